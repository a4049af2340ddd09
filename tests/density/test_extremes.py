"""Numerical extremes: 40 decades of flux, K = 1, r = 0, no photons, grazing normals, 1e9 adds."""

import math

import numpy as np

import dpm_core.density as D
from density_helpers import plane_photons, up


def test_flux_spanning_forty_decades(rng):
    K = 41
    flux = np.float32(10.0 ** np.linspace(-20, 20, K))
    rng.shuffle(flux)
    Phi = np.repeat(flux[None, :, None], 3, axis=2)
    d2 = np.sort(rng.random((1, K))).astype(np.float32)
    r2 = float(d2.max())
    E = D.kernel_estimate(Phi, d2, 7, device="cpu")
    exact = math.fsum(float(f) for f in flux) / (7 * math.pi * r2)  # float32*float64 products are exact
    assert np.isfinite(E).all()
    np.testing.assert_allclose(E[0], exact, rtol=4 * np.finfo(np.float64).eps)
    # weighted (learned) form: the small terms are not lost either when the large ones cancel
    w = np.ones((1, K), np.float32)
    big = np.argmax(flux)
    Phi2 = Phi.copy()
    Phi2[0, big] = 0.0
    E2 = D.learned_estimate(w, Phi2, d2, 7, device="cpu")
    exact2 = math.fsum(float(f) for i, f in enumerate(flux) if i != big) / (7 * math.pi * r2)
    np.testing.assert_allclose(E2[0], exact2, rtol=4 * np.finfo(np.float64).eps)
    # and the PPM gather sums them in float64
    st = D.progressive_init(np.zeros((1, 3), np.float32), up(1), 10.0, alpha=1.0, device="cpu")
    pos = np.zeros((K, 3), np.float32)
    pos[:, 0] = np.sqrt(d2[0])
    D.ppm_pass(st, pos, Phi[0], up(K), n_emitted=1)
    np.testing.assert_allclose(st.tau.numpy()[0], math.fsum(float(f) for f in flux), rtol=K * np.finfo(np.float64).eps)


def test_k_equals_one(rng):
    pp, pn = plane_photons(rng, 1000)
    qp, _ = plane_photons(rng, 30)
    for method in ("hashgrid", "kdtree"):
        res = D.knn(qp, up(30), pp, pn, 1, method=method, device="cpu")
        d2 = ((qp[:, None] - pp[None]) ** 2).sum(-1)
        np.testing.assert_array_equal(res.index[:, 0], d2.argmin(1))
        assert (res.count == 1).all()
    Phi = np.ones((30, 1, 3), np.float32)
    E = D.kernel_estimate(Phi, res.dist2, 10, device="cpu")
    np.testing.assert_allclose(E[:, 0], 1.0 / (10 * math.pi * res.dist2[:, 0].astype(np.float64)), rtol=1e-12)
    # the single photon sits on the bandwidth boundary: cone and Epanechnikov give it zero weight
    for kernel in ("cone", "epanechnikov"):
        assert (D.kernel_estimate(Phi, res.dist2, 10, kernel=kernel, device="cpu") == 0).all()


def test_all_photons_at_one_point():
    K = 8
    for method in ("hashgrid", "kdtree"):
        # 20 coincident photons, query on top of them: r = 0
        pp = np.zeros((20, 3), np.float32)
        res = D.knn(np.zeros((1, 3), np.float32), up(1), pp, up(20), K, method=method, device="cpu")
        assert res.count[0] == K and (res.dist2 == 0).all() and len(set(res.index[0])) == K
    Phi = np.full((1, K, 3), 2.0, np.float32)
    # r = 0 is clamped to min_radius: the photons are spread over that disk
    for kernel, c in (("uniform", 1.0), ("cone", 3.0), ("epanechnikov", 2.0)):
        E = D.kernel_estimate(Phi, res.dist2, 5, kernel=kernel, device="cpu")
        expect = c * K * 2.0 / (5 * math.pi * D.DEFAULT_MIN_RADIUS**2)
        np.testing.assert_allclose(E, expect, rtol=1e-12)
    E = D.learned_estimate(np.ones((1, K), np.float32), Phi, res.dist2, 5, min_radius=1e-3, device="cpu")
    np.testing.assert_allclose(E, K * 2.0 / (5 * math.pi * 1e-6), rtol=1e-12)
    # coincident photons at distance 0.5 from the query: r = 0.5, all K on the boundary
    d2 = np.full((1, K), 0.25, np.float32)
    np.testing.assert_allclose(D.kernel_estimate(Phi, d2, 5, device="cpu"), K * 2.0 / (5 * math.pi * 0.25), rtol=1e-12)


