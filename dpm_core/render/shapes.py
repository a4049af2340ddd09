"""Device records and ray-shape intersection (Warp ``@wp.func`` helpers).

One intersection mechanism (see docs/render.md for the measurement behind it):

* analytic primitives -- sphere, quad, box (slab test in its local frame),
  capped cylinder -- in one flat array of :class:`Prim` records that every ray
  loops over (scenes have at most a few dozen of them);
* one ``wp.Mesh`` BVH, in world space, holding every triangle mesh and every
  torus (tessellated finely with exact vertex normals), queried with
  ``wp.mesh_query_ray``.

All positions and directions are world frame, metres; ray directions are unit
vectors so ``t`` is a distance in metres. The geometric normal ``ng`` is
outward for closed shapes (sphere, box, cylinder, torus, meshes wound
counter-clockwise seen from outside) and ``normalize(cross(edge_u, edge_v))``
for a quad; it decides inside/outside for dielectrics. The shading normal
``ns`` (smooth for triangles, bump-mapped when the shape has a bump map) always
lies in the same hemisphere as ``ng``.
"""

from __future__ import annotations

import warp as wp

PRIM_SPHERE = wp.constant(0)
PRIM_QUAD = wp.constant(1)
PRIM_BOX = wp.constant(2)
PRIM_CYLINDER = wp.constant(3)
PRIM_MESH = wp.constant(4)   # triangles live in the BVH; the record holds frame, material, bump

MAT_DIFFUSE = wp.constant(0)
MAT_MIRROR = wp.constant(1)
MAT_DIELECTRIC = wp.constant(2)

T_MAX = wp.constant(1.0e20)


@wp.struct
class Prim:
    """One scene shape. ``center`` + ``R`` (local -> world rotation) define object
    space (a quad's corner and the frame (edge_u, normal, ...)). ``size``: sphere
    (radius, -, -); box half extents; cylinder (radius, half height, -).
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
    mesh: wp.uint64                       # wp.Mesh id (valid only when has_mesh == 1)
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
    """Closest intersection. ``prim`` < 0 means the ray escaped."""

    prim: int
    t: float
    p: wp.vec3
    ng: wp.vec3
    ns: wp.vec3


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


@wp.func
def intersect_prim(prim: Prim, o: wp.vec3, d: wp.vec3):
    """Dispatch on the primitive kind; world-space ray, returns t > 0 or -1."""
    if prim.kind == PRIM_SPHERE:
        return intersect_sphere(prim.center, prim.size[0], o, d)
    if prim.kind == PRIM_QUAD:
        return intersect_quad(prim, o, d)
    RT = wp.transpose(prim.R)
    ol = RT @ (o - prim.center)
    dl = RT @ d
    if prim.kind == PRIM_BOX:
        return intersect_box(prim.size, ol, dl)
    if prim.kind == PRIM_CYLINDER:
        return intersect_cylinder(prim.size[0], prim.size[1], ol, dl)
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
    else:
        rho = wp.sqrt(pl[0] * pl[0] + pl[2] * pl[2])
        if wp.abs(wp.abs(pl[1]) - prim.size[1]) < wp.abs(rho - prim.size[0]):
            nl = wp.vec3(0.0, wp.sign(pl[1]), 0.0)
        else:
            nl = wp.vec3(pl[0] / rho, 0.0, pl[2] / rho)
    return prim.R @ nl


# ---------------------------------------------------------------- bump map
@wp.func
def bump_normal(prim: Prim, p: wp.vec3, ns: wp.vec3):
    """Tilt the shading normal ``ns`` by the surface gradient of the height field
    ``h(p) = amplitude / frequency * noise(frequency * p_obj)`` (p_obj: object space,
    metres), i.e. a slope of ``amplitude * grad noise``. A pure function of the
    object-space point, so the same point always gets the same normal. Central
    differences of Warp's Perlin noise (step 5e-3 noise cells)."""
    state = wp.rand_init(prim.bump_seed)
    q = (wp.transpose(prim.R) @ (p - prim.center)) * prim.bump_frequency
    h = 5.0e-3
    g = wp.vec3(0.0, 0.0, 0.0)
    for i in range(3):
        e = wp.vec3(0.0, 0.0, 0.0)
        e[i] = h
        g[i] = (wp.noise(state, q + e) - wp.noise(state, q - e)) / (2.0 * h)
    gw = prim.R @ g
    gt = gw - wp.dot(gw, ns) * ns
    return wp.normalize(ns - prim.bump_amplitude * gt)


# ------------------------------------------------------------ the whole scene
@wp.func
def intersect_scene(scene: SceneData, o: wp.vec3, d: wp.vec3):
    """Closest hit of the ray ``o + t d`` (world, unit ``d``, t > 0) over the analytic
    primitives and the triangle BVH."""
    hit = Hit()
    hit.prim = -1
    hit.t = T_MAX
    for i in range(scene.n_analytic):
        t = intersect_prim(scene.prims[i], o, d)
        if t > 0.0 and t < hit.t:
            hit.t = t
            hit.prim = i
    face = int(-1)
    bu = float(0.0)
    bv = float(0.0)
    if scene.has_mesh == 1:
        q = wp.mesh_query_ray(scene.mesh, o, d, hit.t)
        if q.result and q.t > 0.0:
            hit.t = q.t
            face = q.face
            bu = q.u
            bv = q.v
            hit.ng = q.normal
            hit.prim = scene.face_prim[face]
    if hit.prim < 0:
        return hit
    prim = scene.prims[hit.prim]
    hit.p = o + hit.t * d
    if face >= 0:
        i0 = scene.mesh_indices[3 * face]
        i1 = scene.mesh_indices[3 * face + 1]
        i2 = scene.mesh_indices[3 * face + 2]
        # warp barycentrics: p = u * v0 + v * v1 + (1 - u - v) * v2
        n = (bu * scene.mesh_normals[i0] + bv * scene.mesh_normals[i1]
             + (1.0 - bu - bv) * scene.mesh_normals[i2])
        if wp.length_sq(n) > 0.0:
            hit.ns = wp.normalize(n)
        else:
            hit.ns = hit.ng
        if wp.dot(hit.ns, hit.ng) < 0.0:
            hit.ns = -hit.ns
    else:
        if prim.kind == PRIM_SPHERE:
            # re-project onto the surface: removes the float error of o + t d
            hit.p = prim.center + prim.size[0] * wp.normalize(hit.p - prim.center)
        hit.ng = prim_normal(prim, hit.p)
        hit.ns = hit.ng
    if prim.bump_amplitude > 0.0:
        hit.ns = bump_normal(prim, hit.p, hit.ns)
    return hit


@wp.func
def spawn_origin(scene: SceneData, p: wp.vec3, ng: wp.vec3, w: wp.vec3):
    """Origin for a ray leaving surface point ``p`` in direction ``w``: offset by
    ``eps`` along the geometric normal, to the side ``w`` goes to, so the new ray
    cannot hit the surface it starts on (also inside a dielectric)."""
    if wp.dot(w, ng) >= 0.0:
        return p + scene.eps * ng
    return p - scene.eps * ng
