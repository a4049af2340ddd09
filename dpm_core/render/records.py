"""Device records of a scene (``@wp.struct``) and the constants that tag them.

Every kernel of the renderer takes one :class:`SceneData`. All positions and directions are
world frame, metres; ray directions are unit vectors so ``t`` is a distance in metres (see
docs/render.md, "Frames and units").
"""

from __future__ import annotations

import warp as wp

from .bvh import Bvh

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
    MAT_DIELECTRIC (color = transmittance per refraction; ``ior`` the index inside,
    ``ext_ior`` the index on the side ``ng`` points to; ``sigma`` the Beer-Lambert
    absorption coefficient inside, RGB 1/m, and ``absorbing`` = 1 iff it is not zero)."""

    kind: int
    color: wp.vec3
    ior: float
    ext_ior: float
    sigma: wp.vec3
    absorbing: int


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


WRAP_REPEAT = wp.constant(0)
WRAP_MIRROR = wp.constant(1)
WRAP_CLAMP = wp.constant(2)
FILTER_BILINEAR = wp.constant(0)
FILTER_NEAREST = wp.constant(1)


@wp.struct
class BumpTexture:
    """A bitmap bump map's height texture: ``width`` x ``height`` texels at
    ``SceneData.texels[offset:]``, row-major, row 0 at v = 0; ``scale`` multiplies the UV
    gradient; ``filter`` FILTER_*, ``wrap`` WRAP_*."""

    offset: int
    width: int
    height: int
    scale: float
    filter: int
    wrap: int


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
    # Bitmap bump maps; read only by the kernel variants built for them (dummies otherwise,
    # prim_bump_map all -1): prim -> bump_maps index or -1, the texels, and for meshes the world vertices
    # (barycentrics of a hit) and the UV of every triangle corner (3 per face).
    prim_bump_map: wp.array(dtype=wp.int32)
    bump_maps: wp.array(dtype=BumpTexture)
    texels: wp.array(dtype=float)
    mesh_points: wp.array(dtype=wp.vec3)
    mesh_uvs: wp.array(dtype=wp.vec2)


@wp.struct
class Hit:
    """Closest intersection. ``prim`` < 0 means the ray escaped; ``face`` >= 0: a mesh triangle."""

    prim: int
    t: float
    p: wp.vec3
    ng: wp.vec3
    ns: wp.vec3
    face: int
