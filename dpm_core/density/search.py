"""The ring search shared by both kNN variants and the progressive gathers (world frame, metres).

Both kNN kernels (``knn_thread`` one thread per shading point, ``knn_warp`` one CUDA warp per
shading point) walk the same rings over a ``cellgrid.CellGrid``: start at a pilot radius read from
the photon counts around the point, visit the cells of the ring's box that may hold photons of
the annulus ``r_prev <= d < r``, grow the ring while fewer than K were found. The helpers of that
walk live here so that neither variant imports the other (a ring's box is walked by super-cells,
``ring_skips_super``, then by the cells of those it keeps, ``ring_skips_cell``); the side-of-surface rule is here too,
because the progressive gathers (``progressive``) apply the same one.

Host side: ``estimate_cell_width`` sizes the grid from a subsample of the photons.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from dpm_core.density.cellgrid import (SUPER, CellGrid, bbox_device, cell_index, cell_max_dist2, cell_min_dist2,
                                       cell_range_hi, cell_range_lo, super_index, super_max_dist2,
                                       super_min_dist2)

wp.set_module_options({"enable_backward": False})  # nothing is differentiated: half the generated code

KNN_SAMPLE_NEIGHBOURS = 8


@wp.func
def same_side(x: wp.vec3, n_q: wp.vec3, x_i: wp.vec3, n_i: wp.vec3, plane_tolerance: float):
    """Side-of-surface test: photon normal faces the query's side and lies near its plane."""
    if wp.dot(n_i, n_q) <= 0.0:
        return False
    return wp.abs(wp.dot(x_i - x, n_q)) <= plane_tolerance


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
def ring_skips_super(g: CellGrid, x: wp.vec3, A: int, B: int, C: int, lo2: float, hi2: float):
    """Super-cell (A, B, C) holds no photon with lo2 <= d^2 < hi2 from x: empty, or its box is
    wholly beyond the ring or wholly inside the previous ring. Its box is the union of its cells'
    boxes, so it is skipped only where ``ring_skips_cell`` would skip every one of its cells."""
    if g.super_count[super_index(g, A, B, C)] == 0:
        return True
    return super_min_dist2(g, x, A, B, C) > hi2 * 1.00001 or super_max_dist2(g, x, A, B, C) < lo2 * 0.99999


@wp.func
def box_supers(c0: wp.vec3i, c1: wp.vec3i):
    """Super-cells per axis over the cell box [c0, c1] (inclusive); walked flat, t < n0 n1 n2."""
    return wp.vec3i(c1[0] // SUPER - c0[0] // SUPER + 1, c1[1] // SUPER - c0[1] // SUPER + 1,
                    c1[2] // SUPER - c0[2] // SUPER + 1)


@wp.func
def super_at(c0: wp.vec3i, n: wp.vec3i, t: int):
    """Super-cell (A, B, C) number t of the box's ``box_supers`` = n, C fastest."""
    return wp.vec3i(c0[0] // SUPER + t // (n[1] * n[2]), c0[1] // SUPER + (t // n[2]) % n[1],
                    c0[2] // SUPER + t % n[2])


@wp.func
def super_cells_lo(c0: wp.vec3i, s: wp.vec3i):
    """First cell (per axis) of super-cell s inside the box from c0."""
    return wp.vec3i(wp.max(c0[0], s[0] * SUPER), wp.max(c0[1], s[1] * SUPER), wp.max(c0[2], s[2] * SUPER))


@wp.func
def super_cells_hi(c1: wp.vec3i, s: wp.vec3i):
    """Last cell (per axis, inclusive) of super-cell s inside the box up to c1."""
    return wp.vec3i(wp.min(c1[0], s[0] * SUPER + SUPER - 1), wp.min(c1[1], s[1] * SUPER + SUPER - 1),
                    wp.min(c1[2], s[2] * SUPER + SUPER - 1))


@wp.func
def next_ring(r: float, k: int, found: int, r_stop: float):
    """Outer radius of the next ring: grow by ~sqrt(k / found) (surface densities), 1.25-4x."""
    g = float(2.0)
    if found > 0:
        g = wp.clamp(1.1 * wp.sqrt(float(k) / float(found)), 1.25, 4.0)
    return wp.min(r * g, r_stop)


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


__all__ = ["KNN_SAMPLE_NEIGHBOURS", "box_supers", "estimate_cell_width", "next_ring", "pilot_radius",
           "ring_skips_cell", "ring_skips_super", "same_side", "search_limit", "subsample_knn_kernel", "super_at", "super_cells_hi",
           "super_cells_lo"]
