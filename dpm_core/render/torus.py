"""Ray-torus intersection in float64: the quartic's nearest root by root isolation through its
derivatives (Yuksel, HPG 2022), and the torus's core-circle point for normals and re-projection.

Torus frame: centre at the origin, axis local y, metres; ``R`` = major radius (ring), ``r`` =
minor radius (tube). docs/render.md ("Torus") gives the method and its error bounds.
"""

from __future__ import annotations

import warp as wp

_TORUS_MAX_ITER = wp.constant(60)      # safeguarded Newton/bisection steps per bracket (bound)
_TORUS_TOL = wp.constant(wp.float64(1.0e-13))  # step size that ends a bracket search, units of R + r


@wp.func
def _poly4(c4: wp.float64, c3: wp.float64, c2: wp.float64, c1: wp.float64, c0: wp.float64, x: wp.float64):
    return (((c4 * x + c3) * x + c2) * x + c1) * x + c0


@wp.func
def _dpoly4(c4: wp.float64, c3: wp.float64, c2: wp.float64, c1: wp.float64, x: wp.float64):
    return ((wp.float64(4.0) * c4 * x + wp.float64(3.0) * c3) * x + wp.float64(2.0) * c2) * x + c1


@wp.func
def _bracketed_root(c4: wp.float64, c3: wp.float64, c2: wp.float64, c1: wp.float64, c0: wp.float64,
                    lo: wp.float64, hi: wp.float64, f_lo: wp.float64):
    """The root of ``c4 x^4 + ... + c0`` in ``[lo, hi]``, where the polynomial is monotonic
    and changes sign (``f_lo`` = its value at ``lo``). Newton from the midpoint, a Newton
    step that leaves the current bracket is replaced by bisection, and every iterate
    shrinks the bracket, so it cannot diverge; it ends when a step is below the tolerance
    (quadratic convergence: typically 4-7 steps) or after _TORUS_MAX_ITER steps."""
    a = lo
    b = hi
    neg_lo = f_lo < wp.float64(0.0)
    x = wp.float64(0.5) * (a + b)
    for _it in range(_TORUS_MAX_ITER):
        fx = _poly4(c4, c3, c2, c1, c0, x)
        if fx == wp.float64(0.0):
            return x
        if (fx < wp.float64(0.0)) == neg_lo:
            a = x
        else:
            b = x
        xn = wp.float64(0.5) * (a + b)
        dfx = _dpoly4(c4, c3, c2, c1, x)
        if dfx != wp.float64(0.0):
            xt = x - fx / dfx
            if xt > a and xt < b:
                xn = xt
        if wp.abs(xn - x) <= _TORUS_TOL:
            return xn
        x = xn
    return x