def test_no_photons():
    qp = np.zeros((4, 3), np.float32)
    empty = np.zeros((0, 3), np.float32)
    for method in ("hashgrid", "kdtree"):
        res = D.knn(qp, up(4), empty, empty, 10, method=method, device="cpu")
        assert (res.count == 0).all() and (res.index == -1).all() and np.isinf(res.dist2).all()
    E = D.kernel_estimate(np.zeros((4, 10, 3), np.float32), res.dist2, 100, device="cpu")
    assert (E == 0).all()
    E = D.learned_estimate(np.ones((4, 10), np.float32), np.ones((4, 10, 3), np.float32), res.dist2, 100, device="cpu")
    assert (E == 0).all()
    st = D.progressive_init(qp, up(4), 0.1, device="cpu")
    for f in (D.ppm_pass, D.appm_pass):
        before = st.numpy()
        f(st, empty, empty, empty, n_emitted=1000)
        for k, v in st.numpy().items():
            np.testing.assert_array_equal(v, before[k])
    assert st.passes == 2 and st.n_emitted == 2000
    assert (D.radiance(st, 0.8) == 0).all()


def test_grazing_normals():
    """Photon normals at a hair's breadth from perpendicular: dot > 0 counts, dot <= 0 does not."""
    eps = 1e-4
    nrm = np.float32([[math.sqrt(1 - eps * eps), 0, eps], [math.sqrt(1 - eps * eps), 0, -eps], [1, 0, 0],
                      [0, 0, 1]])
    pos = np.float32([[0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0], [0.04, 0, 0]])
    qp, qn = np.zeros((1, 3), np.float32), up(1)
    for method in ("hashgrid", "kdtree"):
        res = D.knn(qp, qn, pos, nrm, 4, method=method, device="cpu")
        assert res.count[0] == 2
        np.testing.assert_array_equal(res.index[0, :2], [0, 3])
    E = D.kernel_estimate(np.ones((1, 4, 3), np.float32), res.dist2, 1, device="cpu")
    np.testing.assert_allclose(E, 2 / (math.pi * 0.04**2), rtol=1e-6)
    # a grazing *query* normal: the same test from the other side
    qn = np.float32([[1, 0, eps], [1, 0, -eps], [1, 0, 0]])
    res = D.knn(np.zeros((3, 3), np.float32), qn, pos, up(4), 4, method="hashgrid", device="cpu")
    np.testing.assert_array_equal(res.count, [4, 0, 0])
    st = D.progressive_init(qp, up(1), 1.0, alpha=1.0, device="cpu")
    D.ppm_pass(st, pos, np.ones((4, 3), np.float32), nrm, n_emitted=1)
    assert st.count.numpy()[0] == 2


def float32_running_sum(c, n):
    """The value of s <- fl32(s + c) after n adds, s = 0, without doing n adds: inside a binade the
    ulp is fixed, so each add moves s by the same rounded increment until the next power of two
    (exact emulation; the first few thousand adds are done one by one to skip round-half ties)."""
    c = np.float32(c)
    s, done = np.float32(0.0), 0
    while done < n and done < 4096:
        s, done = np.float32(s + c), done + 1
    while done < n:
        t = np.float32(s + c)
        inc = float(t) - float(s)
        if inc == 0.0:
            return s  # stalled: every further add rounds back to s
        ulp = float(np.spacing(s))
        assert (float(c) / ulp) % 1.0 != 0.5, "round-half tie: increment not constant"
        top = 2.0 ** (math.floor(math.log2(float(s))) + 1)
        steps = min(n - done, max(1, math.ceil((top - float(s)) / inc) - 1))
        s, done = np.float32(float(s) + steps * inc), done + steps
        if done < n:
            s, done = np.float32(s + c), done + 1
    return s


