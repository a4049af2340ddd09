"""Warp hash-grid kNN against the exact cKDTree reference, and the side-of-surface rules.

Both variants of the pilot-radius + candidate-buffer search are checked against cKDTree:
``thread`` (one thread per query collects and sorts its buffer row, the CPU default) and, where a
GPU is present, ``warp`` (one CUDA warp per query, buffer in shared memory; ``knn_warp``)."""

import numpy as np
import pytest
import warp as wp

from dpm_core.density import KnnResult, KnnTuning, knn, knn_hashgrid, knn_kdtree
from dpm_core.density.cellgrid import (SUPER, CellGrid, build_cell_grid, cell_coord, cell_index, cell_max_dist2,
                                       cell_min_dist2, grid_layout, super_max_dist2, super_min_dist2)
from dpm_core.density.knn_thread import buffer_capacity
from density_helpers import plane_photons, up

needs_cuda = pytest.mark.skipif(not wp.is_cuda_available(), reason="the warp variant runs on CUDA only")
VARIANTS = ["thread", pytest.param("warp", marks=needs_cuda)]


def assert_same_neighbours(a, b, qp=None, pp=None):
    """Identical neighbours: counts and indices equal, distances to float32 rounding.

    With the positions given, two photons at the same distance (a tie; a dense float32 caustic
    has some) may be listed in either order: each differing slot must hold photons equidistant
    from the query to float32 rounding."""
    np.testing.assert_array_equal(a.count, b.count)
    np.testing.assert_allclose(a.dist2, b.dist2, rtol=2e-6, atol=1e-12)
    if qp is None:
        np.testing.assert_array_equal(a.index, b.index)
        return
    q, j = np.nonzero(a.index != b.index)
    assert (a.index[q, j] >= 0).all() and (b.index[q, j] >= 0).all()
    x = qp[q].astype(np.float64)
    da = np.square(pp[a.index[q, j]].astype(np.float64) - x).sum(1)
    db = np.square(pp[b.index[q, j]].astype(np.float64) - x).sum(1)
    np.testing.assert_allclose(da, db, rtol=2e-6, atol=1e-12)
    assert len(q) <= 1e-3 * a.index.size  # ties are rare


def hashgrid(qp, qn, pp, pn, k, variant="thread", margin=None, **kw):
    """One hash-grid variant (on CPU; ``warp`` on the first GPU), numpy out."""
    device = "cuda:0" if variant == "warp" else "cpu"
    arr = lambda a: wp.array(np.asarray(a, np.float32).reshape(-1, 3), dtype=wp.vec3, device=device)  # noqa: E731
    tuning = KnnTuning(variant=variant) if margin is None else KnnTuning(margin=margin, variant=variant)
    out = knn_hashgrid(arr(qp), arr(qn), arr(pp), arr(pn), k, tuning=tuning, **kw)
    return KnnResult(*(a.numpy() for a in out))


def both(qp, qn, pp, pn, k, variant=None, **kw):
    if variant is None:
        g = knn(qp, qn, pp, pn, k, method="hashgrid", device="cpu", **kw)
    else:
        g = hashgrid(qp, qn, pp, pn, k, variant, **kw)
    t = knn(qp, qn, pp, pn, k, method="kdtree", device="cpu", **kw)
    return g, t


