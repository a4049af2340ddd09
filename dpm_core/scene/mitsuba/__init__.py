"""Mitsuba 3 scene XML import (``version="3.x"``) into the project's scene model.

    ms = load_mitsuba("scene.xml", params={"spp": 4}, lenient=False)
    ms.scene      # dpm_core.scene.Scene; its Mesh shapes name keys of ms.meshes
    ms.meshes     # {"meshes/003_bunny.ply": (vertices float32 [V,3] world m, faces int32 [F,3])}
    ms.mesh_uvs   # {"meshes/003_bunny.ply": per-vertex UVs float32 [V,2]} (bump-mapped meshes only)
    ms.textures   # {"textures/003_h.exr": float32 heights [H,W]} (bitmap bump maps, as Mitsuba reads them)
    ms.warnings   # what lenient=True skipped or approximated, one line each
    write_imported(ms, "out/")   # out/scene.yaml + out/meshes/*.ply + out/textures/*.exr

Everything the importer cannot represent exactly is a :class:`~dpm_core.scene.SceneError`
naming the file, the element path (``scene/shape[3]/bsdf/texture``) and the nearest
supported alternative; ``lenient=True`` skips such elements instead and lists them in
``warnings``. The supported subset is tabulated in the README ("Mitsuba scenes").
Nothing is written by :func:`load_mitsuba`; meshes are baked to world space (identity
placement in the returned Scene).
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...io.atomic import atomic_path
from ...io.exr import write_exr
from .. import model as m
from ..io import dump_scene, parse_scene, scene_to_dict
from .convert import Converter
from .xmltree import read_scene_tree

__all__ = ["MitsubaScene", "load_mitsuba", "ply_bytes", "write_imported"]


@dataclass(frozen=True)
class MitsubaScene:
    """An imported scene: ``scene`` (Mesh shapes refer to ``meshes`` keys, relative file
    names, identity placement), ``meshes`` (world-space float32 vertices in metres and int32
    triangles), ``warnings`` (lenient skips and approximations), ``params`` (the final
    ``$name`` table: caller's values over the file's ``<default>``s)."""

    scene: m.Scene
    meshes: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    params: dict[str, str] = field(default_factory=dict)
    mesh_uvs: dict[str, np.ndarray] = field(default_factory=dict)
    textures: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def files(self) -> int:
        """How many files besides scene.yaml the scene needs (meshes and textures)."""
        return len(self.meshes) + len(self.textures)


def load_mitsuba(path: str | os.PathLike, params: dict | None = None, lenient: bool = False) -> MitsubaScene:
    """Import a Mitsuba 3 XML scene; ``params`` override its ``<default>`` values."""
    path = Path(path)
    root, final = read_scene_tree(path, params)
    conv = Converter(path, lenient)
    scene = conv.scene(root, path.stem)
    # Backstop: the result must pass the project's own validation (what load_scene checks).
    parse_scene(scene_to_dict(scene), str(path))
    return MitsubaScene(scene=scene, meshes=dict(conv.meshes), warnings=tuple(conv.warnings), params=final,
                        mesh_uvs=dict(conv.mesh_uvs), textures=dict(conv.textures))


def ply_bytes(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray | None = None) -> bytes:
    """Binary little-endian PLY: float32 ``x y z`` (and ``u v`` when given) vertices,
    ``uchar``/``int32`` triangle lists."""
    v = np.ascontiguousarray(vertices, "<f4").reshape(-1, 3)
    if uv is not None:
        v = np.ascontiguousarray(np.concatenate([v, np.asarray(uv, "<f4").reshape(-1, 2)], axis=1))
    f = np.asarray(faces).reshape(-1, 3)
    rec = np.empty(len(f), np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    rec["n"], rec["i"] = 3, f
    uv_props = "property float u\nproperty float v\n" if uv is not None else ""
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\nproperty float x\n"
              f"property float y\nproperty float z\n{uv_props}element face {len(f)}\n"
              f"property list uchar int vertex_indices\nend_header\n")
    return header.encode("ascii") + v.tobytes() + rec.tobytes()


def exr_bytes(heights: np.ndarray) -> bytes:
    """A float32 one-channel (``Y``) EXR of a height texture, as bytes."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "t.exr"
        write_exr(path, {"Y": np.asarray(heights, np.float32)})
        return path.read_bytes()


def _write_if_changed(path: Path, data: bytes) -> None:
    if path.is_file() and path.read_bytes() == data:
        return  # unchanged: keep the file (and its mtime) as it is
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_imported(ms: MitsubaScene, folder: str | os.PathLike) -> list[str]:
    """Write ``folder/scene.yaml`` (canonical YAML), every mesh as binary PLY and every bump
    texture as EXR beside it; returns the paths written or found up to date, relative to
    ``folder``. Each file is written atomically, only when its bytes change, and ``scene.yaml``
    last, so a reader never sees a scene whose meshes or textures are missing."""
    folder = Path(folder)
    written = []
    for name, (v, f) in ms.meshes.items():
        _write_if_changed(folder / name, ply_bytes(v, f, ms.mesh_uvs.get(name)))
        written.append(name)
    for name, h in ms.textures.items():
        _write_if_changed(folder / name, exr_bytes(h))
        written.append(name)
    text = dump_scene(dataclasses.replace(ms.scene, root=None))
    _write_if_changed(folder / "scene.yaml", text.encode())
    written.append("scene.yaml")
    return written
