"""Texture coordinates of OBJ and PLY meshes, per triangle corner, for bitmap bump maps.

:func:`load_mesh_uv` returns float32 [F, 3, 2]: the (u, v) of corner k of triangle f of
:func:`.meshfile.load_mesh`'s faces (the same fan triangulation), so UV seams (an OBJ vertex
with different ``vt`` in different faces) need no vertex splitting. Conventions follow
Mitsuba 3's loaders: OBJ ``vt`` v is flipped (``v = 1 - vt_v``, Mitsuba's default
``flip_tex_coords``: OBJ files store v upwards, bitmaps row 0 at the top); PLY vertex
properties ``u``/``v`` (or ``s``/``t``, ``texture_u``/``texture_v``) are taken as they are.
Only meshes with a bump map are read a second time for this.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

from .limits import SceneError, clip, one_line
from .meshfile import MAX_MESH_BYTES, _Bad, _ply_header, _PlyAscii, _PlyBinary, load_mesh

PLY_UV_NAMES = (("u", "v"), ("s", "t"), ("texture_u", "texture_v"))


def load_mesh_uv(path: str | os.PathLike, label: str | None = None) -> np.ndarray:
    """Per-corner UVs float32 [F, 3, 2] of the mesh file (read-only); a file without texture
    coordinates (or with a face lacking them) is a :class:`SceneError` naming it."""
    path = Path(path)
    label = one_line(str(path) if label is None else label)
    _, faces = load_mesh(path, label)  # validates the geometry first (cached)
    try:
        st = path.stat()
        uv = _load(str(path.resolve()), st.st_mtime_ns, st.st_size, len(faces))
    except _Bad as e:
        raise SceneError(f"{label}: {e}") from None
    except OSError as e:
        raise SceneError(f"{label}: cannot read ({e.strerror or e})") from None
    return uv


@functools.lru_cache(maxsize=16)
def _load(path: str, mtime_ns: int, size: int, n_faces: int) -> np.ndarray:
    with open(path, "rb") as fh:
        raw = fh.read(MAX_MESH_BYTES + 1)
    if path.lower().endswith(".obj"):
        uv = _obj_uv(raw)
    else:
        per_vertex = _ply_uv(raw)
        uv = per_vertex[np.asarray(load_mesh(path)[1], np.int64)]
    if len(uv) != n_faces:  # cannot happen for a file load_mesh accepted; a cheap guard
        raise _Bad(f"{len(uv)} textured triangles for {n_faces} faces")
    with np.errstate(over="ignore"):
        uv = uv.astype(np.float32)
    if not np.isfinite(uv).all():
        raise _Bad("texture coordinates must be finite (in float32)")
    uv.setflags(write=False)
    return uv


def _obj_uv(raw: bytes) -> np.ndarray:
    text = raw.decode("utf-8")  # load_mesh has checked it is UTF-8 without NUL
    if not any(line.split()[:1] == ["vt"] for line in text.splitlines()):
        raise _Bad("no texture coordinates ('vt' lines); a bump map needs UVs")
    vts: list[tuple[float, float]] = []
    corners: list[int] = []
    counts: list[int] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "vt":
            try:
                vts.append((float(parts[1]), 1.0 - float(parts[2])))
            except (ValueError, IndexError):
                raise _Bad(f"line {lineno}: expected 'vt u v', got {clip(repr(line))}") from None
        elif parts[0] == "f":
            for tok in parts[1:]:
                sub = tok.split("/")
                if len(sub) < 2 or not sub[1]:
                    raise _Bad(f"line {lineno}: face {len(counts)} has a corner without texture "
                               f"coordinates ({clip(repr(tok))}); a bump map needs 'f v/vt ...'")
                try:
                    i = int(sub[1])
                except ValueError:
                    raise _Bad(f"line {lineno}: bad texture index {clip(repr(tok))}") from None
                i = len(vts) + i if i < 0 else i - 1
                if not 0 <= i < len(vts):
                    raise _Bad(f"line {lineno}: face {len(counts)} texture index {clip(sub[1])} out of range "
                               f"(1..{len(vts)} here)")
                corners.append(i)
            counts.append(len(parts) - 1)
    table = np.asarray(vts, np.float64)
    flat = np.asarray(corners, np.int64)
    c = np.asarray(counts, np.int64)
    # the fan (p0, pk, pk+1) of meshfile._validate, polygon after polygon
    offsets = np.concatenate([[0], np.cumsum(c)])
    ntri = c - 2
    poly = np.repeat(np.arange(len(c)), ntri)
    first = offsets[:-1][poly]
    k = np.arange(len(poly)) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
    idx = np.stack([flat[first], flat[first + k], flat[first + k + 1]], axis=1)
    return table[idx]


def _ply_uv(raw: bytes) -> np.ndarray:
    fmt, elements, body = _ply_header(raw)
    reader = _PlyAscii(body) if fmt == "ascii" else _PlyBinary(body, "<" if fmt == "binary_little_endian" else ">")
    for name, count, props in elements:
        scalars = {p[0] for p in props if len(p) == 2}
        names = next((pair for pair in PLY_UV_NAMES if set(pair) <= scalars), None)
        if name == "vertex":
            if names is None:
                raise _Bad("element vertex has no texture coordinates (properties u, v or s, t or "
                           "texture_u, texture_v); a bump map needs UVs")
            cols, _ = reader.element(name, count, props, None)
            return np.stack([cols[names[0]], cols[names[1]]], axis=1).astype(np.float64)
        lists = [p[0] for p in props if len(p) == 3]
        reader.element(name, count, props, lists[0] if lists else None)
    raise _Bad("PLY file needs a 'vertex' element")
