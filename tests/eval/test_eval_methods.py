"""The method registry on real Warp kernels (CPU): every classical method converges to the
closed-form planar-mirror caustic as photons grow; the learned-method hook with unit weights is
exactly uniform PM; chunked tracing equals one launch; budget conversions."""


import time
from pathlib import Path
import numpy as np
import pytest

from mirror_caustic import analytic_floor_radiance, mirror_scene  # noqa: E402  (tests/, via conftest)

from dpm_core.eval import methods as M  # noqa: E402
from dpm_core.render import build_device_scene, render_gbuffer  # noqa: E402
from dpm_core.scene import parse_scene  # noqa: E402

BUDGETS = (20_000, 80_000, 320_000)   # emitted paths; x4 per step


@pytest.fixture(scope="module")
def mirror():
    scene = parse_scene(mirror_scene(16))
    ds = build_device_scene(scene, "cpu")
    gb = render_gbuffer(ds)
    m = gb.mask > 0.5
    assert m.all()
    pts = M.Points(gb.position[m], gb.normal[m], gb.albedo[m], scene.camera, "cpu")
    want = analytic_floor_radiance(pts.position[:, 0].astype(np.float64), pts.position[:, 2].astype(np.float64))
    return ds, pts, want


def test_every_classical_method_converges_to_the_mirror_caustic(mirror):
    """Mean squared relative error against the closed form at 20k, 80k, 320k paths (~0.93 stored
    photons a path, ~1.8% of them in view).

    PM is consistent only if K grows with N while K/N -> 0, so K doubles as N quadruples (K ~
    sqrt N): the variance ~1/K halves and the squared bias ~(K/N)^2 falls 4x, so the error should
    fall to <= 0.5x per step. (At a fixed K the error stalls at the ~1/K variance floor: that is
    the estimator, not a failure.) The progressive methods run passes of 20k paths (1, 4, 16
    passes): PPM's MSE ~ passes^(-2/3), 0.4x per step (APPM = PPM during its 4 warm-up passes).
    Noise margin: 256 points with overlapping neighbourhoods (~100 independent ones) give the MSE
    a ~15% relative sampling error, so an expected 0.4-0.5x step can measure up to ~0.65x; we
    require < 0.75x per step, and the largest budget at least 4x better than the smallest."""
    ds, pts, want = mirror
    errs: dict[str, list[float]] = {}
    for i, n in enumerate(BUDGETS):
        settings = M.Settings(ks=(8 * 2 ** i,), pass_paths=20_000)
        b = M.Budget(ds, pts, n, seed=7, settings=settings)
        for m in M.classical_methods(settings).values():
            r = m.run(b)
            assert r.paths == n and r.photons > 0.8 * n and min(r.t_trace, r.t_search, r.t_estimate) >= 0
            np.testing.assert_allclose(r.radiance[:, 0], r.radiance[:, 2], rtol=1e-6)   # grey scene
            name = m.name.rsplit("_k", 1)[0] if m.family == "pm" else m.name
            errs.setdefault(name, []).append(float(np.mean((r.radiance[:, 0] - want) ** 2 / want ** 2)))
    assert set(errs) == {"pm_uniform", "pm_cone", "pm_epanechnikov", "ppm", "sppm", "appm"}
    for name, e in errs.items():
        assert e[1] < 0.75 * e[0] and e[2] < 0.75 * e[1], (name, e)
        assert e[2] < 0.25 * e[0], (name, e)


def test_learned_hook_with_unit_weights_is_uniform_pm(mirror):
    ds, pts, _ = mirror
    seen = {}

    def predict(features, mask, *, radius, n_emitted, n_photons, k):
        seen.update(features=features, mask=mask, radius=radius, n_photons=n_photons, k=k)
        return np.ones(mask.shape, np.float32)

    M.register_learned("unit", predict, k=16)
    try:
        settings = M.Settings(ks=(16,))
        b = M.Budget(ds, pts, 40_000, seed=3, settings=settings)
        methods = {m.name: m for m in M.select(["pm_uniform", "unit"], settings)}
        assert list(methods) == ["pm_uniform_k16", "unit"] and methods["unit"].family == "learned"
        ref, got = methods["pm_uniform_k16"].run(b), methods["unit"].run(b)
    finally:
        M.unregister_learned("unit")
    np.testing.assert_allclose(got.radiance, ref.radiance, rtol=1e-6)
    f, mask = seen["features"].cpu().numpy(), seen["mask"].cpu().numpy()   # torch, on the points' device
    assert f.shape == (len(pts.position), 16, 9) and f.dtype == np.float32 and mask.all()
    assert np.abs(f).max() <= 1.0 + 1e-5                 # the contract: every feature in [-1, 1]
    assert np.abs(f[..., 2]).max() < 1e-4                 # photons lie on the floor: no normal offset
    np.testing.assert_allclose(np.linalg.norm(f[..., 3:6], axis=-1), 1.0, atol=1e-5)   # unit wi
    assert np.max(np.linalg.norm(f[..., 0:2], axis=-1)) == pytest.approx(1.0, abs=1e-5)  # K-th on the rim
    assert seen["n_photons"] == got.photons and seen["k"] == 16
    with pytest.raises(ValueError, match="taken"):
        M.register_learned("ppm", predict, k=16)


