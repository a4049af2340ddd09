"""Specular optics (Warp ``@wp.func`` helpers): reflection, refraction, Fresnel.

Conventions: ``d`` is the direction of travel of the arriving ray (unit, world),
so ``wo = -d``; ``ng``/``ns`` are the geometric/shading normals of the hit as
returned by ``intersect_scene`` (outward). ``eta`` is the ratio of the indices
of refraction, transmitted side over incident side.

Shading normals (smooth triangles, bump maps) give the reflected/refracted
directions; the geometric normal decides the side (entering vs leaving a
dielectric) and vetoes directions that would end up on the wrong side of the
real surface, in which case the geometric normal is used instead.
"""

from __future__ import annotations

import warp as wp


@wp.func
def reflect(d: wp.vec3, n: wp.vec3):
    """Mirror direction of travel ``d`` about the normal ``n`` (either orientation)."""
    return d - 2.0 * wp.dot(d, n) * n


@wp.func
def fresnel_dielectric(cos_i: float, eta: float):
    """Exact unpolarised Fresnel reflectance of a smooth dielectric interface.
    ``cos_i`` > 0: cosine of the incident angle; ``eta`` = n_t / n_i. Returns 1 at
    total internal reflection."""
    c = wp.clamp(cos_i, 0.0, 1.0)
    sin2_t = (1.0 - c * c) / (eta * eta)
    if sin2_t >= 1.0:
        return 1.0
    cos_t = wp.sqrt(1.0 - sin2_t)
    r_par = (eta * c - cos_t) / (eta * c + cos_t)
    r_perp = (c - eta * cos_t) / (c + eta * cos_t)
    return 0.5 * (r_par * r_par + r_perp * r_perp)


@wp.func
def refract(d: wp.vec3, n: wp.vec3, eta: float):
    """Refracted direction of travel (Snell) for ``d`` arriving against ``n``
    (``dot(d, n)`` < 0), ``eta`` = n_t / n_i. Zero vector at total internal reflection."""
    cos_i = -wp.dot(d, n)
    sin2_t = (1.0 - cos_i * cos_i) / (eta * eta)
    if sin2_t >= 1.0:
        return wp.vec3(0.0, 0.0, 0.0)
    cos_t = wp.sqrt(1.0 - sin2_t)
    return wp.normalize(d / eta + (cos_i / eta - cos_t) * n)


@wp.func
def mirror_direction(d: wp.vec3, ng: wp.vec3, ns: wp.vec3):
    """Reflected direction about the shading normal, falling back to the geometric
    normal if the result would pass through the surface."""
    wr = reflect(d, ns)
    if wp.dot(wr, ng) * wp.dot(d, ng) >= 0.0:
        wr = reflect(d, ng)
    return wr


@wp.func
def interface_event(d: wp.vec3, ng: wp.vec3, ns: wp.vec3, ior: float, ext_ior: float, thin: int):
    """Both branches of a smooth dielectric interface between the medium of index ``ior`` (the
    inside) and that of index ``ext_ior`` (the side ``ng`` points to).

    Returns ``(F, wr, wt)``: the probability of reflection and the reflected and
    transmitted directions of travel. ``entering`` is decided by the geometric
    normal: ``dot(d, ng) < 0`` means the ray enters the inside, ``eta = ior / ext_ior``;
    otherwise it leaves, ``eta = ext_ior / ior``. A ``thin`` surface (a quad) is a
    zero-thickness pane of ``ior`` in ``ext_ior``: ``wt = d`` and ``F = 2R / (1 + R)``,
    the reflectance of a non-absorbing slab summed over its internal reflections. At total
    internal reflection ``F = 1``.
    """
    entering = wp.dot(d, ng) < 0.0
    ng_f = ng
    ns_f = ns
    eta = ior / ext_ior  # ext_ior = 1: exactly ior (the photons of air-only scenes keep their bytes)
    if not entering:
        ng_f = -ng
        ns_f = -ns
        eta = ext_ior / ior
    cos_i = -wp.dot(d, ns_f)
    if cos_i <= 0.0:
        ns_f = ng_f
        cos_i = -wp.dot(d, ng_f)
    wr = reflect(d, ns_f)
    if wp.dot(wr, ng_f) <= 0.0:
        wr = reflect(d, ng_f)
    if thin == 1:
        R = fresnel_dielectric(cos_i, ior / ext_ior)
        return 2.0 * R / (1.0 + R), wr, d
    F = fresnel_dielectric(cos_i, eta)
    wt = wp.vec3(0.0, 0.0, 0.0)
    if F < 1.0:
        wt = refract(d, ns_f, eta)
        if wp.dot(wt, ng_f) >= 0.0:
            wt = refract(d, ng_f, eta)
            F = fresnel_dielectric(-wp.dot(d, ng_f), eta)
        if wp.length_sq(wt) == 0.0:
            F = 1.0
    return F, wr, wt


@wp.func
def dielectric_event(d: wp.vec3, ng: wp.vec3, ns: wp.vec3, ior: float, thin: int):
    """:func:`interface_event` with air outside (``ext_ior = 1``)."""
    return interface_event(d, ng, ns, ior, 1.0, thin)


@wp.func
def beer_lambert(beta: wp.vec3, sigma: wp.vec3, t: float):
    """Throughput ``beta`` after a distance ``t`` (m) through a medium of absorption
    coefficient ``sigma`` (RGB, 1/m): ``beta * exp(-sigma t)`` per channel."""
    return wp.vec3(beta[0] * wp.exp(-sigma[0] * t), beta[1] * wp.exp(-sigma[1] * t), beta[2] * wp.exp(-sigma[2] * t))


@wp.func
def medium_after(medium: int, material: int, absorbing: int, thin: int, d: wp.vec3, wi: wp.vec3, ng: wp.vec3):
    """The absorbing medium (a material index, -1: none) a ray is in after an event at a
    dielectric surface of ``material``: crossing into its inside (``dot(wi, ng) < 0`` after
    arriving from the outside) enters it, crossing out leaves to a clear outside; a
    reflection, or passing a zero-thickness pane, stays where it was."""
    if thin == 1:
        return medium
    crossed = wp.dot(d, ng) * wp.dot(wi, ng) > 0.0
    if not crossed:
        return medium
    if wp.dot(wi, ng) < 0.0 and absorbing == 1:
        return material
    return -1
