"""Bump maps: 3D gradient noise (Perlin type, quintic fade) with its analytic gradient, and the
bump-mapped shading normal of a primitive.

The height field is ``h(p) = amplitude / frequency * noise(frequency * p_obj)`` with ``p_obj``
the object-space point in metres (``frequency`` in 1/m), so the slope is
``amplitude * grad noise``; a pure function of the object-space point.
"""

from __future__ import annotations

import warp as wp

from .records import Prim
from .sampling import pcg


@wp.func
def _corner_gradient(seed: wp.uint32, i: int, j: int, k: int):
    """Pseudo-random lattice gradient in [-1, 1]^3 at integer corner (i, j, k): one hash,
    10 bits per component."""
    h = pcg(pcg(pcg(seed ^ wp.uint32(i)) ^ wp.uint32(j)) ^ wp.uint32(k))
    s = 2.0 / 1023.0
    return wp.vec3(float(h & wp.uint32(1023)) * s - 1.0, float((h >> wp.uint32(10)) & wp.uint32(1023)) * s - 1.0,
                   float((h >> wp.uint32(20)) & wp.uint32(1023)) * s - 1.0)


@wp.func
def _noise_cell(x: wp.vec3):
    """Lattice cell (i, j, k) of ``x``, the offset f in it and the quintic fade u(f)."""
    fl = wp.vec3(wp.floor(x[0]), wp.floor(x[1]), wp.floor(x[2]))
    f = x - fl
    u = wp.vec3(f[0] * f[0] * f[0] * (f[0] * (f[0] * 6.0 - 15.0) + 10.0),
                f[1] * f[1] * f[1] * (f[1] * (f[1] * 6.0 - 15.0) + 10.0),
                f[2] * f[2] * f[2] * (f[2] * (f[2] * 6.0 - 15.0) + 10.0))
    return int(fl[0]), int(fl[1]), int(fl[2]), f, u


@wp.func
def gradient_noise_grad(seed: wp.uint32, x: wp.vec3):
    """Gradient of 3D gradient (Perlin-type) noise with quintic fade at ``x``, analytically
    (Quilez's derivative of the trilinear blend): one evaluation of 8 lattice gradients, where
    central differences would need 6 noise evaluations of 8 each."""
    i, j, k, f, u = _noise_cell(x)
    du = wp.vec3(30.0 * f[0] * f[0] * (f[0] * (f[0] - 2.0) + 1.0),
                 30.0 * f[1] * f[1] * (f[1] * (f[1] - 2.0) + 1.0),
                 30.0 * f[2] * f[2] * (f[2] * (f[2] - 2.0) + 1.0))
    ga = _corner_gradient(seed, i, j, k)
    gb = _corner_gradient(seed, i + 1, j, k)
    gc = _corner_gradient(seed, i, j + 1, k)
    gd = _corner_gradient(seed, i + 1, j + 1, k)
    ge = _corner_gradient(seed, i, j, k + 1)
    gf = _corner_gradient(seed, i + 1, j, k + 1)
    gg = _corner_gradient(seed, i, j + 1, k + 1)
    gh = _corner_gradient(seed, i + 1, j + 1, k + 1)
    va = wp.dot(ga, f)
    vb = wp.dot(gb, f - wp.vec3(1.0, 0.0, 0.0))
    vc = wp.dot(gc, f - wp.vec3(0.0, 1.0, 0.0))
    vd = wp.dot(gd, f - wp.vec3(1.0, 1.0, 0.0))
    ve = wp.dot(ge, f - wp.vec3(0.0, 0.0, 1.0))
    vf = wp.dot(gf, f - wp.vec3(1.0, 0.0, 1.0))
    vg = wp.dot(gg, f - wp.vec3(0.0, 1.0, 1.0))
    vh = wp.dot(gh, f - wp.vec3(1.0, 1.0, 1.0))
    k_abcd = va - vb - vc + vd
    k_aceg = va - vc - ve + vg
    k_abef = va - vb - ve + vf
    k_all = -va + vb + vc - vd + ve - vf - vg + vh
    g = (ga + u[0] * (gb - ga) + u[1] * (gc - ga) + u[2] * (ge - ga)
         + u[0] * u[1] * (ga - gb - gc + gd) + u[1] * u[2] * (ga - gc - ge + gg)
         + u[2] * u[0] * (ga - gb - ge + gf) + u[0] * u[1] * u[2] * (-ga + gb + gc - gd + ge - gf - gg + gh))
    return g + wp.cw_mul(du, wp.vec3(vb - va + u[1] * k_abcd + u[2] * k_abef + u[1] * u[2] * k_all,
                                     vc - va + u[2] * k_aceg + u[0] * k_abcd + u[2] * u[0] * k_all,
                                     ve - va + u[0] * k_abef + u[1] * k_aceg + u[0] * u[1] * k_all))


@wp.func
def gradient_noise(seed: wp.uint32, x: wp.vec3):
    """The noise value itself (for tests of ``gradient_noise_grad``)."""
    i, j, k, f, u = _noise_cell(x)
    x00 = wp.lerp(wp.dot(_corner_gradient(seed, i, j, k), f),
                  wp.dot(_corner_gradient(seed, i + 1, j, k), f - wp.vec3(1.0, 0.0, 0.0)), u[0])
    x10 = wp.lerp(wp.dot(_corner_gradient(seed, i, j + 1, k), f - wp.vec3(0.0, 1.0, 0.0)),
                  wp.dot(_corner_gradient(seed, i + 1, j + 1, k), f - wp.vec3(1.0, 1.0, 0.0)), u[0])
    x01 = wp.lerp(wp.dot(_corner_gradient(seed, i, j, k + 1), f - wp.vec3(0.0, 0.0, 1.0)),
                  wp.dot(_corner_gradient(seed, i + 1, j, k + 1), f - wp.vec3(1.0, 0.0, 1.0)), u[0])
    x11 = wp.lerp(wp.dot(_corner_gradient(seed, i, j + 1, k + 1), f - wp.vec3(0.0, 1.0, 1.0)),
                  wp.dot(_corner_gradient(seed, i + 1, j + 1, k + 1), f - wp.vec3(1.0, 1.0, 1.0)), u[0])
    return wp.lerp(wp.lerp(x00, x10, u[1]), wp.lerp(x01, x11, u[1]), u[2])


@wp.func
def bump_normal(prim: Prim, p: wp.vec3, ns: wp.vec3):
    """Tilt the shading normal ``ns`` by the surface gradient of the height field
    ``h(p) = amplitude / frequency * noise(frequency * p_obj)`` (p_obj: object space,
    metres), i.e. a slope of ``amplitude * grad noise``. A pure function of the
    object-space point, so the same point always gets the same normal. The gradient is
    analytic (``gradient_noise_grad``): the six noise evaluations of a central difference made
    bump maps the tracer's largest cost on the GPU (measured in docs/benchmarks.md)."""
    q = (wp.transpose(prim.R) @ (p - prim.center)) * prim.bump_frequency
    g = gradient_noise_grad(pcg(wp.uint32(prim.bump_seed) ^ wp.uint32(0x5BD1E995)), q)
    gw = prim.R @ g
    gt = gw - wp.dot(gw, ns) * ns
    return wp.normalize(ns - prim.bump_amplitude * gt)
