"""Scene upload: a :class:`~dpm_core.scene.model.Scene` -> device arrays.

Sphere, quad, box, cylinder and torus become analytic :class:`~.records.Prim`
records; triangle meshes (OBJ/PLY) go into one world-space triangle BVH (the project's
own, :mod:`.bvh`), so a procedural scene has no BVH at all
(``SceneBuildOptions(analytic=False)`` tessellates every shape into the BVH, for comparisons
and the mechanism benchmark). See docs/render.md for the why.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path

import numpy as np
import warp as wp

from ..errors import InputError
from ..scene import model as m
from ..scene.io import scene_hash
from ..scene.meshfile import load_mesh
from ..scene.meshuv import load_mesh_uv
from ..scene.texture import load_height_map
from . import geometry as geo
from .bvh import build_bvh, empty_bvh, upload_bvh
from .records import (FILTER_BILINEAR, FILTER_NEAREST, MAT_DIELECTRIC, MAT_DIFFUSE, MAT_MIRROR, PRIM_BOX,
                      PRIM_CYLINDER, PRIM_MESH, PRIM_QUAD, PRIM_SPHERE, PRIM_TORUS, WRAP_CLAMP, WRAP_MIRROR,
                      WRAP_REPEAT, BumpTexture, Light, Material, Prim, SceneData)


@dataclass
class DeviceScene:
    """A scene resident on one Warp device. ``data`` is the struct every kernel takes;
    the other fields keep its arrays alive and describe what was built."""

    scene: m.Scene
    device: str
    data: SceneData
    n_analytic: int
    n_triangles: int
    total_power: np.ndarray          # RGB W, sum over lights
    eps: float                       # ray-origin offset, metres
    has_torus: bool = False          # selects the photon tracer's kernel variant
    has_bump_map: bool = False       # a bitmap bump map: selects the kernel variants with UVs
    scene_hash: str = ""
    _keep: list = field(default_factory=list, repr=False)


def _material_record(mat: m.Material) -> Material:
    r = Material()
    r.ext_ior, r.sigma, r.absorbing = 1.0, wp.vec3(0.0, 0.0, 0.0), 0
    if isinstance(mat, m.Diffuse):
        r.kind, r.color, r.ior = MAT_DIFFUSE, wp.vec3(*mat.albedo), 1.0
    elif isinstance(mat, m.Mirror):
        r.kind, r.color, r.ior = MAT_MIRROR, wp.vec3(*mat.reflectance), 1.0
    elif isinstance(mat, m.Dielectric):
        r.kind, r.color, r.ior = MAT_DIELECTRIC, wp.vec3(*mat.transmittance), float(mat.ior)
        r.ext_ior, r.sigma = float(mat.ext_ior), wp.vec3(*mat.absorption)
        r.absorbing = int(any(c > 0 for c in mat.absorption))
    else:
        raise TypeError(f"unknown material {mat!r}")
    return r


def _prim(kind: int, center, R, material: int, bump: m.Bump | None, size=(0.0, 0.0, 0.0)) -> Prim:
    p = Prim()
    p.kind = int(kind)
    p.center = wp.vec3(*np.asarray(center, np.float64))
    p.R = wp.mat33(*np.asarray(R, np.float64).ravel())
    p.size = wp.vec3(*size)
    p.edge_u = p.edge_v = p.normal = p.w = wp.vec3(0.0, 0.0, 0.0)
    p.material = material
    p.thin = 0
    p.bump_amplitude = float(bump.amplitude) if bump is not None else 0.0
    p.bump_frequency = float(bump.frequency) if bump is not None else 1.0
    p.bump_seed = int(bump.seed) if bump is not None else 0
    return p


def _quad_frame(eu: np.ndarray, ev: np.ndarray):
    n = np.cross(eu, ev)
    nh = n / np.linalg.norm(n)
    x = eu / np.linalg.norm(eu)
    return n, nh, np.stack([x, nh, np.cross(x, nh)], axis=1)


def _mesh_shape_local(shape: m.Shape, root: str | None, n_minor: int):
    """Local-frame triangles of a tessellated shape: (vertices, faces, normals, center, R)."""
    if isinstance(shape, m.Mesh):
        path = Path(root) / shape.file if root is not None else Path(shape.file)
        v, f = load_mesh(path)
        v = v.astype(np.float64) * shape.scale
        f = f.astype(np.int64)
        if geo.is_closed(v, f) and geo.signed_volume(v, f) < 0:
            # wound inside-out: flip so ng points outward (dielectrics need it). An open surface
            # (one side of an interface, e.g. the wine/glass boundary) keeps its file's winding:
            # its signed volume has no meaning, and the winding says which side is outside.
            f = f[:, [0, 2, 1]]
        return v, f, geo.vertex_normals(v, f), shape.translate, geo.euler_xyz_matrix(shape.rotation)
    if isinstance(shape, m.Torus):
        nM, nm = geo.torus_segments(shape.major_radius, shape.minor_radius, n_minor)
        v, f, n = geo.tessellate_torus(shape.major_radius, shape.minor_radius, nM, nm)
        return v, f, n, shape.center, geo.euler_xyz_matrix(shape.rotation)
    if isinstance(shape, m.Sphere):
        v, f, n = geo.tessellate_sphere(shape.radius)
        return v, f, n, shape.center, np.eye(3)
    if isinstance(shape, m.Box):
        v, f, n = geo.tessellate_box(np.asarray(shape.size, np.float64) / 2)
        return v, f, n, shape.center, geo.euler_xyz_matrix(shape.rotation)
    if isinstance(shape, m.Cylinder):
        v, f, n = geo.tessellate_cylinder(shape.radius, shape.height / 2)
        return v, f, n, shape.center, geo.euler_xyz_matrix(shape.rotation)
    if isinstance(shape, m.Quad):
        eu, ev = np.asarray(shape.edge_u, np.float64), np.asarray(shape.edge_v, np.float64)
        _, nh, R = _quad_frame(eu, ev)
        lv = np.stack([np.zeros(3), eu, eu + ev, ev]) @ R  # world offsets -> local (R orthonormal)
        return lv, np.array([[0, 1, 2], [0, 2, 3]]), np.tile(R.T @ nh, (4, 1)), shape.corner, R
    raise TypeError(f"unknown shape {shape!r}")


@dataclass(frozen=True)
class SceneBuildOptions:
    """How :func:`build_device_scene` builds the device scene; for comparisons and benchmarks.
    The defaults are what every stage uses.

    * ``analytic`` (default True): sphere/quad/box/cylinder/torus are intersected analytically
      and only triangle meshes go into the BVH. False: every shape is tessellated into the BVH
      (the baseline of the mechanism comparison, ``benchmarks/trace.py``'s ``primitives-tess``
      row, and the tests that check both mechanisms agree).
    * ``torus_segments`` (default 48): segments around a tessellated torus's tube
      (proportionally more around the ring); applies only with ``analytic=False``.
    * ``bvh_leaf_size`` (default 4): most triangles per BVH leaf, 1..8
      (:func:`.bvh.build_bvh`; ``benchmarks/trace.py --leaf`` compares).
    """

    analytic: bool = True
    torus_segments: int = 48
    bvh_leaf_size: int = 4

    def __post_init__(self) -> None:
        if not isinstance(self.torus_segments, (int, np.integer)) or self.torus_segments < 3:
            raise ValueError(f"SceneBuildOptions.torus_segments: must be an int >= 3, got {self.torus_segments!r}")


_F32_MAX = float(np.finfo(np.float32).max)


def _require_f32(values, where: str) -> None:
    """Raise :class:`InputError` unless every number of ``values`` is finite in float32 (the
    precision of every device record): a value beyond ~3.4e38 becomes inf on upload and
    infinite or NaN photon flux, positions or normals downstream."""
    try:
        a = np.asarray(values, np.float64)
    except OverflowError:  # a Python int too large for float64
        a = np.array([np.inf])
    if not np.all(np.abs(a) <= _F32_MAX):  # False for NaN too
        shown = values if a.size <= 3 else f"an array of {a.size} values"
        raise InputError(f"{where}: must be finite in float32 (|x| <= 3.4e38), got {shown!r}")


def _require_f32_fields(obj, where: str) -> None:
    """:func:`_require_f32` on every number and tuple of numbers of a scene-model dataclass,
    nested ones (material, bump) included; the message names the key path."""
    for f in fields(obj):
        value = getattr(obj, f.name)
        if is_dataclass(value):
            _require_f32_fields(value, f"{where}.{f.name}")
        elif isinstance(value, (int, float)) or (
                isinstance(value, (tuple, list)) and all(isinstance(x, (int, float)) for x in value)):
            _require_f32(value, f"{where}.{f.name}")


def _analytic_record(s: m.Shape, mi: int) -> tuple[Prim, np.ndarray] | None:
    """The analytic :class:`Prim` of a sphere/quad/box/cylinder/torus and points (world, m) that
    bound it; None for a triangle mesh."""
    if isinstance(s, m.Sphere):
        R = geo.euler_xyz_matrix(s.rotation) if s.rotation != (0.0, 0.0, 0.0) else np.eye(3)  # UV frame only
        return (_prim(PRIM_SPHERE, s.center, R, mi, s.bump, (s.radius, 0, 0)),
                np.asarray(s.center) + np.array([[-1.0] * 3, [1.0] * 3]) * s.radius)
    if isinstance(s, m.Quad):
        eu, ev = np.asarray(s.edge_u, np.float64), np.asarray(s.edge_v, np.float64)
        n, nh, R = _quad_frame(eu, ev)
        p = _prim(PRIM_QUAD, s.corner, R, mi, s.bump)
        p.edge_u, p.edge_v, p.normal = wp.vec3(*eu), wp.vec3(*ev), wp.vec3(*nh)
        p.w = wp.vec3(*(n / (n @ n)))
        p.thin = 1
        return p, np.asarray(s.corner) + np.stack([np.zeros(3), eu, ev, eu + ev])
    if isinstance(s, m.Box):
        half = np.asarray(s.size, np.float64) / 2
        return (_prim(PRIM_BOX, s.center, geo.euler_xyz_matrix(s.rotation), mi, s.bump, half),
                np.asarray(s.center) + np.array([-1.0, 1.0])[:, None] * np.linalg.norm(half))
    if isinstance(s, m.Cylinder):
        return (_prim(PRIM_CYLINDER, s.center, geo.euler_xyz_matrix(s.rotation), mi, s.bump,
                      (s.radius, s.height / 2, 0)),
                np.asarray(s.center) + np.array([-1.0, 1.0])[:, None] * math.hypot(s.radius, s.height))
    if isinstance(s, m.Torus):
        return (_prim(PRIM_TORUS, s.center, geo.euler_xyz_matrix(s.rotation), mi, s.bump,
                      (s.major_radius, s.minor_radius, 0)),
                np.asarray(s.center) + np.array([-1.0, 1.0])[:, None] * (s.major_radius + s.minor_radius))
    return None


@dataclass
class _Triangles:
    """World-space triangles of every meshed shape (float64 until upload)."""

    prims: list = field(default_factory=list)       # one PRIM_MESH record per shape
    verts: list = field(default_factory=list)
    faces: list = field(default_factory=list)
    normals: list = field(default_factory=list)
    face_prim: list = field(default_factory=list)
    uvs: list = field(default_factory=list)          # [F, 3, 2] per shape (bitmap bump scenes only)


def _corner_uvs(shape: m.Shape, root: str | None, faces: np.ndarray) -> np.ndarray:
    """UVs [F, 3, 2] of the corners of ``faces`` (as :func:`_mesh_shape_local` returned them):
    the file's for a bump-mapped mesh (a winding flip applied to them too), zeros otherwise."""
    if not isinstance(shape, m.Mesh) or shape.bump_map is None:
        if getattr(shape, "bump_map", None) is not None:
            raise ValueError(f"a bump_map on a {shape.type} needs its analytic shape "
                             f"(SceneBuildOptions(analytic=True)): a tessellated one has no UVs")
        return np.zeros((len(faces), 3, 2), np.float32)
    path = Path(root) / shape.file if root is not None else Path(shape.file)
    uv = load_mesh_uv(path, label=shape.file)
    if not np.array_equal(faces, load_mesh(path)[1]):
        uv = uv[:, [0, 2, 1]]  # _mesh_shape_local reversed the winding
    return uv


