"""Classical kernel estimates: normalisation, closed forms, and statistics on known densities."""

import math

import numpy as np
import pytest
from scipy import integrate, stats

from dpm_core.density import (kernel_estimate, kernel_value, knn, learned_estimate, normalisation,
                              second_moment)
from density_helpers import Bump, Disk, kernel_moments, up

KERNELS = ["uniform", "cone", "epanechnikov"]


@pytest.mark.parametrize("kernel,cone_k", [("uniform", 1), ("cone", 1), ("cone", 1.1), ("cone", 3),
                                           ("epanechnikov", 1)])
@pytest.mark.parametrize("r", [1e-3, 0.7, 5.0])
def test_normalisation_integrates_to_one(kernel, cone_k, r):
    f = lambda d: kernel_value(kernel, d, r, cone_k) * 2 * math.pi * d  # noqa: E731
    total = integrate.quad(f, 0, r, epsabs=0, epsrel=1e-12)[0]
    assert total == pytest.approx(1.0, rel=1e-10)
    m2 = integrate.quad(lambda d: f(d) * d * d, 0, r, epsabs=0, epsrel=1e-12)[0]
    assert second_moment(kernel, r, cone_k) == pytest.approx(m2, rel=1e-10)


def test_normalisation_constants():
    r = 0.3
    assert normalisation("uniform", r) == pytest.approx(1 / (math.pi * r * r))
    assert normalisation("cone", r) == pytest.approx(3 / (math.pi * r * r))
    assert normalisation("epanechnikov", r) == pytest.approx(2 / (math.pi * r * r))


@pytest.mark.parametrize("kernel", KERNELS)
def test_estimate_matches_formula(rng, kernel):
    Q, K, N = 64, 20, 12345
    d2 = np.sort(rng.random((Q, K)), axis=1).astype(np.float32)
    d2[5, 10:] = np.inf  # fewer than K found
    Phi = rng.random((Q, K, 3)).astype(np.float32)
    E = kernel_estimate(Phi, d2, N, kernel=kernel, device="cpu")
    r = np.sqrt(np.nanmax(np.where(np.isfinite(d2), d2, np.nan), axis=1).astype(np.float64))
    for q in (0, 5, 63):
        ok = np.isfinite(d2[q])
        w = kernel_value(kernel, np.sqrt(d2[q, ok].astype(np.float64)), r[q])
        np.testing.assert_allclose(E[q], (w[:, None] * Phi[q, ok]).sum(0) / N, rtol=1e-12)
    # fixed radius: photons beyond it are ignored
    E = kernel_estimate(Phi, d2, N, kernel=kernel, radius=0.5, device="cpu")
    ok = d2[0] <= 0.25
    w = kernel_value(kernel, np.sqrt(d2[0, ok].astype(np.float64)), 0.5)
    np.testing.assert_allclose(E[0], (w[:, None] * Phi[0, ok]).sum(0) / N, rtol=1e-12)


def test_learned_estimate_uniform_weights_is_uniform(rng):
    Q, K = 16, 30
    d2 = np.sort(rng.random((Q, K)), axis=1).astype(np.float32)
    Phi = rng.random((Q, K, 3)).astype(np.float32)
    w = np.ones((Q, K), np.float32)
    np.testing.assert_allclose(learned_estimate(w, Phi, d2, 100, device="cpu"),
                               kernel_estimate(Phi, d2, 100, device="cpu"), rtol=1e-14)
    w = rng.random((Q, K)).astype(np.float32)
    r2 = d2.max(1).astype(np.float64)
    expect = (w[..., None].astype(np.float64) * Phi).sum(1) / (100 * math.pi * r2[:, None])
    np.testing.assert_allclose(learned_estimate(w, Phi, d2, 100, device="cpu"), expect, rtol=1e-12)


def test_learned_estimate_torch_is_differentiable(rng):
    torch = pytest.importorskip("torch")
    Q, K = 8, 10
    d2 = np.sort(rng.random((Q, K)), axis=1).astype(np.float32)
    d2[3, 4:] = np.inf
    Phi = rng.random((Q, K, 3)).astype(np.float32)
    w = torch.tensor(rng.random((Q, K)), dtype=torch.float32, requires_grad=True)
    E = learned_estimate(w, torch.tensor(Phi), torch.tensor(d2), 50)
    np.testing.assert_allclose(E.detach().numpy(),
                               learned_estimate(w.detach().numpy(), Phi, d2, 50, device="cpu"), rtol=1e-6)
    E[:, 1].sum().backward()
    r2 = np.where(np.isfinite(d2), d2, -1).max(1)
    expect = np.where(np.isfinite(d2), Phi[..., 1] / (50 * math.pi * r2[:, None]), 0.0)
    np.testing.assert_allclose(w.grad.numpy(), expect, rtol=1e-5)


# ---- statistics on known densities --------------------------------------------------------


def estimate_at(points, pos, n_emitted, power, kernel, r):
    """Fixed-radius estimate at shading points on the plane from photons of flux ``power``."""
    Q = len(points)
    res = knn(points, up(Q), pos, up(len(pos)), 1500, max_radius=r * (1 + 1e-6), method="kdtree")
    assert (res.count < 1500).all(), "neighbourhood truncated: raise K"
    Phi = np.where(res.index[..., None] >= 0, power, 0.0).astype(np.float32)
    return kernel_estimate(Phi, res.dist2, n_emitted, kernel=kernel, radius=r, device="cpu")


