"""Scene files: strict YAML load, canonical dump, content hash.

A scene file is YAML with the keys ``name``, ``camera``, ``shapes`` and
``lights`` (see the README for an example). Loading validates every key:
unknown keys, wrong types, NaN or infinite numbers and out-of-range values are
a :class:`SceneError` whose message is one line naming the file and the key
path, e.g. ``room.yaml: shapes[3].radius: must be > 0, got -1``, quoting at
most ~80 characters of the offending value.

The text itself is read by :mod:`.yamlfile` (at most 1 MiB of UTF-8, no NUL,
no anchors/aliases, no duplicate keys, nesting depth <= 32). The physical
ranges (SI units, all inclusive unless noted; reasons in :mod:`.limits`):

=====================================  ==========================================
positions, edge components, mesh        finite, |x| <= 1e6 m per component
extent after scale + translate
radii, box sizes, heights, quad edge    [1e-6, 1e6] m; quad/light area >= 1e-12 m^2
lengths, mesh ``scale``
rotations                               [-360, 360] degrees
``camera.fov``                          [0.01, 179] degrees
``camera.width`` / ``height``           integers in [1, 16384], width*height < 2^31
``ior``                                 (1, 10]
albedo / reflectance / transmittance    [0, 1] per channel
light ``power`` (also from radiance)    [0, 1e12] W per channel; total >= 1e-6 W
``bump``                                amplitude [0, 10], frequency (0, 1e4] 1/m,
                                        seed integer in [0, 2^31 - 1]
``bump_map``                            ``scale`` in [-1e6, 1e6]; ``filter`` bilinear |
                                        nearest; ``wrap`` repeat | mirror | clamp;
                                        ``file`` a PNG/EXR (:mod:`.texture`); only on
                                        a sphere, quad or mesh with UVs, not with ``bump``
``name``, mesh ``file``                 printable strings of <= 256 characters
=====================================  ==========================================

With a scene folder (``load_scene``, or ``parse_scene(root=...)``) every mesh
is loaded and checked too (:func:`.meshfile.load_mesh`); its errors read
``scene.yaml: shapes[2].file: meshes/a.ply: face 7 index 99 out of range (0..11)``.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
import os
import typing
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from . import limits as L
from . import model as m
from .limits import SceneError, excerpt
from .meshfile import load_mesh
from .meshuv import load_mesh_uv
from .texture import load_height_map
from .yamlfile import read_scene_yaml

__all__ = ["SceneError", "parse_scene", "load_scene", "scene_to_dict", "dump_scene", "scene_hash"]


def _g(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def _in(lo: float, hi: float, unit: str = "", lo_open: bool = False):
    """Check of a scalar in [lo, hi] (or (lo, hi]); the message names the bound that failed."""
    def check(v: float) -> str | None:
        if lo_open and v <= lo:
            return f"must be > {_g(lo)}{unit}"
        if v < lo:
            return f"must be >= {_g(lo)}{unit}"
        if v > hi:
            return f"must be <= {_g(hi)}{unit}"
        return None
    return check


def _size(v: float) -> str | None:
    if v <= 0:
        return "must be > 0"
    if v < L.MIN_SIZE:
        return f"must be >= {_g(L.MIN_SIZE)} m (smaller rounds to nothing in float32)"
    if v > L.MAX_SIZE:
        return f"must be <= {_g(L.MAX_SIZE)} m"
    return None


def _per(check, what: str = "per channel"):
    def vec(v) -> str | None:
        for c in v:
            msg = check(c)
            if msg is not None:
                return f"{msg} {what}"
        return None
    return vec


_unit3 = _per(lambda c: None if 0.0 <= c <= 1.0 else "must be in [0, 1]")
_coord3 = _per(lambda c: None if abs(c) <= L.MAX_COORD else f"must be within +-{_g(L.MAX_COORD)} m",
               "per component")
_rot3 = _per(lambda c: None if abs(c) <= L.ROTATION_MAX else f"must be within +-{_g(L.ROTATION_MAX)} degrees",
             "per component")
_power3 = _per(_in(0.0, L.MAX_POWER, " W"))


def _ior(v: float) -> str | None:
    if v <= 1.0:
        return "must be > 1"  # relative to the outside air; the tracer takes the inside as denser
    return f"must be <= {_g(L.IOR_MAX)} (no transparent material exceeds ~4)" if v > L.IOR_MAX else None


# Value constraints per (class, field): check(value) -> None or what was expected. A Vec3
# field without an entry is a position or edge and gets the coordinate bound.
_CONSTRAINTS: dict[tuple[type, str], Any] = {
    (m.Diffuse, "albedo"): _unit3,
    (m.Mirror, "reflectance"): _unit3,
    (m.Dielectric, "transmittance"): _unit3,
    (m.Dielectric, "ior"): _ior,
    (m.Dielectric, "ext_ior"): _in(1.0, L.IOR_MAX),   # the medium the normal points into (1: air)
    (m.Dielectric, "absorption"): _per(_in(0.0, 1e6, " 1/m")),   # Beer-Lambert sigma inside
    (m.Bump, "amplitude"): _in(0.0, L.BUMP_AMPLITUDE_MAX),
    (m.Bump, "frequency"): _in(0.0, L.BUMP_FREQUENCY_MAX, " 1/m", lo_open=True),
    (m.Bump, "seed"): _in(0, L.SEED_MAX),
    (m.BumpMap, "scale"): _in(-L.BUMP_SCALE_MAX, L.BUMP_SCALE_MAX),
    (m.BumpMap, "filter"): lambda v: None if v in m.BUMP_FILTERS else f"expected one of {list(m.BUMP_FILTERS)}",
    (m.BumpMap, "wrap"): lambda v: None if v in m.BUMP_WRAPS else f"expected one of {list(m.BUMP_WRAPS)}",
    (m.Sphere, "radius"): _size,
    (m.Box, "size"): _per(_size, "per component"),
    (m.Cylinder, "radius"): _size,
    (m.Cylinder, "height"): _size,
    (m.Torus, "major_radius"): _size,
    (m.Torus, "minor_radius"): _size,
    (m.Mesh, "scale"): _size,
    (m.QuadLight, "power"): _power3,
    (m.Camera, "fov"): _in(L.FOV_RANGE[0], L.FOV_RANGE[1], " degrees"),
    (m.Camera, "width"): _in(1, L.MAX_RESOLUTION, " pixels"),
    (m.Camera, "height"): _in(1, L.MAX_RESOLUTION, " pixels"),
    (m.Camera, "up"): _per(lambda c: None if abs(c) <= L.MAX_COORD else f"must be within +-{_g(L.MAX_COORD)}",
                           "per component"),
}


class _Ctx:
    def __init__(self, file: str, root: Path | None):
        self.file = file
        self.root = root

    def fail(self, path: str, msg: str) -> typing.NoReturn:
        raise SceneError(f"{self.file}: {path}: {msg}")


def _number(ctx: _Ctx, v: Any, path: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        ctx.fail(path, f"expected a number, got {excerpt(v)}")
    try:
        f = float(v)
    except OverflowError:  # an int beyond float64
        ctx.fail(path, f"must be finite, got {excerpt(v)}")
    if not math.isfinite(f):
        ctx.fail(path, f"must be finite, got {v}")
    return f


def _vec3(ctx: _Ctx, v: Any, path: str) -> tuple[float, float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        ctx.fail(path, f"expected a list of 3 numbers, got {excerpt(v)}")
    return tuple(_number(ctx, c, f"{path}[{i}]") for i, c in enumerate(v))  # type: ignore[return-value]


def _parse_value(ctx: _Ctx, tp: Any, v: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is m.Vec3 or (origin is tuple and args == (float, float, float)):
        return _vec3(ctx, v, path)
    if tp is float:
        return _number(ctx, v, path)
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            ctx.fail(path, f"expected an integer, got {excerpt(v)}")
        return int(v)
    if tp is str:
        if not isinstance(v, str):
            ctx.fail(path, f"expected a string, got {excerpt(v)}")
        if len(v) > L.MAX_NAME or not v.isprintable():
            ctx.fail(path, f"expected a printable string of at most {L.MAX_NAME} characters, got {excerpt(v)}")
        return v
    if origin is typing.Union and type(None) in args:  # Optional[X]
        if v is None:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _parse_value(ctx, inner, v, path)
    if tp is m.Material or (origin is typing.Union and m.Diffuse in args):
        return _parse_tagged(ctx, m.MATERIALS, v, path)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        if not isinstance(v, list):
            ctx.fail(path, f"expected a list, got {excerpt(v)}")
        return tuple(_parse_value(ctx, args[0], x, f"{path}[{i}]") for i, x in enumerate(v))
    if tp is m.Shape or (origin is typing.Union and m.Sphere in args):
        return _parse_tagged(ctx, m.SHAPES, v, path)
    if dataclasses.is_dataclass(tp):
        return _parse_dataclass(ctx, tp, v, path)
    raise TypeError(f"no parser for {tp}")  # a bug in the model, not user input


def _parse_tagged(ctx: _Ctx, table: dict, v: Any, path: str) -> Any:
    if not isinstance(v, dict):
        ctx.fail(path, f"expected a mapping, got {excerpt(v)}")
    kind = v.get("type")
    if not isinstance(kind, str) or kind not in table:
        ctx.fail(f"{path}.type", f"expected one of {sorted(table)}, got {excerpt(kind)}")
    return _parse_dataclass(ctx, table[kind], v, path)


@functools.lru_cache(maxsize=None)
def _schema(cls: type) -> tuple[dict, dict]:
    """Type hints and init fields of a model class (resolving hints is slow; scenes have many shapes)."""
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and f.name != "root"}
    return typing.get_type_hints(cls), fields


def _parse_dataclass(ctx: _Ctx, cls: type, v: Any, path: str) -> Any:
    if not isinstance(v, dict):
        ctx.fail(path or "<root>", f"expected a mapping, got {excerpt(v)}")
    hints, fields = _schema(cls)
    allowed = set(fields)
    if cls is m.QuadLight:
        allowed.add("radiance")
    for key in v:
        if key not in allowed:
            ctx.fail(_join(path, L.clip(str(key))), f"unknown key (expected one of {sorted(allowed)})")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        if name == "type":  # a tagged class was chosen by it; elsewhere it must be the default
            if name in v and v[name] != f.default:
                ctx.fail(_join(path, name), f"expected {f.default!r}, got {excerpt(v[name])}")
            continue
        sub = _join(path, name)
        if name not in v:
            if cls is m.QuadLight and name == "power" and "radiance" in v:
                continue
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:  # type: ignore[misc]
                ctx.fail(sub, "required key is missing")
            continue
        val = _parse_value(ctx, hints[name], v[name], sub)
        check = _CONSTRAINTS.get((cls, name))
        if check is None and typing.get_args(hints[name]) == (float, float, float):
            check = _rot3 if name == "rotation" else _coord3
        msg = check(val) if check is not None and val is not None else None
        if msg is not None:
            ctx.fail(sub, f"{msg}, got {excerpt(list(val) if isinstance(val, tuple) else val)}")
        kwargs[name] = val
    _check_object(ctx, cls, v, kwargs, path)
    return cls(**kwargs)


def _check_object(ctx: _Ctx, cls: type, v: dict, kwargs: dict, path: str) -> None:
    """Checks across the fields of one object (done after every field passed its own)."""
    if cls is m.QuadLight:
        _light_power(ctx, v, kwargs, path)
    if cls is m.Torus and kwargs["minor_radius"] >= kwargs["major_radius"]:
        ctx.fail(_join(path, "minor_radius"), f"must be < major_radius ({kwargs['major_radius']}), "
                 f"got {kwargs['minor_radius']}")
    if cls is m.Mesh:
        _check_mesh(ctx, kwargs, path)
    if cls is m.BumpMap and ctx.root is not None:
        target = _scene_file(ctx, kwargs["file"], _join(path, "file"), (".png", ".exr"), "texture")
        try:
            load_height_map(target, label=kwargs["file"])
        except SceneError as e:
            ctx.fail(_join(path, "file"), str(e))
    if kwargs.get("bump_map") is not None and kwargs.get("bump") is not None:
        ctx.fail(_join(path, "bump_map"), "give bump (procedural) or bump_map (bitmap), not both")
    if cls in (m.Quad, m.QuadLight):
        for e in ("edge_u", "edge_v"):
            if _norm(kwargs[e]) < L.MIN_SIZE:
                ctx.fail(_join(path, e), f"must be at least {_g(L.MIN_SIZE)} m long, got {list(kwargs[e])}")
        if _norm(_cross(kwargs["edge_u"], kwargs["edge_v"])) < L.MIN_SIZE ** 2:
            ctx.fail(_join(path, "edge_v"), "edges are parallel or zero: the quad has no area")
    if cls is m.Camera:
        d = [a - b for a, b in zip(kwargs["look_at"], kwargs["eye"])]
        if _norm(d) < L.MIN_SIZE:
            ctx.fail(_join(path, "look_at"), f"must differ from eye (by >= {_g(L.MIN_SIZE)} m)")
        up = kwargs.get("up", (0.0, 1.0, 0.0))
        if _norm(up) == 0.0 or _norm(_cross([c / _norm(d) for c in d], [c / _norm(up) for c in up])) < 1e-6:
            ctx.fail(_join(path, "up"), "must not be parallel to the view direction")
        w, h = kwargs.get("width", 64), kwargs.get("height", 64)
        if w * h > L.MAX_PIXELS:
            ctx.fail(_join(path, "height"), f"width * height must be < 2^31 (an int32 launch), got {w} x {h}")


def _light_power(ctx: _Ctx, v: dict, kwargs: dict, path: str) -> None:
    if ("power" in v) == ("radiance" in v):
        ctx.fail(_join(path, "power"), "give exactly one of power or radiance")
    if "radiance" in v:
        sub = _join(path, "radiance")
        rad = _vec3(ctx, v["radiance"], sub)
        if not all(c >= 0 for c in rad):
            ctx.fail(sub, f"must be >= 0 per channel, got {list(rad)}")
        area = _norm(_cross(kwargs["edge_u"], kwargs["edge_v"]))
        kwargs["power"] = tuple(c * math.pi * area for c in rad)
        if max(kwargs["power"]) > L.MAX_POWER:
            ctx.fail(sub, f"gives {_g(max(kwargs['power']))} W (radiance * pi * area), must be <= "
                     f"{_g(L.MAX_POWER)} W per channel, got {list(rad)}")


def _check_mesh(ctx: _Ctx, kwargs: dict, path: str) -> None:
    """The mesh file: inside the scene's folder, an .obj/.ply that loads and is valid,
    and placed (scale, then translate) within the coordinate bound."""
    file, sub = kwargs["file"], _join(path, "file")
    if ctx.root is None:
        return
    target = _scene_file(ctx, file, sub, (".obj", ".ply"), "mesh")
    try:
        vertices, _ = load_mesh(target, label=file)
        if kwargs.get("bump_map") is not None:
            load_mesh_uv(target, label=file)
    except SceneError as e:
        ctx.fail(sub, str(e))
    reach = float(np.abs(vertices).max()) * kwargs.get("scale", 1.0) + max(map(abs, kwargs.get("translate", (0.0,))))
    if reach > L.MAX_COORD:
        ctx.fail(_join(path, "scale"), f"the mesh reaches {_g(reach)} m from the origin after scale and "
                 f"translate, must stay within {_g(L.MAX_COORD)} m")


def _scene_file(ctx: _Ctx, file: str, sub: str, suffixes: tuple, what: str) -> Path:
    """``file`` resolved inside the scene's folder, with one of ``suffixes``, existing."""
    try:
        root = ctx.root.resolve()
        target = (root / file).resolve()
        if os.path.isabs(file) or root not in target.parents:
            ctx.fail(sub, f"must be a path inside the scene's folder (relative), got {excerpt(file)}")
        if target.suffix.lower() not in suffixes:
            ctx.fail(sub, f"expected an {' or '.join(suffixes)} file, got {excerpt(file)}")
        if not target.is_file():
            ctx.fail(sub, f"{what} file not found: {excerpt(file)}")
    except OSError as e:  # e.g. a name too long for the file system
        ctx.fail(sub, f"cannot use {what} path {excerpt(file)} ({e.strerror})")
    return target


