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

* ``method="hashgrid"`` (the default, ``"auto"``, on every device) -- Warp over a uniform grid of
  cells (``cellgrid``): the photons sorted by cell, a pilot radius read from the photon counts
  around the point, then rings grown until K are found (``search``), each walked by blocks of
  4^3 cells that skip empty space (a point far from every photon no longer loops over every cell
  between). Two variants of the walk:
  ``thread`` (one thread per query, ``knn_thread``; the CPU path) and ``warp`` (one CUDA warp
  per query, ``knn_warp``; the CUDA default for K <= ``knn_warp.max_warp_k()``). Both are exact:
  every photon inside the final ring is examined and every dropped one is farther than K kept.
* ``method="kdtree"`` -- ``scipy.spatial.cKDTree`` on the host, exact, the reference.

Speed (``benchmarks/density.py``, measured in docs/benchmarks.md): the hash grid beats cKDTree
even on one CPU thread, and on a GPU it is the only option that keeps the data on the device.
The mechanism and its memory-traffic reasoning are in docs/density.md; ``KnnTuning`` holds the
knobs that change only the speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import warp as wp

from dpm_core.density import knn_warp
from dpm_core.density._arrays import device_of, kind_of, same_rows, to_kind, to_wp
from dpm_core.density.cellgrid import (INF32, build_cell_grid, cell_width_floor, grid_layout, max_grid_cells,
                                       photon_bbox)
from dpm_core.density.knn_thread import knn_thread
from dpm_core.density.search import estimate_cell_width

wp.set_module_options({"enable_backward": False})  # nothing is differentiated: half the generated code

VARIANTS = ("thread", "warp")


class KnnResult(NamedTuple):
    """``index`` [Q,K] int32 (-1 = missing), ``dist2`` [Q,K] float32 m^2 ascending (inf = missing),
    ``count`` [Q] int32 neighbours found (<= K)."""

    index: object
    dist2: object
    count: object


@dataclass(frozen=True)
class KnnTuning:
    """Knobs of the hash-grid search that change its speed, not its neighbours (the search is
    exact for any values; only photons at equal float32 distance may be listed in another order).
    The defaults are the best measured (``benchmarks/density.py``, docs/benchmarks.md).

    margin: pilot radius factor, r0 = margin x the K-th radius estimated from the photon counts
        of the 27 cells around the point (1.3: ~1.7K candidates expected in the first ring, so
        ~99% of the points finish in one ring). > 0.
    cell_scale: grid cell width = cell_scale x the median K-th-neighbour radius estimated from a
        photon subsample (wider cells: fewer, mostly empty cells per ring box; narrower: fewer
        photons tested). > 0; unused when ``knn`` gets an explicit ``cell_width``.
    variant: ``None`` = ``default_variant(device, k)``; ``"thread"`` (one thread per query, any
        device) | ``"warp"`` (one CUDA warp per query; CUDA and k <= ``knn_warp.max_warp_k()``).
    """

    margin: float = 1.3
    cell_scale: float = 1.5
    variant: str | None = None

    def __post_init__(self):
        if not (math.isfinite(self.margin) and self.margin > 0):
            raise ValueError(f"KnnTuning.margin: expected a finite value > 0, got {self.margin}")
        if not (math.isfinite(self.cell_scale) and self.cell_scale > 0):
            raise ValueError(f"KnnTuning.cell_scale: expected a finite value > 0, got {self.cell_scale}")
        if self.variant not in (None, *VARIANTS):
            raise ValueError(f"KnnTuning.variant: expected None, 'thread' or 'warp', got {self.variant!r}")


DEFAULT_TUNING = KnnTuning()


def default_variant(device, k: int) -> str:
    """The search variant ``knn`` uses: ``warp`` on CUDA up to its K limit, ``thread`` on the CPU
    and beyond (docs/benchmarks.md has the measurements behind the choice)."""
    if wp.get_device(device).is_cuda and k <= knn_warp.max_warp_k():
        return "warp"
    return "thread"


