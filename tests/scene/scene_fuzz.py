"""Malformed scene files generated from valid ones, and the invariant every error must keep.

Not a test module: ``test_fuzz.py`` parametrizes over what this builds. A case is
``(id, write(dir) -> scene path, key path or None)``; the key path is where the
damage was done, and the error must name that path or an ancestor of it (a
vector's bound is reported at the vector, a duplicate or over-deep node below it).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from dpm_core.scene import MATERIALS, SHAPES, Bump, Camera, QuadLight, Scene, SceneError, dump_scene, random_scene

REPO = Path(__file__).resolve().parents[2]
MAX_MESSAGE = 400
MAX_SECONDS = 2.0  # per case, on a loaded CI machine; typical is a few milliseconds


def valid_sources() -> dict[str, str]:
    """Scene texts that load: the committed evaluation scenes and a few procedural ones."""
    out = {p.stem: p.read_text() for p in sorted((REPO / "data" / "scenes").glob("*.yaml"))}
    for seed, index in ((0, 0), (7, 3), (11, 5)):
        out[f"proc{seed}_{index}"] = dump_scene(random_scene(seed, index))
    return out


# ------------------------------------------------------------ the invariant
def _ancestor_or_self(a: str, b: str) -> bool:
    return a == b or b.startswith(a + ".") or b.startswith(a + "[")


def check_error(fn, label: str, key_path: str | None = None, contains: str | None = None) -> str:
    """``fn()`` raises SceneError: one line, < 400 chars, naming ``label`` and (if given) a key
    path on the line of ``key_path`` (an ancestor or a descendant of it), within MAX_SECONDS."""
    t0 = time.perf_counter()
    with pytest.raises(SceneError) as info:
        fn()
    elapsed = time.perf_counter() - t0
    msg = str(info.value)
    assert "\n" not in msg and "\r" not in msg, msg
    assert len(msg) < MAX_MESSAGE, msg
    assert msg.startswith(f"{label}: "), msg
    assert elapsed < MAX_SECONDS, (elapsed, msg)
    if key_path is not None:
        reported = msg[len(label) + 2:].split(": ", 1)[0]
        assert _ancestor_or_self(reported, key_path) or _ancestor_or_self(key_path, reported), (key_path, msg)
    if contains is not None:
        assert contains in msg, msg
    return msg


# ------------------------------------------------------------ walking the data
def _path(parts) -> str:
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


def _class_at(parts: tuple, node: dict):
    """The model class a mapping at ``parts`` is parsed into (None for an unknown position)."""
    if not parts:
        return Scene
    if parts == ("camera",):
        return Camera
    if len(parts) == 2 and parts[0] == "lights":
        return QuadLight
    if len(parts) == 2 and parts[0] == "shapes":
        return SHAPES.get(node.get("type"))
    if parts[-1] == "material":
        return MATERIALS.get(node.get("type"))
    if parts[-1] == "bump":
        return Bump
    return None


def _required(cls, node: dict) -> set[str]:
    req = {f.name for f in dataclasses.fields(cls) if f.init and f.name != "root"
           and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    if cls in SHAPES.values() or cls in MATERIALS.values():
        req.add("type")
    if cls is QuadLight:
        req.discard("power")
        if not ("power" in node and "radiance" in node):
            req.add("power" if "power" in node else "radiance")
    return req


def walk(d, parts=()):
    """Yield ``(parts, value)`` for every node of decoded YAML."""
    yield parts, d
    if isinstance(d, dict):
        for k, v in d.items():
            yield from walk(v, parts + (k,))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield from walk(v, parts + (i,))


def _set(d, parts, value):
    d = copy.deepcopy(d)
    node = d
    for p in parts[:-1]:
        node = node[p]
    if value is _DROP:
        del node[parts[-1]]
    else:
        node[parts[-1]] = value
    return d


_DROP = object()
# Fields where any negative value is out of range (coordinates and edges may be negative).
_NON_NEGATIVE = {"radius", "size", "height", "major_radius", "minor_radius", "fov", "width", "ior", "power",
                 "radiance", "albedo", "reflectance", "transmittance", "frequency", "scale", "amplitude", "seed"}


def data_mutations(data: dict) -> list[tuple[str, dict, str]]:
    """``(what, mutated data, key path)`` for every leaf and mapping of ``data``, each
    certainly invalid: retyped, NaN/inf/huge/negative numbers, dropped required keys,
    unknown keys, over-deep values."""
    out = []
    for parts, v in walk(data):
        if not parts:
            continue
        kp = _path(parts)
        field = next((p for p in reversed(parts) if isinstance(p, str)), "")
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            out += [("str", _set(data, parts, "abc"), kp), ("nan", _set(data, parts, math.nan), kp),
                    ("inf", _set(data, parts, math.inf), kp), ("-inf", _set(data, parts, -math.inf), kp),
                    ("huge", _set(data, parts, 1e300), kp), ("bool", _set(data, parts, True), kp),
                    ("list", _set(data, parts, [1, 2]), kp)]
            if field in _NON_NEGATIVE:
                out.append(("negative", _set(data, parts, -1.5), kp))
        elif isinstance(v, list) and v and all(isinstance(c, (int, float)) for c in v):
            out += [("short", _set(data, parts, v[:2]), kp), ("long", _set(data, parts, v + [0.0]), kp),
                    ("scalar", _set(data, parts, 1.0), kp), ("deep", _set(data, parts, _nest(40)), kp)]
        elif isinstance(v, dict):
            out.append(("unknown", _set(data, parts + ("colour",), 1), kp + ".colour"))
            cls = _class_at(parts, v)
            for key in sorted(_required(cls, v) if cls else ()):
                if key in v:
                    out.append((f"drop-{key}", _set(data, parts + (key,), _DROP), f"{kp}.{key}"))
        elif isinstance(v, str) and field == "type":
            out.append(("type", _set(data, parts, "cone"), kp))
    for key in ("camera", "shapes", "lights"):
        out.append((f"drop-{key}", _set(data, (key,), _DROP), key))
    out.append(("unknown-top", _set(data, ("colour",), 1), "colour"))
    return out


def _nest(depth: int):
    v: list = [1.0]
    for _ in range(depth):
        v = [v]
    return v


# ------------------------------------------------------------ text-level damage
def flow_yaml(d, dup_at: tuple | None = None, parts=()) -> str:
    """``d`` as one-line flow YAML; the mapping at ``dup_at`` repeats its first key."""
    if isinstance(d, dict):
        items = [f"{json.dumps(k)}: {flow_yaml(v, dup_at, parts + (k,))}" for k, v in d.items()]
        if parts == dup_at and d:
            k, v = next(iter(d.items()))
            items.append(f"{json.dumps(k)}: {flow_yaml(v, None, parts + (k,))}")
        return "{" + ", ".join(items) + "}"
    if isinstance(d, list):
        return "[" + ", ".join(flow_yaml(v, dup_at, parts + (i,)) for i, v in enumerate(d)) + "]"
    return yaml.safe_dump(d, default_flow_style=True).split("\n")[0]


def duplicate_key_cases(data: dict) -> list[tuple[str, str, str]]:
    """``(what, text, key path of the repeated key)`` for every mapping."""
    out = []
    for parts, v in walk(data):
        if isinstance(v, dict) and v:
            first = next(iter(v))
            out.append((f"dup@{_path(parts) or 'root'}", flow_yaml(data, dup_at=parts),
                        _path(parts + (first,))))
    return out


def text_cases(text: str) -> list[tuple[str, bytes]]:
    """Damage that lives below the YAML data model: bytes, structure, size."""
    raw = text.encode()
    mid = len(raw) // 2
    name_line = raw.index(b"name:")
    return [
        ("latin1", raw[:mid] + b"\xe9" + raw[mid:]),
        ("xff-start", b"\xff\xfe" + raw),
        ("nul-text", raw[:mid] + b"\0" + raw[mid:]),
        ("nul-name", raw[:name_line] + b'name: "a\\0b"\n' + raw[name_line:].split(b"\n", 1)[1]),
        ("bell", raw[:mid] + b"\x07" + raw[mid:]),
        ("bidi", raw[:name_line] + 'name: "a\u202eb"\n'.encode() + raw[name_line:].split(b"\n", 1)[1]),
        ("deep-text", b"name: " + b"[" * 100_000 + b"]" * 100_000 + b"\n"),
        ("deep-map", b"name: " + b"{a: " * 10_000 + b"1" + b"}" * 10_000 + b"\n"),
        ("alias-bomb", b'a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n' + b"".join(
            f"{chr(98 + i)}: &{chr(98 + i)} [{', '.join(['*' + chr(97 + i)] * 9)}]\n".encode() for i in range(8))),
        ("anchor-only", raw.replace(b"camera:", b"camera: &cam", 1)),
        ("alias-in-shapes", raw.replace(b"camera:", b"camera: &cam", 1) + b"extra: *cam\n"),
        ("merge-key", raw + b"<<: {name: x}\n"),
        ("int-key", raw + b"1: 2\n"),
        ("too-big", b"name: x\n" + b"#" * (1 << 20) + b"\n"),
        ("broken-flow", raw[:mid] + b"\n[1, 2\n"),
        ("python-tag", b"name: !!python/object/apply:os.system [echo hi]\n" + raw),
        ("empty", b""),
        ("scalar-doc", b"42\n"),
        ("list-doc", b"- 1\n- 2\n"),
        ("two-docs", raw + b"\n---\n" + raw),
        ("huge-int", raw.replace(b"fov: ", b"fov: " + b"9" * 5000 + b" #", 1)),
        ("long-str", raw[:name_line] + b"name: " + b"x" * 500_000 + b"\n" + raw[name_line:].split(b"\n", 1)[1]),
    ]


# ------------------------------------------------------------ physical ranges
def magnitude_cases(data: dict) -> list[tuple[str, dict, str]]:
    """Values of the right type but absurd size (the issue's list and the bounds of limits.py)."""
    cases = []
    solid = [i for i, s in enumerate(data["shapes"]) if s["type"] not in ("quad", "mesh")]
    sh = solid[0] if solid else 0
    if solid:
        s = data["shapes"][sh]
        size_key = {"sphere": "radius", "cylinder": "radius", "torus": "major_radius", "box": "size"}[s["type"]]
        big = [1e308] * 3 if size_key == "size" else 1e308
        tiny = [1e-9] * 3 if size_key == "size" else 1e-9
        cases += [
            ("size-1e308", _set(data, ("shapes", sh, size_key), big), f"shapes[{sh}].{size_key}"),
            ("size-1e-9", _set(data, ("shapes", sh, size_key), tiny), f"shapes[{sh}].{size_key}"),
            ("coord-2e6", _set(data, ("shapes", sh, "center"), [2e6, 0.0, 0.0]), f"shapes[{sh}].center"),
            ("rotation-1e9", _set(data, ("shapes", sh, "rotation"), [0.0, 1e9, 0.0]), f"shapes[{sh}].rotation"),
        ]
    light = {k: v for k, v in data["lights"][0].items() if k != "power"}
    q = next(i for i, s in enumerate(data["shapes"]) if s["type"] == "quad")   # every scene has a floor quad
    cases += [
        ("corner-2e6", _set(data, ("shapes", q, "corner"), [0.0, -2e6, 0.0]), f"shapes[{q}].corner"),
        ("fov-1e-300", _set(data, ("camera", "fov"), 1e-300), "camera.fov"),
        ("fov-179.5", _set(data, ("camera", "fov"), 179.5), "camera.fov"),
        ("fov-0", _set(data, ("camera", "fov"), 0.0), "camera.fov"),
        ("width-100000", _set(data, ("camera", "width"), 100_000), "camera.width"),
        ("height-0", _set(data, ("camera", "height"), 0), "camera.height"),
        ("width-float", _set(data, ("camera", "width"), 64.5), "camera.width"),
        ("eye-is-look_at", _set(data, ("camera", "eye"), data["camera"]["look_at"]), "camera.look_at"),
        ("up-parallel", _set(_set(data, ("camera", "eye"), [0.0, 5.0, 0.0]), ("camera", "look_at"), [0.0, 0.0, 0.0]),
         "camera.up"),
        ("power-1e300", _set(data, ("lights", 0, "power"), [1e300, 60.0, 60.0]), "lights[0].power"),
        ("power-2e12", _set(data, ("lights", 0, "power"), [2e12, 0.0, 0.0]), "lights[0].power"),
        ("power-zero", _set(data, ("lights",), [{**data["lights"][0], "power": [0.0, 0.0, 0.0]}]), "lights"),
        ("power-and-radiance", _set(data, ("lights", 0, "radiance"), [1.0, 1.0, 1.0]), "lights[0].power"),
        ("radiance-huge", _set(data, ("lights", 0), {**light, "radiance": [1e15, 1.0, 1.0]}), "lights[0].radiance"),
        ("radiance-negative", _set(data, ("lights", 0), {**light, "radiance": [-1.0, 1.0, 1.0]}), "lights[0].radiance"),
        ("no-lights", _set(data, ("lights",), []), "lights"),
        ("no-shapes", _set(data, ("shapes",), []), "shapes"),
        ("light-edge-1e-9", _set(data, ("lights", 0, "edge_u"), [1e-9, 0.0, 0.0]), "lights[0].edge_u"),
        ("quad-parallel", _set(data, ("shapes", q, "edge_v"), [2 * c for c in data["shapes"][q]["edge_u"]]),
         f"shapes[{q}].edge_v"),
        ("name-int", _set(data, ("name",), 5), "name"),
        ("shapes-mapping", _set(data, ("shapes",), {"a": 1}), "shapes"),
    ]
    spec = [i for i, x in enumerate(data["shapes"]) if x.get("material", {}).get("type") == "dielectric"]
    if spec:
        i = spec[0]
        cases += [("ior-1e308", _set(data, ("shapes", i, "material", "ior"), 1e308), f"shapes[{i}].material.ior"),
                  ("ior-1", _set(data, ("shapes", i, "material", "ior"), 1.0), f"shapes[{i}].material.ior"),
                  ("ior-11", _set(data, ("shapes", i, "material", "ior"), 11.0), f"shapes[{i}].material.ior")]
    bump = {"amplitude": 0.1, "frequency": 3.0, "seed": 1}
    cases += [
        ("bump-amplitude", _set(data, ("shapes", sh, "bump"), {**bump, "amplitude": 1e9}), f"shapes[{sh}].bump.amplitude"),
        ("bump-frequency", _set(data, ("shapes", sh, "bump"), {**bump, "frequency": 1e9}), f"shapes[{sh}].bump.frequency"),
        ("bump-frequency-0", _set(data, ("shapes", sh, "bump"), {**bump, "frequency": 0.0}), f"shapes[{sh}].bump.frequency"),
        ("bump-seed", _set(data, ("shapes", sh, "bump"), {**bump, "seed": 2**40}), f"shapes[{sh}].bump.seed"),
    ]
    return cases


def rng_subset(items: list, n: int, seed: int) -> list:
    """A fixed random subset of ``n`` items (the full cross product is too slow for make test)."""
    if len(items) <= n:
        return items
    idx = np.random.default_rng(seed).choice(len(items), n, replace=False)
    return [items[i] for i in sorted(idx)]