def check_padding(g, k):
    """Missing slots are -1 / inf, found ones valid and ascending."""
    found = np.arange(k)[None, :] < g.count[:, None]
    assert ((g.index >= 0) == found).all() and (np.isfinite(g.dist2) == found).all()
    assert (np.diff(np.where(found, g.dist2, np.float32(3e38)), axis=1) >= 0).all()


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("k", [1, 7, 50])
def test_hashgrid_equals_kdtree_plane(rng, k, variant):
    pp, pn = plane_photons(rng, 4000, flip_fraction=0.3, z_jitter=0.01)
    qp, _ = plane_photons(rng, 300, half=1.1)  # some queries beyond the photons' edge
    g, t = both(qp, up(300), pp, pn, k, variant)
    assert_same_neighbours(g, t, qp, pp)
    assert (g.count == k).all()
    # ascending, and every listed photon is on the query's side
    assert (np.diff(g.dist2, axis=1) >= 0).all()
    assert (pn[g.index][..., 2] > 0).all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_hashgrid_equals_kdtree_volume_and_far_queries(rng, variant):
    # 3D cloud: the 2D cell-width guess is off, the rings must still be exact
    pp = rng.normal(size=(3000, 3)).astype(np.float32)
    pn = rng.normal(size=(3000, 3)).astype(np.float32)
    qp = np.concatenate([rng.normal(size=(100, 3)), rng.normal(size=(20, 3)) + 30.0]).astype(np.float32)
    qn = rng.normal(size=(120, 3)).astype(np.float32)
    g, t = both(qp, qn, pp, pn, 40, variant)
    assert_same_neighbours(g, t, qp, pp)


@pytest.mark.parametrize("variant", VARIANTS)
def test_large_k(rng, variant):
    pp, pn = plane_photons(rng, 3000, flip_fraction=0.1)
    qp, _ = plane_photons(rng, 40)
    g, t = both(qp, up(40), pp, pn, 1000, variant)
    assert_same_neighbours(g, t, qp, pp)
    assert (g.count == 1000).all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_fewer_photons_than_k(rng, variant):
    pp, pn = plane_photons(rng, 30, flip_fraction=0.5)
    qp, _ = plane_photons(rng, 10)
    g, t = both(qp, up(10), pp, pn, 50, variant)
    assert_same_neighbours(g, t, qp, pp)
    n_front = int((pn[:, 2] > 0).sum())
    assert (g.count == n_front).all()  # every front-facing photon, nothing else
    assert (g.index[:, n_front:] == -1).all() and np.isinf(g.dist2[:, n_front:]).all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_side_of_surface_rejection(rng, variant):
    # two sheets 1 mm apart with opposite normals (a thin wall): only the own side counts
    pp, _ = plane_photons(rng, 2000)
    pp[1000:, 2] = -0.001
    pn = up(2000)
    pn[1000:] *= -1
    qp, _ = plane_photons(rng, 50, half=0.8)
    qn = up(50)
    qn[25:] *= -1
    g, t = both(qp, qn, pp, pn, 20, variant)
    assert_same_neighbours(g, t, qp, pp)
    assert (g.index[:25] < 1000).all() and (g.index[25:] >= 1000).all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_plane_tolerance(rng, variant):
    pp, pn = plane_photons(rng, 3000, z_jitter=0.02)
    qp, _ = plane_photons(rng, 60, half=0.8)
    tol = 0.01
    g, t = both(qp, up(60), pp, pn, 25, variant, plane_tolerance=tol)
    assert_same_neighbours(g, t, qp, pp)
    assert (np.abs(pp[g.index][..., 2]) <= tol).all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_max_radius(rng, variant):
    pp, pn = plane_photons(rng, 500)
    qp, _ = plane_photons(rng, 50)
    g, t = both(qp, up(50), pp, pn, 30, variant, max_radius=0.1)
    assert_same_neighbours(g, t, qp, pp)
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


def test_warp_variant_needs_cuda(rng):
    pp, pn = plane_photons(rng, 50)
    arr = lambda a: wp.array(a, dtype=wp.vec3, device="cpu")  # noqa: E731
    with pytest.raises(ValueError, match="variant='warp' needs a CUDA device"):
        knn_hashgrid(arr(pp), arr(pn), arr(pp), arr(pn), 5, tuning=KnnTuning(variant="warp"))


@pytest.mark.parametrize("field, value", [("margin", 0.0), ("margin", float("nan")), ("cell_scale", -1.0),
                                          ("variant", "tile")])
def test_bad_tuning_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"KnnTuning.{field}"):
        KnnTuning(**{field: value})