def _norm(a) -> float:
    return math.sqrt(sum(c * c for c in a))


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


# ------------------------------------------------------------------ public API
def parse_scene(data: Any, file: str = "<scene>", root: str | os.PathLike | None = None) -> m.Scene:
    """Validate a decoded YAML mapping and build a :class:`~dpm_core.scene.model.Scene`."""
    ctx = _Ctx(file, Path(root) if root is not None else None)
    scene = _parse_dataclass(ctx, m.Scene, data, "")
    if not scene.shapes:
        ctx.fail("shapes", "a scene needs at least one shape")
    if not scene.lights:
        ctx.fail("lights", "a scene needs at least one light")
    total = sum(sum(light.power) for light in scene.lights)
    if total < L.MIN_TOTAL_POWER:
        ctx.fail("lights", f"total power over all lights and channels must be >= {_g(L.MIN_TOTAL_POWER)} W "
                 f"(a black scene traces only zeros), got {_g(total)}")
    return dataclasses.replace(scene, root=str(root) if root is not None else None)


def load_scene(path: str | os.PathLike, *, params: dict | None = None, lenient: bool = False,
               mesh_dir: str | os.PathLike | None = None) -> m.Scene:
    """Load and validate a scene file and every mesh it references: strict YAML (see
    :mod:`.yamlfile`; mesh paths resolve against the file's folder) or Mitsuba 3 XML (``.xml``:
    :func:`dpm_core.scene.mitsuba.load_mitsuba` with ``params``/``lenient``). An XML scene whose
    shapes become triangle meshes needs ``mesh_dir``: the imported scene.yaml and its PLY meshes
    (and bump textures) are written there and the returned scene's root points at it."""
    path = Path(path)
    if path.suffix.lower() == ".xml":
        from .mitsuba import load_mitsuba, write_imported  # defusedxml only when XML is read

        ms = load_mitsuba(path, params=params, lenient=lenient)
        if not ms.files:
            return ms.scene
        if mesh_dir is None:
            raise SceneError(f"{path}: {len(ms.meshes)} shapes become triangle meshes and {len(ms.textures)} "
                             f"bump-map textures: pass mesh_dir= (or convert once with python -m "
                             f"pipeline.export_scene)")
        write_imported(ms, mesh_dir)
        return dataclasses.replace(ms.scene, root=str(mesh_dir))
    data = read_scene_yaml(path)
    return parse_scene(data, str(path), path.parent)


