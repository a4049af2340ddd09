"""A dense uniform grid over the photons' bounding box, photons stored sorted by cell.

``wp.HashGrid`` returns each neighbour as an index into the caller's (unsorted) arrays, so a query
reads every candidate's position from a random address. Here the build keeps a copy of the
positions (``vec4``, one 16-byte load) and normals in cell order, so the photons of one cell are
contiguous and a thread scanning it streams through consecutive addresses; ``ids`` maps a sorted
slot back to the caller's index. The grid covers the box without wrapping (``grid_layout``), the
cell ranges double as the photon-count grid of the kNN pilot radius, and a query can skip cells
by their distance (``cell_min_dist2`` / ``cell_max_dist2``) because it knows the cell boxes.
Blocks of ``SUPER``^3 cells ("super-cells") carry their photon count, so a ring walk skips an
empty block, or one wholly outside its ring, with one test instead of 64 (``super_*``): a shading
point far from every photon (a deck beside a pool whose caustic map lights only the pool floor)
otherwise loops over every cell of its search box, ~(2R/w)^3 of them.
Photons outside the box are clamped into the edge cells, whose boxes are open outward, so the
skipping stays exact for any photons (the box only decides how well they spread over cells).

Build (all on the device, deterministic): cell key per photon, a stable radix sort of
(key, index), the start/end of each cell's run, a gather into the sorted copies.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})  # nothing is differentiated: half the generated code

INF32 = float(np.float32(np.inf))
SUPER = wp.constant(4)   # cells per super-cell edge (4: the fewest loop steps on water_pool, 8 is worse)


@wp.struct
class CellGrid:
    lo: wp.vec3  # corner of cell (0, 0, 0)
    w: float  # cell width (m)
    inv_w: float
    dims: wp.vec3i
    pad: float  # slack (m) added around a cell box in distance culling: covers float rounding
    cell_start: wp.array(dtype=int)  # [cells] first sorted slot of a cell (cell = (a*d1 + b)*d2 + c)
    cell_end: wp.array(dtype=int)  # [cells] one past its last slot (start == end: empty)
    position: wp.array(dtype=wp.vec4)  # [P] sorted positions (w unused)
    normal: wp.array(dtype=wp.vec3)  # [P] sorted normals
    ids: wp.array(dtype=int)  # [P] sorted slot -> caller's photon index
    sdims: wp.vec3i  # super-cells per axis, ceil(dims / SUPER)
    super_count: wp.array(dtype=int)  # [super-cells] photons in each block of SUPER^3 cells


@wp.func
def cell_coord(v: float, lo: float, inv_w: float, n: int):
    return int(wp.clamp(wp.floor((v - lo) * inv_w), 0.0, float(n - 1)))


@wp.func
def cell_index(g: CellGrid, a: int, b: int, c: int):
    return (a * g.dims[1] + b) * g.dims[2] + c


@wp.func
def cell_range_lo(g: CellGrid, x: wp.vec3, r: float):
    """First cell (per axis) of the box x +- r, clamped to the grid."""
    return wp.vec3i(cell_coord(x[0] - r, g.lo[0], g.inv_w, g.dims[0]),
                    cell_coord(x[1] - r, g.lo[1], g.inv_w, g.dims[1]),
                    cell_coord(x[2] - r, g.lo[2], g.inv_w, g.dims[2]))


@wp.func
def cell_range_hi(g: CellGrid, x: wp.vec3, r: float):
    """Last cell (per axis, inclusive) of the box x +- r, clamped to the grid."""
    return wp.vec3i(cell_coord(x[0] + r, g.lo[0], g.inv_w, g.dims[0]),
                    cell_coord(x[1] + r, g.lo[1], g.inv_w, g.dims[1]),
                    cell_coord(x[2] + r, g.lo[2], g.inv_w, g.dims[2]))


@wp.func
def axis_gap(v: float, c0: float, c1: float):
    return wp.max(wp.max(c0 - v, v - c1), 0.0)


@wp.func
def cell_lo(g: CellGrid, axis: int, a: int):
    """Lower face of cell a along ``axis``, minus the pad; -inf for the first cell, which also
    holds every photon below the grid (coordinates are clamped onto the grid)."""
    if a == 0:
        return -wp.inf
    return g.lo[axis] + float(a) * g.w - g.pad


@wp.func
def cell_hi(g: CellGrid, axis: int, a: int):
    """Upper face of cell a along ``axis``, plus the pad; +inf for the last cell."""
    if a == g.dims[axis] - 1:
        return wp.inf
    return g.lo[axis] + float(a + 1) * g.w + g.pad


@wp.func
def span_min_dist2(g: CellGrid, x: wp.vec3, c0: wp.vec3i, c1: wp.vec3i):
    """Squared distance from x to the box of cells c0..c1 (inclusive; each grown by ``pad``, edge
    cells open to infinity outward): no photon of those cells is closer, wherever they lie."""
    dx = axis_gap(x[0], cell_lo(g, 0, c0[0]), cell_hi(g, 0, c1[0]))
    dy = axis_gap(x[1], cell_lo(g, 1, c0[1]), cell_hi(g, 1, c1[1]))
    dz = axis_gap(x[2], cell_lo(g, 2, c0[2]), cell_hi(g, 2, c1[2]))
    return dx * dx + dy * dy + dz * dz


@wp.func
def span_max_dist2(g: CellGrid, x: wp.vec3, c0: wp.vec3i, c1: wp.vec3i):
    """Squared distance from x to the farthest point of the box of cells c0..c1 (as above; inf
    where it holds an edge cell): no photon of those cells is farther."""
    dx = wp.max(wp.abs(x[0] - cell_lo(g, 0, c0[0])), wp.abs(cell_hi(g, 0, c1[0]) - x[0]))
    dy = wp.max(wp.abs(x[1] - cell_lo(g, 1, c0[1])), wp.abs(cell_hi(g, 1, c1[1]) - x[1]))
    dz = wp.max(wp.abs(x[2] - cell_lo(g, 2, c0[2])), wp.abs(cell_hi(g, 2, c1[2]) - x[2]))
    return dx * dx + dy * dy + dz * dz


@wp.func
def cell_min_dist2(g: CellGrid, x: wp.vec3, a: int, b: int, c: int):
    """Squared distance from x to cell (a, b, c) (``span_min_dist2`` of the one cell)."""
    return span_min_dist2(g, x, wp.vec3i(a, b, c), wp.vec3i(a, b, c))


@wp.func
def cell_max_dist2(g: CellGrid, x: wp.vec3, a: int, b: int, c: int):
    """Squared distance from x to the farthest point of cell (a, b, c) (``span_max_dist2``)."""
    return span_max_dist2(g, x, wp.vec3i(a, b, c), wp.vec3i(a, b, c))


@wp.func
def super_key(sdims: wp.vec3i, A: int, B: int, C: int):
    """Index of super-cell (A, B, C) in ``super_count``."""
    return (A * sdims[1] + B) * sdims[2] + C


@wp.func
def super_index(g: CellGrid, A: int, B: int, C: int):
    return super_key(g.sdims, A, B, C)


@wp.func
def super_last_cell(g: CellGrid, A: int, B: int, C: int):
    """The last cell (inclusive, per axis) of super-cell (A, B, C); its first is SUPER (A, B, C)."""
    return wp.vec3i(wp.min(A * SUPER + SUPER - 1, g.dims[0] - 1), wp.min(B * SUPER + SUPER - 1, g.dims[1] - 1),
                    wp.min(C * SUPER + SUPER - 1, g.dims[2] - 1))


@wp.func
def super_min_dist2(g: CellGrid, x: wp.vec3, A: int, B: int, C: int):
    """Squared distance from x to super-cell (A, B, C), the box of its cells: no photon of any of
    its cells is closer."""
    return span_min_dist2(g, x, wp.vec3i(A * SUPER, B * SUPER, C * SUPER), super_last_cell(g, A, B, C))


@wp.func
def super_max_dist2(g: CellGrid, x: wp.vec3, A: int, B: int, C: int):
    """Squared distance from x to the farthest point of super-cell (A, B, C) (as above)."""
    return span_max_dist2(g, x, wp.vec3i(A * SUPER, B * SUPER, C * SUPER), super_last_cell(g, A, B, C))


@wp.kernel
def bbox_kernel(points: wp.array(dtype=wp.vec3), n: int, stride: int, lo: wp.array(dtype=float),
                hi: wp.array(dtype=float)):
    """Thread t folds points t, t + stride, ... locally, then 6 atomics (few threads: little
    contention on the 6 addresses)."""
    t = wp.tid()
    a = wp.vec3(wp.inf, wp.inf, wp.inf)
    b = wp.vec3(-wp.inf, -wp.inf, -wp.inf)
    for i in range(t, n, stride):
        p = points[i]
        a = wp.min(a, p)
        b = wp.max(b, p)
    for c in range(3):
        wp.atomic_min(lo, c, a[c])
        wp.atomic_max(hi, c, b[c])


@wp.kernel
def _cell_keys_kernel(points: wp.array(dtype=wp.vec3), lo: wp.vec3, inv_w: float, dims: wp.vec3i,
                      keys: wp.array(dtype=int), vals: wp.array(dtype=int)):
    i = wp.tid()
    p = points[i]
    a = cell_coord(p[0], lo[0], inv_w, dims[0])
    b = cell_coord(p[1], lo[1], inv_w, dims[1])
    c = cell_coord(p[2], lo[2], inv_w, dims[2])
    keys[i] = (a * dims[1] + b) * dims[2] + c
    vals[i] = i


@wp.kernel
def _cell_ranges_kernel(keys: wp.array(dtype=int), n: int, cell_start: wp.array(dtype=int),
                        cell_end: wp.array(dtype=int)):
    j = wp.tid()
    key = keys[j]
    if j == 0:
        cell_start[key] = j
    elif keys[j - 1] != key:
        cell_start[key] = j
    if j == n - 1:
        cell_end[key] = j + 1
    elif keys[j + 1] != key:
        cell_end[key] = j + 1


@wp.kernel
def _super_count_kernel(cell_start: wp.array(dtype=int), cell_end: wp.array(dtype=int), dims: wp.vec3i,
                        sdims: wp.vec3i, super_count: wp.array(dtype=int)):
    cell = wp.tid()
    n = cell_end[cell] - cell_start[cell]
    if n > 0:
        c = cell % dims[2]
        b = (cell // dims[2]) % dims[1]
        a = cell // (dims[1] * dims[2])
        wp.atomic_add(super_count, super_key(sdims, a // SUPER, b // SUPER, c // SUPER), n)


@wp.kernel
def _gather_sorted_kernel(vals: wp.array(dtype=int), points: wp.array(dtype=wp.vec3),
                          normals: wp.array(dtype=wp.vec3), position: wp.array(dtype=wp.vec4),
                          normal: wp.array(dtype=wp.vec3), ids: wp.array(dtype=int)):
    j = wp.tid()
    i = vals[j]
    p = points[i]
    position[j] = wp.vec4(p[0], p[1], p[2], 0.0)
    normal[j] = normals[i]
    ids[j] = i


def build_cell_grid(points: wp.array, normals: wp.array, lo, hi, cell_width: float,
                    dims: tuple[int, int, int]) -> CellGrid:
    """Sort ``points`` (and their ``normals``) into the ``dims`` cells of width ``cell_width``
    from corner ``lo``; ``dims`` should cover the box ``lo..hi`` (``grid_layout``). The struct
    holds (and keeps alive) its arrays."""
    device = points.device
    P = points.shape[0]
    n_cells = int(np.prod(dims))
    keys = wp.empty(2 * P, dtype=wp.int32, device=device)
    vals = wp.empty(2 * P, dtype=wp.int32, device=device)
    wdims = wp.vec3i(*(int(v) for v in dims))
    wlo = wp.vec3(*(float(v) for v in lo))
    wp.launch(_cell_keys_kernel, dim=P, device=device,
              inputs=[points, wlo, 1.0 / cell_width, wdims], outputs=[keys, vals])
    wp.utils.radix_sort_pairs(keys, vals, P, end_bit=max(1, (n_cells - 1).bit_length()))
    cell_start = wp.zeros(n_cells, dtype=wp.int32, device=device)
    cell_end = wp.zeros(n_cells, dtype=wp.int32, device=device)
    wp.launch(_cell_ranges_kernel, dim=P, device=device, inputs=[keys, P], outputs=[cell_start, cell_end])
    position = wp.empty(P, dtype=wp.vec4, device=device)
    normal = wp.empty(P, dtype=wp.vec3, device=device)
    ids = wp.empty(P, dtype=wp.int32, device=device)
    wp.launch(_gather_sorted_kernel, dim=P, device=device, inputs=[vals, points, normals],
              outputs=[position, normal, ids])
    sdims = tuple(-(-int(d) // int(SUPER)) for d in dims)
    super_count = wp.zeros(int(np.prod(sdims)), dtype=wp.int32, device=device)
    wp.launch(_super_count_kernel, dim=n_cells, device=device,
              inputs=[cell_start, cell_end, wdims, wp.vec3i(*sdims)], outputs=[super_count])
    g = CellGrid()
    g.sdims = wp.vec3i(*sdims)
    g.super_count = super_count
    g.lo = wlo
    g.w = float(cell_width)
    g.inv_w = 1.0 / float(cell_width)
    g.dims = wdims
    # float32 rounding of (p - lo) / w can put a photon a few ulps outside its cell's box
    scale = float(max(np.max(np.abs(lo)), np.max(np.abs(hi)), 0.0)) + cell_width * max(dims)
    g.pad = float(1e-6 * scale + 1e-30)
    g.cell_start, g.cell_end = cell_start, cell_end
    g.position, g.normal, g.ids = position, normal, ids
    return g


def photon_bbox(points: wp.array) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounding box (host numpy [3] each) of a wp.array of vec3, via one reduction."""
    lo, hi = bbox_device(points)
    return lo.numpy().astype(np.float64), hi.numpy().astype(np.float64)


