"""Experiment for ``benchmarks/bvh.py --wide``: a 4-wide BVH collapsed from the binary tree of
``dpm_core.render.bvh`` (each node takes the children of its largest-area inner children until
it has four), traversed with the same box and triangle tests. Nearest inner child next, the other
hit inner children pushed; leaf children tested at once. Not used by the tracer: on one CPU
thread it was as fast as the binary tree (0.85-1.04x); whether the shallower tree pays on a GPU
is what the benchmark row is for."""

from __future__ import annotations

import numpy as np
import warp as wp

from dpm_core.render.bvh import BvhArrays, _box_entry, leaf_closest, ray_setup

wp.set_module_options({"enable_backward": False})

EMPTY = -(1 << 30)


def collapse(b: BvhArrays):
    """(boxes (N, 8, 3), child codes (N, 4)) of the 4-wide tree; EMPTY marks unused slots."""
    def area(lo, hi):
        e = np.maximum(hi - lo, 0)
        return e[0] * e[1] + e[1] * e[2] + e[2] * e[0]

    queue, index, out_nodes = [0], {0: 0}, []
    i = 0
    while i < len(queue):
        n = queue[i]
        i += 1
        cand = [(b.child[n, s], b.nodes[n, 2 * s], b.nodes[n, 2 * s + 1]) for s in range(2)]
        while len(cand) < 4:
            inner = [k for k, c in enumerate(cand) if c[0] >= 0]
            if not inner:
                break
            k = max(inner, key=lambda k: area(cand[k][1], cand[k][2]))
            c = cand.pop(k)[0]
            cand += [(b.child[c, s], b.nodes[c, 2 * s], b.nodes[c, 2 * s + 1]) for s in range(2)]
        out_nodes.append(cand)
        for c in cand:
            if c[0] >= 0:
                index[c[0]] = len(queue)
                queue.append(c[0])
    box = np.zeros((len(out_nodes), 8, 3), np.float32)
    code = np.full((len(out_nodes), 4), EMPTY, np.int64)
    for j, cand in enumerate(out_nodes):
        for s, (c, lo, hi) in enumerate(cand):
            box[j, 2 * s], box[j, 2 * s + 1] = lo, hi
            code[j, s] = index[c] if c >= 0 else c
    return box, code.astype(np.int32)


@wp.struct
class Bvh4:
    nodes: wp.array(dtype=wp.vec3)   # 8 per node
    child: wp.array(dtype=wp.vec4i)
    tri: wp.array(dtype=wp.vec3)
    face: wp.array(dtype=wp.int32)


def upload_wide(b: BvhArrays, device) -> "Bvh4":
    box, code = collapse(b)
    d = Bvh4()
    d.nodes = wp.array(box.reshape(-1, 3), dtype=wp.vec3, device=device)
    d.child = wp.array(code, dtype=wp.vec4i, device=device)
    d.tri = wp.array(b.tri.reshape(-1, 3), dtype=wp.vec3, device=device)
    d.face = wp.array(b.face, dtype=wp.int32, device=device)
    return d


stack_t = wp.types.vector(length=96, dtype=wp.int32)  # up to 3 pushes per level


@wp.func
def bvh4_closest_face(bvh: Bvh4, o: wp.vec3, d: wp.vec3, t_max: float):
    inv, kx, ky, kz, sx, sy, sz = ray_setup(d)
    best_t = t_max
    best = int(-1)
    bu = float(0.0)
    bv = float(0.0)
    stack = stack_t()
    sp = int(0)
    node = int(0)
    while node >= 0:
        ch = bvh.child[node]
        near = int(-1)
        near_t = best_t
        for j in range(4):
            code = ch[j]
            if code != EMPTY:
                te = _box_entry(bvh.nodes[8 * node + 2 * j], bvh.nodes[8 * node + 2 * j + 1], o, inv, best_t)
                if te < best_t:
                    if code < 0:
                        best_t, best, bu, bv = leaf_closest(bvh.tri, code, o, kx, ky, kz, sx, sy, sz,
                                                            best_t, best, bu, bv)
                    else:
                        if te < near_t:
                            if near >= 0:
                                stack[sp] = near
                                sp += 1
                            near = code
                            near_t = te
                        else:
                            stack[sp] = code
                            sp += 1
        if near >= 0:
            node = near
        elif sp > 0:
            sp -= 1
            node = stack[sp]
        else:
            node = -1
    f = int(-1)
    if best >= 0:
        f = bvh.face[best]
    return f


@wp.kernel
def query_wide(bvh: Bvh4, o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3),
               face: wp.array(dtype=wp.int32)):
    i = wp.tid()
    face[i] = bvh4_closest_face(bvh, o[i], d[i], 1.0e30)
