"""K-nearest-photon search around shading points (world frame, metres).

A photon i is a *neighbour* of a shading point (x, n_q) only if it lies on the same side of the
surface: ``dot(normal_i, n_q) > 0`` (strict, so a zero query normal rejects every photon: that is
how a masked-out pixel is expressed), and, optionally, ``|dot(x_i - x, n_q)| <= plane_tolerance``
(metres, default ``inf`` = off). The normal test keeps photons of the back face of a thin wall
out of the estimate; the plane test additionally flattens the search sphere into a slab, which
cuts the bias at concave corners but must stay loose enough for curved receivers, so it is left
to the caller (a stage that wants it passes e.g. a few percent of the scene scale). Distances are
Euclidean in 3D (not projected onto the tangent plane), as in Jensen's photon map.

Two implementations give the same neighbours (up to float32 rounding of near-ties):

* ``method="hashgrid"`` -- Warp, one thread per shading point over a ``wp.HashGrid``; the GPU path.
* ``method="kdtree"`` -- ``scipy.spatial.cKDTree`` on the host, exact, the reference.

``method="auto"`` picks ``hashgrid`` on every device. Measured with ``benchmarks/density.py``
on the 2-core CPU dev box (docs/density.md has the table): even with Warp running the launch on a
single CPU thread, the hash grid beat cKDTree (2 workers, including its tree build and the
re-query that the side-of-surface rejection forces) by 2.5-4x for K = 50 and 500, 4k-16k queries,
0.1M-1M plane-ish photons; on a GPU it is the only option that keeps the data on the device.

Mechanism of the hash-grid search (why it looks like this):

* K goes up to 1000, so a per-thread array of K (distance, index) pairs cannot live in registers
  (and a fixed-size Warp vector of 1000 would spill to local memory anyway). Each thread keeps a
  bounded **max-heap in its own row of the output arrays** ``dist2[q, :]``, ``index[q, :]``: no
  scratch memory beyond the [Q, K] result, the heap's hot top levels (the first 31 slots) share
  one or two cache lines per thread, and the heap root (the current K-th distance) is cached in a
  register, so the common case -- a candidate farther than the K-th -- touches no memory. At the
  end the heap is heap-sorted in place, which yields the ascending order without a transpose.
* **Growing radius, no restarts.** The thread searches rings: first all photons with
  ``d < r0`` (r0 = the grid cell width), then, while fewer than K were found, the annulus
  ``r_prev <= d < r`` for a larger r (extrapolated from the count so far assuming a locally 2D
  photon distribution, growth clamped to [1.25, 4]). Every photon is tested in exactly one ring,
  so the heap never restarts. The search stops when K are found, when r reaches ``max_radius``
  (neighbours are those with ``d < max_radius``), or when the ring covers the photons' bounding
  box (then every photon has been seen and ``count < K`` is the exact answer). Once K are found
  with all photons inside r examined, every unseen photon is at ``d >= r >`` the heap root, so the
  result is exact.
* The grid cell width is set from a median K-th-neighbour radius estimated on a subsample of the
  photons (2D density scaling), and the grid dimensions from the photons' bounding box, so a
  plane of photons uses a 2D slab of cells without hash collisions.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import warp as wp

from dpm_core.density._arrays import device_of, kind_of, to_kind, to_wp

INF32 = float(np.float32(np.inf))


class KnnResult(NamedTuple):
    """``index`` [Q,K] int32 (-1 = missing), ``dist2`` [Q,K] float32 m^2 ascending (inf = missing),
    ``count`` [Q] int32 neighbours found (<= K)."""

    index: object
    dist2: object
    count: object


# ---------------------------------------------------------------------------------- kernels


@wp.func
def same_side(x: wp.vec3, n_q: wp.vec3, x_i: wp.vec3, n_i: wp.vec3, plane_tolerance: float):
    """Side-of-surface test: photon normal faces the query's side and lies near its plane."""
    if wp.dot(n_i, n_q) <= 0.0:
        return False
    return wp.abs(wp.dot(x_i - x, n_q)) <= plane_tolerance


@wp.func
def heap_push(dist2: wp.array2d(dtype=float), index: wp.array2d(dtype=int), q: int, size: int,
              d: float, i: int):
    """Insert (d, i) into the max-heap occupying dist2[q, :size] (sift up)."""
    c = size
    while c > 0:
        p = (c - 1) // 2
        if dist2[q, p] >= d:
            break
        dist2[q, c] = dist2[q, p]
        index[q, c] = index[q, p]
        c = p
    dist2[q, c] = d
    index[q, c] = i


