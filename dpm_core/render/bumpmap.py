"""Bitmap bump maps (Mitsuba 3's ``bumpmap`` over a ``bitmap``): UV parameterisations of the
shapes that carry one, the height texture's UV gradient, and the bump-mapped shading normal.

Only the kernel variants built for scenes with bitmap bump maps call these
(:func:`.surface.surface_functions` with ``bump_map=True``); other scenes' kernels do not
contain them. Conventions are Mitsuba 3.9.1's (world frame, metres):

* sphere: ``local = R^T (p - c) / r``, ``u = phi / 2 pi`` (``phi = atan2(y, x)`` in [0, 2 pi)),
  ``v = theta / pi`` (``theta`` from local +z); ``dp/du = 2 pi r R (-y, x, 0)``,
  ``dp/dv = pi r R (z cos phi, z sin phi, -sin theta)`` (``R (1, 0, 0) pi r`` at the poles);
* quad ``corner + u edge_u + v edge_v``: (u, v) itself, ``dp/du = edge_u``, ``dp/dv = edge_v``
  (Mitsuba's rectangle, whose [-1, 1]^2 maps to u = (x + 1) / 2, v = (y + 1) / 2);
* triangle: the corners' UVs interpolated barycentrically, ``dp/du``, ``dp/dv`` from the edges
  and UV differences (an arbitrary frame about ``ng`` where the UVs are degenerate).

Texture (Mitsuba's bitmap ``eval_1_grad``): ``q = uv * (W, H) - 0.5``, the four texels around q
(wrapped), ``dh/du = W [(1 - wy)(f10 - f00) + wy (f11 - f01)]``, ``dh/dv = H [(1 - wx)(f01 - f00)
+ wx (f11 - f10)]``; zero for ``nearest``. Normal (Mitsuba's ``bumpmap``): ``dp/du' = dp/du +
ns (scale dh/du - ns . dp/du)`` (the same for v), ``n' = normalize(cross(dp/du', dp/dv'))``
turned to ``ng``'s side, then mirrored about ``ns`` (``2 (n' . ns) ns - n'``) where the incident
direction and ``n'`` lie on different sides (``flip_invalid_normals``). A specular bounce off
the bumped normal is weighted by Estevez et al.'s shadowing term and killed where ``wo`` lies
on different sides of ``n'`` and ``ns`` (Mitsuba's ``use_shadowing_function`` and its sample
check).
"""

from __future__ import annotations

import warp as wp

from .records import (FILTER_BILINEAR, PRIM_QUAD, PRIM_SPHERE, WRAP_CLAMP, WRAP_REPEAT, BumpTexture, Hit, Prim,
                      SceneData)

_TWO_PI = wp.constant(6.283185307179586)
_PI = wp.constant(3.141592653589793)


@wp.func
def wrap_texel(i: int, n: int, mode: int):
    """Texel index ``i`` wrapped into [0, n): repeat, clamp, or mirror (period 2n, the second
    half reversed), as Dr.Jit's texture wrap modes."""
    if mode == WRAP_CLAMP:
        return wp.clamp(i, 0, n - 1)
    if mode == WRAP_REPEAT:
        r = i % n
        if r < 0:
            r += n
        return r
    m = i % (2 * n)
    if m < 0:
        m += 2 * n
    if m >= n:
        m = 2 * n - 1 - m
    return m


@wp.func
def height_gradient(texels: wp.array(dtype=float), tex: BumpTexture, uv: wp.vec2):
    """(dh/du, dh/dv) of the bilinearly interpolated height texture at ``uv``; zero for nearest."""
    if tex.filter != FILTER_BILINEAR:
        return wp.vec2(0.0, 0.0)
    W = tex.width
    H = tex.height
    # texel centres at (i + 0.5) / W; clamped so that int() stays in int32 for any finite uv
    px = wp.clamp(uv[0] * float(W) - 0.5, -2.0e9, 2.0e9)
    py = wp.clamp(uv[1] * float(H) - 0.5, -2.0e9, 2.0e9)
    fx = wp.floor(px)
    fy = wp.floor(py)
    wx = px - fx
    wy = py - fy
    ix = int(fx)
    iy = int(fy)
    x0 = wrap_texel(ix, W, tex.wrap)
    x1 = wrap_texel(ix + 1, W, tex.wrap)
    y0 = wrap_texel(iy, H, tex.wrap) * W + tex.offset
    y1 = wrap_texel(iy + 1, H, tex.wrap) * W + tex.offset
    f00 = texels[y0 + x0]
    f10 = texels[y0 + x1]
    f01 = texels[y1 + x0]
    f11 = texels[y1 + x1]
    return wp.vec2(float(W) * ((1.0 - wy) * (f10 - f00) + wy * (f11 - f01)),
                   float(H) * ((1.0 - wx) * (f01 - f00) + wx * (f11 - f10)))


@wp.func
def coordinate_frame(n: wp.vec3):
    """Mitsuba's ``coordinate_system`` (Duff et al. 2017): two tangents completing unit ``n``."""
    sign = 1.0
    if n[2] < 0.0:
        sign = -1.0
    a = -1.0 / (sign + n[2])
    b = n[0] * n[1] * a
    s = wp.vec3(n[0] * n[0] * a * sign + 1.0, b * sign, -n[0] * sign)
    t = wp.vec3(b, sign + n[1] * n[1] * a, -n[1])
    return s, t


