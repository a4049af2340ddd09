"""kNN with one thread per shading point: the CPU path (and CUDA for K beyond the warp kernel's).

Each thread walks the rings of ``search`` (pilot radius, growing annuli, cell culling) and appends
its same-side candidates with ``d < r`` to its row of a [Q, cap] scratch buffer (float32 distance +
int32 index, cap = a power of two >= 2K). When the row is full a quickselect (Wirth) keeps the K
smallest, and from then on only closer candidates are appended: exact, since every dropped photon
is farther than K kept ones. At the end the thread quickselects and heapsorts its own row (cache
resident on a CPU core) and writes the K nearest ascending, padded with (inf, -1).
"""

from __future__ import annotations

import warp as wp

from dpm_core.density.cellgrid import CellGrid, cell_index, cell_range_hi, cell_range_lo
from dpm_core.density.search import (box_supers, next_ring, pilot_radius, ring_skips_cell, ring_skips_super,
                                     same_side, search_limit, super_at, super_cells_hi, super_cells_lo)

wp.set_module_options({"enable_backward": False})  # nothing is differentiated: half the generated code


def buffer_capacity(k: int) -> int:
    """Candidate-buffer row length: a power of two >= 2K (at least 32), so that a quickselect
    on overflow frees at least K slots."""
    return 1 << max(5, (2 * k - 1).bit_length())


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
def collect_rings(g: CellGrid, x: wp.vec3, n_q: wp.vec3, k: int, max_radius: float, plane_tolerance: float,
                  box_lo: wp.vec3, box_hi: wp.vec3, margin: float, q: int, buf_d: wp.array2d(dtype=float),
                  buf_i: wp.array2d(dtype=int)):
    """Collect the same-side candidates of query q (at x, unit normal n_q) in its buffer row,
    ring by ring, until k are found or the ring covers the search limit; returns how many the
    row holds (> k possible: the k nearest are among them). Each ring visits the cells of its
    box except those wholly beyond the ring (or the k-th distance) and those wholly inside the
    previous ring (already examined), by super-cells: an empty one, or one wholly outside the
    ring, is skipped with its SUPER^3 cells."""
    cap = buf_d.shape[1]
    m = int(0)
    r_stop = search_limit(x, box_lo, box_hi, max_radius)
    r = wp.min(pilot_radius(g, x, k, box_lo, box_hi, margin), r_stop)
    lo2 = float(-1.0)
    top = float(wp.inf)  # the k-th distance once a selection has happened
    while True:
        hi2 = r * r
        c0 = cell_range_lo(g, x, r)
        c1 = cell_range_hi(g, x, r)
        n = box_supers(c0, c1)
        for t in range(n[0] * n[1] * n[2]):   # the box's super-cells, flat
            sc = super_at(c0, n, t)
            if ring_skips_super(g, x, sc[0], sc[1], sc[2], lo2, wp.min(hi2, top)):
                continue
            a0 = super_cells_lo(c0, sc)
            a1 = super_cells_hi(c1, sc)
            for a in range(a0[0], a1[0] + 1):
                for b in range(a0[1], a1[1] + 1):
                    for c in range(a0[2], a1[2] + 1):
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
    return m


@wp.func
def store_sorted(buf_d: wp.array2d(dtype=float), buf_i: wp.array2d(dtype=int), q: int, m: int, k: int,
                 index: wp.array2d(dtype=int), dist2: wp.array2d(dtype=float)):
    """Write the n = min(m, k) nearest of buffer row q ascending to row q of the outputs, the
    remaining k - n slots as (inf, -1); returns n."""
    n = wp.min(m, k)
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
    return n


@wp.kernel
def knn_thread_kernel(
    g: CellGrid,
    query_position: wp.array(dtype=wp.vec3),
    query_normal: wp.array(dtype=wp.vec3),
    k: int,
    max_radius: float,
    plane_tolerance: float,
    box_lo: wp.vec3,
    box_hi: wp.vec3,
    margin: float,
    buf_d: wp.array2d(dtype=float),
    buf_i: wp.array2d(dtype=int),
    index: wp.array2d(dtype=int),
    dist2: wp.array2d(dtype=float),
    count: wp.array(dtype=int),
):
    """Thread q: the k nearest same-side photons of query q, ascending, into row q of the
    outputs (launch with dim = Q; ``buf_d``/``buf_i`` are [Q, buffer_capacity(k)] scratch)."""
    q = wp.tid()
    x = query_position[q]
    n_q = wp.normalize(query_normal[q])
    m = int(0)
    # a zero normal (masked pixel) rejects every photon: skip the search
    if wp.isfinite(x) and wp.length_sq(n_q) > 0.0:
        m = collect_rings(g, x, n_q, k, max_radius, plane_tolerance, box_lo, box_hi, margin, q, buf_d, buf_i)
    count[q] = store_sorted(buf_d, buf_i, q, m, k, index, dist2)


def knn_thread(cells: CellGrid, query_position: wp.array, query_normal: wp.array, k: int, max_radius: float,
               plane_tolerance: float, lo, hi, margin: float, index: wp.array, dist2: wp.array,
               count: wp.array) -> None:
    """Launch the thread-per-query search into the [Q, k] ``index``/``dist2`` and [Q] ``count``;
    ``lo``/``hi`` the photons' bounding box (m), ``margin`` the pilot radius factor."""
    Q = query_position.shape[0]
    cap = buffer_capacity(k)
    device = query_position.device
    buf_d = wp.empty((Q, cap), dtype=wp.float32, device=device)
    buf_i = wp.empty((Q, cap), dtype=wp.int32, device=device)
    wp.launch(knn_thread_kernel, dim=Q, device=device,
              inputs=[cells, query_position, query_normal, int(k), float(max_radius), float(plane_tolerance),
                      wp.vec3(*lo), wp.vec3(*hi), float(margin), buf_d, buf_i],
              outputs=[index, dist2, count])


__all__ = ["buffer_capacity", "knn_thread", "knn_thread_kernel"]
