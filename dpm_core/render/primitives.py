"""Analytic ray-shape intersection: sphere, quad, box, capped cylinder (Warp ``@wp.func``),
and the outward geometric normal of every analytic primitive (:func:`prim_normal`).

World frame, metres, unit ray directions (``t`` in metres). The box and cylinder tests take the
ray in the shape's local frame (``R^T (o - center)``, ``R^T d``); the torus has its own module
(:mod:`.torus`). ``ng`` is outward for closed shapes and ``normalize(cross(edge_u, edge_v))``
for a quad.
"""

from __future__ import annotations

import warp as wp

from .records import PRIM_BOX, PRIM_QUAD, PRIM_SPHERE, PRIM_TORUS, Prim
from .torus import torus_tube_center


@wp.func
def intersect_sphere(center: wp.vec3, radius: float, o: wp.vec3, d: wp.vec3):
    """Nearest t > 0 of a unit-direction ray with a sphere, -1 on a miss. Uses the
    distance-to-chord form of the discriminant, which keeps float32 accuracy for
    rays starting far from small spheres (pbrt-v4, Sec. 6.8.2)."""
    oc = o - center
    b = wp.dot(oc, d)
    f = oc - b * d
    disc = radius * radius - wp.dot(f, f)
    if disc < 0.0:
        return -1.0
    sq = wp.sqrt(disc)
    q = -b - sq
    if b < 0.0:
        q = -b + sq
    if q == 0.0:
        return -1.0
    c = wp.dot(oc, oc) - radius * radius
    t0 = c / q
    t1 = q
    if t0 > t1:
        tmp = t0
        t0 = t1
        t1 = tmp
    if t0 > 0.0:
        return t0
    if t1 > 0.0:
        return t1
    return -1.0


@wp.func
def intersect_quad(prim: Prim, o: wp.vec3, d: wp.vec3):
    """t > 0 where the ray meets the parallelogram, -1 on a miss."""
    n = wp.cross(prim.edge_u, prim.edge_v)
    denom = wp.dot(n, d)
    if wp.abs(denom) < 1.0e-20:
        return -1.0
    t = wp.dot(n, prim.center - o) / denom
    if t <= 0.0:
        return -1.0
    q = o + t * d - prim.center
    alpha = wp.dot(prim.w, wp.cross(q, prim.edge_v))
    beta = wp.dot(prim.w, wp.cross(prim.edge_u, q))
    if alpha < 0.0 or alpha > 1.0 or beta < 0.0 or beta > 1.0:
        return -1.0
    return t


@wp.func
def intersect_box(half: wp.vec3, o: wp.vec3, d: wp.vec3):
    """Slab test in the box's local frame (``o``, ``d`` local): nearest t > 0, -1 on a miss."""
    t_near = float(-1.0e30)
    t_far = float(1.0e30)
    for i in range(3):
        inv = 1.0 / d[i]
        ta = (-half[i] - o[i]) * inv
        tb = (half[i] - o[i]) * inv
        t_near = wp.max(t_near, wp.min(ta, tb))
        t_far = wp.min(t_far, wp.max(ta, tb))
    if t_near > t_far or t_far <= 0.0:
        return -1.0
    if t_near > 0.0:
        return t_near
    return t_far


@wp.func
def intersect_cylinder(radius: float, half_height: float, o: wp.vec3, d: wp.vec3):
    """Capped cylinder about local y (``o``, ``d`` local): nearest t > 0, -1 on a miss."""
    t_best = float(1.0e30)
    a = d[0] * d[0] + d[2] * d[2]
    if a > 1.0e-20:
        b = o[0] * d[0] + o[2] * d[2]
        c = o[0] * o[0] + o[2] * o[2] - radius * radius
        disc = b * b - a * c
        if disc >= 0.0:
            sq = wp.sqrt(disc)
            q = -b - sq
            if b < 0.0:
                q = -b + sq
            if q != 0.0:
                for k in range(2):
                    t = q / a
                    if k == 1:
                        t = c / q
                    y = o[1] + t * d[1]
                    if t > 0.0 and t < t_best and wp.abs(y) <= half_height:
                        t_best = t
    if wp.abs(d[1]) > 1.0e-20:
        for k in range(2):
            yc = half_height
            if k == 1:
                yc = -half_height
            t = (yc - o[1]) / d[1]
            x = o[0] + t * d[0]
            z = o[2] + t * d[2]
            if t > 0.0 and t < t_best and x * x + z * z <= radius * radius:
                t_best = t
    if t_best < 1.0e30:
        return t_best
    return -1.0


@wp.func
def prim_normal(prim: Prim, p: wp.vec3):
    """Outward unit geometric normal of an analytic primitive at a surface point ``p`` (world)."""
    if prim.kind == PRIM_SPHERE:
        return wp.normalize(p - prim.center)
    if prim.kind == PRIM_QUAD:
        return prim.normal
    pl = wp.transpose(prim.R) @ (p - prim.center)
    nl = wp.vec3(0.0, 0.0, 0.0)
    if prim.kind == PRIM_BOX:
        # the face whose plane the point is closest to, relative to the box size
        best = int(0)
        best_r = float(-1.0)
        for i in range(3):
            r = wp.abs(pl[i]) / prim.size[i]
            if r > best_r:
                best_r = r
                best = i
        nl[best] = wp.sign(pl[best])
    elif prim.kind == PRIM_TORUS:
        nl = wp.normalize(pl - torus_tube_center(prim.size[0], pl))
    else:
        rho = wp.sqrt(pl[0] * pl[0] + pl[2] * pl[2])
        if wp.abs(wp.abs(pl[1]) - prim.size[1]) < wp.abs(rho - prim.size[0]):
            nl = wp.vec3(0.0, wp.sign(pl[1]), 0.0)
        else:
            nl = wp.vec3(pl[0] / rho, 0.0, pl[2] / rho)
    return prim.R @ nl