def _triangles(scene: m.Scene, meshed: list, first_prim: int, torus_segments: int) -> _Triangles:
    """Tessellate/load ``meshed`` ((shape index, shape, material index), in scene order) into
    world-space triangles; their prim records are numbered from ``first_prim``."""
    tris = _Triangles()
    n_verts = 0
    for i, s, mi in meshed:
        v, f, n, center, R = _mesh_shape_local(s, scene.root, torus_segments)
        p = _prim(PRIM_MESH, center, R, mi, s.bump)
        p.thin = 1 if isinstance(s, m.Quad) else 0
        tris.face_prim.append(np.full(len(f), first_prim + len(tris.prims), np.int32))
        tris.prims.append(p)
        world = np.asarray(center, np.float64) + v @ R.T
        what = f"shapes[{i}]" + (f" (mesh {s.file})" if isinstance(s, m.Mesh) else "")
        _require_f32(world, f"scene {scene.name!r}: {what}: vertices")
        tris.verts.append(world)
        tris.normals.append(n @ R.T)
        tris.faces.append(f + n_verts)
        if _has_bump_map(scene):
            tris.uvs.append(_corner_uvs(s, scene.root, f))
        n_verts += len(v)
    return tris


def _has_bump_map(scene: m.Scene) -> bool:
    return any(getattr(s, "bump_map", None) is not None for s in scene.shapes)