@wp.func
def sphere_uv(prim: Prim, p: wp.vec3):
    """UV, dp/du, dp/dv of a sphere point (world)."""
    l = (wp.transpose(prim.R) @ (p - prim.center)) / prim.size[0]
    theta = wp.acos(wp.clamp(l[2], -1.0, 1.0))
    phi = wp.atan2(l[1], l[0])
    if phi < 0.0:
        phi += _TWO_PI
    rd = wp.sqrt(l[0] * l[0] + l[1] * l[1])
    dv = wp.vec3(1.0, 0.0, 0.0)
    if rd > 0.0:
        dv = wp.vec3(l[2] * l[0] / rd, l[2] * l[1] / rd, -rd)
    r = prim.size[0]
    return (wp.vec2(phi / _TWO_PI, theta / _PI), prim.R @ wp.vec3(-l[1], l[0], 0.0) * (_TWO_PI * r),
            prim.R @ dv * (_PI * r))


@wp.func
def triangle_uv(scene: SceneData, face: int, p: wp.vec3, ng: wp.vec3):
    """UV, dp/du, dp/dv of a point of triangle ``face`` (world)."""
    p0 = scene.mesh_points[scene.mesh_indices[3 * face]]
    e1 = scene.mesh_points[scene.mesh_indices[3 * face + 1]] - p0
    e2 = scene.mesh_points[scene.mesh_indices[3 * face + 2]] - p0
    q = p - p0
    d00 = wp.dot(e1, e1)
    d01 = wp.dot(e1, e2)
    d11 = wp.dot(e2, e2)
    d20 = wp.dot(q, e1)
    d21 = wp.dot(q, e2)
    den = d00 * d11 - d01 * d01
    b1 = float(0.0)
    b2 = float(0.0)
    if den > 0.0:
        b1 = (d11 * d20 - d01 * d21) / den
        b2 = (d00 * d21 - d01 * d20) / den
    uv0 = scene.mesh_uvs[3 * face]
    duv0 = scene.mesh_uvs[3 * face + 1] - uv0
    duv1 = scene.mesh_uvs[3 * face + 2] - uv0
    uv = uv0 + b1 * duv0 + b2 * duv1
    det = duv0[0] * duv1[1] - duv0[1] * duv1[0]
    if det != 0.0:
        return uv, (duv1[1] * e1 - duv0[1] * e2) / det, (duv0[0] * e2 - duv1[0] * e1) / det
    s, t = coordinate_frame(ng)
    return uv, s, t


@wp.func
def surface_uv(scene: SceneData, prim: Prim, hit: Hit):
    """UV, dp/du, dp/dv at ``hit`` (sphere, quad or mesh triangle)."""
    if hit.face >= 0:
        return triangle_uv(scene, hit.face, hit.p, hit.ng)
    if prim.kind == PRIM_SPHERE:
        return sphere_uv(prim, hit.p)
    q = hit.p - prim.center  # PRIM_QUAD: center is the corner
    uv = wp.vec2(wp.dot(wp.cross(q, prim.edge_v), prim.w), wp.dot(wp.cross(prim.edge_u, q), prim.w))
    if prim.kind != PRIM_QUAD:
        uv = wp.vec2(0.0, 0.0)  # never uploaded: only spheres, quads and meshes carry bump maps
    return uv, prim.edge_u, prim.edge_v


@wp.func
def bitmap_bump_normal(scene: SceneData, tex: BumpTexture, prim: Prim, hit: Hit, d: wp.vec3):
    """The bump-mapped shading normal at ``hit`` for a ray arriving along ``d`` (module
    docstring); ``hit.ns`` is the unbumped shading normal."""
    uv, dpdu, dpdv = surface_uv(scene, prim, hit)
    g = tex.scale * height_gradient(scene.texels, tex, uv)
    ns = hit.ns
    du = dpdu + ns * (g[0] - wp.dot(ns, dpdu))
    dv = dpdv + ns * (g[1] - wp.dot(ns, dpdv))
    c = wp.cross(du, dv)
    if not (wp.length_sq(c) > 0.0):
        return ns
    n = wp.normalize(c)
    if wp.dot(hit.ng, n) < 0.0:
        n = -n
    if wp.dot(d, ns) * wp.dot(d, n) <= 0.0:  # -d on different sides of ns and n
        n = 2.0 * wp.dot(n, ns) * ns - n
    return n


@wp.func
def bump_weight(ns: wp.vec3, nb: wp.vec3, wo: wp.vec3):
    """Weight of a specular bounce leaving along ``wo`` off the bumped normal ``nb`` (``ns``
    unbumped): 0 where ``wo`` lies on different sides of the two, else Estevez et al.'s
    shadowing term ``2 / (1 + sqrt(1 + alpha^2 tan^2 theta_o))``, ``alpha^2 = min(1, tan^2
    theta_n / 8)``, angles from ``ns``."""
    co = wp.dot(wo, ns)
    if co * wp.dot(wo, nb) <= 0.0:
        return 0.0
    cn = wp.dot(nb, ns)
    a2 = 1.0
    if cn != 0.0:
        a2 = wp.min(0.125 * wp.max(0.0, 1.0 - cn * cn) / (cn * cn), 1.0)
    return 2.0 / (1.0 + wp.sqrt(1.0 + a2 * wp.max(0.0, 1.0 - co * co) / (co * co)))