def bbox_device(points: wp.array):
    lo = wp.full(3, INF32, dtype=wp.float32, device=points.device)
    hi = wp.full(3, -INF32, dtype=wp.float32, device=points.device)
    n = points.shape[0]
    threads = min(n, 1 << 15) if points.device.is_cuda else 1
    wp.launch(bbox_kernel, dim=threads, inputs=[points, n, threads], outputs=[lo, hi], device=points.device)
    return lo, hi


def max_grid_cells(device) -> int:
    """Cell budget of one grid: 2^25 cells (256 MB of cell ranges) on a GPU, 2^22 on the CPU,
    where every build clears the whole table on one thread."""
    return 1 << 25 if wp.get_device(device).is_cuda else 1 << 22


def grid_layout(lo: np.ndarray, hi: np.ndarray, cell_width: float, max_cells: int = 1 << 22
                ) -> tuple[tuple[int, int, int], float]:
    """Cell-grid ``(dims, cell_width)`` covering the box ``lo..hi`` in at most ``max_cells`` cells.

    A grid smaller than the box would pile the photons of the rest of the scene into its edge
    cells (``wp.HashGrid``, used before, folded them modulo its dims onto every cell instead: a
    PPM run in a large room slowed down ~100x as its radii shrank; docs/density.md). So the cell
    width is widened until the box fits in ``max_cells`` cells; it is never narrowed below
    ``cell_width``.
    """
    ext = np.maximum(np.asarray(hi, np.float64) - np.asarray(lo, np.float64), 0.0)
    w = float(cell_width)
    dims = np.ceil(ext / w) + 1
    if np.prod(dims) > max_cells:
        # Solve prod(ext_i / w + 1) <= max_cells for w by bisection on log w.
        lo_w, hi_w = w, max(float(ext.max()), w) * 2.0
        for _ in range(60):
            mid = math.sqrt(lo_w * hi_w)
            if np.prod(np.ceil(ext / mid) + 1) > max_cells:
                lo_w = mid
            else:
                hi_w = mid
        w = hi_w
        dims = np.ceil(ext / w) + 1
    return (int(dims[0]), int(dims[1]), int(dims[2])), w


def cell_width_floor(lo, hi) -> float:
    """Smallest cell width worth using for the box lo..hi (a degenerate box gets a tiny one)."""
    return float(max(1e-7 * max(float(np.max(np.asarray(hi) - np.asarray(lo))), 1e-30), 1e-30))


__all__ = ["SUPER", "CellGrid", "bbox_device", "build_cell_grid", "cell_coord", "cell_index", "cell_max_dist2",
           "cell_min_dist2", "cell_range_hi", "cell_range_lo", "cell_width_floor", "grid_layout",
           "max_grid_cells", "photon_bbox", "span_max_dist2", "span_min_dist2", "super_index", "super_key",
           "super_last_cell", "super_max_dist2", "super_min_dist2"]