_FILTER = {"bilinear": FILTER_BILINEAR, "nearest": FILTER_NEAREST}
_WRAP = {"repeat": WRAP_REPEAT, "mirror": WRAP_MIRROR, "clamp": WRAP_CLAMP}


def _bump_maps(scene: m.Scene, prim_shapes: list) -> tuple[np.ndarray, list, np.ndarray]:
    """Per prim the index of its :class:`BumpTexture` (-1: none), the records and the texels
    (float32, every texture row-major one after another)."""
    index, records, texels, offset = [], [], [], 0
    for s in prim_shapes:
        bm = getattr(s, "bump_map", None)
        if bm is None:
            index.append(-1)
            continue
        path = Path(scene.root) / bm.file if scene.root is not None else Path(bm.file)
        h = load_height_map(path, label=bm.file)
        rec = BumpTexture()
        rec.offset, rec.height, rec.width = offset, int(h.shape[0]), int(h.shape[1])
        rec.scale, rec.filter, rec.wrap = float(bm.scale), _FILTER[bm.filter], _WRAP[bm.wrap]
        index.append(len(records))
        records.append(rec)
        texels.append(h.ravel())
        offset += h.size
    if offset >= 2 ** 31:
        raise ValueError(f"scene {scene.name!r}: {offset} texels in all, at most 2^31 - 1 (int32 indices)")
    return np.asarray(index, np.int32), records, (np.concatenate(texels) if texels else np.zeros(1, np.float32))


