"""PPM / SPPM / APPM: the update formulas, serialisation, and convergence on a known density."""

import math

import numpy as np
import pytest
from scipy import special

import dpm_core.density as D
from density_helpers import Bump, up

SIGMA, R0, PHOTONS = 0.3, 0.1, 20000


def grid_points(half=0.45, n=7):
    xs = np.linspace(-half, half, n)
    return np.array([[x, y, 0.0] for x in xs for y in xs], np.float32)


def test_single_pass_closed_form():
    # one point at the origin; 5 photons inside R = 1, one outside, one on the back face
    pos = np.float32([[0.1, 0, 0], [0, 0.2, 0], [-0.3, 0, 0], [0, -0.9, 0], [0.5, 0.5, 0],
                      [1.5, 0, 0], [0, 0.1, 0]])
    nrm = up(7)
    nrm[6] *= -1
    Phi = np.float32([[1, 2, 3]] * 7)
    st = D.progressive_init(np.zeros((1, 3), np.float32), up(1), 1.0, device="cpu")
    D.ppm_pass(st, pos, Phi, nrm, n_emitted=100)
    M, alpha = 5, 2.0 / 3.0
    ratio = alpha * M / M  # (N + alpha M) / (N + M) with N = 0
    assert st.count.numpy()[0] == pytest.approx(alpha * M, rel=1e-15)
    assert st.radius.numpy()[0] == pytest.approx(math.sqrt(ratio), rel=1e-15)
    np.testing.assert_allclose(st.tau.numpy()[0], np.float64([5, 10, 15]) * ratio, rtol=1e-15)
    # second pass: N = 10/3, M counted within the *new* radius sqrt(2/3) = 0.816 -> 4 photons
    D.ppm_pass(st, pos, Phi, nrm, n_emitted=100)
    N, M2 = alpha * M, 4
    ratio2 = (N + alpha * M2) / (N + M2)
    assert st.count.numpy()[0] == pytest.approx(N + alpha * M2, rel=1e-15)
    assert st.radius.numpy()[0] == pytest.approx(math.sqrt(ratio * ratio2), rel=1e-15)
    np.testing.assert_allclose(st.tau.numpy()[0], (np.float64([5, 10, 15]) * ratio + [4, 8, 12]) * ratio2, rtol=1e-14)
    R = math.sqrt(ratio * ratio2)
    np.testing.assert_allclose(D.radiance(st, 0.5), 0.5 / math.pi * st.tau.numpy() / (200 * math.pi * R * R), rtol=1e-14)
    assert st.passes == 2 and st.n_emitted == 200


def test_sppm_with_fixed_points_is_ppm(rng):
    pts = grid_points()
    a = D.progressive_init(pts, up(len(pts)), R0, device="cpu")
    b = D.progressive_init(pts, up(len(pts)), R0, device="cpu")
    for _ in range(3):
        pos = Bump(SIGMA).sample(rng, 5000)
        D.ppm_pass(a, pos, np.ones((5000, 3), np.float32), up(5000), n_emitted=5000)
        D.sppm_pass(b, pts, up(len(pts)), pos, np.ones((5000, 3), np.float32), up(5000), n_emitted=5000)
    for k, v in a.numpy().items():
        np.testing.assert_array_equal(v, b.numpy()[k])


def test_sppm_gathers_around_the_pass_point_with_weight():
    st = D.progressive_init(np.zeros((1, 3), np.float32), up(1), 0.1, device="cpu")
    pos = np.float32([[5.0, 0, 0], [5.05, 0, 0]])  # far from the reference point, near the pass point
    D.sppm_pass(st, np.float32([[5.0, 0, 0]]), up(1), pos, np.ones((2, 3), np.float32), up(2),
                n_emitted=1, weight=np.float32([[2.0, 1.0, 0.0]]))
    np.testing.assert_allclose(st.tau.numpy()[0], np.float64([4, 2, 0]) * (2 / 3), rtol=1e-15)


def test_state_round_trips_through_a_dict(rng):
    pts = grid_points()
    st = D.progressive_init(pts, up(len(pts)), R0, device="cpu")
    for _ in range(2):
        D.appm_pass(st, Bump(SIGMA).sample(rng, 3000), np.ones((3000, 3), np.float32), up(3000), n_emitted=3000)
    d = st.to_dict()
    assert all(isinstance(v, np.ndarray) for v in d.values())
    back = D.ProgressiveState.from_dict(d, device="cpu")
    for k, v in back.to_dict().items():
        np.testing.assert_array_equal(v, d[k])
    # and the restored state keeps going identically
    pos = Bump(SIGMA).sample(rng, 3000)
    for s in (st, back):
        D.appm_pass(s, pos, np.ones((3000, 3), np.float32), up(3000), n_emitted=3000)
    for k, v in back.numpy().items():
        np.testing.assert_array_equal(v, st.numpy()[k])