def test_float32_emulator_matches_a_real_running_sum():
    n = 3_000_000
    real = np.cumsum(np.full(n, 0.1, np.float32), dtype=np.float32)[-1]  # sequential float32 adds
    assert float32_running_sum(0.1, n) == real


def test_billion_accumulations():
    """1e9 photons of 0.1 W through one shading point: 1e5 per pass gathered by the Warp kernel
    (float64 register sums), then 1e4 passes of state updates. A float32 running sum of the same
    adds stalls near 2^21; the library is exact to float64 precision."""
    n_pass, passes = 100_000, 10_000
    phi = np.float32(0.1)
    total = float(phi) * n_pass * passes
    assert float32_running_sum(phi, n_pass * passes) < 0.05 * total  # float32 goes badly wrong

    pos = np.zeros((n_pass, 3), np.float32)
    pos[:, 0] = np.linspace(0, 0.5, n_pass)
    flux = np.full((n_pass, 3), phi, np.float32)
    st = D.progressive_init(np.zeros((1, 3), np.float32), up(1), 1.0, alpha=1.0, device="cpu")
    D.ppm_pass(st, pos, flux, up(n_pass), n_emitted=n_pass)
    np.testing.assert_allclose(st.tau.numpy()[0], float(phi) * n_pass, rtol=1e-12)
    M = st.count.numpy().copy()
    Phi_M = st.tau.numpy().copy()
    assert M[0] == n_pass
    for _ in range(passes - 1):
        D.ppm_accumulate(st, M, Phi_M, n_emitted=n_pass)
    assert st.count.numpy()[0] == n_pass * passes  # exactly 1e9
    np.testing.assert_allclose(st.tau.numpy()[0], total, rtol=1e-12)
    np.testing.assert_allclose(D.irradiance(st)[0], total / (1e9 * math.pi), rtol=1e-12)


def test_many_passes_with_shrinking_radius_match_a_float64_reference():
    """alpha = 2/3 over 10^4 passes of M = 1e5: the kernel's update equals the recursion done in
    Python floats (an independent float64 implementation), while the same recursion in float32
    drifts."""
    M, Phi, passes, alpha = 1e5, 1e4, 10_000, 2.0 / 3.0
    st = D.progressive_init(np.zeros((1, 3), np.float32), up(1), 1.0, device="cpu")
    N, R2, tau = 0.0, 1.0, 0.0
    N32, R232, tau32 = np.float32(0), np.float32(1), np.float32(0)
    for _ in range(passes):
        D.ppm_accumulate(st, np.float64([M]), np.float64([[Phi, Phi, Phi]]))
        ratio = (N + alpha * M) / (N + M)
        N, R2, tau = N + alpha * M, R2 * ratio, (tau + Phi) * ratio
        r32 = np.float32((N32 + np.float32(alpha) * np.float32(M)) / (N32 + np.float32(M)))
        N32, R232, tau32 = np.float32(N32 + np.float32(alpha * M)), np.float32(R232 * r32), np.float32((tau32 + np.float32(Phi)) * r32)
    np.testing.assert_allclose(st.count.numpy()[0], N, rtol=1e-12)
    np.testing.assert_allclose(st.radius.numpy()[0] ** 2, R2, rtol=1e-11)
    np.testing.assert_allclose(st.tau.numpy()[0], tau, rtol=1e-11)
    # the estimate tau / R^2 in float32 is off by far more than float64's 1e-11
    assert abs(float(tau32) / float(R232) - tau / R2) / (tau / R2) > 1e-6