def _light_records(scene: m.Scene) -> tuple[list[Light], np.ndarray, list[np.ndarray]]:
    """The :class:`Light` records, the inclusive CDF of light selection (float64) and the
    points (world, m) of every light quad."""
    sums = np.array([sum(l.power) for l in scene.lights], np.float64)
    total = sums.sum()
    if not len(scene.lights) or total <= 0:
        raise ValueError(f"scene {scene.name!r}: lights: total power must be > 0")
    lights, points = [], []
    for i, (l, lsum) in enumerate(zip(scene.lights, sums)):
        eu, ev = np.asarray(l.edge_u, np.float64), np.asarray(l.edge_v, np.float64)
        rec = Light()
        rec.corner, rec.edge_u, rec.edge_v = wp.vec3(*l.corner), wp.vec3(*eu), wp.vec3(*ev)
        rec.normal = wp.vec3(*(np.cross(eu, ev) / np.linalg.norm(np.cross(eu, ev))))
        # Phi = power / p_light with p_light = lsum / total (a light of zero power is never chosen)
        phi = np.asarray(l.power, np.float64) * (total / lsum if lsum > 0 else 0.0)
        _require_f32(phi, f"scene {scene.name!r}: lights[{i}].power: photon flux Phi = power / p_light")
        rec.Phi = wp.vec3(*phi)
        lights.append(rec)
        points.append(np.asarray(l.corner) + np.stack([np.zeros(3), eu, ev, eu + ev]))
    cdf = np.cumsum(sums) / total
    cdf[-1] = 1.0
    return lights, cdf, points


