"""Host-side geometry: rotations and tessellation (numpy, no Warp).

Frames: every shape has a local frame (its "object space"), centred on the
shape's centre (a quad's corner, a mesh's ``translate``), axes rotated by the
shape's XYZ Euler angles, in metres (a mesh's ``scale`` is applied before the
rotation, so object space is never scaled). ``world = center + R @ local``.

Euler convention: ``rotation = (rx, ry, rz)`` degrees rotates about the x axis
first, then y, then z, all about fixed (world-aligned) axes through the centre:
``R = Rz @ Ry @ Rx``.
"""

from __future__ import annotations

import math

import numpy as np


def euler_xyz_matrix(rotation_deg) -> np.ndarray:
    """``R = Rz @ Ry @ Rx`` for XYZ Euler angles in degrees (local -> world), float64 [3, 3]."""
    rx, ry, rz = (math.radians(float(a)) for a in rotation_deg)
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (unit, float64 [V, 3]): each vertex gets the sum
    of its faces' unnormalised cross products (|cross| = 2 * area), normalised.
    Orientation follows the winding (counter-clockwise seen from the front)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    # A vertex used by no face (or only by degenerate ones) gets an arbitrary unit normal.
    n = np.where(length > 0, n / np.maximum(length, 1e-300), np.array([0.0, 1.0, 0.0]))
    return n


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume enclosed by a triangle mesh (positive when wound counter-clockwise
    seen from outside); measured about the vertex centroid to limit cancellation."""
    v = np.asarray(vertices, np.float64)
    v = v - v.mean(axis=0)
    f = np.asarray(faces, np.int64)
    return float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0)


def is_closed(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """True when every edge of the mesh is shared by exactly two faces. Vertices are welded by
    position to 1e-7 of the bounding box (a generator may duplicate a seam or a crease vertex,
    e.g. a UV sphere's seam at 0 and 2 pi), and faces that weld to a line are dropped."""
    v = np.asarray(vertices, np.float64)
    cell = 1e-7 * max(float(np.linalg.norm(v.max(0) - v.min(0))), 1e-30)
    _, weld = np.unique(np.round(v / cell), axis=0, return_inverse=True)
    f = weld.reshape(-1)[np.asarray(faces, np.int64)]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return bool(len(f) and np.all(counts == 2))


def torus_segments(major_radius: float, minor_radius: float, n_minor: int = 48) -> tuple[int, int]:
    """Segment counts ``(n_major, n_minor)`` giving about the same chord length around
    the tube and around the ring's outer equator. With ``n_minor`` segments the
    largest distance between the polygonal tube and the true tube (the sagitta) is
    ``minor_radius * (1 - cos(pi / n_minor))`` (2.1e-3 r for 48)."""
    n_major = int(math.ceil(n_minor * (major_radius + minor_radius) / minor_radius))
    return min(max(n_major, 8), 4096), int(n_minor)


def tessellate_torus(major_radius: float, minor_radius: float, n_major: int, n_minor: int):
    """Torus about local y in its local frame: ``(vertices [V,3], faces [F,3], normals [V,3])``
    float64/int64, outward winding, exact analytic vertex normals (for smooth shading).
    Used by the tessellated baseline (``build_device_scene(..., analytic=False)``) only:
    otherwise a torus is the analytic primitive ``PRIM_TORUS``."""
    u = np.arange(n_major) * (2 * math.pi / n_major)
    w = np.arange(n_minor) * (2 * math.pi / n_minor)
    U, W = np.meshgrid(u, w, indexing="ij")
    ring = major_radius + minor_radius * np.cos(W)
    verts = np.stack([ring * np.cos(U), minor_radius * np.sin(W), ring * np.sin(U)], -1).reshape(-1, 3)
    normals = np.stack([np.cos(W) * np.cos(U), np.sin(W), np.cos(W) * np.sin(U)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    a = i * n_minor + j
    b = ((i + 1) % n_major) * n_minor + j
    c = ((i + 1) % n_major) * n_minor + (j + 1) % n_minor
    d = i * n_minor + (j + 1) % n_minor
    # Winding chosen so cross(b - a, c - a) points along the outward normal.
    faces = np.concatenate([np.stack([a, d, c], -1).reshape(-1, 3), np.stack([a, c, b], -1).reshape(-1, 3)])
    return verts, faces, normals


def tessellate_sphere(radius: float, n_theta: int = 64, n_phi: int = 128):
    """UV sphere about the origin: ``(vertices, faces, normals)``; smooth analytic normals."""
    th = np.linspace(0.0, math.pi, n_theta + 1)
    ph = np.arange(n_phi) * (2 * math.pi / n_phi)
    T, P = np.meshgrid(th, ph, indexing="ij")
    normals = np.stack([np.sin(T) * np.cos(P), np.cos(T), np.sin(T) * np.sin(P)], -1).reshape(-1, 3)
    verts = radius * normals
    i, j = np.meshgrid(np.arange(n_theta), np.arange(n_phi), indexing="ij")
    a = i * n_phi + j
    b = i * n_phi + (j + 1) % n_phi
    c = (i + 1) * n_phi + (j + 1) % n_phi
    d = (i + 1) * n_phi + j
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    # Drop the degenerate triangles at the poles.
    v = verts[faces]
    keep = np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1) > 1e-12 * radius ** 2
    return verts, faces[keep], normals


def tessellate_box(half: np.ndarray):
    """Box of half extents ``half`` about the origin; 4 vertices per face so normals stay flat."""
    verts, faces, normals = [], [], []
    for axis in range(3):
        for sgn in (-1.0, 1.0):
            n = np.zeros(3)
            n[axis] = sgn
            t = np.zeros(3)
            t[(axis + 1) % 3] = 1.0
            b = np.cross(n, t)
            c = n * half[axis]
            tu, bv = t * half[(axis + 1) % 3], b * (np.abs(b) @ half)
            base = len(verts)
            verts += [c - tu - bv, c + tu - bv, c + tu + bv, c - tu + bv]
            normals += [n] * 4
            faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    return np.array(verts), np.array(faces), np.array(normals)


def tessellate_cylinder(radius: float, half_height: float, n: int = 128):
    """Capped cylinder about local y: smooth side normals, flat caps."""
    phi = np.arange(n) * (2 * math.pi / n)
    ring = np.stack([np.cos(phi), np.zeros(n), np.sin(phi)], -1)
    lo, hi = ring * radius - [0, half_height, 0], ring * radius + [0, half_height, 0]
    j = np.arange(n)
    k = (j + 1) % n
    side = np.concatenate([np.stack([j, n + k, k], -1), np.stack([j, n + j, n + k], -1)])
    verts = [lo, hi]
    normals = [ring, ring]
    faces = [side]
    for sgn, rim in ((1.0, hi), (-1.0, lo)):
        base = sum(len(x) for x in verts)
        centre = np.array([[0.0, sgn * half_height, 0.0]])
        verts += [rim, centre]
        normals += [np.tile([0.0, sgn, 0.0], (n + 1, 1))]
        c = base + n
        tri = np.stack([np.full(n, c), base + k, base + j], -1) if sgn > 0 else np.stack([np.full(n, c), base + j, base + k], -1)
        faces.append(tri)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(normals)
