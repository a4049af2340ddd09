"""Random numbers and direction sampling (Warp ``@wp.func`` helpers).

Random numbers are counter based: the ``dim``-th uniform of path ``path`` under
``seed`` is a hash of ``(seed, path, dim)``, so a photon path depends only on
its index and the seed, never on thread scheduling or on how the paths are
split into launches. For fixed ``(seed, dim)`` the map ``path -> value`` is a
bijection of 32-bit integers (PCG hash, Jarzynski & Olano 2020, composed with
xor), so no two paths of one run share a random sequence; Warp's own
``rand_init(seed, offset)`` iterates one 32-bit state, whose chains overlap
between paths at the ~1e9-path scale of the ground truth.
"""

from __future__ import annotations

import warp as wp


_PCG_MUL = wp.constant(wp.uint32(747796405))
_PCG_INC = wp.constant(wp.uint32(2891336453))
_PCG_OUT = wp.constant(wp.uint32(277803737))
_GOLDEN = wp.constant(wp.uint32(0x9E3779B9))


@wp.func
def pcg(x: wp.uint32):
    """PCG-RXS-M-XS hash: a bijection of 32-bit integers."""
    b = x * _PCG_MUL + _PCG_INC
    c = ((b >> ((b >> wp.uint32(28)) + wp.uint32(4))) ^ b) * _PCG_OUT
    return (c >> wp.uint32(22)) ^ c


@wp.func
def seed_key(seed: wp.uint32):
    """Per-run key from the user seed (taken modulo 2^32)."""
    return pcg(seed ^ _GOLDEN)


@wp.func
def rand_uniform(key: wp.uint32, path: wp.uint32, dim: int):
    """Uniform in [0, 1) (24 bits): the ``dim``-th number of path ``path``."""
    h = pcg(path ^ pcg(key + wp.uint32(dim)))
    h = pcg(h + key)
    return float(h >> wp.uint32(8)) * (1.0 / 16777216.0)


@wp.func
def onb_from_normal(n: wp.vec3):
    """Orthonormal tangents (t, b) with (t, b, n) right handed (Duff et al. 2017)."""
    s = wp.where(n[2] >= 0.0, 1.0, -1.0)
    a = -1.0 / (s + n[2])
    b = n[0] * n[1] * a
    t = wp.vec3(1.0 + s * n[0] * n[0] * a, s * b, -s * n[0])
    bt = wp.vec3(b, s + n[1] * n[1] * a, -n[1])
    return t, bt


@wp.func
def sample_cosine_hemisphere(n: wp.vec3, u1: float, u2: float):
    """Unit direction about ``n`` with pdf cos(theta)/pi (Malley's method)."""
    r = wp.sqrt(u1)
    phi = 2.0 * wp.pi * u2
    z = wp.sqrt(wp.max(0.0, 1.0 - u1))
    t, b = onb_from_normal(n)
    return wp.normalize(r * wp.cos(phi) * t + r * wp.sin(phi) * b + z * n)
