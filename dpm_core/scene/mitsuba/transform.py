"""Mitsuba ``<transform>`` operations as 4x4 float64 matrices (column vectors: ``p' = M @ p``).

Mitsuba composes the operations of one ``<transform>`` element in document order, each new
one applied after (left-multiplied onto) the ones before it: ``<translate/><rotate/>``
translates first, then rotates about the world origin.
"""

from __future__ import annotations

import math

import numpy as np


def translate(v) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = v
    return m


def scale(v) -> np.ndarray:
    return np.diag([float(v[0]), float(v[1]), float(v[2]), 1.0])


def rotate(axis, angle_deg: float) -> np.ndarray:
    """Rotation by ``angle_deg`` about ``axis``: ``cos I + sin [a]x + (1 - cos) a a^T``, right-handed
    (counter-clockwise seen looking down the axis towards the origin).

    Exactly Mitsuba's ``Transform4f::rotate`` as its XML parser calls it: the axis is used as
    given, NOT normalised, so a non-unit axis gives a non-rigid matrix (checked against
    Mitsuba 3.9.1); :func:`~.values.parse_transform` logs a warning for that case."""
    a = np.asarray(axis, np.float64)
    t = math.radians(float(angle_deg))
    c, s = math.cos(t), math.sin(t)
    x, y, z = a
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    m = np.eye(4)
    m[:3, :3] = c * np.eye(3) + s * K + (1 - c) * np.outer(a, a)
    return m


def look_at(origin, target, up) -> np.ndarray:
    """Mitsuba's ``lookat``: columns ``left = normalize(up x dir)``, ``up' = dir x left``,
    ``dir = normalize(target - origin)``, translation ``origin``. Raises ``ValueError`` when
    ``target == origin`` or ``up`` is parallel to the view direction."""
    o, t, u = (np.asarray(x, np.float64) for x in (origin, target, up))
    d = t - o
    if np.linalg.norm(d) == 0:
        raise ValueError("target must differ from origin")
    d /= np.linalg.norm(d)
    left = np.cross(u, d)
    if np.linalg.norm(left) <= 1e-12 * max(np.linalg.norm(u), 1e-300):
        raise ValueError("up must not be parallel to the view direction")
    left /= np.linalg.norm(left)
    new_up = np.cross(d, left)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, new_up, d, o
    return m


def apply_point(m: np.ndarray, p) -> np.ndarray:
    """Affine image of points ``p`` [..., 3]."""
    p = np.asarray(p, np.float64)
    return p @ m[:3, :3].T + m[:3, 3]


def orthogonal_scales(lin: np.ndarray, tol: float = 1e-6):
    """Column lengths of ``lin`` [3, 3] if its columns are mutually orthogonal (relative
    tolerance ``tol``), else ``None``."""
    s = np.linalg.norm(lin, axis=0)
    if np.any(s <= 0):
        return None
    u = lin / s
    g = u.T @ u
    return s if np.abs(g - np.eye(3)).max() <= tol else None


def euler_xyz_from_matrix(R: np.ndarray) -> tuple[float, float, float]:
    """XYZ Euler angles (degrees) with ``R = Rz @ Ry @ Rx`` (the project's convention,
    ``dpm_core.render.geometry.euler_xyz_matrix``) for a proper rotation ``R``."""
    sy = -R[2, 0]
    if abs(sy) < 1 - 1e-12:
        ry = math.asin(max(-1.0, min(1.0, sy)))
        rx = math.atan2(R[2, 1], R[2, 2])
        rz = math.atan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: only rz -/+ rx is determined; put it all in rz
        ry = math.copysign(math.pi / 2, sy)
        rx = 0.0
        rz = math.atan2(-R[0, 1], R[1, 1])
    return tuple(math.degrees(a) for a in (rx, ry, rz))  # type: ignore[return-value]