@wp.func
def heap_sift_down(dist2: wp.array2d(dtype=float), index: wp.array2d(dtype=int), q: int, size: int,
                   d: float, i: int):
    """Place (d, i) at the root of the max-heap dist2[q, :size] and sift it down."""
    c = int(0)
    while True:
        child = 2 * c + 1
        if child >= size:
            break
        dc = dist2[q, child]
        if child + 1 < size:
            dr = dist2[q, child + 1]
            if dr > dc:
                child = child + 1
                dc = dr
        if dc <= d:
            break
        dist2[q, c] = dc
        index[q, c] = index[q, child]
        c = child
    dist2[q, c] = d
    index[q, c] = i


@wp.kernel
def bbox_kernel(points: wp.array(dtype=wp.vec3), lo: wp.array(dtype=float), hi: wp.array(dtype=float)):
    t = wp.tid()
    p = points[t]
    for a in range(3):
        wp.atomic_min(lo, a, p[a])
        wp.atomic_max(hi, a, p[a])


@wp.kernel
def gather_points_kernel(points: wp.array(dtype=wp.vec3), ids: wp.array(dtype=int),
                         out: wp.array(dtype=wp.vec3)):
    t = wp.tid()
    out[t] = points[ids[t]]


@wp.kernel
def knn_hashgrid_kernel(
    grid: wp.uint64,
    photon_position: wp.array(dtype=wp.vec3),
    photon_normal: wp.array(dtype=wp.vec3),
    query_position: wp.array(dtype=wp.vec3),
    query_normal: wp.array(dtype=wp.vec3),
    k: int,
    cell_width: float,
    max_radius: float,
    plane_tolerance: float,
    box_lo: wp.vec3,
    box_hi: wp.vec3,
    index: wp.array2d(dtype=int),
    dist2: wp.array2d(dtype=float),
    count: wp.array(dtype=int),
):
    q = wp.tid()
    x = query_position[q]
    n_q = wp.normalize(query_normal[q])
    size = int(0)
    if wp.isfinite(x):
        # farthest corner of the photon box: a ring this large has seen every photon
        far = wp.vec3(wp.max(wp.abs(x[0] - box_lo[0]), wp.abs(x[0] - box_hi[0])),
                      wp.max(wp.abs(x[1] - box_lo[1]), wp.abs(x[1] - box_hi[1])),
                      wp.max(wp.abs(x[2] - box_lo[2]), wp.abs(x[2] - box_hi[2])))
        r_stop = wp.min(max_radius, wp.length(far) * 1.001 + 1.0e-6)
        r = wp.min(cell_width, r_stop)
        lo2 = float(-1.0)
        top = float(wp.inf)
        while True:
            hi2 = r * r
            for i in wp.hash_grid_query(grid, x, r):
                x_i = photon_position[i]
                d = wp.length_sq(x_i - x)
                if d >= lo2 and d < hi2:
                    if same_side(x, n_q, x_i, photon_normal[i], plane_tolerance):
                        if size < k:
                            heap_push(dist2, index, q, size, d, i)
                            size += 1
                            if size == k:
                                top = dist2[q, 0]
                        elif d < top:
                            heap_sift_down(dist2, index, q, size, d, i)
                            top = dist2[q, 0]
            if size >= k or r >= r_stop:
                break
            lo2 = hi2
            g = float(2.0)
            if size > 0:
                g = wp.clamp(1.1 * wp.sqrt(float(k) / float(size)), 1.25, 4.0)
            r = wp.min(r * g, r_stop)
        # heap sort in place: repeatedly move the max to the end of the shrinking heap
        n = size
        while n > 1:
            n -= 1
            d_last = dist2[q, n]
            i_last = index[q, n]
            dist2[q, n] = dist2[q, 0]
            index[q, n] = index[q, 0]
            heap_sift_down(dist2, index, q, n, d_last, i_last)
    for j in range(size, k):
        index[q, j] = -1
        dist2[q, j] = wp.inf
    count[q] = size


# ---------------------------------------------------------------------------------- host