def run_progressive(method, passes, seed, checkpoints, jitter=0.0):
    """Photons from the bump with 1 W per path: E(x) = p(x). Returns RMS relative error at the
    checkpoints and the final state."""
    rng = np.random.default_rng(seed)
    bump = Bump(SIGMA)
    pts = grid_points()
    Q = len(pts)
    st = D.progressive_init(pts, up(Q), R0, device="cpu")
    c = pts[:, :2].astype(np.float64)
    if jitter:  # pixel of side `jitter` around each point: the target is the pixel-average irradiance
        s = SIGMA * math.sqrt(2)
        box = lambda u: (special.erf((u + jitter / 2) / s) - special.erf((u - jitter / 2) / s)) / 2  # noqa: E731
        target = box(c[:, 0]) * box(c[:, 1]) / jitter**2
    else:
        target = bump.pdf(np.linalg.norm(c, axis=1))
    errors = {}
    for i in range(1, passes + 1):
        pos = bump.sample(rng, PHOTONS)
        flux, nrm = np.ones((PHOTONS, 3), np.float32), up(PHOTONS)
        if method == "ppm":
            D.ppm_pass(st, pos, flux, nrm, n_emitted=PHOTONS)
        elif method == "sppm":
            sp = pts.copy()
            sp[:, :2] += rng.uniform(-jitter / 2, jitter / 2, (Q, 2))
            D.sppm_pass(st, sp, up(Q), pos, flux, nrm, n_emitted=PHOTONS)
        else:
            D.appm_pass(st, pos, flux, nrm, n_emitted=PHOTONS)
        if i in checkpoints:
            E = D.irradiance(st)[:, 0]
            errors[i] = math.sqrt(np.mean(np.square(E / target - 1)))
    return errors, st


@pytest.mark.parametrize("method", ["ppm", "sppm", "appm"])
def test_progressive_converges(method):
    """RMS relative error falls as passes grow. Theory for PPM at alpha = 2/3: bias ~ R^2 ~ i^(-1/3)
    and variance ~ 1/(i R^2) ~ i^(-2/3), so RMSE ~ i^(-1/3): 16x the passes -> 0.40x the error;
    we require a clear decrease (< 0.7x) plus monotonicity, averaged over two seeds."""
    checkpoints = (4, 16, 64)
    errs = [run_progressive(method, 64, seed, checkpoints, jitter=0.05 if method == "sppm" else 0.0)[0]
            for seed in (1, 2)]
    e = {i: np.mean([x[i] for x in errs]) for i in checkpoints}
    assert e[64] < e[16] < e[4]
    assert e[64] < 0.7 * e[4]


def test_ppm_radius_schedule():
    """With M photons per pass in R the PPM radius follows R_i^2 / R_0^2 = prod (N + a M)/(N + M);
    for a smooth density, asymptotically R^2 ~ i^(alpha - 1): check R^2 shrinks by ~ 4^(-1/3)
    between passes 16 and 64 (within the Poisson noise of M)."""
    _, st16 = run_progressive("ppm", 16, 3, ())
    _, st64 = run_progressive("ppm", 64, 3, ())
    shrink = np.median((st64.radius.numpy() / st16.radius.numpy()) ** 2)
    assert shrink == pytest.approx(4 ** (-1 / 3), rel=0.1)


def test_appm_radius_is_mse_optimal_at_the_peak():
    """At the bump's peak p = 1/(2 pi s^2), Lap p = -2p/s^2, psi = p (1 W photons): the optimal
    uniform-kernel radius r^6 = 32 psi / (pi N Lap^2) is s (16/N)^(1/6)."""
    _, st = run_progressive("appm", 64, 4, ())
    centre = len(st) // 2  # grid_points() has the origin in the middle
    N = 64 * PHOTONS
    r_opt = SIGMA * (16 / N) ** (1 / 6)
    R = st.radius.numpy()
    assert R[centre] == pytest.approx(r_opt, rel=0.35)
    assert (R <= R0 * (1 + 1e-12)).all() and (R >= 1e-3 * R0).all()


def test_mismatched_rows_are_refused_not_read_past(rng):
    """A photon array shorter than the others, or per-point radii / weights of another size, is a
    ValueError naming the array (the pass kernels would read past its end otherwise)."""
    x, p, flux = rng.random((10, 3)), rng.random((100, 3)), rng.random((100, 3))
    with pytest.raises(ValueError, match="progressive_init: position, normal: expected the same number of rows, got 10, 5"):
        D.progressive_init(x, up(5), radius=0.1)
    with pytest.raises(ValueError, match=r"progressive_init: radius: expected a scalar or \[10\] radii, got shape \(5,\)"):
        D.progressive_init(x, up(10), radius=np.ones(5))
    s = D.progressive_init(x, up(10), radius=0.1)
    for name, call in (("ppm_pass", lambda f: D.ppm_pass(s, p, f, up(100), n_emitted=100)),
                       ("appm_pass", lambda f: D.appm_pass(s, p, f, up(100), n_emitted=100)),
                       ("sppm_pass", lambda f: D.sppm_pass(s, x, up(10), p, f, up(100), n_emitted=100))):
        with pytest.raises(ValueError, match=f"{name}: photon_position, photon_flux, photon_normal: "
                                             "expected the same number of rows, got 100, 50, 100"):
            call(flux[:50])
    with pytest.raises(ValueError, match="sppm_pass: weight: expected 10 rows to match the state, got 3"):
        D.sppm_pass(s, x, up(10), p, flux, up(100), n_emitted=100, weight=np.ones((3, 3)))
    assert s.passes == 0 and s.n_emitted == 0   # a refused pass changes nothing
    D.ppm_pass(s, p, flux, up(100), n_emitted=100)
    assert s.passes == 1 and np.isfinite(D.radiance(s, 0.5)).all()
