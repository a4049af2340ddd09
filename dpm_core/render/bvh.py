"""The triangle BVH: a binned-SAH binary tree built on the host (numpy) and a closest-hit
traversal in Warp, the same code on ``cpu`` and ``cuda``.

Why not ``wp.Mesh``: its ray query reaches a triangle through three dependent loads
(leaf -> primitive index -> vertex indices -> vertices) and recomputes the ray's shear, with
three divisions, for every triangle it tests. Here

* an inner node holds both children's boxes (4 x vec3, read together, Aila & Laine 2009), so a
  traversal step reads one node instead of two;
* a leaf is a range of triangles stored vertex by vertex in leaf order (no index lookup);
* the watertight ray-triangle test (Woop, Benthin & Wald 2013, the algorithm ``wp.Mesh`` uses)
  has its per-ray shear computed once per query.

Child encoding: ``child >= 0`` is an inner node; ``child < 0`` a leaf with
``-(child + 1) = first << LEAF_BITS | (count - 1)``. A tree of one leaf has a root whose two
children are that leaf.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

LEAF_BITS = 3                # up to 8 triangles per leaf
MAX_LEAF = 1 << LEAF_BITS
STACK_SIZE = 32              # traversal stack (zero-initialised per query: keep it short)
MAX_DEPTH = STACK_SIZE - 1   # deepest leaf; a traversal holds at most MAX_DEPTH pending nodes
N_BINS = 16


@dataclass
class BvhArrays:
    """Host BVH: ``nodes`` (n_inner, 4, 3) float32 = child 0 lower, upper, child 1 lower,
    upper; ``child`` (n_inner, 2) int32; ``tri`` (F, 3, 3) float32 vertices in leaf order;
    ``face`` (F,) int32 the input face of each leaf-order triangle; ``depth`` of the tree."""

    nodes: np.ndarray
    child: np.ndarray
    tri: np.ndarray
    face: np.ndarray
    depth: int


def _leaf_code(first: np.ndarray, count: np.ndarray) -> np.ndarray:
    return -((first.astype(np.int64) << LEAF_BITS | (count - 1)) + 1)


def build_bvh(vertices: np.ndarray, faces: np.ndarray, leaf_size: int = 4) -> BvhArrays:
    """Binned SAH (16 bins per axis, traversal cost 1, triangle cost 1), built level by level:
    every node of a level is split in one vectorised pass. A node becomes a leaf when it has at
    most ``leaf_size`` triangles and splitting does not lower the SAH cost; a node whose
    centroids coincide, or whose depth plus log2 of its triangle count reaches ``MAX_DEPTH``, is
    split at the median of its centroids along its widest axis (halving from there on keeps every
    leaf at depth <= ``MAX_DEPTH``, so the traversal stack cannot overflow)."""
    if not 1 <= leaf_size <= MAX_LEAF:
        raise ValueError(f"bvh leaf_size: must be in 1..{MAX_LEAF}, got {leaf_size}")
    V = np.asarray(vertices, np.float32)
    Fi = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(Fi) == 0:
        raise ValueError("bvh: no triangles")
    if len(Fi) >= 1 << (31 - LEAF_BITS):
        raise ValueError(f"bvh: {len(Fi)} triangles, at most {(1 << (31 - LEAF_BITS)) - 1}")
    tri = V[Fi]                                   # (F, 3, 3)
    lo_t, hi_t = tri.min(1), tri.max(1)
    cen = 0.5 * (lo_t + hi_t)
    n = len(tri)

    order = np.arange(n)
    # the nodes of a level are (first, count) ranges of `order`; slot = 2 * parent + side
    seg_first, seg_count = np.array([0]), np.array([n])
    seg_slot = np.array([-1])
    n_inner = 0
    codes: list[tuple[np.ndarray, np.ndarray]] = []      # (slots, codes) of every node
    slot_boxes: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (slots, lower, upper)
    depth = 0
    while len(seg_first):
        m = len(seg_first)
        seg_id = np.repeat(np.arange(m), seg_count)
        pos = _ranges(seg_first, seg_count)
        prim = order[pos]
        starts = np.concatenate([[0], np.cumsum(seg_count)[:-1]])
        lo = np.minimum.reduceat(lo_t[prim], starts)
        hi = np.maximum.reduceat(hi_t[prim], starts)
        slot_boxes.append((seg_slot, lo, hi))
        c = cen[prim]
        clo = np.minimum.reduceat(c, starts)
        chi = np.maximum.reduceat(c, starts)
        ext = chi - clo
        # binned SAH: bin of each centroid on each axis
        scale = np.where(ext > 0, N_BINS / np.where(ext > 0, ext, 1), 0)
        b = np.minimum(((c - clo[seg_id]) * scale[seg_id]).astype(np.int64), N_BINS - 1)  # (P, 3)
        flat = _sah_costs(seg_id, seg_count, b, lo_t[prim], hi_t[prim]).reshape(m, -1)
        best = flat.argmin(1)
        best_cost = flat[np.arange(m), best]
        best_ax, best_bin = best // (N_BINS - 1), best % (N_BINS - 1)
        area = _area(lo, hi)
        with np.errstate(invalid="ignore", divide="ignore"):
            split_cost = 1.0 + best_cost / np.where(area > 0, area, 1)
        leaf = (seg_count <= leaf_size) & ~(split_cost < seg_count)
        deep = depth + np.ceil(np.log2(seg_count)) >= MAX_DEPTH
        median = ~leaf & (~np.isfinite(best_cost) | deep)
        # sides: 0 left, 1 right
        side = (b[np.arange(len(prim)), best_ax[seg_id]] > best_bin[seg_id]).astype(np.int64)
        if median.any():
            side = np.where(median[seg_id], _median_sides(seg_id, seg_count, starts, c, ext), side)
        side[leaf[seg_id]] = 0
        # stable partition of each splitting node's range: left then right
        perm = np.lexsort((side, seg_id))
        order[pos] = prim[perm]
        n_right = np.bincount(seg_id, weights=side, minlength=m).astype(np.int64)
        n_left = seg_count - n_right
        # node codes: leaves now; inner nodes get the next indices
        split = ~leaf
        code = np.empty(m, np.int64)
        code[leaf] = _leaf_code(seg_first[leaf], seg_count[leaf])
        code[split] = n_inner + np.arange(split.sum())
        codes.append((seg_slot, code))
        ids = code[split]
        n_inner += len(ids)
        seg_first = np.stack([seg_first[split], seg_first[split] + n_left[split]], 1).ravel()
        seg_count = np.stack([n_left[split], n_right[split]], 1).ravel()
        seg_slot = np.stack([2 * ids, 2 * ids + 1], 1).ravel()
        depth += 1
    if n_inner == 0:   # a single leaf: the root's two children are that leaf
        _, lo, hi = slot_boxes[0]
        nodes = np.stack([lo[0], hi[0], lo[0], hi[0]])[None].astype(np.float32)
        childs = np.full((1, 2), _leaf_code(np.array([0]), np.array([n]))[0], np.int32)
        return BvhArrays(nodes, childs, tri[order], order.astype(np.int32), 1)
    assert depth - 1 <= MAX_DEPTH, depth
    nodes, childs = _inner_nodes(n_inner, slot_boxes, codes)
    return BvhArrays(nodes, childs, tri[order], order.astype(np.int32), depth - 1)


def _median_sides(seg_id: np.ndarray, seg_count: np.ndarray, starts: np.ndarray, c: np.ndarray,
                  ext: np.ndarray) -> np.ndarray:
    """Side (0 left, 1 right) of each primitive in a median split of its node along the node's
    widest centroid axis; coincident centroids: the range is split in half (stable order)."""
    wide = ext.argmax(1)
    rank = np.empty(len(c), np.int64)
    keyv = c[np.arange(len(c)), wide[seg_id]]
    o2 = np.lexsort((keyv, seg_id))
    rank[o2] = np.arange(len(c)) - starts[seg_id[o2]]
    return (rank >= seg_count[seg_id] // 2).astype(np.int64)


def _sah_costs(seg_id: np.ndarray, seg_count: np.ndarray, b: np.ndarray, lo_p: np.ndarray,
               hi_p: np.ndarray) -> np.ndarray:
    """SAH cost (without the constant traversal term) of splitting each of the level's ``m``
    nodes after bin ``i`` on each axis: (m, 3, N_BINS - 1), inf where a side would be empty.
    ``b`` (P, 3): each primitive's bin per axis, ``lo_p``/``hi_p`` (P, 3) its box."""
    m = len(seg_count)
    cost = np.full((m, 3, N_BINS - 1), np.inf)
    for ax in range(3):
        key = seg_id * N_BINS + b[:, ax]
        cnt = np.bincount(key, minlength=m * N_BINS).reshape(m, N_BINS)
        blo = np.full((m * N_BINS, 3), np.inf, np.float32)
        bhi = np.full((m * N_BINS, 3), -np.inf, np.float32)
        np.minimum.at(blo, key, lo_p)
        np.maximum.at(bhi, key, hi_p)
        blo, bhi = blo.reshape(m, N_BINS, 3), bhi.reshape(m, N_BINS, 3)
        # left = bins 0..i, right = bins i+1..
        llo, lhi = np.minimum.accumulate(blo, 1), np.maximum.accumulate(bhi, 1)
        rlo = np.minimum.accumulate(blo[:, ::-1], 1)[:, ::-1]
        rhi = np.maximum.accumulate(bhi[:, ::-1], 1)[:, ::-1]
        nl = np.cumsum(cnt, 1)
        nr = seg_count[:, None] - nl
        al = _area(llo[:, :-1], lhi[:, :-1])
        ar = _area(rlo[:, 1:], rhi[:, 1:])
        cst = al * nl[:, :-1] + ar * nr[:, :-1]
        cst[(nl[:, :-1] == 0) | (nr[:, :-1] == 0)] = np.inf
        cost[:, ax] = cst
    return cost