def knn(query_position, query_normal, photon_position, photon_normal, k: int, *,
        max_radius: float = math.inf, plane_tolerance: float = math.inf,
        method: str = "auto", device: str = "auto", cell_width: float | None = None) -> KnnResult:
    """The ``k`` nearest same-side photons of each shading point.

    Args:
        query_position, query_normal: [Q,3] shading points and unit normals (world, metres).
        photon_position, photon_normal: [P,3] photon hits and their surface normals.
        k: neighbours per query, 1..any (tested up to 1000).
        max_radius: only photons with ``d < max_radius`` (metres) count; bounds the search cost
            of shading points far from every photon.
        plane_tolerance: max ``|dot(x_i - x, n_q)|`` in metres (default off, see module doc).
        method: ``auto`` | ``hashgrid`` (Warp) | ``kdtree`` (scipy, host).
        device: ``auto`` | ``cpu`` | ``cuda[:N]`` for the Warp path.
        cell_width: hash-grid cell (metres); default estimated from the photon density.

    Returns a KnnResult of arrays of the same kind as ``query_position``. Fewer than ``k``
    neighbours is not an error: ``count`` says how many, the rest are -1 / inf.
    """
    if k < 1:
        raise ValueError(f"knn: k must be >= 1, got {k}")
    kind = kind_of(query_position)
    device = device_of(device, query_position)
    if method == "auto":
        method = "hashgrid"
    if method == "kdtree":
        idx, d2, cnt = knn_kdtree(*(_host(a) for a in (query_position, query_normal,
                                                       photon_position, photon_normal)),
                                  k, max_radius=max_radius, plane_tolerance=plane_tolerance)
        if kind == "numpy":
            return KnnResult(idx, d2, cnt)
        return KnnResult(*(to_kind(to_wp(a, dt, device), kind)
                           for a, dt in ((idx, wp.int32), (d2, wp.float32), (cnt, wp.int32))))
    if method != "hashgrid":
        raise ValueError(f"knn: method must be auto, hashgrid or kdtree, got {method!r}")
    out = knn_hashgrid(to_wp(query_position, wp.vec3, device, (3,)),
                       to_wp(query_normal, wp.vec3, device, (3,)),
                       to_wp(photon_position, wp.vec3, device, (3,)),
                       to_wp(photon_normal, wp.vec3, device, (3,)),
                       k, max_radius=max_radius, plane_tolerance=plane_tolerance,
                       cell_width=cell_width)
    return KnnResult(*(to_kind(a, kind) for a in out))


def knn_hashgrid(query_position: wp.array, query_normal: wp.array, photon_position: wp.array,
                 photon_normal: wp.array, k: int, *, max_radius: float = math.inf,
                 plane_tolerance: float = math.inf, cell_width: float | None = None,
                 grid: wp.HashGrid | None = None):
    """Warp hash-grid kNN on wp.arrays (vec3); returns (index, dist2, count) wp.arrays.

    Host round trips: one small read-back of the photon bounding box and of a <= 4096-photon
    subsample to size the grid (skipped for the subsample when ``cell_width`` is given).
    """
    device = query_position.device
    Q, P = query_position.shape[0], photon_position.shape[0]
    index = wp.empty((Q, k), dtype=wp.int32, device=device)
    dist2 = wp.empty((Q, k), dtype=wp.float32, device=device)
    count = wp.zeros(Q, dtype=wp.int32, device=device)
    if Q == 0:
        return index, dist2, count
    if P == 0:
        index.fill_(-1)
        dist2.fill_(INF32)
        return index, dist2, count
    lo, hi = photon_bbox(photon_position)
    if cell_width is None:
        cell_width = estimate_cell_width(photon_position, k, lo, hi)
    cell_width = float(max(cell_width, 1e-7 * max(float(np.max(hi - lo)), 1e-30), 1e-30))
    if grid is None:
        grid = wp.HashGrid(*grid_dims(lo, hi, cell_width), device=device)
    grid.build(photon_position, cell_width)
    max_r = float(min(max_radius, 3.0e38))
    plane = float(min(plane_tolerance, 3.0e38))
    wp.launch(knn_hashgrid_kernel, dim=Q, device=device,
              inputs=[grid.id, photon_position, photon_normal, query_position, query_normal, int(k),
                      cell_width, max_r, plane, wp.vec3(*lo), wp.vec3(*hi)],
              outputs=[index, dist2, count])
    return index, dist2, count


