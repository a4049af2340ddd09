"""Ray casting against a device scene: closest hits for arbitrary rays (tests,
debugging, probes). World frame, metres."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import warp as wp

from .records import SceneData
from .scene import DeviceScene
from .surface import surface_functions

wp.set_module_options({"enable_backward": False})  # nothing is differentiated: half the generated code


@dataclass
class RayHits:
    """Host arrays, one row per ray: ``prim`` [R] int32 (index into the scene's
    primitive records, -1 = miss), ``t`` [R] (metres), ``position``/``ng``/``ns``
    [R, 3] world (``ng`` outward geometric normal, ``ns`` shading normal)."""

    prim: np.ndarray
    t: np.ndarray
    position: np.ndarray
    ng: np.ndarray
    ns: np.ndarray


@functools.cache
def cast_rays_kernel(bump_map: bool = False) -> wp.Kernel:
    """The ray-casting kernel with or without bitmap bump maps (see :mod:`.camera`)."""
    intersect_scene = surface_functions(True, bump_map).intersect_scene

    @wp.kernel(enable_backward=False, module="unique")
    def cast_rays_kernel(scene: SceneData, origins: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3),
                         prim: wp.array(dtype=wp.int32), t: wp.array(dtype=float), p: wp.array(dtype=wp.vec3),
                         ng: wp.array(dtype=wp.vec3), ns: wp.array(dtype=wp.vec3)):
        i = wp.tid()
        hit = intersect_scene(scene, origins[i], wp.normalize(dirs[i]))
        prim[i] = hit.prim
        t[i] = hit.t
        p[i] = hit.p
        ng[i] = hit.ng
        ns[i] = hit.ns

    return cast_rays_kernel


def cast_rays(dscene: DeviceScene, origins, directions) -> RayHits:
    """Closest hit of each ray ``origins[i] + t * normalize(directions[i])``, t > 0; ``ns``
    bump-mapped (procedural and bitmap), as the G-buffer sees it."""
    o = np.ascontiguousarray(np.asarray(origins, np.float32).reshape(-1, 3))
    d = np.ascontiguousarray(np.asarray(directions, np.float32).reshape(-1, 3))
    n, dev = len(o), dscene.device
    outs = [wp.empty(n, dtype=wp.int32, device=dev), wp.empty(n, dtype=float, device=dev)]
    outs += [wp.empty(n, dtype=wp.vec3, device=dev) for _ in range(3)]
    if n:
        wp.launch(cast_rays_kernel(dscene.has_bump_map), dim=n, device=dev,
                  inputs=[dscene.data, wp.array(o, dtype=wp.vec3, device=dev), wp.array(d, dtype=wp.vec3, device=dev)],
                  outputs=outs)
    prim, t, p, g, s = (a.numpy() for a in outs)
    miss = prim < 0
    t = np.where(miss, np.inf, t)
    return RayHits(prim=prim, t=t, position=p, ng=g, ns=s)
