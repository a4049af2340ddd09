"""Whole-scene ray queries, in kernel variants: the closest hit over the analytic primitives and
the triangle BVH, the bump-mapped shading normal, and the origin of a spawned ray.

One intersection mechanism (see docs/render.md for the measurement behind it):

* analytic primitives -- sphere, quad, box, capped cylinder (:mod:`.primitives`), torus
  (:mod:`.torus`) -- in one flat array of :class:`~.records.Prim` records that every ray loops
  over (scenes have at most a few dozen of them);
* one triangle BVH (:mod:`.bvh`: binned SAH, watertight closest-hit traversal), in world
  space, holding every triangle mesh (OBJ/PLY). Procedural scenes need no BVH.

All positions and directions are world frame, metres; ray directions are unit vectors so ``t``
is a distance in metres. The geometric normal ``ng`` is outward for closed shapes (sphere, box,
cylinder, torus, meshes wound counter-clockwise seen from outside) and
``normalize(cross(edge_u, edge_v))`` for a quad; it decides inside/outside for dielectrics. The
shading normal ``ns`` (smooth for triangles, bump-mapped when the shape has a bump map) always
lies in the same hemisphere as ``ng``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import warp as wp

from .bump import bump_normal
from .bumpmap import bitmap_bump_normal
from .bvh import bvh_closest
from .primitives import intersect_box, intersect_cylinder, intersect_quad, intersect_sphere, prim_normal
from .records import (PRIM_BOX, PRIM_CYLINDER, PRIM_QUAD, PRIM_SPHERE, PRIM_TORUS, T_MAX, TORUS_T_MIN_EPS, Hit, Prim,
                      SceneData)
from .torus import intersect_torus, torus_tube_center


@wp.func
def closest_mesh(scene: SceneData, o: wp.vec3, d: wp.vec3, hit: Hit):
    """The triangle BVH's hit if closer than ``hit.t``, complete (``p``, ``ng``, interpolated
    ``ns`` facing ``ng``); otherwise ``hit`` unchanged."""
    if scene.has_mesh == 1:
        b = bvh_closest(scene.bvh, o, d, hit.t)
        face = b.face
        if face >= 0:
            hit.t = b.t
            hit.face = face
            hit.ng = b.ng
            hit.prim = scene.face_prim[face]
            hit.p = o + hit.t * d
            i0 = scene.mesh_indices[3 * face]
            i1 = scene.mesh_indices[3 * face + 1]
            i2 = scene.mesh_indices[3 * face + 2]
            # barycentrics: p = u * v0 + v * v1 + (1 - u - v) * v2
            n = (b.u * scene.mesh_normals[i0] + b.v * scene.mesh_normals[i1]
                 + (1.0 - b.u - b.v) * scene.mesh_normals[i2])
            if wp.length_sq(n) > 0.0:
                hit.ns = wp.normalize(n)
            else:
                hit.ns = hit.ng
            if wp.dot(hit.ns, hit.ng) < 0.0:
                hit.ns = -hit.ns
    return hit


@wp.func
def finish_analytic(scene: SceneData, o: wp.vec3, d: wp.vec3, hit: Hit):
    """Point and normals of an analytic hit (a mesh hit or a miss is returned unchanged)."""
    if hit.prim >= 0 and hit.face < 0:
        prim = scene.prims[hit.prim]
        hit.p = o + hit.t * d
        if prim.kind == PRIM_SPHERE:
            # re-project onto the surface: removes the float error of o + t d
            hit.p = prim.center + prim.size[0] * wp.normalize(hit.p - prim.center)
        elif prim.kind == PRIM_TORUS:
            # the same for the torus: onto the tube around the nearest core-circle point
            pl = wp.transpose(prim.R) @ (hit.p - prim.center)
            cc = torus_tube_center(prim.size[0], pl)
            hit.p = prim.center + prim.R @ (cc + prim.size[1] * wp.normalize(pl - cc))
        hit.ng = prim_normal(prim, hit.p)
        hit.ns = hit.ng
    return hit


@wp.func
def shading_normal(prim: Prim, hit: Hit):
    """The hit's shading normal with the primitive's bump map applied. The photon tracer calls it
    only at specular hits, the only ones whose directions use it (bump normals at every hit
    made bump-mapped scenes several times slower on the GPU: measured in docs/benchmarks.md)."""
    if prim.bump_amplitude > 0.0:
        return bump_normal(prim, hit.p, hit.ns)
    return hit.ns


@wp.func
def scene_shading_normal(scene: SceneData, hit: Hit, d: wp.vec3):
    """``shading_normal`` plus the primitive's bitmap bump map (:mod:`.bumpmap`) for a ray
    arriving along ``d``; only kernels built for scenes with bitmap bump maps call it."""
    ns = shading_normal(scene.prims[hit.prim], hit)
    bi = scene.prim_bump_map[hit.prim]
    if bi >= 0:
        ns = bitmap_bump_normal(scene, scene.bump_maps[bi], scene.prims[hit.prim], hit, d)
    return ns


@dataclass(frozen=True)
class SurfaceFunctions:
    """The scene-intersection functions of one kernel variant (see :func:`surface_functions`)."""

    intersect_surface: wp.Function
    intersect_scene: wp.Function


@functools.cache
def surface_functions(torus: bool, bump_map: bool = False) -> SurfaceFunctions:
    """The scene-intersection functions (``intersect_prim`` and ``closest_analytic`` are
    internal to them), compiled with (``torus=True``: any scene) or without the torus's float64
    root finder. Registers are allocated per kernel for its worst path, and that solver alone
    takes a large share of the photon tracer's registers, i.e. of its resident warps per SM
    (``benchmarks/regs.py``; measured in docs/benchmarks.md). A kernel for a scene without tori
    calls the ``torus=False`` set (the photon tracer does); the module-level names below are
    the ``torus=True`` set. ``bump_map=True``: ``intersect_scene`` applies bitmap bump maps too
    (:func:`scene_shading_normal`); without it no bitmap code is compiled in. Cached: one set
    of Warp functions per variant."""

    @wp.func
    def intersect_prim(prim: Prim, o: wp.vec3, d: wp.vec3, t_min: float):
        """Dispatch on the primitive kind; world-space ray, returns t > 0 or -1. ``t_min``
        (metres) applies to the torus, whose float64 root finder would otherwise find the
        surface a ray starts on when that ray is not offset; the other shapes take t > 0."""
        if prim.kind == PRIM_SPHERE:
            return intersect_sphere(prim.center, prim.size[0], o, d)
        if prim.kind == PRIM_QUAD:
            return intersect_quad(prim, o, d)
        if wp.static(torus):
            if prim.kind == PRIM_TORUS:
                # world -> local in float64: the local ray is the float32 world ray to ~1e-16
                RTd = wp.transpose(wp.mat33d(prim.R))
                o64 = RTd @ (wp.vec3d(o) - wp.vec3d(prim.center))
                d64 = RTd @ wp.vec3d(d)
                return intersect_torus(prim.size[0], prim.size[1], o64, d64, t_min)
        RT = wp.transpose(prim.R)
        ol = RT @ (o - prim.center)
        dl = RT @ d
        if prim.kind == PRIM_BOX:
            return intersect_box(prim.size, ol, dl)
        if prim.kind == PRIM_CYLINDER:
            return intersect_cylinder(prim.size[0], prim.size[1], ol, dl)
        return -1.0

    @wp.func
    def closest_analytic(scene: SceneData, o: wp.vec3, d: wp.vec3):
        """Nearest analytic primitive of the ray ``o + t d``: only ``prim`` and ``t`` are set."""
        hit = Hit()
        hit.prim = -1
        hit.face = -1
        hit.t = T_MAX
        t_min = TORUS_T_MIN_EPS * scene.eps
        for i in range(scene.n_analytic):
            t = intersect_prim(scene.prims[i], o, d, t_min)
            if t > 0.0 and t < hit.t:
                hit.t = t
                hit.prim = i
        return hit

    @wp.func
    def intersect_surface(scene: SceneData, o: wp.vec3, d: wp.vec3):
        """Closest hit of the ray ``o + t d`` (world, unit ``d``, t > 0) over the analytic
        primitives and the triangle BVH; ``ns`` without the bump map (see ``shading_normal``)."""
        hit = closest_mesh(scene, o, d, closest_analytic(scene, o, d))
        return finish_analytic(scene, o, d, hit)

    @wp.func
    def intersect_scene(scene: SceneData, o: wp.vec3, d: wp.vec3):
        """``intersect_surface`` with the bump-mapped shading normal in ``ns``."""
        hit = intersect_surface(scene, o, d)
        if hit.prim >= 0:
            if wp.static(bump_map):
                hit.ns = scene_shading_normal(scene, hit, d)
            else:
                hit.ns = shading_normal(scene.prims[hit.prim], hit)
        return hit

    return SurfaceFunctions(intersect_surface, intersect_scene)


_any_scene = surface_functions(True)
intersect_surface = _any_scene.intersect_surface
intersect_scene = _any_scene.intersect_scene


@wp.func
def spawn_origin(scene: SceneData, p: wp.vec3, ng: wp.vec3, w: wp.vec3):
    """Origin for a ray leaving surface point ``p`` in direction ``w``: offset by
    ``eps`` along the geometric normal, to the side ``w`` goes to, so the new ray
    cannot hit the surface it starts on (also inside a dielectric)."""
    if wp.dot(w, ng) >= 0.0:
        return p + scene.eps * ng
    return p - scene.eps * ng