def photon_bbox(points: wp.array) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounding box (host numpy [3] each) of a wp.array of vec3, via one reduction."""
    lo = wp.full(3, INF32, dtype=wp.float32, device=points.device)
    hi = wp.full(3, -INF32, dtype=wp.float32, device=points.device)
    wp.launch(bbox_kernel, dim=points.shape[0], inputs=[points], outputs=[lo, hi], device=points.device)
    lo, hi = lo.numpy().astype(np.float64), hi.numpy().astype(np.float64)
    return lo, hi


def grid_dims(lo: np.ndarray, hi: np.ndarray, cell_width: float, max_cells: int = 1 << 22,
              max_dim: int = 1024) -> tuple[int, int, int]:
    """Hash-grid dimensions covering the box (so no two occupied cells collide) within a budget."""
    ext = np.maximum(np.asarray(hi) - np.asarray(lo), 0.0)
    dims = np.clip(np.ceil(ext / cell_width) + 1, 1, max_dim)
    while np.prod(dims) > max_cells:
        dims = np.maximum(np.floor(dims * 0.8), 1)
    return int(dims[0]), int(dims[1]), int(dims[2])


def estimate_cell_width(points: wp.array, k: int, lo=None, hi=None, n_sample: int = 4096) -> float:
    """Typical K-th-neighbour radius (metres) from a subsample, assuming a 2D (surface) density.

    The median distance to the 8th neighbour within an s-point subsample of P photons scales to the
    full set as r_K ~ r_8 * sqrt(K s / (8 P)) for photons on surfaces.
    """
    from scipy.spatial import cKDTree

    P = points.shape[0]
    s = min(P, n_sample)
    ids = wp.array(np.linspace(0, P - 1, s).astype(np.int32), dtype=wp.int32, device=points.device)
    sub = wp.empty(s, dtype=wp.vec3, device=points.device)
    wp.launch(gather_points_kernel, dim=s, inputs=[points, ids], outputs=[sub], device=points.device)
    sub = sub.numpy().astype(np.float64)
    if lo is None:
        lo, hi = sub.min(0), sub.max(0)
    extent = float(np.max(np.asarray(hi) - np.asarray(lo)))
    if s < 2 or extent <= 0.0:
        return max(extent, 1e-6)
    ks = min(8, s - 1)
    d, _ = cKDTree(sub).query(sub[:: max(1, s // 512)], k=ks + 1)
    r_s = float(np.median(d[:, ks]))
    r = r_s * math.sqrt(k * s / (ks * P))
    return float(np.clip(r, extent / 4096.0, extent))


def knn_kdtree(query_position, query_normal, photon_position, photon_normal, k: int, *,
               max_radius: float = math.inf, plane_tolerance: float = math.inf):
    """Exact host reference with the same side-of-surface rules (numpy in, numpy out).

    cKDTree returns nearest photons regardless of side, so each query asks for k, then 2k, 4k...
    candidates until k of them pass the side test, the tree is exhausted or max_radius is reached.
    """
    from scipy.spatial import cKDTree

    qp = np.asarray(query_position, np.float32)
    qn = np.asarray(query_normal, np.float64)
    pp = np.asarray(photon_position, np.float32)
    pn = np.asarray(photon_normal, np.float32)
    Q, P = len(qp), len(pp)
    index = np.full((Q, k), -1, np.int32)
    dist2 = np.full((Q, k), np.inf, np.float32)
    count = np.zeros(Q, np.int32)
    if Q == 0 or P == 0:
        return index, dist2, count
    tree = cKDTree(pp.astype(np.float64))
    qnorm = np.linalg.norm(qn, axis=1, keepdims=True)
    n_q = np.where(qnorm > 0, qn / np.where(qnorm > 0, qnorm, 1), 0.0).astype(np.float32)
    pending = np.flatnonzero(np.isfinite(qp).all(1))
    kk = min(k, P)
    bound = max_radius if np.isfinite(max_radius) else np.inf
    while len(pending):
        d, i = tree.query(qp[pending].astype(np.float64), k=kk, distance_upper_bound=bound, workers=-1)
        d, i = d.reshape(len(pending), kk), i.reshape(len(pending), kk)
        found = i < P
        ic = np.where(found, i, 0)
        # same float32 arithmetic as the Warp kernel for the side and plane tests
        ok = found & (np.einsum("qkc,qc->qk", pn[ic], n_q[pending]) > 0)
        off = pp[ic] - qp[pending][:, None, :]
        ok &= np.abs(np.einsum("qkc,qc->qk", off, n_q[pending])) <= plane_tolerance
        n_ok = ok.sum(1)
        exhausted = (kk == P) | ~found[:, -1]
        done = (n_ok >= k) | exhausted
        rows = np.flatnonzero(done)
        if len(rows):
            # the first k valid candidates of each finished row, in distance order
            order = np.argsort(~ok[rows], axis=1, kind="stable")[:, :k]
            keep = np.take_along_axis(ok[rows], order, 1)
            q = pending[rows]
            m = order.shape[1]
            index[q, :m] = np.where(keep, np.take_along_axis(i[rows], order, 1), -1)
            dist2[q, :m] = np.where(keep, np.square(np.take_along_axis(d[rows], order, 1)), np.inf)
            count[q] = keep.sum(1)
        pending = pending[~done]
        kk = min(2 * kk, P)
    return index, dist2, count


def _host(a):
    if isinstance(a, wp.array):
        return a.numpy()
    if type(a).__module__.startswith("torch"):
        return a.detach().cpu().numpy()
    return np.asarray(a)
