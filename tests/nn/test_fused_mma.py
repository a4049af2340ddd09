"""The host side of the tensor-core kernel (dpm_core.nn.fused_mma), on the CPU.

The kernel's PTX needs a CUDA card (``tools/gpu/mma.sh`` checks it there). Its code runs here:
``fused_mma.cu`` compiled for the CPU with ``mma_emulator.hpp`` (each lane a thread, mma.sync,
shuffles and ballots emulated from the PTX ISA's definitions), against the eager model. Also
tested: the packing of the weights into ``mma.m16n8k16`` B fragments and of the
biases into accumulator order, checked against the PTX ISA's fragment tables entry by entry;
and the packed network as a whole, read back through those tables at the kernel's offsets and
evaluated step by step as the kernel does (chunks of 32 rows, the masked pooling, the context's
product as the first predictor layer's bias, the replicated last column, float16 operands),
against the eager model.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from dpm_core.nn.fused_mma import MAX_WIDTH, SOURCE, MmaNetwork, constants_header, pack_b, pack_bias, supported
from dpm_core.nn.models import build_model, preset


def perturbed(cfg, seed=0):
    torch.manual_seed(seed)
    m = build_model(cfg).eval()
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.2)
    return m


def halves(packed: torch.Tensor) -> torch.Tensor:
    """int32 [..] -> float32 [.., 2] (low half, high half) of the float16 pairs."""
    lo = (packed & 0xFFFF).to(torch.int16)
    hi = ((packed >> 16) & 0xFFFF).to(torch.int16)
    return torch.stack([lo.view(torch.float16), hi.view(torch.float16)], -1).float()


def test_pack_b_matches_the_ptx_fragment_table():
    """PTX ISA, mma.m16n8k16 .f16 B fragment: lane = 4 groupID + threadID_in_group holds b0, b1
    (register 0) at rows 2 tig + {0, 1} and b2, b3 (register 1) at rows 2 tig + 8 + {0, 1}, all in
    column groupID; fragment (kk, j) covers rows 16 kk.., columns 8 j.."""
    kd, nd = 32, 32
    w = torch.arange(kd * nd, dtype=torch.float32).reshape(kd, nd)   # exact in float16 (< 2048)
    p = halves(pack_b(w)).reshape(kd // 16, nd // 16, 32, 2, 2, 2)    # [kk, pair, lane, n-tile, reg, half]
    for kk, j, lane in [(0, 0, 0), (0, 0, 5), (1, 0, 31), (0, 1, 6), (1, 1, 19), (1, 3, 9)]:
        g, tig = divmod(lane, 4)
        row, col = 16 * kk + 2 * tig, 8 * j + g
        frag = p[kk, j // 2, lane, j % 2]
        assert frag[0].tolist() == [w[row, col], w[row + 1, col]]
        assert frag[1].tolist() == [w[row + 8, col], w[row + 9, col]]
    single = halves(pack_b(w[:, :8])).reshape(kd // 16, 32, 2, 2)    # nd = 8: one fragment a lane
    assert single[1, 9, 1].tolist() == [w[16 + 2 + 8, 2], w[16 + 3 + 8, 2]]
    for bad in ((20, 16), (16, 24)):
        with pytest.raises(ValueError, match="16k, 16n"):
            pack_b(torch.zeros(*bad))


def test_pack_bias_is_in_accumulator_order():
    """C fragment: c0, c1 at (groupID, 2 tig + {0, 1}), c2, c3 at (groupID + 8, same columns)."""
    v = torch.arange(13, dtype=torch.float32)
    p = pack_bias(v, 16).reshape(2, 4, 4)   # [n-tile, tig, 4]
    assert p[0, 1].tolist() == [2, 3, 2, 3]
    assert p[1, 2].tolist() == [12, 0, 12, 0]   # column 13 is padding
    assert p[1, 0].tolist() == [8, 9, 8, 9]


def unpack_b(net: MmaNetwork, name: str, kd: int, nd: int) -> torch.Tensor:
    """The [kd, nd] matrix at ``net.offsets[name]`` (uint2 units), through the PTX B table."""
    n = kd // 16 * nd // 8 * 64
    p = halves(net.wts[2 * net.offsets[name]: 2 * net.offsets[name] + n].cpu())
    # [kk, j, lane, reg, half]: nd = 8 one fragment a lane, else n-tiles 2q, 2q + 1 side by side
    p = p.reshape(kd // 16, 1, 32, 2, 2) if nd == 8 else \
        p.reshape(kd // 16, nd // 16, 32, 2, 2, 2).transpose(2, 3).reshape(kd // 16, nd // 8, 32, 2, 2)
    w = torch.empty(kd, nd)
    for kk in range(kd // 16):
        for j in range(nd // 8):
            for lane in range(32):
                g, tig = divmod(lane, 4)
                for r in range(2):
                    for h in range(2):
                        w[16 * kk + 2 * tig + 8 * r + h, 8 * j + g] = p[kk, j, lane, r, h]
    return w


def unpack_bias(net: MmaNetwork, name: str, n: int) -> torch.Tensor:
    """The n-vector at ``net.offsets[name]`` (floats), read from lane t's (c0, c1) of each n-tile."""
    p = net.bs[net.offsets[name]: net.offsets[name] + 2 * n].cpu().reshape(n // 8, 4, 4)
    return p[:, :, :2].reshape(-1)


def emulate(net: MmaNetwork, x, mask, n_photons, k: int) -> torch.Tensor:
    """The kernel's steps at the matrix level from the packed buffers: w [B, K]."""
    from dpm_core.nn.models import scalar_inputs

    f16 = lambda t: t.half().float()  # noqa: E731  (the products' operands)
    relu = torch.relu
    B, K = mask.shape
    nch = math.ceil(K / net.rows)
    rows = nch * net.rows
    X = torch.zeros(B, rows, 16)
    valid = torch.zeros(B, rows, dtype=torch.bool)
    valid[:, :K] = mask
    X[:, :K, :9] = torch.where(mask[..., None], x, 0.0)
    W = {n: unpack_b(net, n, kd, nd) for n, kd, nd in [("O1", 16, net.H1), ("O2", net.H1, net.H2),
                                                        ("O3", net.H2, net.C), ("OPF", net.C, net.P1),
                                                        ("OPC", 2 * net.C, net.P1), ("OP2", net.P1, net.P2),
                                                        ("OP3", net.P2, 8)]}
    b = {n: unpack_bias(net, n, d) for n, d in [("B1", net.H1), ("B2", net.H2), ("B3", net.C), ("BP1", net.P1),
                                                 ("BP2", net.P2), ("WS", net.P1)]}
    ws1 = net.bs[net.offsets["WS"] + 2 * net.P1: net.offsets["WS"] + 4 * net.P1].cpu().reshape(-1, 4, 4)[:, :, :2].reshape(-1)
    h = relu(f16(X) @ f16(W["O1"]) + b["B1"])
    h = relu(f16(h) @ f16(W["O2"]) + b["B2"])
    f = relu(f16(h) @ f16(W["O3"]) + b["B3"]) * valid[..., None]
    mx, mean = f.amax(1), f.sum(1) / valid.sum(1, keepdim=True).clamp_min(1)
    s = torch.nn.functional.pad(scalar_inputs(n_photons, k, net.cfg.any_k, X), (0, 2 - net.cfg.n_scalars))
    pb = f16(torch.cat([mx, mean], -1)) @ f16(W["OPC"]) + b["BP1"] + s[:, :1] * b["WS"] + s[:, 1:] * ws1
    h = relu(f16(f) @ f16(W["OPF"]) + pb[:, None])
    h = relu(f16(h) @ f16(W["OP2"]) + b["BP2"])
    o = f16(h) @ f16(W["OP3"]) + net.bs[net.offsets["BP3"]].cpu()
    assert torch.equal(o[..., 0], o[..., 7])   # the last layer's weights in all 8 columns
    w = torch.nn.functional.softplus(o[..., 0]) * valid
    return w[:, :K]


@pytest.mark.parametrize("arch,K", [("dpm", 50), ("dpm", 37), ("dpm", 130), ("dpm_any_k", 50)])
def test_packed_network_read_back_matches_the_eager_model(arch, K):
    cfg = preset("dpm", any_k=True) if arch == "dpm_any_k" else preset(arch)
    m = perturbed(cfg)
    net = MmaNetwork(m)
    g = torch.Generator().manual_seed(1)
    B = 24
    counts = torch.randint(0, K + 1, (B,), generator=g)
    counts[0], counts[1] = 0, K                       # an empty and a full neighbourhood
    mask = torch.arange(K)[None] < counts[:, None]
    x = torch.rand(B, K, 9, generator=g) * 2 - 1
    x[~mask] = float("nan")                           # padding may hold anything
    n = torch.full((B,), 3e4)
    with torch.no_grad():
        ref = m(x, mask, n, K)
        got = emulate(net, x, mask, n, K)
    assert torch.isfinite(got).all()
    assert float((got - ref).abs().max()) <= 5e-3 * float(ref.abs().max())   # float16 operands (seen: 1e-3)


def test_offsets_are_aligned_and_the_network_fits_the_kernel():
    net = MmaNetwork(perturbed(preset("dpm")))
    for name in ("B1", "B2", "B3", "BP1", "BP2", "WS"):
        assert net.offsets[name] % 4 == 0, name     # float4 loads: 16-byte aligned
    assert net.constants(50, True, True, False)["KEEP"] == 1 and net.constants(50, True, True, False)["NCH"] == 2
    assert net.constants(500, True, True, False)["KEEP"] == 0
    assert MmaNetwork(perturbed(preset("dpm")), keep=1).constants(50, True, True, False)["KEEP"] == 0
    with pytest.raises(ValueError, match=f"at most {MAX_WIDTH} channels"):
        MmaNetwork(perturbed(preset("dpm_l")))
    with pytest.raises(TypeError, match="DPM or Direct"):
        MmaNetwork(torch.nn.Linear(2, 2))


@pytest.mark.skipif(torch.cuda.is_available(), reason="the refusal on a machine without a GPU")
def test_launch_off_cuda_is_refused_with_a_clear_error():
    assert not supported("cpu")
    net = MmaNetwork(perturbed(preset("dpm")))
    x, mask = torch.zeros(2, 5, 9), torch.ones(2, 5, dtype=torch.bool)
    with pytest.raises(RuntimeError, match="CUDA devices only"):
        net(x, mask, torch.full((2,), 1e4), 5)
    with pytest.raises(ValueError, match="features: expected shape"):
        net(torch.zeros(2, 5, 8), mask, torch.full((2,), 1e4), 5)


# ------------------------------------------------------------------ the kernel body on the CPU

EMULATOR = Path(__file__).with_name("mma_emulator.hpp")


@functools.lru_cache(maxsize=None)
def emulated_kernel(constants: tuple, build_dir: str):
    """The body of ``fused_mma.cu`` compiled for the CPU with ``mma_emulator.hpp`` (g++, C++20):
    a ctypes function over the kernel's arguments."""
    head = constants_header(constants)
    src = f"""#define DPM_MMA_EMULATE 1
#include "{EMULATOR}"
static void dpm_point(arr<const float> feat, arr<const int8_t> mask, arr<const float> flux, arr<const float> s,
                      arr<const int32_t> wts, arr<const float> bs, arr<float> w_out, arr<float> e_out,
                      arr<float> ctx_out, int B, int K, int tid) {{
{head}
#include "{SOURCE}"
}}
extern "C" void dpm_run(const float* feat, const int8_t* mask, const float* flux, const float* s, const int32_t* wts,
                        const float* bs, float* w_out, float* e_out, float* ctx_out, int B, int K) {{
    dpm_emu::run_warps(B, [&](int tid) {{
        dpm_point({{feat}}, {{mask}}, {{flux}}, {{s}}, {{wts}}, {{bs}}, {{w_out}}, {{e_out}}, {{ctx_out}}, B, K, tid);
    }});
}}
"""
    name = hashlib.sha1(src.encode() + SOURCE.read_bytes() + EMULATOR.read_bytes()).hexdigest()[:16]
    cpp, lib = Path(build_dir) / f"{name}.cpp", Path(build_dir) / f"{name}.so"
    cpp.write_text(src)
    subprocess.run(["g++", "-std=c++20", "-O1", "-shared", "-fPIC", "-pthread", "-Wno-unknown-pragmas",
                    str(cpp), "-o", str(lib)], check=True, capture_output=True, text=True)
    fn = ctypes.CDLL(str(lib)).dpm_run
    fn.restype = None
    return fn


def run_emulated(net: MmaNetwork, features, mask, flux, s, predict: bool, store_w: bool, build_dir):
    """What ``MmaNetwork._launch`` returns, from the emulated kernel: (w, e, ctx) numpy or None."""
    B, K = mask.shape
    const = net.constants(K, predict, store_w, flux is not None)
    fn = emulated_kernel(tuple(sorted(const.items())), str(build_dir))
    f32 = lambda t: np.ascontiguousarray((np.zeros(4) if t is None else t).reshape(-1), np.float32)  # noqa: E731
    w = np.zeros(B * K, np.float32) if store_w else np.zeros(4, np.float32)
    e = np.zeros(B * 3, np.float32) if flux is not None else np.zeros(4, np.float32)
    ctx = np.zeros(B * 2 * net.C, np.float32) if not predict else np.zeros(4, np.float32)
    args = [f32(features.numpy()), np.ascontiguousarray(mask.numpy().astype(np.int8).reshape(-1)),
            f32(None if flux is None else flux.numpy()), f32(None if s is None else s.numpy()),
            np.ascontiguousarray(net.wts.numpy()), np.ascontiguousarray(net.bs.numpy()), w, e, ctx]
    fn(*[a.ctypes.data_as(ctypes.c_void_p) for a in args], ctypes.c_int(B), ctypes.c_int(K))
    return (w.reshape(B, K) if store_w else None, e.reshape(B, 3) if flux is not None else None,
            ctx.reshape(B, -1) if not predict else None)


needs_gxx = pytest.mark.skipif(shutil.which("g++") is None, reason="needs g++ (C++20) to build the emulated kernel")


def padded_inputs(B, K, seed):
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, K + 1, (B,), generator=g)
    counts[0], counts[1] = 0, K
    mask = torch.arange(K)[None] < counts[:, None]
    mask[2] = torch.rand(K, generator=g) < 0.5          # a scattered mask, not a prefix
    x = torch.rand(B, K, 9, generator=g) * 2 - 1
    x[~mask] = float("nan")                             # padding may hold anything
    flux = torch.rand(B, K, 3, generator=g) * 10.0 ** torch.randint(-3, 4, (B, K, 1), generator=g).float()
    flux[~mask] = float("inf")
    return x, mask, flux, torch.full((B,), 3e4)