def test_tuning_changes_speed_not_neighbours(rng):
    """Cell scale and pilot margin only change how the rings are walked: same neighbours."""
    qp, qn, pp, pn = caustic_scene(rng, n_dense=4000, n_sparse=800)
    base = knn(qp, qn, pp, pn, 20, device="cpu")
    for tuning in (KnnTuning(cell_scale=0.5), KnnTuning(cell_scale=4.0, margin=0.7)):
        assert_same_neighbours(knn(qp, qn, pp, pn, 20, device="cpu", tuning=tuning), base, qp, pp)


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


def caustic_scene(rng, n_dense=20000, n_sparse=1500):
    """A dense caustic (sigma 1 cm, 200x the background density at its peak) next to sparse
    photons, 10% back-facing, and queries across both plus some far from every photon."""
    pp, pn = plane_photons(rng, n_sparse, flip_fraction=0.1, z_jitter=0.002)
    dense = np.zeros((n_dense, 3), np.float32)
    dense[:, :2] = rng.normal(0.3, 0.01, (n_dense, 2))
    dense[:, 2] = rng.normal(0.0, 0.002, n_dense)
    dn = up(n_dense)
    dn[rng.random(n_dense) < 0.1] *= -1
    pp, pn = np.concatenate([pp, dense]), np.concatenate([pn, dn])
    g = np.linspace(0.2, 0.4, 12)  # through the caustic, its edge and the background
    qp = np.c_[np.stack(np.meshgrid(g, g), -1).reshape(-1, 2), np.zeros(144)].astype(np.float32)
    qp = np.concatenate([qp, plane_photons(rng, 40)[0],
                         np.float32([[5.0, 5.0, 0.0], [0.0, 0.0, 3.0], [-40.0, 2.0, 1.0]])])
    return qp, up(len(qp)), pp, pn


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("k", [1, 50, 300])
def test_strongly_varying_density(rng, k, variant):
    # the pilot density is wrong at the caustic's edge (too high just outside, too low inside)
    qp, qn, pp, pn = caustic_scene(rng)
    g, t = both(qp, qn, pp, pn, k, variant)
    assert_same_neighbours(g, t, qp, pp)
    check_padding(g, k)
    assert (g.count == k).all()


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("margin", [0.05, 6.0])
def test_pilot_radius_far_off(rng, margin, variant):
    # margin 0.05: the first ring holds almost nothing, the search must grow ring by ring;
    # margin 6: ~36x K candidates in ring 1, the buffer overflows and is re-selected many times
    qp, qn, pp, pn = caustic_scene(rng, n_dense=8000, n_sparse=1000)
    k = 40
    assert 36 * k > 2 * buffer_capacity(k)
    g = hashgrid(qp, qn, pp, pn, k, variant, margin=margin)
    t = knn(qp, qn, pp, pn, k, method="kdtree")
    assert_same_neighbours(g, t, qp, pp)
    check_padding(g, k)


@pytest.mark.parametrize("variant", VARIANTS)
def test_masked_and_far_queries_with_max_radius(rng, variant):
    pp, pn = plane_photons(rng, 2000, flip_fraction=0.2)
    qp, _ = plane_photons(rng, 30, half=0.9)
    qn = up(30)
    qn[:10] = 0.0  # masked pixels: zero normal rejects everything
    qp[10:15] += np.float32([0.0, 0.0, 0.5])  # half a metre above the plane
    g, t = both(qp, qn, pp, pn, 16, variant, max_radius=0.3)
    assert_same_neighbours(g, t, qp, pp)
    check_padding(g, 16)
    assert (g.count[:10] == 0).all() and (g.count[10:15] == 0).all() and (g.count[15:] == 16).all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_no_photons_no_queries(variant):
    qp, _ = plane_photons(np.random.default_rng(0), 5)
    none = np.zeros((0, 3), np.float32)
    g = hashgrid(qp, up(5), none, none, 8, variant)
    assert (g.count == 0).all() and (g.index == -1).all() and np.isinf(g.dist2).all()
    g = hashgrid(none, none, qp, up(5), 8, variant)
    assert g.index.shape == (0, 8) and g.count.shape == (0,)


