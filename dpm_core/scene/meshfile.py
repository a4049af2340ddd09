"""Triangle meshes from OBJ and PLY files (vertices and faces only).

Normals in the files are ignored: smooth shading normals are recomputed from
the geometry (area-weighted vertex normals) so every mesh is treated alike.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .io import SceneError


def load_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(vertices [V, 3] float32, faces [F, 3] int32)``; polygons are
    fan-triangulated. Raises :class:`SceneError` naming the file on bad input."""
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix == ".obj":
            v, f = _load_obj(path)
        elif suffix == ".ply":
            v, f = _load_ply(path)
        else:
            raise SceneError(f"{path}: expected an .obj or .ply file")
    except (ValueError, IndexError, UnicodeDecodeError) as e:
        if isinstance(e, SceneError):
            raise
        raise SceneError(f"{path}: malformed mesh file ({e})") from None
    if len(f) == 0:
        raise SceneError(f"{path}: mesh has no faces")
    if f.min() < 0 or f.max() >= len(v):
        raise SceneError(f"{path}: face index out of range (0..{len(v) - 1})")
    if not np.isfinite(v).all():
        raise SceneError(f"{path}: vertex coordinates must be finite")
    return v.astype(np.float32), f.astype(np.int32)


def _fan(poly: list[int]) -> list[list[int]]:
    return [[poly[0], poly[i], poly[i + 1]] for i in range(1, len(poly) - 1)]


def _load_obj(path: Path):
    verts, faces = [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            verts.append([float(x) for x in parts[1:4]])
        elif parts[0] == "f":
            idx = []
            for tok in parts[1:]:
                i = int(tok.split("/")[0])
                idx.append(i - 1 if i > 0 else len(verts) + i)  # OBJ: 1-based, negative = relative
            faces.extend(_fan(idx))
    return np.array(verts, np.float64).reshape(-1, 3), np.array(faces, np.int64).reshape(-1, 3)


_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
              "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2",
              "uint16": "u2", "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8"}


def _load_ply(path: Path):
    raw = path.read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise ValueError("not a PLY file (missing 'ply' magic or end_header)")
    header = raw[:end].decode("ascii").splitlines()
    body = raw[raw.index(b"\n", end) + 1:]
    fmt, elements = None, []
    for line in header:
        p = line.split()
        if not p:
            continue
        if p[0] == "format":
            fmt = p[1]
        elif p[0] == "element":
            elements.append([p[1], int(p[2]), []])
        elif p[0] == "property":
            elements[-1][2].append(p[1:])
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ValueError(f"unsupported PLY format {fmt}")
    verts = faces = None
    if fmt == "ascii":
        tokens = body.decode("ascii").split()
        pos = 0
        for name, count, props in elements:
            rows = []
            for _ in range(count):
                row = []
                for prop in props:
                    if prop[0] == "list":
                        n = int(tokens[pos]); pos += 1
                        row.append([int(float(t)) for t in tokens[pos:pos + n]]); pos += n
                    else:
                        row.append(float(tokens[pos])); pos += 1
                rows.append(row)
            verts, faces = _ply_collect(name, props, rows, verts, faces)
    else:
        bo = "<" if fmt == "binary_little_endian" else ">"
        off = 0
        for name, count, props in elements:
            if all(p[0] != "list" for p in props):
                dt = np.dtype([(p[1], bo + _PLY_TYPES[p[0]]) for p in props])
                arr = np.frombuffer(body, dt, count, off); off += dt.itemsize * count
                rows = [list(r) for r in arr]
            else:
                rows = []
                for _ in range(count):
                    row = []
                    for prop in props:
                        if prop[0] == "list":
                            ct, it = np.dtype(bo + _PLY_TYPES[prop[1]]), np.dtype(bo + _PLY_TYPES[prop[2]])
                            n = int(np.frombuffer(body, ct, 1, off)[0]); off += ct.itemsize
                            row.append(np.frombuffer(body, it, n, off).tolist()); off += it.itemsize * n
                        else:
                            t = np.dtype(bo + _PLY_TYPES[prop[0]])
                            row.append(float(np.frombuffer(body, t, 1, off)[0])); off += t.itemsize
                    rows.append(row)
            verts, faces = _ply_collect(name, props, rows, verts, faces)
    if verts is None or faces is None:
        raise ValueError("PLY file needs 'vertex' and 'face' elements")
    return verts, faces


def _ply_collect(name, props, rows, verts, faces):
    names = [p[-1] for p in props]
    if name == "vertex":
        ix = [names.index(c) for c in ("x", "y", "z")]
        verts = np.array([[r[i] for i in ix] for r in rows], np.float64).reshape(-1, 3)
    elif name == "face":
        li = next(i for i, p in enumerate(props) if p[0] == "list")
        tris = []
        for r in rows:
            tris.extend(_fan([int(i) for i in r[li]]))
        faces = np.array(tris, np.int64).reshape(-1, 3)
    return verts, faces