def build_device_scene(scene: m.Scene, device: str = "cpu", *, eps: float | None = None,
                       options: SceneBuildOptions = SceneBuildOptions()) -> DeviceScene:
    """Upload ``scene`` to ``device`` (``cpu`` or ``cuda[:N]``).

    Sphere/quad/box/cylinder/torus become analytic records, triangle meshes go into one BVH
    (``options``: :class:`SceneBuildOptions`, e.g. everything tessellated into the BVH for
    comparisons). ``eps``: ray-origin offset in metres (default 1e-5 of the scene's
    bounding-box diagonal, at least 1e-6). Raises :class:`~dpm_core.errors.InputError` naming
    the field when a shape or light parameter, a mesh vertex or a light's photon flux is not
    finite in float32 (the device's precision).
    """
    if not isinstance(options, SceneBuildOptions):
        raise TypeError(f"options: must be a SceneBuildOptions, got {type(options).__name__}")
    for i, s in enumerate(scene.shapes):
        _require_f32_fields(s, f"scene {scene.name!r}: shapes[{i}]")
    for i, l in enumerate(scene.lights):
        _require_f32_fields(l, f"scene {scene.name!r}: lights[{i}]")
    wp.init()
    materials: list[Material] = []
    mat_index: dict = {}
    analytic_prims: list[Prim] = []
    meshed: list[tuple[int, m.Shape, int]] = []
    analytic_shapes: list[m.Shape] = []
    points = [np.zeros((0, 3))]
    for i, s in enumerate(scene.shapes):
        if s.material not in mat_index:
            mat_index[s.material] = len(materials)
            materials.append(_material_record(s.material))
        mi = mat_index[s.material]
        rec = _analytic_record(s, mi) if options.analytic else None
        if rec is not None:
            analytic_prims.append(rec[0])
            analytic_shapes.append(s)
            points.append(rec[1])
        else:
            meshed.append((i, s, mi))
    tris = _triangles(scene, meshed, len(analytic_prims), options.torus_segments)
    if tris.verts:
        points.append(np.concatenate(tris.verts))
    lights, cdf, light_points = _light_records(scene)
    points += light_points
    pts = np.concatenate(points)
    diag = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    if eps is None:
        eps = max(1e-5 * diag, 1e-6)
    bumps = _bump_maps(scene, analytic_shapes + [s for _, s, _ in meshed]) if _has_bump_map(scene) else None
    d, keep, n_tri = _upload(analytic_prims + tris.prims, len(analytic_prims), materials, lights, cdf, tris,
                             float(eps), options.bvh_leaf_size, device, bumps)
    total_rgb = np.sum([l.power for l in scene.lights], axis=0).astype(np.float64)
    try:
        h = scene_hash(scene)
    except OSError:
        h = ""
    return DeviceScene(scene=scene, device=str(device), data=d, n_analytic=len(analytic_prims), n_triangles=n_tri,
                       total_power=total_rgb, eps=float(eps), scene_hash=h, _keep=keep,
                       has_torus=any(p.kind == PRIM_TORUS for p in analytic_prims), has_bump_map=bumps is not None)


def _upload(prims: list, n_analytic: int, materials: list, lights: list, cdf: np.ndarray, tris: _Triangles,
            eps: float, leaf_size: int, dev: str, bumps: tuple | None = None) -> tuple[SceneData, list, int]:
    """The :class:`SceneData` struct on ``dev``, the arrays that keep it alive, the triangle count.
    ``bumps``: :func:`_bump_maps`' arrays, None for a scene without bitmap bump maps (dummies)."""
    keep: list = []

    def arr(data, dtype):
        a = wp.array(data, dtype=dtype, device=dev)
        keep.append(a)
        return a

    d = SceneData()
    d.prims = arr(prims if prims else [Prim()], Prim)
    d.n_analytic = n_analytic
    d.materials = arr(materials, Material)
    d.lights = arr(lights, Light)
    d.light_cdf = arr(cdf.astype(np.float32), float)
    d.n_lights = len(lights)
    d.eps = eps
    n_tri = 0
    if tris.verts:
        V = np.concatenate(tris.verts).astype(np.float32)
        F = np.concatenate(tris.faces).astype(np.int32).ravel()
        N = np.concatenate(tris.normals)
        N = (N / np.linalg.norm(N, axis=1, keepdims=True)).astype(np.float32)
        d.bvh, d.has_mesh = upload_bvh(build_bvh(V, F.reshape(-1, 3), leaf_size), dev), 1
        keep.append(d.bvh)
        d.mesh_indices = arr(F, wp.int32)
        d.mesh_normals = arr(N, wp.vec3)
        d.face_prim = arr(np.concatenate(tris.face_prim), wp.int32)
        n_tri = len(F) // 3
    else:
        d.bvh, d.has_mesh = empty_bvh(dev), 0
        keep.append(d.bvh)
        d.mesh_indices = arr(np.zeros(3, np.int32), wp.int32)
        d.mesh_normals = arr(np.zeros((1, 3), np.float32), wp.vec3)
        d.face_prim = arr(np.zeros(1, np.int32), wp.int32)
    if bumps is not None:
        index, records, texels = bumps
        d.prim_bump_map = arr(index, wp.int32)
        d.bump_maps = arr(records, BumpTexture)
        d.texels = arr(np.ascontiguousarray(texels, np.float32), float)
    else:
        d.prim_bump_map = arr(np.full(max(len(prims), 1), -1, np.int32), wp.int32)  # any variant can run
        d.bump_maps = arr([BumpTexture()], BumpTexture)
        d.texels = arr(np.zeros(1, np.float32), float)
    if bumps is not None and tris.verts:
        d.mesh_points = arr(V, wp.vec3)
        d.mesh_uvs = arr(np.ascontiguousarray(np.concatenate(tris.uvs).reshape(-1, 2), np.float32), wp.vec2)
    else:
        d.mesh_points = arr(np.zeros((1, 3), np.float32), wp.vec3)
        d.mesh_uvs = arr(np.zeros((1, 2), np.float32), wp.vec2)
    return d, keep, n_tri