@wp.func
def intersect_torus(R_major: float, r_minor: float, o_local: wp.vec3d, d_local: wp.vec3d, t_min: float):
    """Nearest ``t > t_min`` of the ray ``o_local + t d_local`` (torus frame: centre at the
    origin, axis y; ``d_local`` unit) with the torus
    ``(|p|^2 + R^2 - r^2)^2 = 4 R^2 (p_x^2 + p_z^2)``, -1 on a miss. All in float64.

    1. Scale by ``1 / (R + r)`` (the torus fits the unit sphere) and clip the ray to the
       bounding sphere ``|p| <= 1`` and slab ``|p_y| <= r``, both padded by ``r / 1024``
       so the interval ends lie off the surface: ``[lo, hi]``, ``lo >= t_min``. A ray
       missing either is rejected without a quartic.
    2. Move the origin to ``o + lo d`` (inside the bound, so every coefficient is O(1)
       whatever the ray's distance) and form the quartic ``f(u)``, ``u in [0, hi - lo]``.
    3. Root isolation through the derivatives (Yuksel, "High-performance polynomial root
       finding for graphics", HPG 2022): the roots of the quadratic ``f''`` (closed form)
       split ``[0, L]`` into pieces where the cubic ``f'`` is monotonic, so each piece holds
       at most one root of ``f'``, found by bracketed Newton; those critical points split
       ``[0, L]`` into pieces where ``f`` is monotonic, and the first piece whose ends differ
       in sign holds the nearest root, again found by bracketed Newton. The pieces are
       walked left to right and the search stops at the first root.

    No root can be missed except within rounding of a tangency (a double root whose
    extremum ``f(c)`` is below the float64 evaluation noise, ~1e-15 of ``(R + r)^4``):
    a grazing ray then hits or misses at the tangent point, which is the same ray within
    rounding. Root accuracy is ~1e-14 (R + r) / cos(incidence) for a crossing ray.

    Why one long function (~130 lines): steps 1-3 are one float64 pipeline whose state (the
    scaled ray, the interval, five coefficients, the piece ends) every step reads; split into
    functions, each would take a dozen float64 arguments and the order of the steps above
    would no longer be visible in one place. Warp inlines it either way."""
    zero = wp.float64(0.0)
    one = wp.float64(1.0)
    k = one / (wp.float64(R_major) + wp.float64(r_minor))
    Rs = wp.float64(R_major) * k
    rs = wp.float64(r_minor) * k
    o = o_local * k
    d = d_local
    a2 = wp.dot(d, d)
    # bounding sphere and slab, padded by rs / 1024 so that the search interval never
    # starts or ends on the surface (both touch the torus: the slab along the top and
    # bottom circles, the sphere along the outer equator)
    pad = rs * wp.float64(1.0 / 1024.0)
    rb = one + pad
    b = wp.dot(o, d)
    fch = o - (b / a2) * d
    disc = a2 * (rb * rb - wp.dot(fch, fch))
    if disc <= zero:
        return -1.0
    sq = wp.sqrt(disc)
    q = -b - sq
    if b < zero:
        q = -b + sq
    t0 = q / a2
    t1 = (wp.dot(o, o) - rb * rb) / q
    if t0 > t1:
        tmp = t0
        t0 = t1
        t1 = tmp
    ys = rs + pad
    if d[1] != zero:
        ya = (-ys - o[1]) / d[1]
        yb = (ys - o[1]) / d[1]
        t0 = wp.max(t0, wp.min(ya, yb))
        t1 = wp.min(t1, wp.max(ya, yb))
    elif wp.abs(o[1]) > ys:
        return -1.0
    lo = wp.max(t0, wp.float64(t_min) * k)
    hi = t1
    if not (lo < hi):
        return -1.0
    # quartic in u = t - lo, origin shifted into the bound
    p = o + lo * d
    bb = wp.dot(p, d)
    K = wp.dot(p, p) + Rs * Rs - rs * rs
    e = d[0] * d[0] + d[2] * d[2]
    g = p[0] * d[0] + p[2] * d[2]
    h = p[0] * p[0] + p[2] * p[2]
    four_R2 = wp.float64(4.0) * Rs * Rs
    c4 = a2 * a2
    c3 = wp.float64(4.0) * a2 * bb
    c2 = wp.float64(4.0) * bb * bb + wp.float64(2.0) * a2 * K - four_R2 * e
    c1 = wp.float64(4.0) * bb * K - wp.float64(2.0) * four_R2 * g
    c0 = K * K - four_R2 * h
    L = hi - lo
    # f'' = A u^2 + B u + C: its roots in (0, L) bound the monotonic pieces of f'
    A = wp.float64(12.0) * c4
    B = wp.float64(6.0) * c3
    C = wp.float64(2.0) * c2
    ends = wp.vec4d(zero, L, L, L)
    n_pieces = int(1)
    disc2 = B * B - wp.float64(4.0) * A * C
    if disc2 > zero:
        sq2 = wp.sqrt(disc2)
        q2 = wp.float64(-0.5) * (B - sq2)
        if B > zero:
            q2 = wp.float64(-0.5) * (B + sq2)
        r1 = q2 / A
        r2 = C / q2
        if r1 > r2:
            tmp = r1
            r1 = r2
            r2 = tmp
        if r1 > zero and r1 < L:
            ends[n_pieces] = r1
            n_pieces += 1
        if r2 > zero and r2 < L:
            ends[n_pieces] = r2
            n_pieces += 1
    # f' = 4 c4 u^3 + 3 c3 u^2 + 2 c2 u + c1 (as a quartic with leading coefficient 0)
    d3 = wp.float64(4.0) * c4
    d2 = wp.float64(3.0) * c3
    d1 = wp.float64(2.0) * c2
    u_a = zero
    f_a = c0
    if f_a == zero:
        return wp.float32((lo + u_a) / k)
    pa = zero
    dpa = c1
    for j in range(n_pieces):
        pb = ends[j + 1]
        dpb = _poly4(zero, d3, d2, d1, c1, pb)
        if (dpa < zero) != (dpb < zero) and dpa != zero and dpb != zero:
            cr = _bracketed_root(zero, d3, d2, d1, c1, pa, pb, dpa)
            f_c = _poly4(c4, c3, c2, c1, c0, cr)
            if f_c == zero:
                return wp.float32((lo + cr) / k)
            if (f_c < zero) != (f_a < zero):
                u = _bracketed_root(c4, c3, c2, c1, c0, u_a, cr, f_a)
                return wp.float32((lo + u) / k)
            u_a = cr
            f_a = f_c
        pa = pb
        dpa = dpb
    f_b = _poly4(c4, c3, c2, c1, c0, L)
    if f_b == zero or (f_b < zero) != (f_a < zero):
        u = _bracketed_root(c4, c3, c2, c1, c0, u_a, L, f_a)
        return wp.float32((lo + u) / k)
    return -1.0


@wp.func
def torus_tube_center(R_major: float, pl: wp.vec3):
    """Nearest point of the torus's core circle (radius ``R_major`` in the local xz plane)
    to the local point ``pl``."""
    rho = wp.sqrt(pl[0] * pl[0] + pl[2] * pl[2])
    if rho > 0.0:
        return wp.vec3(pl[0], 0.0, pl[2]) * (R_major / rho)
    return wp.vec3(R_major, 0.0, 0.0)
