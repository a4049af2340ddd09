"""The fused Triton inference kernel (dpm_core.nn.fused) against the eager networks.

On a machine without a GPU the kernel runs in Triton's interpreter (tests/conftest.py), so every
case here checks the kernel's own arithmetic: tiling, chunking over K, masking, pooling, the
predictor without the concat, softplus and the Eqn. 2 sum. "ieee" (float32 products) must match
the eager float32 model to float32 rounding; the tensor-core precisions to their mantissa.
"""

from __future__ import annotations

import math
import os

import pytest
import torch

fused = pytest.importorskip("dpm_core.nn.fused")
if not fused.supported("cuda" if torch.cuda.is_available() else "cpu"):
    pytest.skip("Triton is not installed (or not in interpreter mode on the CPU)", allow_module_level=True)

from dpm_core.nn.checkpoint import load_model  # noqa: E402
from dpm_core.nn.models import build_model, direct_log_scale, preset  # noqa: E402
from dpm_core.nn.fused import FusedNetwork, default_tile  # noqa: E402

DEV = "cuda" if torch.cuda.is_available() else "cpu"
ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]


def perturbed(cfg, seed=0):
    """A network with O(1) random weights (an untrained DPM is nearly the uniform kernel: the
    predictor's last layer starts at 0.01 x its init, which would hide errors in the kernel)."""
    torch.manual_seed(seed)
    m = build_model(cfg).eval()
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.2)
    return m.to(DEV)


def inputs(B, K, seed=0, counts=None):
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, K + 1, (B,), generator=g) if counts is None else torch.as_tensor(counts)
    mask = torch.arange(K)[None, :] < counts[:, None]
    x = torch.rand(B, K, 9, generator=g) * 2 - 1
    x[~mask] = float("nan")                     # padding may hold anything
    flux = torch.rand(B, K, 3, generator=g) * 1e-3
    flux[~mask] = float("inf")
    n = torch.full((B,), 3e4, dtype=torch.float64)
    return x.to(DEV), mask.to(DEV), flux.to(DEV), n.to(DEV)


def eager_sum(w, mask, flux):
    return (torch.where(mask, w, 0.0)[..., None] * torch.where(mask[..., None], flux, 0.0)).sum(1)


CASES = [("dpm", 1), ("dpm", 5), ("dpm", 16), ("dpm", 50), ("dpm", 130), ("dpm_l", 50), ("dpm_l", 70)]