@pytest.mark.parametrize("variant", VARIANTS)
def test_k_above_photon_count_exactly_at_buffer_edge(rng, variant):
    # K = 33 (cap 128): photons just below K, at K, and above cap in the same scene
    for n in (30, 33, 200):
        pp, pn = plane_photons(rng, n)
        qp, _ = plane_photons(rng, 12)
        g, t = both(qp, up(12), pp, pn, 33, variant)
        assert_same_neighbours(g, t, qp, pp)
        check_padding(g, 33)
        assert (g.count == min(n, 33)).all()


def test_grid_layout_never_wraps():
    """The layout must cover the box within budget (no photons piled into edge cells)."""
    for ext, w, budget in (((8.0, 6.0, 8.0), 0.002, 1 << 22), ((1.0, 1.0, 1e-3), 1e-3, 1 << 22),
                           ((100.0, 0.0, 0.0), 1e-4, 1 << 10), ((0.0, 0.0, 0.0), 0.5, 8)):
        lo = np.array([-1.0, 2.0, 3.0])
        hi = lo + np.array(ext)
        dims, cw = grid_layout(lo, hi, w, budget)
        assert np.prod(dims) <= budget
        assert cw >= w
        assert all(d * cw >= e for d, e in zip(dims, ext))   # no two distant cells share a slot
        if np.prod(np.ceil(np.array(ext) / w) + 1) <= budget:
            assert cw == w                                    # not widened when it fits


@pytest.mark.parametrize("variant", VARIANTS)
def test_ties_at_the_kth_distance(rng, variant):
    """K = 50 (row of 128): 30 photons at one point and 60 coincident ones a little farther but
    earlier in cell order (the row arrives unsorted and the last 20 neighbours are all tied);
    also a row where the ties lie below the K-th place and one with fewer candidates than K."""
    q = np.zeros((1, 3), np.float32)
    near, far = np.float32([0.01, 0, 0]), np.float32([-0.0105, 0.001, 0])  # earlier in cell order
    spread = plane_photons(rng, 60, half=0.5)[0] * np.float32([1, 1, 0]) + np.float32([0.05, 0.05, 0])
    for pp in (np.r_[np.tile(near, (30, 1)), np.tile(far, (60, 1)), spread],
               np.r_[np.tile(near, (90, 1)), spread],
               np.r_[np.tile(near, (10, 1)), spread[:45]]):
        pp = pp[rng.permutation(len(pp))]  # candidates arrive unsorted
        g, t = both(q, up(1), pp, up(len(pp)), 50, variant)
        np.testing.assert_array_equal(g.count, t.count)
        np.testing.assert_allclose(g.dist2, t.dist2, rtol=2e-6)
        found = g.index[0, : g.count[0]]
        assert len(set(found)) == len(found)  # distinct photons, each at its listed distance
        np.testing.assert_allclose(np.square(pp[found] - q[0]).sum(1), g.dist2[0, : g.count[0]], rtol=2e-6)
        check_padding(g, 50)


@wp.kernel
def _cell_bounds_probe(g: CellGrid, x: wp.array(dtype=wp.vec3), ok: wp.array(dtype=int)):
    i, j = wp.tid()  # query i against sorted photon j
    p4 = g.position[j]
    p = wp.vec3(p4[0], p4[1], p4[2])
    a = cell_coord(p[0], g.lo[0], g.inv_w, g.dims[0])
    b = cell_coord(p[1], g.lo[1], g.inv_w, g.dims[1])
    c = cell_coord(p[2], g.lo[2], g.inv_w, g.dims[2])
    d = wp.length_sq(p - x[i])
    inside = cell_min_dist2(g, x[i], a, b, c) <= d and d <= cell_max_dist2(g, x[i], a, b, c)
    # the photon sits in the cell range its cell index says
    cell = cell_index(g, a, b, c)
    ranged = g.cell_start[cell] <= j and j < g.cell_end[cell]
    ok[i * g.position.shape[0] + j] = int(inside and ranged)


