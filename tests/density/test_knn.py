"""Warp hash-grid kNN against the exact cKDTree reference, and the side-of-surface rules."""

import numpy as np
import pytest
import warp as wp

from dpm_core.density import knn, knn_kdtree
from density_helpers import plane_photons, up


def assert_same_neighbours(a, b):
    """Identical neighbours: counts and indices equal, distances to float32 rounding."""
    np.testing.assert_array_equal(a.count, b.count)
    np.testing.assert_allclose(a.dist2, b.dist2, rtol=2e-6, atol=1e-12)
    np.testing.assert_array_equal(a.index, b.index)


def both(qp, qn, pp, pn, k, **kw):
    g = knn(qp, qn, pp, pn, k, method="hashgrid", device="cpu", **kw)
    t = knn(qp, qn, pp, pn, k, method="kdtree", device="cpu", **kw)
    return g, t


@pytest.mark.parametrize("k", [1, 7, 50])
def test_hashgrid_equals_kdtree_plane(rng, k):
    pp, pn = plane_photons(rng, 4000, flip_fraction=0.3, z_jitter=0.01)
    qp, _ = plane_photons(rng, 300, half=1.1)  # some queries beyond the photons' edge
    g, t = both(qp, up(300), pp, pn, k)
    assert_same_neighbours(g, t)
    assert (g.count == k).all()
    # ascending, and every listed photon is on the query's side
    assert (np.diff(g.dist2, axis=1) >= 0).all()
    assert (pn[g.index][..., 2] > 0).all()


def test_hashgrid_equals_kdtree_volume_and_far_queries(rng):
    # 3D cloud: the 2D cell-width guess is off, the rings must still be exact
    pp = rng.normal(size=(3000, 3)).astype(np.float32)
    pn = rng.normal(size=(3000, 3)).astype(np.float32)
    qp = np.concatenate([rng.normal(size=(100, 3)), rng.normal(size=(20, 3)) + 30.0]).astype(np.float32)
    qn = rng.normal(size=(120, 3)).astype(np.float32)
    g, t = both(qp, qn, pp, pn, 40)
    assert_same_neighbours(g, t)


def test_large_k(rng):
    pp, pn = plane_photons(rng, 3000, flip_fraction=0.1)
    qp, _ = plane_photons(rng, 40)
    g, t = both(qp, up(40), pp, pn, 1000)
    assert_same_neighbours(g, t)
    assert (g.count == 1000).all()


def test_fewer_photons_than_k(rng):
    pp, pn = plane_photons(rng, 30, flip_fraction=0.5)
    qp, _ = plane_photons(rng, 10)
    g, t = both(qp, up(10), pp, pn, 50)
    assert_same_neighbours(g, t)
    n_front = int((pn[:, 2] > 0).sum())
    assert (g.count == n_front).all()  # every front-facing photon, nothing else
    assert (g.index[:, n_front:] == -1).all() and np.isinf(g.dist2[:, n_front:]).all()


def test_side_of_surface_rejection(rng):
    # two sheets 1 mm apart with opposite normals (a thin wall): only the own side counts
    pp, _ = plane_photons(rng, 2000)
    pp[1000:, 2] = -0.001
    pn = up(2000)
    pn[1000:] *= -1
    qp, _ = plane_photons(rng, 50, half=0.8)
    qn = up(50)
    qn[25:] *= -1
    g, t = both(qp, qn, pp, pn, 20)
    assert_same_neighbours(g, t)
    assert (g.index[:25] < 1000).all() and (g.index[25:] >= 1000).all()


def test_plane_tolerance(rng):
    pp, pn = plane_photons(rng, 3000, z_jitter=0.02)
    qp, _ = plane_photons(rng, 60, half=0.8)
    tol = 0.01
    g, t = both(qp, up(60), pp, pn, 25, plane_tolerance=tol)
    assert_same_neighbours(g, t)
    assert (np.abs(pp[g.index][..., 2]) <= tol).all()


def test_max_radius(rng):
    pp, pn = plane_photons(rng, 500)
    qp, _ = plane_photons(rng, 50)
    g, t = both(qp, up(50), pp, pn, 30, max_radius=0.1)
    assert_same_neighbours(g, t)
    assert (g.count < 30).any()
    assert (g.dist2[np.isfinite(g.dist2)] < 0.01).all()
    # a brute-force count of photons within max_radius bounds the count from above
    d2 = ((qp[:, None, :] - pp[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(g.count, np.minimum((d2 < 0.01).sum(1), 30))


def test_warp_arrays_in_warp_arrays_out(rng):
    pp, pn = plane_photons(rng, 500)
    qp, _ = plane_photons(rng, 20)
    arr = lambda a: wp.array(a, dtype=wp.vec3, device="cpu")  # noqa: E731
    g = knn(arr(qp), arr(up(20)), arr(pp), arr(pn), 5, method="hashgrid")
    assert isinstance(g.index, wp.array)
    ref = knn_kdtree(qp, up(20), pp, pn, 5)
    np.testing.assert_array_equal(g.index.numpy(), ref[0])


def test_bad_k():
    with pytest.raises(ValueError, match="k must be"):
        knn(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), 0)


def test_torch_in_torch_out(rng):
    torch = pytest.importorskip("torch")
    pp, pn = plane_photons(rng, 500)
    qp, _ = plane_photons(rng, 20)
    t = lambda a: torch.from_numpy(a)  # noqa: E731
    g = knn(t(qp), t(up(20)), t(pp), t(pn), 5)
    assert isinstance(g.index, torch.Tensor) and isinstance(g.dist2, torch.Tensor)
    np.testing.assert_array_equal(g.index.numpy(), knn_kdtree(qp, up(20), pp, pn, 5)[0])
