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

* ``method="hashgrid"`` -- Warp, one thread per shading point over a uniform grid of cells
  (``cellgrid``); the GPU path.
* ``method="kdtree"`` -- ``scipy.spatial.cKDTree`` on the host, exact, the reference.

``method="auto"`` picks ``hashgrid`` on every device (``default_sort`` picks its variant).
Measured with ``benchmarks/density.py`` on the 2-core CPU dev box (docs/density.md has the table): even with Warp running the launch on a
single CPU thread, the hash grid beat cKDTree (2 workers, including its tree build and the
re-query that the side-of-surface rejection forces) by 2.5-4x for K = 50 and 500, 4k-16k queries,
0.1M-1M plane-ish photons; on a GPU it is the only option that keeps the data on the device.

Mechanism of the hash-grid search (docs/density.md has the memory-traffic reasoning):

* **Cell grid.** The photons are sorted into a dense grid over their bounding box
  (``cellgrid.build_cell_grid``: radix sort by cell, copies of positions and normals in cell
  order), so a thread scanning a cell reads consecutive addresses instead of gathering each
  candidate from the caller's unsorted arrays as ``wp.HashGrid`` queries do (2x faster on an
  H100). The cell width is ``CELL_SCALE`` x a median K-th-neighbour radius estimated on the
  device from a subsample of the photons (2D density scaling); the grid never wraps.
* **Pilot radius.** A query reads the photon counts of the 27 cells around it as a surface
  density and starts its search at ``r0 = PILOT_MARGIN * sqrt(K / (pi density))``, so that ~99%
  of the queries finish in one ring.
* **Collect into a buffer, growing rings.** Each thread appends its same-side candidates with
  ``d < r`` to its row of a [Q, cap] scratch buffer (cap = power of two >= 2K), visiting the
  cells of the ring's box except those wholly outside the ring (or beyond the K-th distance once
  known) and those wholly inside the previous ring. While fewer than K were found it searches the
  annulus ``r_prev <= d < r`` of a larger r (extrapolated from the count assuming a 2D density,
  growth clamped to [1.25, 4]); every photon is tested in exactly one ring. It stops when K are
  found, at ``max_radius``, or once the ring covers the photons' bounding box. When the row is
  full a quickselect keeps the K smallest, and only closer candidates are appended afterwards.
  Exact: every photon inside r was examined and every dropped one is farther than K kept ones.
* **Sort.** On the CPU the thread quickselects and heapsorts its own row. ``sort="tile"``: one
  block per row sorts it in shared memory (``wp.tile_sort``) and stores the first K.
* **CUDA: one warp per query** (``knn_warp``, the default there): the same walk, but the 32 lanes
  of a warp read a cell's photons together and append to a buffer in shared memory, select the
  K best by a binary search on the distance bits and sort them with a bitonic network: K=500 for
  512x512 queries among 4M photons in 11 ms on an H100 against 31 ms for thread + tile sort.
  A max-heap per thread in global memory (the first kernel, removed; docs/density.md) scattered
  every sift step across the warp's rows.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import warp as wp

from dpm_core.density._arrays import device_of, kind_of, to_kind, to_wp
from dpm_core.density.cellgrid import (INF32, CellGrid, bbox_device, build_cell_grid, cell_index,
                                       cell_max_dist2, cell_min_dist2, cell_range_hi, cell_range_lo,
                                       cell_width_floor, grid_layout, max_grid_cells, photon_bbox)

wp.set_module_options({"enable_backward": False})  # nothing is differentiated: half the generated code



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
def sift_down_at(dist2: wp.array2d(dtype=float), index: wp.array2d(dtype=int), q: int, start: int,
                 size: int, d: float, i: int):
    """Place (d, i) at node ``start`` of the max-heap dist2[q, :size] and sift it down."""
    c = start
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


KNN_SAMPLE_NEIGHBOURS = 8