def test_direct_learned_method_returns_its_irradiance(mirror):
    ds, pts, _ = mirror
    E0 = 0.85   # W/m^2, any constant

    M.register_learned("direct", lambda f, mask, **kw: np.full((mask.shape[0], 3), E0), k=4, direct=True)
    try:
        (m,) = M.select(["direct"], M.Settings(ks=(4,)))
        r = m.run(M.Budget(ds, pts, 5000, seed=1, settings=M.Settings(ks=(4,))))
    finally:
        M.unregister_learned("direct")
    np.testing.assert_allclose(r.radiance, pts.albedo / np.pi * E0, rtol=1e-6)   # L = albedo / pi * E


def test_chunked_tracing_equals_one_launch(mirror):
    ds = mirror[0]
    one = M.trace_map(ds, 5000, 11, chunk_paths=1 << 20)
    many = M.trace_map(ds, 5000, 11, chunk_paths=700)
    assert one.n_photons == many.n_photons > 0 and one.n_emitted == many.n_emitted == 5000
    for a, b in ((one.position, many.position), (one.flux, many.flux), (one.wi, many.wi)):
        np.testing.assert_array_equal(a.numpy(), b.numpy())


def test_split_trace_slices_are_the_separately_traced_parts(mirror):
    """A budget is traced once for PM and the progressive passes: each part's slice of the map
    (boundaries across and inside launches, an empty-ish part) is, byte for byte, what tracing
    that part's paths alone gives."""
    ds = mirror[0]
    sizes = [3000, 1, 5000, 2999, 700]
    pm, starts = M.trace_split(ds, sizes, 11, chunk_paths=2048)
    assert len(starts) == len(sizes) + 1 and starts[0] == 0 and starts[-1] == pm.n_photons
    assert pm.n_emitted == sum(sizes) and np.all(np.diff(starts) >= 0)
    offset = 0
    for i, m in enumerate(sizes):
        alone = M.trace_map(ds, m, 11, chunk_paths=1 << 20, path_offset=offset)
        a, b = starts[i], starts[i + 1]
        assert alone.n_photons == b - a
        for whole, part in ((pm.position, alone.position), (pm.flux, alone.flux), (pm.normal, alone.normal),
                            (pm.wi, alone.wi)):
            np.testing.assert_array_equal(whole.numpy()[a:b], part.numpy())
        offset += m


def test_progressive_methods_share_the_trace_and_match_per_pass_tracing(mirror):
    """PPM/APPM of a budget, computed together on slices of its one map, equal (bit for bit) the
    same passes traced one by one; SPPM computed alone equals PPM (the reason SPPM takes PPM's
    result when both are evaluated); the budget's wall split counts the shared trace once."""
    from dpm_core.density import appm_pass, initial_radius, ppm_pass, progressive_init, radiance

    ds, pts, _ = mirror
    s = M.Settings(pass_paths=7000)
    b = M.Budget(ds, pts, 30_001, seed=5, settings=s)
    got = {k: b.progressive(k) for k in M.PROGRESSIVE}
    assert b.wall["trace"] == got["ppm"].t_trace == got["appm"].t_trace > 0
    assert b.wall["search"] == pytest.approx(got["ppm"].t_search + got["appm"].t_search)
    assert got["sppm"].info["same_as"] == "ppm" and got["ppm"].info["passes"] == 5
    for kind, step in (("ppm", ppm_pass), ("appm", appm_pass)):
        st = progressive_init(pts.position, pts.normal, initial_radius(pts.camera, pts.position, s.radius_px),
                              alpha=s.alpha, device="cpu")
        offset = 0
        for m in b.passes():
            p = M.trace_map(ds, m, 5, s.chunk_paths, path_offset=offset)
            step(st, p.position, p.flux, p.normal, n_emitted=m)
            offset += m
        np.testing.assert_array_equal(got[kind].radiance, radiance(st, pts.albedo))
    alone = M.Budget(ds, pts, 30_001, seed=5, settings=s, progressive=("sppm",)).progressive("sppm")
    assert "same_as" not in alone.info
    np.testing.assert_array_equal(alone.radiance, got["ppm"].radiance)