def test_cell_grid_bounds_hold_for_photons_outside_the_box(rng):
    """Distance culling is exact only if no photon lies outside its cell's (padded) box: true for
    photons clamped into edge cells from outside the grid's box too (edge cells open outward)."""
    pp = rng.uniform(-1.0, 1.0, (3000, 3)).astype(np.float32)
    pn = np.tile(np.float32([0, 0, 1]), (3000, 1))
    lo, hi = np.array([-0.5, -0.5, -0.2]), np.array([0.5, 0.4, 0.3])  # most photons lie outside
    dims, w = grid_layout(lo, hi, 0.1)
    cells = build_cell_grid(wp.array(pp, dtype=wp.vec3), wp.array(pn, dtype=wp.vec3), lo, hi, w, dims)
    x = rng.uniform(-1.5, 1.5, (40, 3)).astype(np.float32)
    ok = wp.zeros(40 * 3000, dtype=int)
    wp.launch(_cell_bounds_probe, dim=(40, 3000), inputs=[cells, wp.array(x, dtype=wp.vec3)], outputs=[ok])
    assert ok.numpy().all()
    assert sorted(cells.ids.numpy()) == list(range(3000))


@wp.kernel
def _super_bounds_probe(g: CellGrid, x: wp.array(dtype=wp.vec3), ok: wp.array(dtype=int)):
    i, j = wp.tid()  # query i against sorted photon j: inside its super-cell's distance bounds
    p4 = g.position[j]
    p = wp.vec3(p4[0], p4[1], p4[2])
    A = cell_coord(p[0], g.lo[0], g.inv_w, g.dims[0]) // SUPER
    B = cell_coord(p[1], g.lo[1], g.inv_w, g.dims[1]) // SUPER
    C = cell_coord(p[2], g.lo[2], g.inv_w, g.dims[2]) // SUPER
    d = wp.length_sq(p - x[i])
    ok[i * g.position.shape[0] + j] = int(super_min_dist2(g, x[i], A, B, C) <= d
                                          and d <= super_max_dist2(g, x[i], A, B, C))


