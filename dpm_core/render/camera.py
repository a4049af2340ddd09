"""Camera G-buffer: one shading point per pixel.

A pinhole camera shoots one ray through each pixel centre (image row 0 at the
top, column 0 at the left). The ray follows specular bounces until it reaches
a diffuse surface -- the pixel's shading point -- or escapes, or runs out of
``max_depth`` bounces (masked out).

Albedo-throughput convention: the G-buffer ``albedo`` is the diffuse albedo of
the shading point times the throughput of the camera path that reached it
(mirror reflectance; at a dielectric the Fresnel factor of the branch taken, F
or 1 - F, times the transmittance on refraction; ``exp(-sigma t)`` per segment
inside an absorbing dielectric). A dielectric takes the more probable branch
(reflect iff F >= 1/2; total internal reflection reflects), so the G-buffer is
deterministic. The pixel's caustic radiance is then
``L = albedo / pi * E(position)`` with E the photon irradiance estimate.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from .bumpmap import bump_weight
from .materials import beer_lambert, interface_event, medium_after, mirror_direction
from .records import MAT_DIELECTRIC, MAT_DIFFUSE, MAT_MIRROR, SceneData
from .scene import DeviceScene
from .surface import scene_shading_normal, spawn_origin, surface_functions

wp.set_module_options({"enable_backward": False})  # nothing is differentiated: half the generated code


@wp.struct
class PinholeCamera:
    """World-frame camera basis; ``right``, ``up`` scaled by tan(fov/2) (times aspect for ``right``)."""

    eye: wp.vec3
    forward: wp.vec3
    right: wp.vec3
    up: wp.vec3
    width: int
    height: int


@dataclass
class GBuffer:
    """Host arrays [H, W, ...]: ``position`` (world, m), ``normal`` (unit shading normal,
    world, facing the arriving camera ray), ``albedo`` (diffuse albedo times camera-path
    throughput), ``mask`` (float32, 1 where a diffuse shading point was found, else 0;
    the other arrays are 0 there)."""

    position: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray
    mask: np.ndarray


def camera_record(cam) -> PinholeCamera:
    """Camera basis from a :class:`~dpm_core.scene.model.Camera` (vertical ``fov`` in degrees)."""
    eye = np.asarray(cam.eye, np.float64)
    f = np.asarray(cam.look_at, np.float64) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, np.asarray(cam.up, np.float64))
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    th = math.tan(math.radians(cam.fov) / 2)
    c = PinholeCamera()
    c.eye, c.forward = wp.vec3(*eye), wp.vec3(*f)
    c.right, c.up = wp.vec3(*(r * th * cam.width / cam.height)), wp.vec3(*(u * th))
    c.width, c.height = int(cam.width), int(cam.height)
    return c


@wp.func
def camera_ray(cam: PinholeCamera, row: int, col: int):
    x = 2.0 * (float(col) + 0.5) / float(cam.width) - 1.0
    y = 1.0 - 2.0 * (float(row) + 0.5) / float(cam.height)
    return wp.normalize(cam.forward + x * cam.right + y * cam.up)


@functools.cache
def gbuffer_kernel_variant(bump_map: bool) -> wp.Kernel:
    """The G-buffer kernel with (``bump_map=True``) or without bitmap bump maps: only scenes
    that have them pay for their code (the photon tracer's precedent, :mod:`.photons`)."""
    fns = surface_functions(True, bump_map)
    intersect_scene = fns.intersect_scene
    intersect_surface = fns.intersect_surface

    @wp.kernel(enable_backward=False, module="unique")
    def gbuffer_kernel(scene: SceneData, cam: PinholeCamera, max_depth: int,
                       position: wp.array(dtype=wp.vec3), normal: wp.array(dtype=wp.vec3),
                       albedo: wp.array(dtype=wp.vec3), mask: wp.array(dtype=float)):
        i = wp.tid()
        row = i // cam.width
        col = i - row * cam.width
        o = cam.eye
        d = camera_ray(cam, row, col)
        beta = wp.vec3(1.0, 1.0, 1.0)
        medium = int(-1)  # absorbing dielectric the ray is in (material index), -1: none
        position[i] = wp.vec3(0.0, 0.0, 0.0)
        normal[i] = wp.vec3(0.0, 0.0, 0.0)
        albedo[i] = wp.vec3(0.0, 0.0, 0.0)
        mask[i] = 0.0
        for depth in range(max_depth):
            if wp.static(bump_map):
                hit = intersect_surface(scene, o, d)
                ns0 = hit.ns  # unbumped: the bitmap bump's bounce weight needs it
                if hit.prim >= 0:
                    hit.ns = scene_shading_normal(scene, hit, d)
            else:
                hit = intersect_scene(scene, o, d)
            if hit.prim < 0:
                return
            prim = scene.prims[hit.prim]
            mat = scene.materials[prim.material]
            if medium >= 0:
                beta = beer_lambert(beta, scene.materials[medium].sigma, hit.t)
            if mat.kind == MAT_DIFFUSE:
                ns = hit.ns
                if wp.dot(ns, d) > 0.0:
                    ns = -ns
                position[i] = hit.p
                normal[i] = ns
                albedo[i] = wp.cw_mul(beta, mat.color)
                mask[i] = 1.0
                return
            wi = d
            if mat.kind == MAT_MIRROR:
                wi = mirror_direction(d, hit.ng, hit.ns)
                beta = wp.cw_mul(beta, mat.color)
            elif mat.kind == MAT_DIELECTRIC:
                F, wr, wt = interface_event(d, hit.ng, hit.ns, mat.ior, mat.ext_ior, prim.thin)
                if F >= 0.5:
                    wi = wr
                    beta = beta * F
                else:
                    wi = wt
                    beta = wp.cw_mul(beta, mat.color) * (1.0 - F)
                medium = medium_after(medium, prim.material, mat.absorbing, prim.thin, d, wi, hit.ng)
            if wp.static(bump_map):
                if scene.prim_bump_map[hit.prim] >= 0:
                    beta = beta * bump_weight(ns0, hit.ns, wi)
            o = spawn_origin(scene, hit.p, hit.ng, wi)
            d = wi

    return gbuffer_kernel


gbuffer_kernel = gbuffer_kernel_variant(False)


def render_gbuffer(dscene: DeviceScene, max_depth: int = 16) -> GBuffer:
    """Trace the scene camera's G-buffer (one shading point per pixel, host arrays [H, W, ...]);
    ``max_depth`` bounds the number of surfaces a camera ray visits. See the module
    docstring for the albedo-throughput convention."""
    if max_depth < 1:
        raise ValueError(f"max_depth: must be >= 1 (the camera ray's first surface), got {max_depth}")
    cam = camera_record(dscene.scene.camera)
    H, W, dev = cam.height, cam.width, dscene.device
    outs = [wp.empty(H * W, dtype=wp.vec3, device=dev) for _ in range(3)] + [wp.empty(H * W, dtype=float, device=dev)]
    wp.launch(gbuffer_kernel_variant(dscene.has_bump_map), dim=H * W, device=dev,
              inputs=[dscene.data, cam, int(max_depth)], outputs=outs)
    p, n, a, msk = (x.numpy() for x in outs)
    return GBuffer(position=p.reshape(H, W, 3), normal=n.reshape(H, W, 3), albedo=a.reshape(H, W, 3),
                   mask=msk.reshape(H, W))


def gbuffer_preview(gb: GBuffer) -> np.ndarray:
    """Preview image, uint8 [H, 2W, 3]: albedo (sRGB-ish gamma 1/2.2, clipped) on the
    left, shading normals mapped ``0.5 * n + 0.5`` on the right; masked pixels black."""
    m = gb.mask[..., None] > 0
    alb = np.clip(gb.albedo, 0.0, 1.0) ** (1 / 2.2)
    nrm = 0.5 * gb.normal + 0.5
    img = np.concatenate([np.where(m, alb, 0.0), np.where(m, nrm, 0.0)], axis=1)
    return (np.clip(img, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
