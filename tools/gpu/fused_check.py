"""A fused kernel against the eager network on the GPU, one committed model:

    CUDA_LAUNCH_BLOCKING=1 python3 tools/gpu/fused_check.py dpm_k50 1001 50 [--tile 2 64 4] [--point-rows 64]
        [--precision fp16] [--multi-pass] [--full] [--mask-dtype int8|float32|uint8] [--wgmma] [--tol 0.01]
        [--backend triton|mma] [--sum]

``--backend mma``: the tensor-core kernel (``dpm_core.nn.fused_mma``; ``--multi-pass`` there
recomputes the features instead of keeping them); ``--sum`` also checks Eqn. 2's sum from the
kernel (``kernel_sum``) against the eager weights' sum.

B points with K photons each, random valid counts 0..K (padded neighbourhoods; ``--full``: all K
valid), random features in [-1, 1]. Prints the largest difference from the float32 eager model
and the eager output's peak, or the error. Run each model in its own process: an illegal address
ends the CUDA context. ``--wgmma`` compiles every tile with Triton's Hopper warp-group products
(``fused.compile_env`` turns them off for 4-warp tiles): how the defect of 2026-12-16/17
reproduces (H100 and H200, Triton 3.6.0: illegal address for dpm_k50 and direct_k50_l2, NaN for
dpm_k500; with them off all three match, docs/benchmarks.md "Fused inference kernel"). Run it
with a fresh ``TRITON_CACHE_DIR``: Triton's disk cache is keyed on the variable, not on this flag.
"""

import argparse
import sys

import torch

from dpm_core.nn import fused
from dpm_core.nn.checkpoint import load_model
from dpm_core.nn.fused import FusedNetwork
from dpm_core.nn.models import direct_log_scale

ap = argparse.ArgumentParser()
ap.add_argument("name")
ap.add_argument("B", type=int)
ap.add_argument("K", type=int)
ap.add_argument("--tile", type=int, nargs=3)
ap.add_argument("--point-rows", type=int, help="rows of the point-level tensors (FusedNetwork point_rows)")
ap.add_argument("--precision", default="fp16")
ap.add_argument("--multi-pass", action="store_true")
ap.add_argument("--full", action="store_true")
ap.add_argument("--mask-dtype", default="int8")
ap.add_argument("--device", default="cuda")
ap.add_argument("--wgmma", action="store_true", help="Hopper warp-group products for every tile (reproduces the defect)")
ap.add_argument("--backend", default="triton", choices=["triton", "mma"])
ap.add_argument("--sum", action="store_true", help="also the kernel's sum of w Phi (DPM only)")
ap.add_argument("--tol", type=float, help="exit 1 unless max |fused - eager| <= tol x the eager peak")
a = ap.parse_args()
if a.wgmma:
    fused.compile_env = lambda num_warps: {}
dev, B, K = a.device, a.B, a.K
m, _ = load_model(f"data/models/{a.name}/model.safetensors", device=dev)
g = torch.Generator(device=dev).manual_seed(0)
x = torch.rand(B, K, 9, device=dev, generator=g) * 2 - 1
count = torch.full((B,), K, device=dev) if a.full else torch.randint(0, K + 1, (B,), device=dev, generator=g)
mask = torch.arange(K, device=dev)[None] < count[:, None]
n = torch.full((B,), 1e5, device=dev)
if a.backend == "mma":
    from dpm_core.nn.fused_mma import MmaNetwork

    net = MmaNetwork(m, keep=1 if a.multi_pass else 2)
else:
    net = FusedNetwork(m, precision=a.precision, tile=tuple(a.tile) if a.tile else None,
                       single_pass=not a.multi_pass, point_rows=a.point_rows)
    net.mask_dtype = getattr(torch, a.mask_dtype)
with torch.no_grad():
    if m.cfg.arch == "direct":
        ls = direct_log_scale(torch.rand(B, 3, device=dev), torch.rand(B, device=dev) * 0.01 + 1e-3,
                              torch.full((B,), 1e6, dtype=torch.float64, device=dev))
        out = net(x, mask, n, ls, K)
        if dev == "cuda":
            torch.cuda.synchronize()
        ref = m(x, mask, n, ls, K)
    else:
        out = net(x, mask, n, K)
        if dev == "cuda":
            torch.cuda.synchronize()
        ref = m(x, mask, n, K)
if a.sum and m.cfg.arch != "direct":   # Eqn. 2's sum from the kernel against the eager weights'
    flux = torch.rand(B, K, 3, device=dev, generator=g) * 10.0 ** torch.randint(-3, 4, (B, K, 1), device=dev, generator=g)
    with torch.no_grad():
        _, e = net.kernel_sum(x, mask, flux, n, K)
        ref_e = torch.einsum("bk,bkc->bc", torch.where(mask, ref, 0.0), torch.where(mask[..., None], flux, 0.0))
    de = (e - ref_e).abs() / ref_e.abs().clamp_min(1e-3 * float(ref_e.abs().max()))
    print("kernel sum: max relative difference", float(de.max()))
    if a.tol is not None and not float(de.max()) <= 10 * a.tol:
        sys.exit(1)
d = (out - ref).abs()
worst = int(d.reshape(B, -1).max(-1).values.argmax())
print(vars(a), "max |fused - eager|", float(d.max()), "peak", float(ref.abs().max()),
      "worst point", worst, "its valid count", int(count[worst]))
if a.tol is not None and not float(d.max()) <= a.tol * float(ref.abs().max()):
    sys.exit(1)