def test_super_cells_count_every_photon_and_bound_its_distance(rng):
    """The super-cell level the ring walk skips by: each block of SUPER^3 cells counts exactly the
    photons of its cells (dims not a multiple of SUPER: partial blocks at the far faces), and its
    distance bounds hold for every photon in it, photons clamped in from outside the box too."""
    pp = rng.uniform(-1.0, 1.0, (6000, 3)).astype(np.float32)
    pp = pp[(pp[:, 0] < -0.2) | (pp[:, 0] > 0.4)][:3000]           # a slab wider than a block is empty
    pn = np.tile(np.float32([0, 0, 1]), (3000, 1))
    lo, hi = np.array([-0.5, -0.5, -0.2]), np.array([0.5, 0.4, 0.3])
    dims, w = grid_layout(lo, hi, 0.07)
    assert any(d % SUPER for d in dims)
    cells = build_cell_grid(wp.array(pp, dtype=wp.vec3), wp.array(pn, dtype=wp.vec3), lo, hi, w, dims)
    n = (cells.cell_end.numpy() - cells.cell_start.numpy()).reshape(dims)
    sd = tuple(-(-d // SUPER) for d in dims)
    assert tuple(cells.sdims) == sd
    padded = np.zeros(tuple(s * SUPER for s in sd), np.int64)
    padded[: dims[0], : dims[1], : dims[2]] = n
    expect = padded.reshape(sd[0], SUPER, sd[1], SUPER, sd[2], SUPER).sum((1, 3, 5))
    np.testing.assert_array_equal(cells.super_count.numpy().reshape(sd), expect)
    assert expect.sum() == 3000 and (expect == 0).any()
    x = rng.uniform(-1.5, 1.5, (40, 3)).astype(np.float32)
    ok = wp.zeros(40 * 3000, dtype=int)
    wp.launch(_super_bounds_probe, dim=(40, 3000), inputs=[cells, wp.array(x, dtype=wp.vec3)], outputs=[ok])
    assert ok.numpy().all()


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("k", [1, 8, 50])
def test_queries_far_from_every_photon_in_a_deep_grid(rng, k, variant):
    """The case the super-cells are for (a deck beside a lit pool floor): photons on a patch of a
    floor and on a far wall, so the grid is deep in every axis and mostly empty; half the queries
    on the floor beyond the patch, many cells from every same-side photon. Exact against cKDTree."""
    floor, _ = plane_photons(rng, 6000, half=0.3)                   # z = 0, facing +z
    wall = np.column_stack([rng.uniform(-2, 2, 1500), np.full(1500, 2.0), rng.uniform(0, 3, 1500)])
    pp = np.concatenate([floor, wall]).astype(np.float32)
    pn = np.concatenate([up(6000), np.tile(np.float32([0, -1, 0]), (1500, 1))]).astype(np.float32)
    near, _ = plane_photons(rng, 100, half=0.3)
    far = np.column_stack([rng.uniform(-2, 2, 100), rng.uniform(-2, 1.5, 100), np.zeros(100)])
    far = far[np.abs(far).max(1) > 0.8]
    qp = np.concatenate([near, far]).astype(np.float32)
    g, t = both(qp, up(len(qp)), pp, pn, k, variant)
    assert_same_neighbours(g, t, qp, pp)
    assert (g.count == k).all()
    assert (pn[g.index][..., 2] > 0).all()                          # only the floor's photons


def test_gather_neighbours_numpy_torch_warp(rng):
    """Per-neighbour attribute rows equal numpy fancy indexing, zero where fewer than K."""
    import torch

    from dpm_core.density import gather_neighbours

    pp, pn = plane_photons(rng, 40)
    qp, _ = plane_photons(rng, 7)
    res = knn(qp, up(7), pp[:30], pn[:30], 35, device="cpu")  # 30 photons < K: padded with -1
    flux = rng.uniform(0, 1, (30, 3)).astype(np.float32)
    expect = np.where(res.index[..., None] >= 0, flux[np.maximum(res.index, 0)], 0.0)
    np.testing.assert_array_equal(gather_neighbours(res.index, flux), expect)
    got_t = gather_neighbours(torch.from_numpy(res.index), torch.from_numpy(flux))
    np.testing.assert_array_equal(got_t.numpy(), expect)
    got_w = gather_neighbours(wp.array(res.index, dtype=wp.int32), wp.array(flux, dtype=wp.vec3))
    assert isinstance(got_w, wp.array) and got_w.shape == (7, 35)
    np.testing.assert_array_equal(got_w.numpy(), expect)
    assert (res.index == -1).any()


def test_mismatched_rows_and_foreign_indices_are_refused_not_read_past(rng):
    """Every kernel indexes its arrays by one thread index: a shorter normal array, or an index
    from a larger photon set, would be read past its end (garbage on the CPU, garbage or a fault on
    a GPU). Each is a ValueError naming the arrays; valid -1 padding still gathers zeros."""
    from dpm_core.density import gather_neighbours

    qp, pp = rng.random((10, 3)).astype(np.float32), rng.random((100, 3)).astype(np.float32)
    qn, pn = up(10), up(100)
    for method in ("hashgrid", "kdtree"):
        with pytest.raises(ValueError, match="photon_position, photon_normal: expected the same number of rows, got 100, 50"):
            knn(qp, qn, pp, pn[:50], 4, method=method)
        with pytest.raises(ValueError, match="query_position, query_normal: expected the same number of rows, got 10, 5"):
            knn(qp, qn[:5], pp, pn, 4, method=method)
    with pytest.raises(ValueError, match="knn_kdtree: query_position, query_normal"):
        knn_kdtree(qp, qn[:5], pp, pn, 4)
    with pytest.raises(ValueError, match="knn_hashgrid: photon_position, photon_normal"):
        knn_hashgrid(*(wp.array(a, dtype=wp.vec3, device="cpu") for a in (qp, qn, pp, pn[:99])), 4)
    flux = rng.random((100, 3)).astype(np.float32)
    with pytest.raises(ValueError, match="gather_neighbours: index: entries >= the 100 rows of values"):
        gather_neighbours(np.array([[99, 100]]), flux)
    got = gather_neighbours(np.array([[99, -1, 0]]), flux)
    np.testing.assert_array_equal(got[0], [flux[99], [0, 0, 0], flux[0]])