@needs_gxx
@pytest.mark.parametrize("arch,K,keep", [("dpm", 50, 2), ("dpm", 37, 2), ("dpm", 50, 1), ("dpm", 130, 2),
                                         ("dpm_any_k", 50, 2), ("dpm", 1, 2), ("data/models/dpm_k50", 50, 2)])
def test_emulated_kernel_matches_the_eager_model(arch, K, keep, tmp_path_factory):
    """The kernel's own code (fused_mma.cu), each lane a thread and the PTX emulated: kernel
    weights and Eqn. 2's sum against the float32 eager model, on padded and scattered masks
    (features kept in shared memory for one pass, and recomputed); O(1) random weights, and the
    committed DPM K=50 (the network the GPU check runs first)."""
    if arch.startswith("data/"):
        from dpm_core.nn.checkpoint import load_model

        m = load_model(Path(__file__).resolve().parents[2] / arch / "model.safetensors", device="cpu")[0].eval()
    else:
        m = perturbed(preset("dpm", any_k=True) if arch == "dpm_any_k" else preset(arch))
    net = MmaNetwork(m, keep=keep)
    x, mask, flux, n = padded_inputs(10, K, seed=K)
    s = net._scalars(n, 10, K, "cpu")
    build = tmp_path_factory.mktemp("mma_emu")
    w, e, _ = run_emulated(net, x, mask, flux, s, True, True, build)
    with torch.no_grad():
        ref = m(x, mask, n, K)
    peak = float(ref.abs().max())
    assert np.isfinite(w).all() and not w[~mask.numpy()].any()     # padding gets weight 0
    assert float(np.abs(w - ref.numpy()).max()) <= 5e-3 * peak, float(np.abs(w - ref.numpy()).max()) / peak
    ref_e = (torch.where(mask, ref, 0.0)[..., None] * torch.where(mask[..., None], flux, 0.0)).sum(1).numpy()
    rel = np.abs(e - ref_e) / np.maximum(np.abs(ref_e), 1e-3 * np.abs(ref_e).max())
    assert rel.max() <= 5e-3
    w2, e2, _ = run_emulated(net, x, mask, flux, s, True, False, build)   # the sum alone
    assert w2 is None and np.array_equal(e2, e)


@needs_gxx
def test_emulated_kernel_pools_the_direct_baselines_context(tmp_path_factory):
    m = perturbed(preset("direct"))
    net = MmaNetwork(m)
    x, mask, _, _ = padded_inputs(8, 50, seed=3)
    _, _, ctx = run_emulated(net, x, mask, None, None, False, False, tmp_path_factory.mktemp("mma_emu"))
    with torch.no_grad():
        ref = m.context(x, mask)[1]
    assert float(np.abs(ctx - ref.numpy()).max()) <= 5e-3 * float(ref.abs().max())
    assert not ctx[0].any()          # no photons: an all-zero context
