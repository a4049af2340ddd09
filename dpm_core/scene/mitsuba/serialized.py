"""Mitsuba's ``.serialized`` mesh format (reader), as documented for its ``serialized`` shape.

Layout, little endian: ``uint16`` format id ``0x041C``, ``uint16`` version (3 or 4), then a
zlib stream holding ``uint32`` flags (0x1 normals, 0x2 texcoords, 0x8 colours, 0x10 face
normals, 0x1000 single / 0x2000 double precision), (version 4:) a NUL-terminated UTF-8 name,
``uint64`` vertex and triangle counts, positions [V, 3], optional normals [V, 3], texcoords
[V, 2], colours [V, 3], then triangle indices [F, 3] (``uint32``; ``uint64`` above 2^32
vertices). Several meshes are concatenated, each with its own header; the file ends with the
offsets of every mesh (``uint64``, version 3: ``uint32``) and a ``uint32`` mesh count.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from ..io import SceneError

FORMAT_ID = 0x041C
MAX_MESH_BYTES = 1 << 31  # decompressed payload of one mesh
_NAME_MAX = 4096


def read_serialized(path: Path, shape_index: int, shown: str) -> tuple[np.ndarray, np.ndarray]:
    """Mesh ``shape_index`` of a ``.serialized`` file: ``(vertices [V,3] float64, faces [F,3]
    int64)`` in the file's object space. Every damage is a :class:`SceneError` naming ``shown``."""

    def bad(msg: str):
        return SceneError(f"{shown}: {msg}")

    try:
        raw = path.read_bytes()
    except OSError as e:
        raise bad(f"cannot read: {e.strerror}") from None
    if len(raw) < 4:
        raise bad("not a Mitsuba .serialized file (shorter than its header)")
    fmt, version = struct.unpack_from("<HH", raw, 0)
    if fmt != FORMAT_ID:
        raise bad(f"not a Mitsuba .serialized file (format id 0x{fmt:04X}, expected 0x{FORMAT_ID:04X})")
    if version not in (3, 4):
        raise bad(f"unsupported .serialized version {version} (expected 3 or 4)")
    offset = 0
    if shape_index > 0:
        if len(raw) < 8:
            raise bad("missing end-of-file mesh dictionary")
        (count,) = struct.unpack_from("<I", raw, len(raw) - 4)
        if shape_index >= count:
            raise bad(f"shape_index {shape_index} out of range (the file holds {count} meshes)")
        width = 8 if version == 4 else 4
        pos = len(raw) - 4 - width * (count - shape_index)
        if pos < 0:
            raise bad("end-of-file mesh dictionary is truncated")
        (offset,) = struct.unpack_from("<Q" if width == 8 else "<I", raw, pos)
        if offset + 4 > len(raw) or struct.unpack_from("<HH", raw, offset) != (fmt, version):
            raise bad(f"mesh {shape_index}: offset {offset} does not point at a mesh header")
    z = zlib.decompressobj()
    try:
        head = z.decompress(raw[offset + 4:], 4 + _NAME_MAX + 1 + 16)
        flags = struct.unpack_from("<I", head, 0)[0]
        pos = 4
        if version == 4:
            end = head.find(b"\0", pos)
            if end < 0:
                raise bad(f"mesh {shape_index}: name not terminated within {_NAME_MAX} bytes")
            pos = end + 1
        n_v, n_f = struct.unpack_from("<QQ", head, pos)
        pos += 16
        fsize = 8 if flags & 0x2000 else 4
        per_vertex = 3 + (3 if flags & 0x1 else 0) + (2 if flags & 0x2 else 0) + (3 if flags & 0x8 else 0)
        isize = 8 if n_v > 0xFFFFFFFF else 4
        need = n_v * per_vertex * fsize + n_f * 3 * isize
        if need > MAX_MESH_BYTES:
            raise bad(f"mesh {shape_index}: {n_v} vertices / {n_f} triangles exceed the "
                      f"{MAX_MESH_BYTES >> 20} MiB limit")
        body = head[pos:]
        if len(body) < need:
            body += z.decompress(z.unconsumed_tail, need - len(body))
    except zlib.error as e:
        raise bad(f"mesh {shape_index}: corrupt zlib stream ({e})") from None
    except struct.error:
        raise bad(f"mesh {shape_index}: truncated header") from None
    if len(body) < need:
        raise bad(f"mesh {shape_index}: truncated data ({len(body)} of {need} bytes)")
    ftype = np.dtype("<f8" if fsize == 8 else "<f4")
    verts = np.frombuffer(body, ftype, n_v * 3, 0).astype(np.float64).reshape(-1, 3)
    faces_at = n_v * per_vertex * fsize
    faces = np.frombuffer(body, np.dtype("<u8" if isize == 8 else "<u4"), n_f * 3, faces_at)
    faces = faces.astype(np.int64).reshape(-1, 3)
    if n_f == 0:
        raise bad(f"mesh {shape_index}: no triangles")
    if faces.max() >= n_v:
        raise bad(f"mesh {shape_index}: triangle index {int(faces.max())} out of range (0..{n_v - 1})")
    if not np.isfinite(verts).all():
        raise bad(f"mesh {shape_index}: vertex positions must be finite")
    return verts, faces
