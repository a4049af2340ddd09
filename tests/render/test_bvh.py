"""The triangle BVH (dpm_core.render.bvh): tree invariants of the host builder, closest hits
against brute force (float64 numpy), and watertightness of closed meshes."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from dpm_core.render.bvh import LEAF_BITS, MAX_DEPTH, MAX_LEAF, Bvh, build_bvh, bvh_closest, upload_bvh
from dpm_core.render.geometry import tessellate_box, tessellate_sphere


@wp.kernel
def _query(bvh: Bvh, o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3), t_max: float,
           t: wp.array(dtype=float), face: wp.array(dtype=wp.int32), uv: wp.array(dtype=wp.vec2)):
    i = wp.tid()
    h = bvh_closest(bvh, o[i], d[i], t_max)
    t[i] = h.t
    face[i] = h.face
    uv[i] = wp.vec2(h.u, h.v)


def query(b, o, d, t_max=1.0e30):
    n = len(o)
    t, f, uv = (wp.empty(n, dtype=float), wp.empty(n, dtype=wp.int32), wp.empty(n, dtype=wp.vec2))
    wp.launch(_query, n, inputs=[upload_bvh(b, "cpu"), wp.array(o, dtype=wp.vec3), wp.array(d, dtype=wp.vec3),
                                 float(t_max), t, f, uv], device="cpu")
    return t.numpy(), f.numpy(), uv.numpy()


def brute(V, F, o, d):
    """Nearest t > 0 per ray over all triangles (Moller-Trumbore, float64), and its face."""
    V = V.astype(np.float64)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    e1, e2 = b - a, c - a
    o, d = o.astype(np.float64)[:, None], d.astype(np.float64)[:, None]
    p = np.cross(d, e2)
    det = np.sum(e1 * p, -1)
    s = o - a
    u = np.sum(s * p, -1) / det
    q = np.cross(s, e1)
    v = np.sum(d * q, -1) / det
    t = np.sum(e2 * q, -1) / det
    ok = (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    t = np.where(ok, t, np.inf)
    return t.min(1), np.where(np.isfinite(t.min(1)), t.argmin(1), -1)


def rays(n, rng, box=1.5):
    o = rng.uniform(-box, box, (n, 3)).astype(np.float32)
    d = rng.normal(size=(n, 3))
    return o, (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def check_tree(b, n_faces, leaf_size):
    """Every face once; every leaf within the leaf size; every child box holds its subtree."""
    assert sorted(b.face.tolist()) == list(range(n_faces))
    assert b.depth <= MAX_DEPTH
    lo_t, hi_t = b.tri.min(1), b.tri.max(1)

    def extent(code):
        if code < 0:
            x = -(int(code) + 1)
            first, count = x >> LEAF_BITS, (x & (MAX_LEAF - 1)) + 1
            assert count <= leaf_size
            return lo_t[first:first + count].min(0), hi_t[first:first + count].max(0)
        los, his = zip(*(extent(c) for c in b.child[code]))
        for s in range(2):
            assert np.all(b.nodes[code, 2 * s] <= los[s]) and np.all(b.nodes[code, 2 * s + 1] >= his[s])
        return np.minimum(*los), np.maximum(*his)

    extent(0)


@pytest.mark.parametrize("leaf_size", [1, 4, 8])
def test_tree_invariants_and_closest_hit_against_brute_force(leaf_size):
    rng = np.random.default_rng(leaf_size)
    V, F, _ = tessellate_sphere(1.0, 12, 24)
    V = V.astype(np.float32)
    # a second, overlapping shape: boxes of the two overlap, nearest-first order matters
    Vb, Fb, _ = tessellate_box(np.array([0.6, 0.3, 0.9]))
    V = np.concatenate([V, Vb.astype(np.float32) + np.float32(0.4)])
    F = np.concatenate([F, Fb + len(V) - len(Vb)])
    b = build_bvh(V, F, leaf_size)
    check_tree(b, len(F), leaf_size)
    o, d = rays(3000, rng)
    t, face, uv = query(b, o, d)
    t_ref, face_ref = brute(V, F, o, d)
    hit = face >= 0
    assert np.array_equal(hit, np.isfinite(t_ref))
    np.testing.assert_allclose(t[hit], t_ref[hit], rtol=1e-5, atol=1e-6)
    # the face may differ only where two triangles are hit at the same distance (an edge)
    assert np.mean(face[hit] == face_ref[hit]) > 0.995
    # barycentrics reproduce the hit point: p = u a + v b + (1 - u - v) c
    Vf = V[F[face[hit]]].astype(np.float64)
    u, v = uv[hit, 0:1], uv[hit, 1:2]
    p = u * Vf[:, 0] + v * Vf[:, 1] + (1 - u - v) * Vf[:, 2]
    np.testing.assert_allclose(p, o[hit] + t[hit, None] * d[hit], atol=2e-5)


def test_t_max_bounds_the_search():
    V, F, _ = tessellate_sphere(1.0, 8, 16)
    b = build_bvh(V.astype(np.float32), F)
    o = np.zeros((2, 3), np.float32)
    d = np.array([[1, 0, 0], [0, 0, 1]], np.float32)
    t, face, _ = query(b, o, d, t_max=0.5)        # the sphere is ~1 away: nothing closer than 0.5
    assert np.all(face < 0) and np.all(t == 0.5)
    t, face, _ = query(b, o, d, t_max=2.0)
    assert np.all(face >= 0) and np.all(np.abs(t - 1.0) < 0.02)


def test_closed_mesh_is_watertight_through_vertices_and_edges():
    """Rays from inside a closed sphere aimed exactly at its vertices and edge midpoints (where
    float rounding in the box or the triangle test loses hits) all hit it."""
    rng = np.random.default_rng(3)
    V, F, _ = tessellate_sphere(1.0, 30, 60)
    V = V.astype(np.float32)
    b = build_bvh(V, F, 4)
    n = 40000
    o = rng.uniform(-0.5, 0.5, (n, 3)).astype(np.float32)
    tgt = np.concatenate([V[rng.integers(0, len(V), n // 2)],
                          0.5 * (V[F[:, 0]] + V[F[:, 1]])[rng.integers(0, len(F), n - n // 2)]])
    d = tgt - o
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    _, face, _ = query(b, o, d)
    assert np.all(face >= 0), f"{np.sum(face < 0)} of {n} rays escaped a closed mesh"


def test_coincident_centroids_single_triangle_and_bad_input():
    # 40 copies of one triangle: no SAH split exists; the median split keeps the tree valid
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    F = np.tile(np.arange(3), (40, 1))
    b = build_bvh(V, F, 2)
    check_tree(b, 40, 2)
    t, face, _ = query(b, np.array([[0.2, 0.2, 1.0]], np.float32), np.array([[0, 0, -1]], np.float32))
    assert face[0] >= 0 and abs(t[0] - 1.0) < 1e-6
    one = build_bvh(V, np.arange(3)[None], 4)   # a single leaf: root with that leaf twice
    t, face, _ = query(one, np.array([[0.2, 0.2, -2.0]], np.float32), np.array([[0, 0, 1]], np.float32))
    assert face[0] == 0 and abs(t[0] - 2.0) < 1e-6
    with pytest.raises(ValueError, match="leaf_size"):
        build_bvh(V, F, MAX_LEAF + 1)
    with pytest.raises(ValueError, match="no triangles"):
        build_bvh(V, np.zeros((0, 3), np.int64))


def test_depth_stays_within_the_stack_on_a_degenerate_distribution():
    """Triangles at x = 1.6^k: binned SAH splits one triangle off per level (depth ~ 120
    without the guard); the median split takes over so that no leaf is deeper than MAX_DEPTH."""
    x = (1.6 ** np.arange(120)).astype(np.float32)
    z = np.zeros_like(x)
    V = np.stack([np.stack([x, z, z], 1), np.stack([x, z + 1, z], 1), np.stack([x, z, z + 1], 1)], 1).reshape(-1, 3)
    F = np.arange(len(V)).reshape(-1, 3)
    b = build_bvh(V, F, 1)
    assert MAX_DEPTH - 8 <= b.depth <= MAX_DEPTH   # the guard was needed, and it held
    check_tree(b, len(F), 1)
    t, face, _ = query(b, np.array([[-1.0, 0.2, 0.2]], np.float32), np.array([[1.0, 0.0, 0.0]], np.float32))
    assert face[0] == 0 and abs(t[0] - 2.0) < 1e-6