def test_calibration_grows_until_it_is_timed(mirror):
    ds = mirror[0]
    s = M.Settings()
    rate, ppp, n = M.calibrate(ds, 1000, 5, s, min_seconds=0.0)
    assert n == 1000 and rate > 0 and 0.8 < ppp <= 1.0 + 1e-9     # ~0.93 stored photons a path here
    _, _, n = M.calibrate(ds, 1000, 5, s, min_seconds=1e6, max_paths=16_000)
    assert n == 16_000                                            # 1000 -> 4000 -> 16000, then capped


def test_budgets_and_passes():
    assert M.budget_paths("time", 0.5, 2e6, 0.1, 10**9) == 1_000_000
    assert M.budget_paths("photons", 15_000, 2e6, 0.1, 10**9) == 150_000
    assert M.budget_paths("photons", 15_000, 2e6, 0.1, 1000) == 1000      # clipped at max_paths
    with pytest.raises(ValueError, match="kind"):
        M.budget_paths("paths", 1, 1, 1, 1)
    b = M.Budget(None, None, 1_000_003, 0, M.Settings(pass_paths=100_000, max_passes=8))
    sizes = b.passes()
    assert len(sizes) == 8 and sum(sizes) == 1_000_003 and max(sizes) - min(sizes) <= 1
    assert M.Budget(None, None, 3, 0, M.Settings(pass_paths=1)).passes() == [1, 1, 1]
    with pytest.raises(ValueError, match="unknown method"):
        M.select(["pm_gauss"], M.Settings())
    names = [m.name for m in M.select(["pm_cone", "appm", "pm_cone_k50"], M.Settings(ks=(50, 500)))]
    assert names == ["pm_cone_k50", "pm_cone_k500", "appm"]


def test_torch_weights_stay_on_the_device_and_give_the_same_estimate(mirror):
    """A network's torch weights take the on-device Eqn. 2 path; w = 1 is still uniform PM."""
    import torch

    ds, pts, _ = mirror
    M.register_learned("unit_torch", lambda f, mask, **kw: torch.ones(mask.shape), k=16)
    try:
        settings = M.Settings(ks=(16,))
        b = M.Budget(ds, pts, 40_000, seed=3, settings=settings)
        methods = {m.name: m for m in M.select(["pm_uniform", "unit_torch"], settings)}
        ref, got = methods["pm_uniform_k16"].run(b), methods["unit_torch"].run(b)
    finally:
        M.unregister_learned("unit_torch")
    np.testing.assert_allclose(got.radiance, ref.radiance, rtol=1e-9, atol=1e-300)


def test_learned_methods_of_one_k_share_the_features_and_each_pays_for_them(mirror):
    """The network input is made once per (budget, K) and shared; every learned method's
    estimation time includes its making (what it would pay alone); the budget's wall counts it once."""
    ds, pts, _ = mirror
    made = []

    def features(points, pm, nb):
        made.append(nb.index.shape)
        time.sleep(0.05)   # a cost the timings must show
        return M.network_features(points, pm, nb)

    def unit(f, mask, **kw):
        return np.ones(mask.shape, np.float32)

    for name in ("unit_a", "unit_b"):
        M.register_learned(name, unit, k=8, features=features)
    try:
        settings = M.Settings(ks=(8,))
        b = M.Budget(ds, pts, 20_000, seed=2, settings=settings)
        ra, rb = (m.run(b) for m in M.select(["unit_a", "unit_b"], settings))
        M.Budget(ds, pts, 20_000, seed=2, settings=settings).features(16, features)   # another K: made again
    finally:
        for name in ("unit_a", "unit_b"):
            M.unregister_learned(name)
    assert made == [(len(pts.position), 8), (len(pts.position), 16)]
    np.testing.assert_array_equal(ra.radiance, rb.radiance)
    assert ra.t_estimate >= 0.05 and rb.t_estimate >= 0.05
    assert 0.05 <= b.wall["estimate"] < ra.t_estimate + rb.t_estimate


