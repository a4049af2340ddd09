"""Scene model: the dataclasses a scene file is parsed into.

World frame: right-handed, metres, y up in the procedural scenes. Colours are
linear RGB. Angles in scene files are in degrees.

Only what the DPM scenes need is modelled: diffuse, mirror and dielectric
surfaces, quad area lights and a pinhole camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Union

Vec3 = tuple[float, float, float]


# ---------------------------------------------------------------- materials
@dataclass(frozen=True)
class Diffuse:
    """Lambertian reflector; ``albedo`` in [0, 1] per channel."""

    albedo: Vec3 = (0.8, 0.8, 0.8)
    type: str = "diffuse"


@dataclass(frozen=True)
class Mirror:
    """Perfect specular reflector with RGB ``reflectance`` in [0, 1]."""

    reflectance: Vec3 = (1.0, 1.0, 1.0)
    type: str = "mirror"


@dataclass(frozen=True)
class Dielectric:
    """Smooth dielectric (glass, water): exact Fresnel, index of refraction
    ``ior`` in (1, 10] relative to the outside medium (air), RGB ``transmittance`` in
    [0, 1] applied once per refraction event."""

    ior: float = 1.5
    transmittance: Vec3 = (1.0, 1.0, 1.0)
    # Interface media (docs/render.md "Materials"): ``ior`` is the index on the inside, ``ext_ior`` on the
    # side ng points to; ``absorption`` (1/m, RGB): Beer-Lambert inside. Dumped only when not at the default.
    ext_ior: float = field(default=1.0, metadata={"omit_default": True})
    absorption: Vec3 = field(default=(0.0, 0.0, 0.0), metadata={"omit_default": True})
    type: str = "dielectric"


Material = Union[Diffuse, Mirror, Dielectric]
MATERIALS = {"diffuse": Diffuse, "mirror": Mirror, "dielectric": Dielectric}


@dataclass(frozen=True)
class Bump:
    """Procedural bump map: the shading normal is tilted by the gradient of a
    height field ``amplitude * noise(frequency * p, seed)`` evaluated at the
    object-space hit point ``p``; ``amplitude`` is a slope scale (dimensionless),
    ``frequency`` in 1/m."""

    amplitude: float = 0.1
    frequency: float = 4.0
    seed: int = 0


@dataclass(frozen=True)
class BumpMap:
    """Bitmap bump map, Mitsuba 3's ``bumpmap`` over a ``bitmap`` texture: ``file`` (PNG or
    EXR, relative to the scene's folder) is a height field h(u, v) over the shape's UV
    parameterisation (texel row 0 at v = 0, column 0 at u = 0; PNG values are read raw,
    i.e. 8-bit v / 255, RGB as luminance; EXR channel Y or the luminance of R, G, B). The
    shading normal is ``normalize(cross(dp/du + n scale dh/du, dp/dv + n scale dh/dv))``
    (facing the geometric normal), ``scale`` dimensionless (height units per UV unit become
    metres along n). ``filter``: ``bilinear`` (h interpolated, gradient piecewise) or
    ``nearest`` (gradient zero: no effect, as in Mitsuba); ``wrap``: ``repeat``, ``mirror``,
    ``clamp`` outside [0, 1]. Only shapes with UVs take one: sphere, quad, mesh with UVs."""

    file: str
    scale: float = 1.0
    filter: str = "bilinear"
    wrap: str = "repeat"


BUMP_FILTERS = ("bilinear", "nearest")
BUMP_WRAPS = ("repeat", "mirror", "clamp")


# ------------------------------------------------------------------- shapes
# Every shape carries a material and an optional bump map. ``rotation`` is an
# XYZ Euler rotation in degrees about the shape's own centre.
@dataclass(frozen=True)
class Sphere:
    center: Vec3
    radius: float
    material: Material = Diffuse()
    bump: Optional[Bump] = None
    type: str = "sphere"
    # The frame of the UV parameterisation (XYZ Euler, degrees; Mitsuba's: u = phi / 2 pi about
    # local z from local x, v = theta / pi from local +z); only a bump_map sees it.
    rotation: Vec3 = field(default=(0.0, 0.0, 0.0), metadata={"omit_default": True})
    bump_map: Optional[BumpMap] = None


@dataclass(frozen=True)
class Box:
    """Axis-aligned box of edge lengths ``size`` centred on ``center``, then
    rotated by ``rotation`` (degrees)."""

    center: Vec3
    size: Vec3
    rotation: Vec3 = (0.0, 0.0, 0.0)
    material: Material = Diffuse()
    bump: Optional[Bump] = None
    type: str = "box"


@dataclass(frozen=True)
class Quad:
    """Parallelogram ``corner + u*edge_u + v*edge_v``, u, v in [0, 1]; its
    geometric normal is ``normalize(cross(edge_u, edge_v))``. Two-sided."""

    corner: Vec3
    edge_u: Vec3
    edge_v: Vec3
    material: Material = Diffuse()
    bump: Optional[Bump] = None
    type: str = "quad"
    bump_map: Optional[BumpMap] = None   # UV = (u, v) of corner + u edge_u + v edge_v


@dataclass(frozen=True)
class Cylinder:
    """Closed (capped) cylinder; axis along local y, rotated by ``rotation``."""

    center: Vec3
    radius: float
    height: float
    rotation: Vec3 = (0.0, 0.0, 0.0)
    material: Material = Diffuse()
    bump: Optional[Bump] = None
    type: str = "cylinder"


@dataclass(frozen=True)
class Torus:
    """Torus around local y: ``major_radius`` to the tube centre,
    ``minor_radius`` of the tube; requires minor < major."""

    center: Vec3
    major_radius: float
    minor_radius: float
    rotation: Vec3 = (0.0, 0.0, 0.0)
    material: Material = Diffuse()
    bump: Optional[Bump] = None
    type: str = "torus"


@dataclass(frozen=True)
class Mesh:
    """Triangle mesh from an OBJ or PLY ``file`` (path relative to the scene
    file's folder, which it may not leave), placed by ``scale``, then
    ``rotation`` (degrees), then ``translate``."""

    file: str
    translate: Vec3 = (0.0, 0.0, 0.0)
    rotation: Vec3 = (0.0, 0.0, 0.0)
    scale: float = 1.0
    material: Material = Diffuse()
    bump: Optional[Bump] = None
    type: str = "mesh"
    bump_map: Optional[BumpMap] = None   # UVs from the file: OBJ vt, PLY u/v (s/t, texture_u/v)


Shape = Union[Sphere, Box, Quad, Cylinder, Torus, Mesh]
SHAPES = {"sphere": Sphere, "box": Box, "quad": Quad, "cylinder": Cylinder,
          "torus": Torus, "mesh": Mesh}


# ------------------------------------------------------------------- lights
@dataclass(frozen=True)
class QuadLight:
    """One-sided Lambertian quad area light ``corner + u*edge_u + v*edge_v``,
    emitting into the half-space of ``normalize(cross(edge_u, edge_v))``.

    A file gives either ``power`` (total RGB flux, W) or ``radiance``
    (W m^-2 sr^-1); the loader converts radiance to power with
    ``Phi = L * pi * area``. The model always holds ``power``.
    """

    corner: Vec3
    edge_u: Vec3
    edge_v: Vec3
    power: Vec3
    type: str = "quad"


# ------------------------------------------------------------------- camera
@dataclass(frozen=True)
class Camera:
    """Pinhole camera. ``fov`` is the vertical field of view in degrees, in
    [0.01, 179]; ``width`` x ``height`` pixels (each in [1, 16384]), one shading
    point per pixel. The ranges of every field are in :mod:`.limits`."""

    eye: Vec3
    look_at: Vec3
    up: Vec3 = (0.0, 1.0, 0.0)
    fov: float = 45.0
    width: int = 64
    height: int = 64


@dataclass(frozen=True)
class Scene:
    camera: Camera
    shapes: tuple[Shape, ...]
    lights: tuple[QuadLight, ...]
    name: str = "scene"
    # Folder that relative mesh paths resolve against (not part of the file).
    root: Optional[str] = field(default=None, compare=False, repr=False)