def shading_points(centres):
    return np.array([[x, y, 0.0] for x, y in centres], np.float32)


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("density", ["bump", "disk"])
def test_fixed_radius_estimate_is_chi_square_consistent(rng, kernel, density):
    """z = (E_hat - E[E_hat]) / sd with the exact mean and variance of the estimator; sum z^2 over
    shading points with disjoint kernel disks is chi-square with m degrees of freedom."""
    N, power, r = 60000, np.float32([1.0, 2.0, 0.5]), 0.04
    if density == "bump":
        dens = Bump(0.3)
        centres = [(x, y) for x in np.linspace(-0.45, 0.45, 7) for y in np.linspace(-0.45, 0.45, 7)]
    else:
        dens = Disk(0.5)
        # interior, and straddling the sharp edge where the estimate is about half
        centres = [(x, y) for x in np.linspace(-0.3, 0.3, 5) for y in np.linspace(-0.3, 0.3, 5)]
        centres += [(0.5 * math.cos(t), 0.5 * math.sin(t)) for t in np.linspace(0, 2 * math.pi, 24, endpoint=False)]
    pts = shading_points(centres)
    E = estimate_at(pts, dens.sample(rng, N), N, power, kernel, r)
    c = np.linalg.norm(pts[:, :2].astype(np.float64), axis=1)
    m1, m2 = np.array([kernel_moments(dens, lambda d: kernel_value(kernel, d, r), ci, r) for ci in c]).T
    mean = m1[:, None] * power
    sd = np.sqrt((m2 - m1**2) / N)[:, None] * power
    z2 = float((((E - mean) / sd)[:, 0]) ** 2 @ np.ones(len(c)))  # one channel: channels are copies
    m = len(c)
    assert stats.chi2.ppf(1e-4, m) < z2 < stats.chi2.ppf(1 - 1e-4, m)
    np.testing.assert_allclose(E[:, 2] / E[:, 0], 0.5, rtol=1e-6)  # RGB scales with the photon flux


@pytest.mark.parametrize("kernel", KERNELS)
def test_leading_order_bias(kernel):
    """E[E_hat] - E = 1/4 * second_moment * Laplacian(E) + O(r^4) on the smooth bump."""
    dens = Bump(0.3)
    for c in (0.0, 0.45):  # peak (Laplacian < 0) and flank (> 0)
        biases = []
        for r in (0.04, 0.02):
            m1, _ = kernel_moments(dens, lambda d: kernel_value(kernel, d, r), c, r)
            predicted = 0.25 * second_moment(kernel, r) * dens.laplacian(c)
            biases.append((m1 - dens.pdf(c)) / predicted)
        # the relative error of the leading-order term shrinks like r^2
        assert abs(biases[0] - 1) < 0.05 and abs(biases[1] - 1) < abs(biases[0] - 1) / 3


@pytest.mark.parametrize("kernel", KERNELS)
def test_knn_bandwidth_on_uniform_density(rng, kernel):
    """With r = distance to the K-th photon in a region of constant density, pi r^2 N p ~ Gamma(K):
    E[E_uniform / E] = K / (K - 1), while cone and Epanechnikov give the K-th photon zero weight and
    the other K-1 are uniform in the disk, so E[E_hat / E] = 1 exactly."""
    N, K, a = 100000, 16, 1.0
    dens = Disk(a)
    pts = shading_points([(x, y) for x in np.linspace(-0.6, 0.6, 13) for y in np.linspace(-0.6, 0.6, 13)])
    pos = dens.sample(rng, N)
    res = knn(pts, up(len(pts)), pos, up(N), K, method="kdtree")
    Phi = np.ones((len(pts), K, 3), np.float32)
    ratio = kernel_estimate(Phi, res.dist2, N, kernel=kernel, device="cpu")[:, 0] / dens.pdf(0.0)
    expect = K / (K - 1) if kernel == "uniform" else 1.0
    # uniform: Var = K^2 / ((K-1)^2 (K-2)); use the sample sd for the other two
    sd = math.sqrt(K * K / ((K - 1) ** 2 * (K - 2))) if kernel == "uniform" else ratio.std(ddof=1)
    assert abs(ratio.mean() - expect) < 4.5 * sd / math.sqrt(len(pts))
    if kernel == "uniform":
        assert ratio.var(ddof=1) == pytest.approx(sd * sd, rel=0.5)


def test_bad_arguments():
    d2 = np.zeros((1, 1), np.float32)
    Phi = np.zeros((1, 1, 3), np.float32)
    with pytest.raises(ValueError, match="kernel"):
        kernel_estimate(Phi, d2, 1, kernel="gauss")
    for n in (0, -5, float("nan"), float("inf")):   # NaN would pass a plain "<= 0" test
        with pytest.raises(ValueError, match="n_emitted"):
            kernel_estimate(Phi, d2, n)
    with pytest.raises(ValueError, match="dist2"):
        kernel_estimate(Phi, np.zeros((1, 2), np.float32), 1)
