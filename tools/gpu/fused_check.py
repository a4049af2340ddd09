"""The fused kernel (dpm_core.nn.fused) against the eager network on the GPU, one committed model:

    CUDA_LAUNCH_BLOCKING=1 python3 tools/gpu/fused_check.py dpm_k50 1001 50 [bq ch warps]

B points with K photons each, random valid counts 0..K (padded neighbourhoods), random features
in [-1, 1]. Prints the largest difference from the float32 eager model and the eager output's
peak, or the error. Run each model in its own process: an illegal address ends the CUDA context.
On 2026-12-16 (H200, Triton 3.6.0, commit 6c64a58) this faulted or differed (0.4-0.8 of the peak)
for every K = 50 case and passed for dpm_k500 (K = 500, 1 x 128-row chunks): the open defect.
"""

import sys

import torch

from dpm_core.nn.checkpoint import load_model
from dpm_core.nn.fused import FusedNetwork
from dpm_core.nn.models import direct_log_scale

name, B, K = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
tile = tuple(int(v) for v in sys.argv[4:7]) or None
m, _ = load_model(f"data/models/{name}/model.safetensors", device="cuda")
g = torch.Generator(device="cuda").manual_seed(0)
x = torch.rand(B, K, 9, device="cuda", generator=g) * 2 - 1
mask = torch.arange(K, device="cuda")[None] < torch.randint(0, K + 1, (B,), device="cuda", generator=g)[:, None]
n = torch.full((B,), 1e5, device="cuda")
net = FusedNetwork(m, tile=tile)
with torch.no_grad():
    if m.cfg.arch == "direct":
        ls = direct_log_scale(torch.rand(B, 3, device="cuda"), torch.rand(B, device="cuda") * 0.01 + 1e-3,
                              torch.full((B,), 1e6, dtype=torch.float64, device="cuda"))
        out, ref = net(x, mask, n, ls, K), m(x, mask, n, ls, K)
    else:
        out, ref = net(x, mask, n, K), m(x, mask, n, K)
torch.cuda.synchronize()
print(name, B, K, tile, "max |fused - eager|", float((out - ref).abs().max()), "peak", float(ref.abs().max()))