def knn(query_position, query_normal, photon_position, photon_normal, k: int, *,
        max_radius: float = math.inf, plane_tolerance: float = math.inf,
        method: str = "auto", device: str = "auto", cell_width: float | None = None,
        tuning: KnnTuning | None = None) -> KnnResult:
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
        tuning: hash-grid speed knobs (``KnnTuning``; default ``KnnTuning()``).

    Returns a KnnResult of arrays of the same kind as ``query_position``. Fewer than ``k``
    neighbours is not an error: ``count`` says how many, the rest are -1 / inf.
    """
    if k < 1:
        raise ValueError(f"knn: k must be >= 1, got {k}")
    same_rows("knn", query_position=query_position, query_normal=query_normal)
    same_rows("knn", photon_position=photon_position, photon_normal=photon_normal)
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
                       cell_width=cell_width, tuning=tuning)
    return KnnResult(*(to_kind(a, kind) for a in out))


def knn_hashgrid(query_position: wp.array, query_normal: wp.array, photon_position: wp.array,
                 photon_normal: wp.array, k: int, *, max_radius: float = math.inf,
                 plane_tolerance: float = math.inf, cell_width: float | None = None,
                 tuning: KnnTuning | None = None) -> KnnResult:
    """Warp hash-grid kNN on wp.arrays (vec3) on their device; a KnnResult of wp.arrays.

    Host round trip: one small read-back (the photon bounding box and the 8th-neighbour
    distances of a 1024-photon subsample) to size the grid.
    Scratch: the cell grid (sorted copies of the photons, 2 x 4 bytes per cell); the thread
    variant also a [Q, cap] candidate buffer (float32 + int32), cap = the next power of two
    >= 2K; the warp variant keeps its candidates in shared memory.
    """
    tuning = tuning or DEFAULT_TUNING
    device = query_position.device
    variant = tuning.variant or default_variant(device, k)
    if variant == "warp" and not (wp.get_device(device).is_cuda and k <= knn_warp.max_warp_k()):
        raise ValueError(f"knn_hashgrid: tuning.variant='warp' needs a CUDA device and k <= "
                         f"{knn_warp.max_warp_k()}, got {device} and k={k}")
    Q = same_rows("knn_hashgrid", query_position=query_position, query_normal=query_normal)
    P = same_rows("knn_hashgrid", photon_position=photon_position, photon_normal=photon_normal)
    index = wp.empty((Q, k), dtype=wp.int32, device=device)
    dist2 = wp.empty((Q, k), dtype=wp.float32, device=device)
    count = wp.zeros(Q, dtype=wp.int32, device=device)
    if Q == 0:
        return KnnResult(index, dist2, count)
    if P == 0:
        index.fill_(-1)
        dist2.fill_(INF32)
        return KnnResult(index, dist2, count)
    if cell_width is None:
        cell_width, lo, hi = estimate_cell_width(photon_position, k)
        cell_width *= tuning.cell_scale
    else:
        lo, hi = photon_bbox(photon_position)
    cell_width = max(float(cell_width), cell_width_floor(lo, hi))
    # At most ~2 cells per photon: a query whose ring must grow far (few or clustered photons,
    # e.g. K = 500 among 5k photons in a room) visits every cell of its ring's box, empty or not.
    dims, cell_width = grid_layout(lo, hi, cell_width, min(max_grid_cells(device), max(2 * P, 4096)))
    cells = build_cell_grid(photon_position, photon_normal, lo, hi, cell_width, dims)
    search = knn_warp.knn_warp if variant == "warp" else knn_thread
    search(cells, query_position, query_normal, k, min(max_radius, 3.0e38), min(plane_tolerance, 3.0e38),
           lo, hi, tuning.margin, index, dist2, count)
    return KnnResult(index, dist2, count)


@wp.kernel
def gather_neighbours_kernel(index: wp.array2d(dtype=int), values: wp.array(dtype=wp.vec3),
                             out: wp.array2d(dtype=wp.vec3), beyond: wp.array(dtype=int)):
    q, j = wp.tid()
    i = index[q, j]
    if i >= 0 and i < values.shape[0]:
        out[q, j] = values[i]
    else:
        out[q, j] = wp.vec3()
        if i >= values.shape[0]:   # never read past the end: flagged, raised by the caller
            beyond[0] = 1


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
        beyond = wp.zeros(1, dtype=int, device=device)
        wp.launch(gather_neighbours_kernel, dim=idx.shape, inputs=[idx, vals], outputs=[out, beyond], device=device)
        if beyond.numpy()[0]:   # a 4-byte read-back
            raise ValueError(f"gather_neighbours: index: entries >= the {vals.shape[0]} rows of values "
                             "(an index from another photon set?)")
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
    Q = same_rows("knn_kdtree", query_position=qp, query_normal=qn)
    P = same_rows("knn_kdtree", photon_position=pp, photon_normal=pn)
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
