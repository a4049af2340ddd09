"""Scene files: strict YAML load, canonical dump, content hash.

A scene file is YAML with the keys ``name``, ``camera``, ``shapes`` and
``lights`` (see the README for an example). Loading validates every key:
unknown keys, wrong types, NaN or infinite numbers and out-of-range values are
a :class:`SceneError` whose message names the file and the key path, e.g.
``room.yaml: shapes[3].radius: must be > 0, got -1``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import typing
from pathlib import Path
from typing import Any

import yaml

from ..errors import InputError
from . import model as m


class SceneError(InputError):
    """Invalid scene input; the message is one line naming file and key path."""


# Value constraints per (class, field): (predicate, what was expected).
_positive = (lambda v: v > 0, "must be > 0")
_unit = (lambda v: all(0.0 <= c <= 1.0 for c in v), "must be in [0, 1] per channel")
_nonneg3 = (lambda v: all(c >= 0.0 for c in v), "must be >= 0 per channel")
_pos3 = (lambda v: all(c > 0.0 for c in v), "must be > 0 per component")
_CONSTRAINTS: dict[tuple[type, str], tuple] = {
    (m.Diffuse, "albedo"): _unit,
    (m.Mirror, "reflectance"): _unit,
    (m.Dielectric, "transmittance"): _unit,
    (m.Dielectric, "ior"): (lambda v: v > 1.0, "must be > 1"),
    (m.Dielectric, "ext_ior"): (lambda v: v >= 1.0, "must be >= 1"),
    (m.Dielectric, "absorption"): _nonneg3,
    (m.Bump, "amplitude"): (lambda v: v >= 0, "must be >= 0"),
    (m.Bump, "frequency"): _positive,
    (m.Sphere, "radius"): _positive,
    (m.Box, "size"): _pos3,
    (m.Cylinder, "radius"): _positive,
    (m.Cylinder, "height"): _positive,
    (m.Torus, "major_radius"): _positive,
    (m.Torus, "minor_radius"): _positive,
    (m.Mesh, "scale"): _positive,
    (m.QuadLight, "power"): _nonneg3,
    (m.Camera, "fov"): (lambda v: 0 < v < 180, "must be in (0, 180) degrees"),
    (m.Camera, "width"): _positive,
    (m.Camera, "height"): _positive,
}


class _Ctx:
    def __init__(self, file: str, root: Path | None):
        self.file = file
        self.root = root

    def fail(self, path: str, msg: str) -> typing.NoReturn:
        raise SceneError(f"{self.file}: {path}: {msg}")


def _fmt(v: Any) -> str:
    return repr(v) if isinstance(v, str) else str(v)


def _number(ctx: _Ctx, v: Any, path: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        ctx.fail(path, f"expected a number, got {_fmt(v)}")
    if not math.isfinite(v):
        ctx.fail(path, f"must be finite, got {v}")
    return float(v)


def _vec3(ctx: _Ctx, v: Any, path: str) -> tuple[float, float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        ctx.fail(path, f"expected a list of 3 numbers, got {_fmt(v)}")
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
            ctx.fail(path, f"expected an integer, got {_fmt(v)}")
        return int(v)
    if tp is str:
        if not isinstance(v, str):
            ctx.fail(path, f"expected a string, got {_fmt(v)}")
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
            ctx.fail(path, f"expected a list, got {_fmt(v)}")
        return tuple(_parse_value(ctx, args[0], x, f"{path}[{i}]") for i, x in enumerate(v))
    if tp is m.Shape or (origin is typing.Union and m.Sphere in args):
        return _parse_tagged(ctx, m.SHAPES, v, path)
    if dataclasses.is_dataclass(tp):
        return _parse_dataclass(ctx, tp, v, path)
    raise TypeError(f"no parser for {tp}")  # a bug in the model, not user input


def _parse_tagged(ctx: _Ctx, table: dict, v: Any, path: str) -> Any:
    if not isinstance(v, dict):
        ctx.fail(path, f"expected a mapping, got {_fmt(v)}")
    kind = v.get("type")
    if kind not in table:
        ctx.fail(f"{path}.type", f"expected one of {sorted(table)}, got {_fmt(kind)}")
    return _parse_dataclass(ctx, table[kind], v, path)


def _parse_dataclass(ctx: _Ctx, cls: type, v: Any, path: str) -> Any:
    if not isinstance(v, dict):
        ctx.fail(path or "<root>", f"expected a mapping, got {_fmt(v)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and f.name != "root"}
    allowed = set(fields)
    if cls is m.QuadLight:
        allowed.add("radiance")
    for key in v:
        if key not in allowed:
            ctx.fail(_join(path, str(key)), f"unknown key (expected one of {sorted(allowed)})")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        if name == "type":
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
        if check is not None and val is not None and not check[0](val):
            ctx.fail(sub, f"{check[1]}, got {_fmt(list(val) if isinstance(val, tuple) else val)}")
        kwargs[name] = val
    if cls is m.QuadLight:
        kwargs = _light_power(ctx, v, kwargs, path)
    if cls is m.Torus and kwargs["minor_radius"] >= kwargs["major_radius"]:
        ctx.fail(_join(path, "minor_radius"), f"must be < major_radius ({kwargs['major_radius']}), "
                 f"got {kwargs['minor_radius']}")
    if cls is m.Mesh:
        _check_mesh_path(ctx, kwargs["file"], _join(path, "file"))
    if cls in (m.Quad, m.QuadLight):
        n = _cross(kwargs["edge_u"], kwargs["edge_v"])
        if math.sqrt(sum(c * c for c in n)) <= 0.0:
            ctx.fail(_join(path, "edge_v"), "edges are parallel or zero: the quad has no area")
    if cls is m.Camera:
        d = [a - b for a, b in zip(kwargs["look_at"], kwargs["eye"])]
        if math.sqrt(sum(c * c for c in d)) == 0.0:
            ctx.fail(_join(path, "look_at"), "must differ from eye")
        c = _cross(d, kwargs.get("up", (0.0, 1.0, 0.0)))
        if math.sqrt(sum(x * x for x in c)) == 0.0:
            ctx.fail(_join(path, "up"), "must not be parallel to the view direction")
    return cls(**kwargs)


def _light_power(ctx: _Ctx, v: dict, kwargs: dict, path: str) -> dict:
    if ("power" in v) == ("radiance" in v):
        ctx.fail(_join(path, "power"), "give exactly one of power or radiance")
    if "radiance" in v:
        L = _vec3(ctx, v["radiance"], _join(path, "radiance"))
        if not all(c >= 0 for c in L):
            ctx.fail(_join(path, "radiance"), f"must be >= 0 per channel, got {list(L)}")
        n = _cross(kwargs["edge_u"], kwargs["edge_v"])
        area = math.sqrt(sum(c * c for c in n))
        kwargs["power"] = tuple(c * math.pi * area for c in L)
    return kwargs


def _check_mesh_path(ctx: _Ctx, file: str, path: str) -> None:
    if ctx.root is None:
        return
    root = ctx.root.resolve()
    target = (root / file).resolve()
    if os.path.isabs(file) or root not in target.parents:
        ctx.fail(path, f"must be a path inside the scene's folder {root}, got {file!r}")
    if target.suffix.lower() not in (".obj", ".ply"):
        ctx.fail(path, f"expected an .obj or .ply file, got {file!r}")
    if not target.is_file():
        ctx.fail(path, f"mesh file not found: {target}")


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


# ------------------------------------------------------------------ public API
def parse_scene(data: Any, file: str = "<scene>", root: str | os.PathLike | None = None) -> m.Scene:
    """Validate a decoded YAML mapping and build a :class:`~dpm_core.scene.model.Scene`."""
    ctx = _Ctx(file, Path(root) if root is not None else None)
    scene = _parse_dataclass(ctx, m.Scene, data, "")
    if not scene.lights:
        ctx.fail("lights", "a scene needs at least one light")
    return dataclasses.replace(scene, root=str(root) if root is not None else None)


def load_scene(path: str | os.PathLike) -> m.Scene:
    """Load and validate a scene file (``yaml.safe_load`` only)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise SceneError(f"{path}: cannot read: {e.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else "<root>"
        raise SceneError(f"{path}: {where}: invalid YAML ({getattr(e, 'problem', e)})") from None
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
    """sha256 of the canonical YAML and of every referenced mesh file's bytes."""
    h = hashlib.sha256(dump_scene(scene).encode())
    for s in scene.shapes:
        if isinstance(s, m.Mesh) and scene.root is not None:
            h.update((Path(scene.root) / s.file).read_bytes())
    return h.hexdigest()[:16]
