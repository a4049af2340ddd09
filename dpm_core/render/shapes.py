"""Device records and ray-shape intersection (Warp ``@wp.func`` helpers).

One intersection mechanism (see docs/render.md for the measurement behind it):

* analytic primitives -- sphere, quad, box (slab test in its local frame),
  capped cylinder, torus (float64 quartic, roots isolated through its
  derivatives) -- in one flat array of :class:`Prim` records that every ray
  loops over (scenes have at most a few dozen of them);
* one triangle BVH (:mod:`.bvh`: binned SAH, watertight closest-hit traversal),
  in world space, holding every triangle mesh (OBJ/PLY). Procedural scenes need
  no BVH.

All positions and directions are world frame, metres; ray directions are unit
vectors so ``t`` is a distance in metres. The geometric normal ``ng`` is
outward for closed shapes (sphere, box, cylinder, torus, meshes wound
counter-clockwise seen from outside) and ``normalize(cross(edge_u, edge_v))``
for a quad; it decides inside/outside for dielectrics. The shading normal
``ns`` (smooth for triangles, bump-mapped when the shape has a bump map) always
lies in the same hemisphere as ``ng``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import warp as wp

from .bvh import Bvh, bvh_closest
from .sampling import pcg

PRIM_SPHERE = wp.constant(0)
PRIM_QUAD = wp.constant(1)
PRIM_BOX = wp.constant(2)
PRIM_CYLINDER = wp.constant(3)
PRIM_MESH = wp.constant(4)   # triangles live in the BVH; the record holds frame, material, bump
PRIM_TORUS = wp.constant(5)

MAT_DIFFUSE = wp.constant(0)
MAT_MIRROR = wp.constant(1)
MAT_DIELECTRIC = wp.constant(2)

T_MAX = wp.constant(1.0e20)
# a hit closer than TORUS_T_MIN_EPS * eps to the ray origin is the surface the ray starts on
TORUS_T_MIN_EPS = wp.constant(0.1)


@wp.struct
class Prim:
    """One scene shape. ``center`` + ``R`` (local -> world rotation) define object
    space (a quad's corner and the frame (edge_u, normal, ...)). ``size``: sphere
    (radius, -, -); box half extents; cylinder (radius, half height, -); torus
    (major radius, minor radius, -), axis local y.
    ``w`` = cross(edge_u, edge_v) / |cross|^2 (quad barycentrics)."""

    kind: int
    center: wp.vec3
    R: wp.mat33
    size: wp.vec3
    edge_u: wp.vec3
    edge_v: wp.vec3
    normal: wp.vec3
    w: wp.vec3
    material: int
    thin: int               # 1: zero-thickness surface (quad): dielectric acts as a thin pane
    bump_amplitude: float   # 0: no bump map
    bump_frequency: float   # 1/m
    bump_seed: int


@wp.struct
class Material:
    """``kind``: MAT_DIFFUSE (color = albedo), MAT_MIRROR (color = reflectance),
    MAT_DIELECTRIC (color = transmittance per refraction, ior relative to air)."""

    kind: int
    color: wp.vec3
    ior: float


@wp.struct
class Light:
    """One-sided Lambertian quad ``corner + u edge_u + v edge_v`` emitting along
    ``normal``; ``Phi`` is the flux a path starts with when this light is chosen:
    ``power / p_light`` (W), with ``p_light`` proportional to the light's RGB sum."""

    corner: wp.vec3
    edge_u: wp.vec3
    edge_v: wp.vec3
    normal: wp.vec3
    Phi: wp.vec3


@wp.struct
class SceneData:
    prims: wp.array(dtype=Prim)
    n_analytic: int                       # prims[0:n_analytic] are intersected analytically
    materials: wp.array(dtype=Material)
    bvh: Bvh                              # every triangle (valid only when has_mesh == 1)
    has_mesh: int
    mesh_normals: wp.array(dtype=wp.vec3)  # smooth per-vertex normals, world
    mesh_indices: wp.array(dtype=wp.int32)  # 3 per face
    face_prim: wp.array(dtype=wp.int32)     # face -> index into prims
    lights: wp.array(dtype=Light)
    light_cdf: wp.array(dtype=float)        # inclusive CDF of light selection
    n_lights: int
    eps: float                              # ray-origin offset along ng, metres


@wp.struct
class Hit:
    """Closest intersection. ``prim`` < 0 means the ray escaped; ``face`` >= 0: a mesh triangle."""

    prim: int
    t: float
    p: wp.vec3
    ng: wp.vec3
    ns: wp.vec3
    face: int


# ------------------------------------------------------------ primitives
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


# ------------------------------------------------------------------ torus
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
    rounding. Root accuracy is ~1e-14 (R + r) / cos(incidence) for a crossing ray."""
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


# ---------------------------------------------------------------- bump map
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
    analytic (``gradient_noise_grad``): on an H100 the six noise evaluations of a central
    difference made bump maps the tracer's largest cost."""
    q = (wp.transpose(prim.R) @ (p - prim.center)) * prim.bump_frequency
    g = gradient_noise_grad(pcg(wp.uint32(prim.bump_seed) ^ wp.uint32(0x5BD1E995)), q)
    gw = prim.R @ g
    gt = gw - wp.dot(gw, ns) * ns
    return wp.normalize(ns - prim.bump_amplitude * gt)


# ------------------------------------------------------------ the whole scene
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
    only at specular hits, the only ones whose directions use it (central-difference bump
    normals at every hit made bump-mapped scenes 3.6-4.4x slower on an H100)."""
    if prim.bump_amplitude > 0.0:
        return bump_normal(prim, hit.p, hit.ns)
    return hit.ns


@dataclass(frozen=True)
class SurfaceFunctions:
    """The scene-intersection functions of one kernel variant (see :func:`surface_functions`)."""

    closest_analytic: wp.Function
    intersect_surface: wp.Function
    intersect_scene: wp.Function


@functools.cache
def surface_functions(torus: bool) -> SurfaceFunctions:
    """The scene-intersection functions (``intersect_prim`` is internal to them), compiled
    with (``torus=True``: any scene) or without the torus's float64 root finder. Registers are
    allocated per kernel for its worst path, and that solver alone needs 82 of them: the photon
    tracer takes 167 registers per thread with it and 128 without (ptxas, sm_90;
    ``benchmarks/regs.py``), i.e. 8 or 16 resident warps per SM. A kernel for a scene without
    tori calls the ``torus=False`` set (the photon tracer does);
    the module-level names below are the ``torus=True`` set."""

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
        primitives and the triangle BVH; ``ns`` without the bump map (see ``shading_normal``).
        Three steps, which the wavefront photon schedule runs as separate kernels."""
        hit = closest_mesh(scene, o, d, closest_analytic(scene, o, d))
        return finish_analytic(scene, o, d, hit)

    @wp.func
    def intersect_scene(scene: SceneData, o: wp.vec3, d: wp.vec3):
        """``intersect_surface`` with the bump-mapped shading normal in ``ns``."""
        hit = intersect_surface(scene, o, d)
        if hit.prim >= 0:
            hit.ns = shading_normal(scene.prims[hit.prim], hit)
        return hit

    return SurfaceFunctions(closest_analytic, intersect_surface, intersect_scene)


_any_scene = surface_functions(True)
closest_analytic = _any_scene.closest_analytic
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
