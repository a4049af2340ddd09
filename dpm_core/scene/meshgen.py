"""Deterministic triangle-mesh generators for the evaluation scenes (host numpy, float64).

Every generator returns ``(vertices [V, 3] float64, faces [F, 3] int64)`` in metres, object
space, y up, wound counter-clockwise seen from the side the surface's normal points to (the
renderer's ``ng``). The same arguments give the same arrays bit for bit (no random state other
than an explicit seed), so :func:`write_ply` of them gives the same bytes.

* :func:`lathe` -- a profile curve in the (r, y) half plane revolved about the y axis (egg,
  wine glass, rings). A profile is a list of polylines; where two meet the vertex is duplicated,
  so the renderer's smooth vertex normals keep the crease sharp.
* :func:`height_field_volume` -- a closed box whose top is ``y = h(x, z)`` (a water volume).
* :func:`tube` -- a circular tube swept along a closed curve (a knot), rotation-minimising frames.
* :func:`quads_mesh` -- axis-aligned rectangles (pool tiles).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Sequence

import numpy as np


def lathe(polylines: Sequence[np.ndarray], segments: int, closed_loop: bool = False
          ) -> tuple[np.ndarray, np.ndarray]:
    """Revolve a profile about the y axis with ``segments`` steps of angle.

    ``polylines``: arrays [P_i, 2] of (r >= 0, y), consecutive ones sharing their end point; the
    normal points to the right of the direction of travel in the (r, y) plane (r to the right, y
    up): travelling up the outside of a body gives an outward normal. A point with r = 0 is a
    pole (one vertex). ``closed_loop``: the last point of the last polyline joins the first one
    (a ring's cross-section, no poles).
    """
    if segments < 3:
        raise ValueError(f"segments: must be >= 3, got {segments}")
    phi = 2 * np.pi * np.arange(segments) / segments
    c, s = np.cos(phi), np.sin(phi)
    verts: list[np.ndarray] = []
    faces: list[np.ndarray] = []
    n = 0

    def ring(r: float, y: float) -> np.ndarray:
        nonlocal n
        if r == 0.0:
            verts.append(np.array([[0.0, y, 0.0]]))
            idx = np.full(segments, n)
            n += 1
        else:
            # angle phi about +y from +x towards -z: counter-clockwise seen from above
            verts.append(np.stack([r * c, np.full(segments, y), -r * s], 1))
            idx = n + np.arange(segments)
            n += segments
        return idx

    first_ring = None
    for pl in polylines:
        pl = np.asarray(pl, np.float64)
        if pl.ndim != 2 or pl.shape[1] != 2 or len(pl) < 2 or np.any(pl[:, 0] < 0):
            raise ValueError("polylines: each must be [P >= 2, 2] of (r >= 0, y)")
        prev = ring(*pl[0])
        if first_ring is None:
            first_ring = prev
        for p in pl[1:]:
            cur = ring(*p)
            faces.append(_band(prev, cur))
            prev = cur
    if closed_loop:
        faces.append(_band(prev, first_ring))
    v = np.concatenate(verts)
    f = np.concatenate(faces)
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])  # pole fans
    return v, f[keep]


def _band(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Two triangles per segment between ring ``a`` and the next profile ring ``b`` (index
    arrays of equal length, a pole repeated), wound so the normal is right of a -> b."""
    a1, b1 = np.roll(a, -1), np.roll(b, -1)
    return np.concatenate([np.stack([a, a1, b1], 1), np.stack([a, b1, b], 1)])


def height_field_volume(nx: int, nz: int, x_range: tuple[float, float], z_range: tuple[float, float],
                        bottom: float, height: Callable[[np.ndarray, np.ndarray], np.ndarray]
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Closed volume ``x_range x [bottom, h(x, z)] x z_range``: a grid of ``nx x nz`` cells on
    top (``height`` vectorised over the grid, must stay above ``bottom``), flat sides and bottom
    with their own vertices (sharp edges). Outward normals."""
    x = np.linspace(*x_range, nx + 1)
    z = np.linspace(*z_range, nz + 1)
    X, Z = np.meshgrid(x, z, indexing="ij")       # [nx+1, nz+1]
    H = np.asarray(height(X, Z), np.float64)
    if not np.all(H > bottom):
        raise ValueError("height: must stay above bottom")
    verts = [np.stack([X, H, Z], -1).reshape(-1, 3)]
    idx = np.arange((nx + 1) * (nz + 1)).reshape(nx + 1, nz + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    # +x then +z seen from above (+y) is clockwise, so (a, d, c) is counter-clockwise from above
    faces = [np.stack([a, d, c], -1).reshape(-1, 3), np.stack([a, c, b], -1).reshape(-1, 3)]
    n = len(verts[0])
    x0, x1 = x_range
    z0, z1 = z_range
    corners = np.array([[x0, bottom, z0], [x1, bottom, z0], [x1, bottom, z1], [x0, bottom, z1]])
    verts.append(corners)
    c = n + np.arange(4)
    faces.append(np.array([[c[0], c[1], c[2]], [c[0], c[2], c[3]]]))  # bottom, facing -y
    # sides: the top edge's grid vertices and the two bottom corners below its ends, as a fan
    # (no T-junction with the bottom: the mesh stays closed edge by edge)
    sides = [(idx[:, 0], c[0], c[1], (0, 0, -1)), (idx[-1, :], c[1], c[2], (1, 0, 0)),
             (idx[::-1, -1], c[2], c[3], (0, 0, 1)), (idx[0, ::-1], c[3], c[0], (-1, 0, 0))]
    V = np.concatenate(verts)
    for top, b0, b1, out in sides:
        h = len(top) // 2
        tri = np.concatenate([np.stack([top[:h], top[1:h + 1], np.full(h, b0)], 1),
                              np.stack([top[h:-1], top[h + 1:], np.full(len(top) - 1 - h, b1)], 1),
                              np.array([[top[h], b1, b0]])])
        nrm = np.cross(V[tri[:, 1]] - V[tri[:, 0]], V[tri[:, 2]] - V[tri[:, 0]])
        flip = nrm @ np.asarray(out, np.float64) < 0
        tri[flip] = tri[flip][:, [0, 2, 1]]   # wind each face outward
        faces.append(tri)
    return V, np.concatenate(faces)


def tube(curve: np.ndarray, radius: float, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """Circular tube of ``radius`` around the closed curve ``curve`` [N, 3] (the last point
    joins the first; do not repeat it), ``segments`` vertices around. Frames are parallel
    transported (rotation minimising) and the closing twist spread evenly over the loop, so
    the mesh closes without a seam. Outward normals; the caller keeps ``radius`` below the
    curve's radius of curvature and half its distance to itself."""
    p = np.asarray(curve, np.float64)
    N = len(p)
    t = np.roll(p, -1, 0) - np.roll(p, 1, 0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    a = np.cross(t[0], [0.0, 0.0, 1.0] if abs(t[0, 2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    frames = np.empty((N + 1, 3))
    frames[0] = a
    for i in range(1, N + 1):  # double reflection method (Wang et al. 2008)
        ti, tp = t[i % N], t[i - 1]
        v1 = p[i % N] - p[i - 1] if i < N else p[0] - p[N - 1]
        c1 = v1 @ v1
        r = frames[i - 1] - 2 / c1 * (v1 @ frames[i - 1]) * v1
        tl = tp - 2 / c1 * (v1 @ tp) * v1
        v2 = ti - tl
        c2 = v2 @ v2
        frames[i] = r - 2 / c2 * (v2 @ r) * v2 if c2 > 0 else r
    # twist between the transported frame at the end and the start frame, about t[0]
    b0 = np.cross(t[0], frames[0])
    twist = np.arctan2(frames[N] @ b0, frames[N] @ frames[0])
    ang = -twist * np.arange(N) / N
    u = frames[:N]
    w = np.cross(t, u)
    u, w = np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * w, -np.sin(ang)[:, None] * u + np.cos(ang)[:, None] * w
    th = 2 * np.pi * np.arange(segments) / segments
    # around the tube: u -> w is counter-clockwise seen looking back along t (w = t x u)
    V = p[:, None, :] + radius * (np.cos(th)[None, :, None] * u[:, None, :] + np.sin(th)[None, :, None] * w[:, None, :])
    idx = np.arange(N * segments).reshape(N, segments)
    i0, i1 = idx, np.roll(idx, -1, 0)                 # along the curve
    j1 = np.roll(i0, -1, 1)                            # around
    k1 = np.roll(i1, -1, 1)
    F = np.concatenate([np.stack([i0, j1, k1], -1).reshape(-1, 3), np.stack([i0, k1, i1], -1).reshape(-1, 3)])
    return V.reshape(-1, 3), F


def quads_mesh(rects: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Parallelograms ``corner + u*edge_u + v*edge_v`` as two triangles each, normal
    ``cross(edge_u, edge_v)`` (as the scene's ``quad``). ``rects``: (corner, edge_u, edge_v)."""
    if not rects:
        raise ValueError("rects: need at least one")
    o, eu, ev = (np.asarray([r[i] for r in rects], np.float64) for i in range(3))
    v = np.stack([o, o + eu, o + eu + ev, o + ev], 1).reshape(-1, 3)
    b = 4 * np.arange(len(rects))[:, None]
    f = np.concatenate([b + [0, 1, 2], b + [0, 2, 3]], 1).reshape(-1, 3)
    return v, f


def write_ply(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Binary little-endian PLY: float32 x, y, z and uchar/int32 triangle lists. Deterministic
    bytes for the same arrays (no timestamp or comment)."""
    v = np.ascontiguousarray(vertices, "<f4")
    f = np.asarray(faces, np.int64)
    if f.min() < 0 or f.max() >= len(v) or not np.isfinite(v).all():
        raise ValueError("write_ply: face index out of range or vertex not finite")
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n").encode("ascii")
    rec = np.empty(len(f), np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    rec["n"] = 3
    rec["i"] = f
    Path(path).write_bytes(header + v.tobytes() + rec.tobytes())