def test_warm_up_runs_on_a_prefix_that_keeps_the_count_class(mirror):
    """The untimed warm-up runs every method on at most ~256 shading points (the first ones), and
    the count keeps the full count's residue mod 16 (Triton's integer specialisation)."""
    _, pts, _ = mirror
    for q in (100, 256, 272, 1000, 1003):
        reps = -(-q // len(pts.position))
        full = M.Points(np.tile(pts.position, (reps, 1))[:q], np.tile(pts.normal, (reps, 1))[:q],
                        np.tile(pts.albedo, (reps, 1))[:q], pts.camera, "cpu")
        sub = M.warm_up_points(full)
        n = len(sub.position)
        assert n == min(q, 256 + q % 16) and n % 16 == q % 16
        np.testing.assert_array_equal(sub.position, full.position[:n])
        np.testing.assert_array_equal(sub.albedo, full.albedo[:n])
        assert (sub is full) == (n == q)


@pytest.mark.parametrize("model", ["dpm_k50", "direct_k50_l2"])
def test_committed_network_on_no_shading_points_gives_an_empty_result(model):
    """A learned method asked for zero points returns zero rows (it used to concatenate an empty
    list of chunks and raise from torch.cat)."""
    import torch

    from dpm_core.eval.learned import register_model

    name, = register_model(Path(__file__).parents[2] / "data" / "models" / model / "model.safetensors")
    try:
        predict = M._LEARNED[name][0]
        f, mask = torch.zeros((0, 50, 9)), torch.zeros((0, 50), dtype=torch.bool)
        kw = dict(radius=torch.zeros(0), n_emitted=1000, n_photons=100, k=50)
        out = predict(f, mask, **kw, **({"albedo": np.zeros((0, 3))} if model.startswith("direct") else {}))
        assert tuple(out.shape) == ((0, 3) if model.startswith("direct") else (0, 50))
    finally:
        M.unregister_learned(name)


@pytest.mark.parametrize("model", ["dpm_l_k500", "direct_k50_l2"])
def test_committed_network_in_cpu_chunks_equals_one_pass(model, monkeypatch):
    """The evaluation runs an eager network on the CPU in cache-sized chunks of points
    (``chunk_entries``); the result is the network on all points at once."""
    import torch

    from dpm_core.eval import learned
    from dpm_core.nn.checkpoint import load_model
    from dpm_core.nn.loss import inverse_mulaw
    from dpm_core.nn.models import direct_log_scale

    path = Path(__file__).parents[2] / "data" / "models" / model / "model.safetensors"
    net, _ = load_model(path)
    K, Q = 24, 37
    assert learned.chunk_entries(net.cfg, "cpu") == (8 << 20) // (4 * max(net.cfg.extractor + net.cfg.predictor))
    assert learned.chunk_entries(net.cfg, "cuda") == learned.CHUNK_ENTRIES
    monkeypatch.setattr(learned, "CPU_LAYER_BYTES", 4 * max(net.cfg.extractor + net.cfg.predictor) * 5 * K)  # 5 points
    name, = learned.register_model(path, ks=(K,), name="chunked")
    g = torch.Generator().manual_seed(0)
    f = torch.rand(Q, K, 9, generator=g) * 2 - 1
    mask = torch.arange(K)[None] < torch.randint(0, K + 1, (Q, 1), generator=g)
    kw = dict(radius=torch.rand(Q, generator=g) * 0.1 + 0.01, n_emitted=1e6, n_photons=3e5, k=K)
    try:
        predict = M._LEARNED[name][0]
        with torch.no_grad():
            n = torch.full((Q,), 3e5)
            if model.startswith("direct"):
                albedo = np.full((Q, 3), 0.5, np.float32)
                got = predict(f, mask, **kw, albedo=albedo)
                scale = direct_log_scale(torch.as_tensor(albedo), kw["radius"], torch.full((Q,), 1e6, dtype=torch.float64))
                t = net(f, mask, n, scale, K).float()
                want = np.pi * inverse_mulaw(t, net.cfg.mu) / 0.5
            else:
                got, want = predict(f, mask, **kw), net(f, mask, n, K)
    finally:
        M.unregister_learned(name)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-7)