@pytest.mark.parametrize("arch,K", CASES)
def test_ieee_matches_eager_float32(arch, K):
    m = perturbed(preset(arch))
    x, mask, flux, n = inputs(9, K, seed=K)
    with torch.no_grad():
        ref = m(x, mask, n)
    net = FusedNetwork(m, "ieee")
    w = net(x, mask, n)
    assert torch.isfinite(w).all()
    assert torch.equal(w[~mask], torch.zeros_like(w[~mask]))      # padding gets weight 0
    tol = 1e-5 * float(ref.abs().max()) + 1e-6
    assert float((w - ref).abs().max()) <= tol
    w2, e = net.kernel_sum(x, mask, flux, n)
    assert torch.equal(w2, w)
    assert torch.allclose(e, eager_sum(ref, mask, flux), rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("arch,K", [("dpm", 50), ("dpm", 130), ("direct", 50)])
def test_point_rows_variant_matches(arch, K):
    """point_rows = 16 (the first GPU runs' point-level tensors) and the default (64 with 4 warps)
    compute the same network; a size below the points per program
    is refused."""
    m = perturbed(preset(arch))
    x, mask, flux, n = inputs(5, K, seed=K + 1)
    base, tall = FusedNetwork(m, "ieee", point_rows=16), FusedNetwork(m, "ieee")
    assert tall.launch_config(K)[0]["QP"] == 64 and base.launch_config(K)[0]["QP"] == 16
    if arch == "direct":
        assert torch.allclose(tall.context(x, mask), base.context(x, mask), rtol=1e-6, atol=1e-7)
    else:
        w, e = base.kernel_sum(x, mask, flux, n)
        w64, e64 = tall.kernel_sum(x, mask, flux, n)
        assert torch.allclose(w64, w, rtol=1e-6, atol=1e-7) and torch.allclose(e64, e, rtol=1e-6, atol=1e-12)
    with pytest.raises(ValueError, match="point_rows"):
        FusedNetwork(m, "ieee", tile=(2, 64, 4), point_rows=1).context(x, mask)


def test_compile_env_turns_wgmma_off_for_4_warp_tiles_only(monkeypatch):
    """DPM and the direct baseline (4-warp tiles) compile without Hopper warp-group products, DPM-L
    (8 warps) with them; the variable is set only around the launch and the caller's value comes
    back after it."""
    dpm, dpm_l = FusedNetwork(perturbed(preset("dpm"))), FusedNetwork(perturbed(preset("dpm_l")))
    assert fused.compile_env(dpm.launch_config(50)[1]["num_warps"]) == {"DISABLE_MMA_V3": "1"}
    assert fused.compile_env(dpm.launch_config(500)[1]["num_warps"]) == {"DISABLE_MMA_V3": "1"}
    assert fused.compile_env(dpm_l.launch_config(500)[1]["num_warps"]) == {}
    seen = []
    launch = fused._dpm_kernel.__getitem__

    def spy(grid):
        seen.append(os.environ.get("DISABLE_MMA_V3"))
        return launch(grid)
    monkeypatch.setattr(type(fused._dpm_kernel), "__getitem__", lambda self, grid: spy(grid))
    monkeypatch.setenv("DISABLE_MMA_V3", "0")
    x, mask, _, n = inputs(3, 20, seed=2)
    FusedNetwork(perturbed(preset("dpm")), "ieee")(x, mask, n)
    assert seen == ["1"] and os.environ["DISABLE_MMA_V3"] == "0"
    monkeypatch.delenv("DISABLE_MMA_V3")
    with fused._environ({"DISABLE_MMA_V3": "1"}):
        assert os.environ["DISABLE_MMA_V3"] == "1"
    assert "DISABLE_MMA_V3" not in os.environ


def test_any_k_gets_its_k_and_photon_count():
    m = perturbed(preset("dpm", any_k=True), seed=3)
    x, mask, _, n = inputs(6, 40, seed=1)
    net = FusedNetwork(m, "ieee")
    for k in (8, 40, 500):
        with torch.no_grad():
            ref = m(x, mask, n, k)
        assert float((net(x, mask, n, k) - ref).abs().max()) <= 1e-5 * float(ref.abs().max())
    # the inputs matter: another K or photon count gives other weights
    assert not torch.allclose(net(x, mask, n, 8), net(x, mask, n, 500))
    assert not torch.allclose(net(x, mask, n, 40), net(x, mask, n * 100, 40))


def test_direct_baseline_context_and_head():
    m = perturbed(preset("direct"), seed=4)
    x, mask, _, n = inputs(7, 50, seed=2, counts=[0, 1, 50, 20, 7, 49, 3])
    ls = direct_log_scale(torch.rand(7, 3, device=DEV), torch.rand(7, device=DEV) * 0.1 + 0.01,
                          torch.full((7,), 1e5, dtype=torch.float64, device=DEV))
    with torch.no_grad():
        ref = m(x, mask, n, ls)
        _, ctx_ref = m.context(x, mask)
    net = FusedNetwork(m, "ieee")
    assert torch.allclose(net.context(x, mask), ctx_ref, rtol=1e-5, atol=1e-6)
    assert torch.allclose(net(x, mask, n, ls), ref, rtol=1e-5, atol=1e-6)


def test_permutation_and_padding_invariance():
    m = perturbed(preset("dpm"), seed=5)
    x, mask, flux, n = inputs(4, 50, seed=6, counts=[50, 50, 50, 50])
    net = FusedNetwork(m, "ieee")
    w, e = net.kernel_sum(x, mask, flux, n)
    perm = torch.randperm(50, generator=torch.Generator().manual_seed(0)).to(DEV)
    wp, ep = net.kernel_sum(x[:, perm], mask[:, perm], flux[:, perm], n)
    assert torch.allclose(wp, w[:, perm], rtol=1e-5, atol=1e-7)
    assert torch.allclose(ep, e, rtol=1e-5)
    # 14 padded rows of garbage after the 50 real ones change nothing
    pad = lambda t, v: torch.cat([t, torch.full((4, 14) + t.shape[2:], v, dtype=t.dtype, device=DEV)], 1)  # noqa: E731
    w64, e64 = net.kernel_sum(pad(x, 7.0), pad(mask, False), pad(flux, 1e30), n)
    assert torch.allclose(w64[:, :50], w, rtol=1e-5, atol=1e-7) and not w64[:, 50:].any()
    assert torch.allclose(e64, e, rtol=1e-5)


def test_empty_neighbourhoods_and_extreme_flux():
    m = perturbed(preset("dpm"), seed=7)
    x, mask, flux, n = inputs(5, 20, seed=8, counts=[0, 0, 1, 20, 20])
    flux = flux.clone()
    flux[3] = 1e20                     # HDR: the float32 sum of K weights x 1e20 stays finite
    flux[4] = 1e-20
    w, e = FusedNetwork(m, "ieee").kernel_sum(x, mask, flux, n)
    assert torch.isfinite(e).all() and not w[:2].any() and not e[:2].any()
    with torch.no_grad():
        ref = eager_sum(m(x, mask, n), mask, flux)
    assert torch.allclose(e, ref, rtol=1e-5, atol=0)


INTERPRETED = DEV == "cpu"
BF16 = pytest.param("bf16", 2e-2, marks=pytest.mark.skipif(
    INTERPRETED, reason="Triton's CPU interpreter reads bfloat16 tensors as garbage (checked on the GPU)"))


@pytest.mark.parametrize("precision,rtol", [("fp16", 2e-3), BF16, ("tf32", 2e-3)])
def test_tensor_core_precisions_on_trained_weights(precision, rtol):
    """The committed DPM K=50 on inputs in its range: the per-point Eqn. 2 sum within ``rtol``
    (relative to its magnitude) of the float32 eager model; fp16 / tf32 keep 10 mantissa bits,
    bf16 7."""
    model, _ = load_model(ROOT / "data/models/dpm_k50/model.safetensors", device=DEV)
    x, mask, flux, n = inputs(64, 50, seed=9, counts=torch.full((64,), 50))
    x = x.clamp(-1, 1)
    with torch.no_grad():
        ref = eager_sum(model(x, mask, n), mask, flux)
    _, e = FusedNetwork(model, precision).kernel_sum(x, mask, flux, n)
    rel = ((e - ref).abs() / ref.abs()).max()
    assert float(rel) <= rtol, float(rel)


def test_tiles_cover_any_k_and_refuse_bad_shapes():
    for k in (1, 7, 16, 33, 50, 64, 65, 500):
        bq, ch, warps = default_tile(k, 64)
        assert ch & (ch - 1) == 0 and ch >= 16 and bq >= 1 and bq * ch <= 128 and warps in (4, 8)
    m = perturbed(preset("dpm"))
    net = FusedNetwork(m, "fp16", tile=(1, 16, 4))      # a 3-chunk K on a forced small tile
    x, mask, flux, n = inputs(3, 40, seed=10)
    with torch.no_grad():
        ref = eager_sum(m(x, mask, n), mask, flux)
    assert torch.allclose(net.kernel_sum(x, mask, flux, n)[1], ref, rtol=2e-3, atol=1e-8)
    with pytest.raises(ValueError, match="features: expected shape"):
        net(x[:, :, :8], mask, n)
    with pytest.raises(ValueError, match="precision"):
        FusedNetwork(m, "fp8")
    assert math.isfinite(float(net(x[:0], mask[:0], n[:0]).sum()))   # no points: empty output


@pytest.fixture
def eager_and_fused():
    """The committed DPM K=50 registered twice as an evaluation method, eager and fused: the two
    predict callables and their tags; unregistered afterwards."""
    from dpm_core.eval import methods
    from dpm_core.eval.learned import register_model

    path = ROOT / "data/models/dpm_k50/model.safetensors"
    names = []
    try:
        names += register_model(path, device=DEV, name="t_eager", fused=False)
        names += register_model(path, device=DEV, name="t_fused", fused=True)
        yield [(methods._LEARNED[n][0], methods._LEARNED[n][3]) for n in names]
    finally:
        for name in names:
            methods.unregister_learned(name)


def learned_inputs(B, seed):
    x, mask, _, n = inputs(B, 50, seed=seed)
    return x, mask, dict(radius=None, n_emitted=1e6, n_photons=float(n[0]), k=50)


def test_evaluation_registers_the_fused_network(eager_and_fused):
    """dpm_core.eval.learned runs a committed network through the kernel when asked, under its own
    tag (its results are not the eager model's bit for bit)."""
    (eager, tag_e), (fast, tag_f) = eager_and_fused
    x, mask, kw = learned_inputs(16, seed=11)
    assert tag_f == tag_e + "-fused"
    assert torch.allclose(fast(x, mask, **kw), eager(x, mask, **kw), rtol=2e-3, atol=1e-4)


def test_mma_kernel_off_its_cards_takes_the_triton_kernel():
    """``kernel="mma"`` where the tensor-core kernel cannot run (no CUDA sm_80+: here) or the
    network is too wide for it (DPM-L) registers the Triton kernel, under its tag."""
    from dpm_core.eval import methods
    from dpm_core.eval.learned import register_model
    from dpm_core.nn import fused_mma

    names = []
    try:
        for name in ("dpm_k50", "dpm_l_k500"):
            path = ROOT / f"data/models/{name}/model.safetensors"
            names += register_model(path, device=DEV, name=f"t_{name}", fused=True, kernel="mma")
        for n in names:
            tag = methods._LEARNED[n][3]
            wide = "dpm_l" in n
            want = "-fused-mma" if fused_mma.supported(DEV) and not wide else "-fused"
            assert tag.endswith(want), (n, tag)
        with pytest.raises(ValueError, match="kernel: expected one of"):
            register_model(ROOT / "data/models/dpm_k50/model.safetensors", device=DEV, name="t_bad", fused=True,
                           kernel="cuda")
    finally:
        for name in names:
            methods.unregister_learned(name)


def test_evaluation_falls_back_to_eager_where_triton_fails(monkeypatch, caplog, eager_and_fused):
    """A card with too little shared memory for a tile: Triton's error is said once and the eager
    network answers (the same weights as a plain eager registration)."""
    from triton.runtime.errors import OutOfResources

    def fail(self, *a):
        raise OutOfResources(1016832, 232448, "shared memory")

    monkeypatch.setattr(FusedNetwork, "__call__", fail)
    (eager, _), (fast, _) = eager_and_fused
    x, mask, kw = learned_inputs(8, seed=12)
    with caplog.at_level("WARNING"):
        w_f = fast(x, mask, **kw)
        w_f2 = fast(x, mask, **kw)
    assert torch.equal(w_f, eager(x, mask, **kw)) and torch.equal(w_f2, w_f)
    assert sum("eager from here on" in r.message for r in caplog.records) == 1