@wp.kernel
def subsample_knn_kernel(points: wp.array(dtype=wp.vec3), n_points: int, n_sub: int, n_probe: int,
                         out: wp.array(dtype=float)):
    """Squared distance from probe photon s to its 8th nearest among an evenly strided subsample of
    ``n_sub`` photons (the probes are every ``n_sub // n_probe``-th of them; the probe itself, at
    distance 0, is not counted). Brute force: n_probe x n_sub distances, trivial on a GPU."""
    s = wp.tid()
    step = float(n_points - 1) / float(wp.max(n_sub - 1, 1))
    last = n_points - 1  # float32 rounding of j * step may land one past the end for P > 2^24
    x = points[wp.min(int(float(s * (n_sub // n_probe)) * step), last)]
    best = wp.vector(wp.inf, length=9, dtype=float)  # ascending, best[0] = the probe itself
    for j in range(n_sub):
        d = wp.length_sq(points[wp.min(int(float(j) * step), last)] - x)
        if d < best[8]:
            c = int(8)
            while c > 0 and best[c - 1] > d:
                best[c] = best[c - 1]
                c -= 1
            best[c] = d
    out[s] = best[KNN_SAMPLE_NEIGHBOURS]


@wp.func
def search_limit(x: wp.vec3, box_lo: wp.vec3, box_hi: wp.vec3, max_radius: float):
    """Largest ring worth searching around x: the farthest corner of the photon box (a ring
    this large has seen every photon), or max_radius if smaller."""
    far = wp.vec3(wp.max(wp.abs(x[0] - box_lo[0]), wp.abs(x[0] - box_hi[0])),
                  wp.max(wp.abs(x[1] - box_lo[1]), wp.abs(x[1] - box_hi[1])),
                  wp.max(wp.abs(x[2] - box_lo[2]), wp.abs(x[2] - box_hi[2])))
    return wp.min(max_radius, wp.length(far) * 1.001 + 1.0e-6)


@wp.func
def ring_skips_cell(g: CellGrid, x: wp.vec3, a: int, b: int, c: int, lo2: float, hi2: float):
    """Cell (a, b, c) holds no photon with lo2 <= d^2 < hi2 from x: wholly beyond the ring (or
    the K-th distance, passed as hi2 once known) or wholly inside the previous ring. The factors
    keep a cell whose bound ties the radius within float rounding."""
    return cell_min_dist2(g, x, a, b, c) > hi2 * 1.00001 or cell_max_dist2(g, x, a, b, c) < lo2 * 0.99999


@wp.func
def next_ring(r: float, k: int, found: int, r_stop: float):
    """Outer radius of the next ring: grow by ~sqrt(k / found) (surface densities), 1.25-4x."""
    g = float(2.0)
    if found > 0:
        g = wp.clamp(1.1 * wp.sqrt(float(k) / float(found)), 1.25, 4.0)
    return wp.min(r * g, r_stop)


@wp.func
def select_smallest(dist2: wp.array2d(dtype=float), index: wp.array2d(dtype=int), q: int, n: int,
                    k: int):
    """Wirth's quickselect on row q: afterwards dist2[q, :k] holds the k smallest of dist2[q, :n]
    (any order) and dist2[q, k-1] their maximum, which is returned."""
    t = k - 1
    lo = int(0)
    hi = n - 1
    while lo < hi:
        pivot = dist2[q, t]
        i = lo
        j = hi
        while i <= j:
            while dist2[q, i] < pivot:
                i += 1
            while pivot < dist2[q, j]:
                j -= 1
            if i <= j:
                di = dist2[q, i]
                ii = index[q, i]
                dist2[q, i] = dist2[q, j]
                index[q, i] = index[q, j]
                dist2[q, j] = di
                index[q, j] = ii
                i += 1
                j -= 1
        if j < t:
            lo = i
        if t < i:
            hi = j
    return dist2[q, t]


@wp.func
def pilot_radius(g: CellGrid, x: wp.vec3, k: int, box_lo: wp.vec3, box_hi: wp.vec3, margin: float):
    """Initial search radius: photons in the 3x3x3 cells of width w around x, read as a surface
    density n / (9 w^2), give r0 = margin * sqrt(k / (pi density)). Only a guess: the ring
    search stays exact whatever r0 is."""
    out = wp.vec3(wp.max(wp.max(box_lo[0] - x[0], x[0] - box_hi[0]), 0.0),
                  wp.max(wp.max(box_lo[1] - x[1], x[1] - box_hi[1]), 0.0),
                  wp.max(wp.max(box_lo[2] - x[2], x[2] - box_hi[2]), 0.0))
    d_box = wp.length(out)  # no photon is closer than this
    if d_box > g.w:
        return d_box + g.w
    c0 = cell_range_lo(g, x, g.w)
    c1 = cell_range_hi(g, x, g.w)
    n = int(0)
    for a in range(c0[0], c1[0] + 1):
        for b in range(c0[1], c1[1] + 1):
            for c in range(c0[2], c1[2] + 1):
                cell = cell_index(g, a, b, c)
                n += g.cell_end[cell] - g.cell_start[cell]
    if n == 0:
        return d_box + g.w
    return margin * g.w * wp.sqrt(9.0 * float(k) / (wp.pi * float(n)))


@wp.kernel
def knn_select_kernel(
    g: CellGrid,
    query_position: wp.array(dtype=wp.vec3),
    query_normal: wp.array(dtype=wp.vec3),
    k: int,
    max_radius: float,
    plane_tolerance: float,
    box_lo: wp.vec3,
    box_hi: wp.vec3,
    margin: float,
    sort_here: int,
    buf_d: wp.array2d(dtype=float),
    buf_i: wp.array2d(dtype=int),
    index: wp.array2d(dtype=int),
    dist2: wp.array2d(dtype=float),
    count: wp.array(dtype=int),
):
    """Collect the same-side candidates of query q in its buffer row (capacity cap >= 2k); on
    overflow keep the k smallest (quickselect) and only accept closer ones from then on. Each
    ring visits the cells of its box except those wholly beyond the ring (or the k-th distance)
    and those wholly inside the previous ring (already examined). With ``sort_here`` the thread
    also sorts its k best and writes the outputs (CPU), else it pads the row with (inf, -1) for
    the block-per-row tile sort (GPU)."""
    q = wp.tid()
    cap = buf_d.shape[1]
    x = query_position[q]
    n_q = wp.normalize(query_normal[q])
    m = int(0)
    # a zero normal (masked pixel) rejects every photon: skip the search
    if wp.isfinite(x) and wp.length_sq(n_q) > 0.0:
        r_stop = search_limit(x, box_lo, box_hi, max_radius)
        r = wp.min(pilot_radius(g, x, k, box_lo, box_hi, margin), r_stop)
        lo2 = float(-1.0)
        top = float(wp.inf)  # the k-th distance once a selection has happened
        while True:
            hi2 = r * r
            c0 = cell_range_lo(g, x, r)
            c1 = cell_range_hi(g, x, r)
            for a in range(c0[0], c1[0] + 1):
                for b in range(c0[1], c1[1] + 1):
                    for c in range(c0[2], c1[2] + 1):
                        if ring_skips_cell(g, x, a, b, c, lo2, wp.min(hi2, top)):
                            continue
                        cell = cell_index(g, a, b, c)
                        for j in range(g.cell_start[cell], g.cell_end[cell]):
                            p4 = g.position[j]
                            x_i = wp.vec3(p4[0], p4[1], p4[2])
                            d = wp.length_sq(x_i - x)
                            if d >= lo2 and d < hi2 and d < top:
                                if same_side(x, n_q, x_i, g.normal[j], plane_tolerance):
                                    if m == cap:
                                        top = select_smallest(buf_d, buf_i, q, m, k)
                                        m = k
                                    if d < top:
                                        buf_d[q, m] = d
                                        buf_i[q, m] = g.ids[j]
                                        m += 1
            if m >= k or r >= r_stop:
                break
            lo2 = hi2
            r = next_ring(r, k, m, r_stop)
    n = wp.min(m, k)
    count[q] = n
    if sort_here != 0:
        if m > k:
            select_smallest(buf_d, buf_i, q, m, k)
        # heapsort buf[q, :n] ascending (max-heap, pop the max to the end)
        for s in range(n // 2 - 1, -1, -1):
            sift_down_at(buf_d, buf_i, q, s, n, buf_d[q, s], buf_i[q, s])
        e = n
        while e > 1:
            e -= 1
            d_last = buf_d[q, e]
            i_last = buf_i[q, e]
            buf_d[q, e] = buf_d[q, 0]
            buf_i[q, e] = buf_i[q, 0]
            sift_down_at(buf_d, buf_i, q, 0, e, d_last, i_last)
        for j in range(n):
            dist2[q, j] = buf_d[q, j]
            index[q, j] = buf_i[q, j]
        for j in range(n, k):
            dist2[q, j] = wp.inf
            index[q, j] = -1
    else:
        for j in range(m, cap):
            buf_d[q, j] = wp.inf
            buf_i[q, j] = -1


_TILE_SORT_KERNELS: dict = {}


def tile_sort_kernel(cap: int):
    """Block-per-query kernel sorting one [cap] buffer row in shared memory (wp.tile_sort) and
    storing its first K (the output's width; the rest of the tile is clipped by tile_store)."""
    if cap not in _TILE_SORT_KERNELS:
        @wp.kernel(module="unique")
        def sort_rows(buf_d: wp.array2d(dtype=float), buf_i: wp.array2d(dtype=int),
                      index: wp.array2d(dtype=int), dist2: wp.array2d(dtype=float)):
            q = wp.tid()
            keys = wp.tile_load(buf_d, shape=(1, cap), offset=(q, 0))
            vals = wp.tile_load(buf_i, shape=(1, cap), offset=(q, 0))
            wp.tile_sort(keys, vals)
            wp.tile_store(dist2, keys, offset=(q, 0))
            wp.tile_store(index, vals, offset=(q, 0))

        _TILE_SORT_KERNELS[cap] = sort_rows
    return _TILE_SORT_KERNELS[cap]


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
    out = _knn_hashgrid(to_wp(query_position, wp.vec3, device, (3,)),
                        to_wp(query_normal, wp.vec3, device, (3,)),
                        to_wp(photon_position, wp.vec3, device, (3,)),
                        to_wp(photon_normal, wp.vec3, device, (3,)),
                        k, max_radius=max_radius, plane_tolerance=plane_tolerance,
                        cell_width=cell_width)
    return KnnResult(*(to_kind(a, kind) for a in out))


def knn_hashgrid(query_position: wp.array, query_normal: wp.array, photon_position: wp.array,
                 photon_normal: wp.array, k: int, *, max_radius: float = math.inf,
                 plane_tolerance: float = math.inf, cell_width: float | None = None):
    """Warp hash-grid kNN on wp.arrays (vec3); returns (index, dist2, count) wp.arrays.

    Host round trip: one small read-back (the photon bounding box and the 8th-neighbour
    distances of a 1024-photon subsample) to size the grid.
    Scratch: the cell grid (sorted copies of the photons, 2 x 4 bytes per cell); the thread and
    tile variants (CPU) also a [Q, cap] candidate buffer (float32 + int32), cap = next power of
    two >= 2K; the CUDA warp variant keeps its candidates in shared memory.
    """
    return _knn_hashgrid(query_position, query_normal, photon_position, photon_normal, k,
                         max_radius=max_radius, plane_tolerance=plane_tolerance,
                         cell_width=cell_width)


TILE_SORT_MAX = 2048  # largest buffer row sorted by one block in shared memory (16 KB of pairs)
PILOT_MARGIN = 1.3  # r0 = margin * estimated K-th radius: ~1.7K candidates expected in ring 1
# Grid cell width = CELL_SCALE x the estimated median K-th-neighbour radius. Wider cells mean
# fewer (mostly empty) cells per query box, narrower ones fewer photons tested; on an H100
# (512x512 queries, 4M photons) 1.5 was best for K=50 and K=500 among 0.5-3 (docs/benchmarks.md).
CELL_SCALE = 1.5


def default_sort(device, k: int) -> str:
    """The search variant ``knn`` uses: ``warp`` on CUDA (one warp per query, ``knn_warp``) up to
    its K limit, ``thread`` on the CPU and beyond. ``tile`` (thread per query, then one block per
    row sorts it) is kept as an option: on an H100 it was 5-43% faster than ``warp`` for K <= 50
    over 4M evenly spread photons, but 2-9x slower where photons are few and clustered and rings
    grow far (docs/benchmarks.md, eighth measurement)."""
    from dpm_core.density import knn_warp

    if wp.get_device(device).is_cuda and k <= knn_warp.max_warp_k():
        return "warp"
    return "thread"


def buffer_capacity(k: int) -> int:
    """Candidate-buffer row length: a power of two (tile sort) >= 2K, so that a quickselect
    on overflow frees at least K slots."""
    return 1 << max(5, (2 * k - 1).bit_length())


def _knn_hashgrid(query_position, query_normal, photon_position, photon_normal, k, *,
                  max_radius=math.inf, plane_tolerance=math.inf, cell_width=None,
                  sort: str | None = None, margin: float = PILOT_MARGIN,
                  cell_scale: float = CELL_SCALE, sort_block_dim: int | None = None):
    """Pilot radius + candidate buffer + sort over a cell grid (module doc).
    ``sort`` (default ``default_sort``): ``warp`` (one CUDA warp per query, ``knn_warp``) |
    ``thread`` (each thread collects and sorts its row) | ``tile`` (each thread collects, one block
    per row sorts; K <= TILE_SORT_MAX / 2). Tuning knobs for the
    benchmark: ``margin`` (pilot radius factor), ``cell_scale`` (grid cell width relative to the
    estimated K-th-neighbour radius), ``sort_block_dim`` (threads per tile-sort block)."""
    from dpm_core.density import knn_warp  # imports this module's ring helpers

    device = query_position.device
    if sort is None:
        sort = default_sort(device, k)
    if sort not in ("tile", "thread", "warp"):
        raise ValueError(f"knn_hashgrid: sort must be tile, thread or warp, got {sort!r}")
    if sort == "warp" and not (wp.get_device(device).is_cuda and k <= knn_warp.max_warp_k()):
        raise ValueError(f"knn_hashgrid: sort=warp needs a CUDA device and k <= "
                         f"{knn_warp.max_warp_k()}, got {device} and k={k}")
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
    if cell_width is None:
        cell_width, lo, hi = estimate_cell_width(photon_position, k)
        cell_width *= cell_scale
    else:
        lo, hi = photon_bbox(photon_position)
    cell_width = max(float(cell_width), cell_width_floor(lo, hi))
    # At most ~2 cells per photon: a query whose ring must grow far (few or clustered photons,
    # e.g. K = 500 among 5k photons in a room) visits every cell of its ring's box, empty or not.
    dims, cell_width = grid_layout(lo, hi, cell_width, min(max_grid_cells(device), max(2 * P, 4096)))
    max_r = float(min(max_radius, 3.0e38))
    plane = float(min(plane_tolerance, 3.0e38))
    cap = buffer_capacity(k)
    cells = build_cell_grid(photon_position, photon_normal, lo, hi, cell_width, dims)
    if sort == "warp":
        wcap = knn_warp.warp_capacity(k)
        wp.launch(knn_warp.knn_warp_kernel, dim=32 * Q, device=device,
                  block_dim=32 * knn_warp.warps_per_block(wcap),
                  inputs=[cells, query_position, query_normal, int(k), wcap, max_r, plane,
                          wp.vec3(*lo), wp.vec3(*hi), float(margin)],
                  outputs=[index, dist2, count])
        return index, dist2, count
    buf_d = wp.empty((Q, cap), dtype=wp.float32, device=device)
    buf_i = wp.empty((Q, cap), dtype=wp.int32, device=device)
    wp.launch(knn_select_kernel, dim=Q, device=device,
              inputs=[cells, query_position, query_normal, int(k), max_r, plane,
                      wp.vec3(*lo), wp.vec3(*hi), float(margin), int(sort == "thread")],
              outputs=[buf_d, buf_i, index, dist2, count])
    if sort == "tile":
        wp.launch_tiled(tile_sort_kernel(cap), dim=Q, inputs=[buf_d, buf_i], outputs=[index, dist2],
                        block_dim=sort_block_dim or min(256, max(32, cap // 8)), device=device)
    return index, dist2, count


def estimate_cell_width(points: wp.array, k: int, n_sample: int = 1024, n_probe: int = 1024
                        ) -> tuple[float, np.ndarray, np.ndarray]:
    """Typical K-th-neighbour radius (metres) of the photons, assuming a 2D (surface) density,
    and their bounding box ``(lo, hi)`` (float64 [3]); one read-back for both.

    The median distance to the 8th neighbour of ``n_probe`` photons within an evenly strided
    s-photon subsample of the P photons scales to the full set as r_K ~ r_8 * sqrt(K s / (8 P)).
    """
    P = points.shape[0]
    s = min(P, n_sample)
    lo_d, hi_d = bbox_device(points)
    n_probe = max(1, min(n_probe, s))
    r8 = wp.empty(n_probe, dtype=float, device=points.device)
    if s > KNN_SAMPLE_NEIGHBOURS:
        wp.launch(subsample_knn_kernel, dim=n_probe, inputs=[points, P, s, n_probe], outputs=[r8],
                  device=points.device)
    lo, hi = lo_d.numpy().astype(np.float64), hi_d.numpy().astype(np.float64)
    extent = float(np.max(hi - lo))
    if s <= KNN_SAMPLE_NEIGHBOURS or extent <= 0.0:
        return max(extent, 1e-6), lo, hi
    r_s = float(np.sqrt(np.median(r8.numpy())))
    r = r_s * math.sqrt(k * s / (KNN_SAMPLE_NEIGHBOURS * P))
    return float(np.clip(r, extent / 4096.0, extent)), lo, hi


@wp.kernel
def gather_neighbours_kernel(index: wp.array2d(dtype=int), values: wp.array(dtype=wp.vec3),
                             out: wp.array2d(dtype=wp.vec3)):
    q, j = wp.tid()
    i = index[q, j]
    if i >= 0:
        out[q, j] = values[i]
    else:
        out[q, j] = wp.vec3()


def gather_neighbours(index, values, *, device: str = "auto"):
    """Per-neighbour rows of a photon attribute: ``values`` [P,3] (e.g. flux) at ``index`` [Q,K]
    (a ``knn`` result) -> [Q,K,3], zero where the index is -1. Arrays in the kind of ``index``
    (numpy, torch or wp.array), on its device; the gather runs there."""
    kind = kind_of(index)
    device = device_of(device, index)
    idx = to_wp(index, wp.int32, device)
    if idx.ndim != 2:
        raise ValueError(f"gather_neighbours: index must be [Q,K], got shape {idx.shape}")
    vals = to_wp(values, wp.vec3, device, (3,))
    out = wp.empty(idx.shape, dtype=wp.vec3, device=device)
    if idx.size:
        wp.launch(gather_neighbours_kernel, dim=idx.shape, inputs=[idx, vals], outputs=[out], device=device)
    return to_kind(out, kind)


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