def _inner_nodes(n_inner: int, slot_boxes: list, codes: list) -> tuple[np.ndarray, np.ndarray]:
    """The inner-node arrays (``nodes`` float32 (n_inner, 4, 3), ``child`` int32 (n_inner, 2))
    from every level's (slots, lower, upper) boxes and (slots, codes); slot = 2 * parent + side."""
    nodes = np.empty((n_inner, 4, 3), np.float32)
    childs = np.empty((n_inner, 2), np.int64)
    for (slots, lo, hi), (_, code) in zip(slot_boxes[1:], codes[1:]):
        parent, s = slots // 2, slots % 2
        nodes[parent, 2 * s] = lo
        nodes[parent, 2 * s + 1] = hi
        childs[parent, s] = code
    return nodes, childs.astype(np.int32)


def _ranges(first: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Concatenation of arange(f, f + c) for each (f, c), vectorised."""
    total = int(count.sum())
    starts = np.concatenate([[0], np.cumsum(count)[:-1]])
    return np.arange(total) - np.repeat(starts - first, count)


def _area(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    e = np.maximum(hi - lo, 0.0)
    return e[..., 0] * e[..., 1] + e[..., 1] * e[..., 2] + e[..., 2] * e[..., 0]


# ------------------------------------------------------------------ device
@wp.struct
class Bvh:
    nodes: wp.array(dtype=wp.vec3)    # 4 per inner node
    child: wp.array(dtype=wp.vec2i)
    tri: wp.array(dtype=wp.vec3)      # 3 per triangle, leaf order
    face: wp.array(dtype=wp.int32)    # leaf-order triangle -> input face


@wp.struct
class BvhHit:
    """``face`` < 0: no triangle closer than the query's ``t_max``. Barycentrics: the hit point
    is ``u a + v b + (1 - u - v) c`` of the face's vertices (a, b, c) (``wp.Mesh``'s convention)."""

    t: float
    u: float
    v: float
    face: int
    ng: wp.vec3   # unit geometric normal, (b - a) x (c - a)


def upload_bvh(b: BvhArrays, device) -> Bvh:
    d = Bvh()
    d.nodes = wp.array(b.nodes.reshape(-1, 3), dtype=wp.vec3, device=device)
    d.child = wp.array(b.child, dtype=wp.vec2i, device=device)
    d.tri = wp.array(b.tri.reshape(-1, 3), dtype=wp.vec3, device=device)
    d.face = wp.array(b.face, dtype=wp.int32, device=device)
    return d


def empty_bvh(device) -> Bvh:
    """Placeholder arrays for a scene without triangles (never traversed: ``has_mesh == 0``)."""
    d = Bvh()
    d.nodes = wp.zeros(4, dtype=wp.vec3, device=device)
    d.child = wp.zeros(1, dtype=wp.vec2i, device=device)
    d.tri = wp.zeros(3, dtype=wp.vec3, device=device)
    d.face = wp.zeros(1, dtype=wp.int32, device=device)
    return d


stack_t = wp.types.vector(length=STACK_SIZE, dtype=wp.int32)


@wp.func
def _box_entry(lo: wp.vec3, hi: wp.vec3, o: wp.vec3, inv: wp.vec3, t_max: float):
    """Entry distance of the ray into the box, or t_max where it misses it before t_max. The
    exit distance is enlarged by 1 + 2 gamma_3 (Ize 2013), so that float rounding never culls a
    box the ray grazes: a ray through a vertex or edge of a closed mesh finds a triangle."""
    a = wp.cw_mul(lo - o, inv)
    b = wp.cw_mul(hi - o, inv)
    t0 = wp.max(wp.max(wp.min(a[0], b[0]), wp.min(a[1], b[1])), wp.max(wp.min(a[2], b[2]), 0.0))
    t1 = wp.min(wp.min(wp.max(a[0], b[0]), wp.max(a[1], b[1])), wp.min(wp.max(a[2], b[2]), t_max))
    if t0 <= t1 * 1.0000006:
        return t0
    return t_max


@wp.func
def _tri_dist(a: wp.vec3, b: wp.vec3, c: wp.vec3, o: wp.vec3, kx: int, ky: int, kz: int,
              sx: float, sy: float, sz: float):
    """Watertight ray-triangle test (Woop et al. 2013) with the ray's shear precomputed:
    returns (t, U, V, det); t < 0 on a miss. The edge functions are float64 (float32 products
    are exact there, so a shared edge gets the same value, sign flipped, from both of its
    triangles whatever the compiler fuses into FMAs)."""
    A = a - o
    B = b - o
    C = c - o
    ax = A[kx] - sx * A[kz]
    ay = A[ky] - sy * A[kz]
    bx = B[kx] - sx * B[kz]
    by = B[ky] - sy * B[kz]
    cx = C[kx] - sx * C[kz]
    cy = C[ky] - sy * C[kz]
    U = float(wp.float64(cx) * wp.float64(by) - wp.float64(cy) * wp.float64(bx))
    V = float(wp.float64(ax) * wp.float64(cy) - wp.float64(ay) * wp.float64(cx))
    W = float(wp.float64(bx) * wp.float64(ay) - wp.float64(by) * wp.float64(ax))
    if (U < 0.0 or V < 0.0 or W < 0.0) and (U > 0.0 or V > 0.0 or W > 0.0):
        return -1.0, 0.0, 0.0, 0.0
    det = U + V + W
    if det == 0.0:
        return -1.0, 0.0, 0.0, 0.0
    T = U * (sz * A[kz]) + V * (sz * B[kz]) + W * (sz * C[kz])
    return T / det, U, V, det


@wp.func
def ray_setup(d: wp.vec3):
    """Per-ray constants of a query: 1/d (zero components replaced by 1e-20, as in ``wp.Mesh``)
    for the slab test, and the axis permutation and shear of the watertight triangle test."""
    dd = d
    for i in range(3):
        if dd[i] == 0.0:
            dd[i] = 1.0e-20
    inv = wp.vec3(1.0 / dd[0], 1.0 / dd[1], 1.0 / dd[2])
    ad = wp.vec3(wp.abs(d[0]), wp.abs(d[1]), wp.abs(d[2]))
    kz = int(0)
    if ad[1] > ad[kz]:
        kz = 1
    if ad[2] > ad[kz]:
        kz = 2
    kx = (kz + 1) % 3
    ky = (kx + 1) % 3
    if d[kz] < 0.0:
        tmp = kx
        kx = ky
        ky = tmp
    return inv, kx, ky, kz, d[kx] / d[kz], d[ky] / d[kz], 1.0 / d[kz]


@wp.func
def leaf_closest(tri: wp.array(dtype=wp.vec3), code: int, o: wp.vec3, kx: int, ky: int, kz: int,
                 sx: float, sy: float, sz: float, best_t: float, best: int, bu: float, bv: float):
    """Test the triangles of leaf ``code`` against the ray; returns the updated nearest hit
    (t, leaf-order triangle, barycentrics u, v)."""
    x = -(code + 1)
    first = x >> LEAF_BITS
    for k in range(first, first + (x & (MAX_LEAF - 1)) + 1):
        t, U, V, det = _tri_dist(tri[3 * k], tri[3 * k + 1], tri[3 * k + 2], o, kx, ky, kz, sx, sy, sz)
        if t > 0.0 and t < best_t:
            best_t = t
            best = k
            bu = U / det
            bv = V / det
    return best_t, best, bu, bv


@wp.func
def bvh_closest(bvh: Bvh, o: wp.vec3, d: wp.vec3, t_max: float):
    """Nearest triangle hit with 0 < t < t_max (a :class:`BvhHit`)."""
    inv, kx, ky, kz, sx, sy, sz = ray_setup(d)
    best_t = t_max
    best = int(-1)
    bu = float(0.0)
    bv = float(0.0)
    stack = stack_t()
    sp = int(0)
    node = int(0)
    while node >= 0:
        ta = _box_entry(bvh.nodes[4 * node], bvh.nodes[4 * node + 1], o, inv, best_t)
        tb = _box_entry(bvh.nodes[4 * node + 2], bvh.nodes[4 * node + 3], o, inv, best_t)
        ch = bvh.child[node]
        # leaf children are tested at once (their triangles lie in one contiguous range)
        for side in range(2):
            code = ch[side]
            te = ta
            if side == 1:
                te = tb
            if code < 0 and te < best_t:
                best_t, best, bu, bv = leaf_closest(bvh.tri, code, o, kx, ky, kz, sx, sy, sz, best_t, best, bu, bv)
        go_a = ch[0] >= 0 and ta < best_t
        go_b = ch[1] >= 0 and tb < best_t
        if go_a and go_b:
            near = ch[0]
            far = ch[1]
            if tb < ta:
                near = ch[1]
                far = ch[0]
            stack[sp] = far
            sp += 1
            node = near
        elif go_a:
            node = ch[0]
        elif go_b:
            node = ch[1]
        elif sp > 0:
            sp -= 1
            node = stack[sp]
        else:
            node = -1
    h = BvhHit()
    h.t = best_t
    h.u = bu
    h.v = bv
    h.face = int(-1)
    if best >= 0:
        h.face = bvh.face[best]
        a = bvh.tri[3 * best]
        h.ng = wp.normalize(wp.cross(bvh.tri[3 * best + 1] - a, bvh.tri[3 * best + 2] - a))
    return h