def scene_to_dict(scene: m.Scene) -> dict:
    """Plain-data form of a scene (lists, floats, strings), the inverse of
    :func:`parse_scene`. Defaults are written out so the file is self-contained."""

    def conv(x: Any) -> Any:
        if dataclasses.is_dataclass(x):
            out = {}
            for f in dataclasses.fields(x):
                val = getattr(x, f.name)
                if f.name == "root" or val is None:  # None is every optional field's default
                    continue
                if f.metadata.get("omit_default") and val == f.default:  # new fields keep old files' hashes
                    continue
                out[f.name] = conv(val)
            return out
        if isinstance(x, tuple):
            return [conv(c) for c in x]
        if isinstance(x, float):
            return float(x)
        return x

    return conv(scene)


def dump_scene(scene: m.Scene) -> str:
    """Canonical YAML text: fixed key order, so equal scenes give equal bytes."""
    return yaml.safe_dump(scene_to_dict(scene), sort_keys=False, default_flow_style=None, width=120)


def scene_hash(scene: m.Scene) -> str:
    """sha256 of the canonical YAML and of every referenced mesh and texture file's bytes."""
    h = hashlib.sha256(dump_scene(scene).encode())
    for s in scene.shapes:
        if isinstance(s, m.Mesh) and scene.root is not None:
            h.update((Path(scene.root) / s.file).read_bytes())
        if getattr(s, "bump_map", None) is not None and scene.root is not None:
            h.update((Path(scene.root) / s.bump_map.file).read_bytes())
    return h.hexdigest()[:16]
