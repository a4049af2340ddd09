"""Triangle meshes from OBJ and PLY files (vertices and faces only), validated.

Normals in the files are ignored: smooth shading normals are recomputed from
the geometry (area-weighted vertex normals) so every mesh is treated alike.
Polygons are fan-triangulated in file order, so a mesh always gives the same
triangles.

Every problem is a one-line :class:`SceneError` naming the mesh file and the
place: a line (OBJ), an element/property (PLY header), a face or a vertex
index. Checked: readable UTF-8/ASCII text where text is expected, at most
``MAX_MESH_BYTES``, PLY property types of the PLY spec only (``float128`` and
the like are refused), a face element with an integer list property, a binary
body as long as the header promises, at least one vertex and one face, every
face with >= 3 vertices and indices in range (checked before any cast, so a
huge index is an error, not an ``OverflowError``), vertices finite in float32,
and a mesh of non-zero total area. PLY bodies are decoded with numpy in bulk
(a Python loop runs only for PLY faces of mixed sizes); OBJ is read line by line.
"""

from __future__ import annotations

import functools

import os
import struct
from pathlib import Path

import numpy as np

from .limits import SceneError, clip, one_line

MAX_MESH_BYTES = 1 << 30        # 1 GiB: ~30M triangles as binary PLY
MAX_HEADER = 1 << 16            # a PLY header is a few hundred bytes
MAX_COUNT = 2**31 - 1           # vertices / faces: int32 indices on the device
_F32_MAX = float(np.finfo(np.float32).max)


class _Bad(Exception):
    """A problem in a mesh file; the message is the part after the file name."""


def load_mesh(path: str | os.PathLike, label: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(vertices [V, 3] float32, faces [F, 3] int32)`` of an .obj or .ply file;
    polygons are fan-triangulated. Raises :class:`SceneError` ``"<label>: <what>"``,
    ``label`` defaulting to the path."""
    path = Path(path)
    label = one_line(str(path) if label is None else label)
    try:
        suffix = path.suffix.lower()
        if suffix not in (".obj", ".ply"):
            raise _Bad(f"expected an .obj or .ply file, got suffix {suffix!r}")
        try:
            st = path.stat()
        except (OSError, ValueError) as e:  # ValueError: a NUL byte in the path
            raise _Bad(f"cannot read ({getattr(e, 'strerror', None) or e})") from None
        return _load(str(path.resolve()), st.st_mtime_ns, st.st_size)
    except _Bad as e:
        raise SceneError(f"{label}: {e}") from None


@functools.lru_cache(maxsize=16)
def _load(path: str, mtime_ns: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Parse and validate a mesh file, once per (file, modification time, size): a stage
    validates a scene's meshes in ``load_scene`` and uploads them in ``build_device_scene``,
    and a 150k-triangle mesh costs 0.1-1 s to read. The arrays are read-only (shared)."""
    suffix = Path(path).suffix.lower()
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_MESH_BYTES + 1)
    except OSError as e:
        raise _Bad(f"cannot read ({e.strerror or e})") from None
    if len(raw) > MAX_MESH_BYTES:
        raise _Bad(f"larger than {MAX_MESH_BYTES} bytes")
    if not raw.strip():
        raise _Bad("empty file")
    v, counts, flat, base = _parse_obj(raw) if suffix == ".obj" else _parse_ply(raw)
    v, f = _validate(v, counts, flat, base)
    v.setflags(write=False)
    f.setflags(write=False)
    return v, f


# ------------------------------------------------------------------ validation
def _validate(v: np.ndarray, counts: np.ndarray, flat: np.ndarray, base: int):
    """Check polygons (``counts`` [P] vertices each, ``flat`` indices, 0-based, int64 or
    float64) against ``v`` [V, 3] and fan-triangulate. ``base`` is how the file numbers
    vertices (OBJ 1, PLY 0), for the messages."""
    nv = len(v)
    if nv == 0:
        raise _Bad("no vertices")
    if len(counts) == 0:
        raise _Bad("no faces")
    if nv > MAX_COUNT:
        raise _Bad(f"{nv} vertices, at most {MAX_COUNT} supported")
    with np.errstate(over="ignore"):  # a double beyond float32 becomes inf here: check after the cast
        v32 = v.astype(np.float32)
    bad = ~np.isfinite(v32).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise _Bad(f"vertex {i} must be finite (in float32), got {clip(str(tuple(v[i].tolist())))}")
    short = counts < 3
    if short.any():
        i = int(np.argmax(short))
        raise _Bad(f"face {i} has {int(counts[i])} vertices, need >= 3")
    offsets = np.concatenate([[0], np.cumsum(counts)])
    out = (flat < 0) | (flat >= nv)
    if flat.dtype.kind == "f":  # ASCII PLY: indices were read as numbers
        out |= flat != np.floor(flat)
    if out.any():
        pos = int(np.argmax(out))
        face = int(np.searchsorted(offsets, pos, side="right") - 1)
        x = flat[pos]
        shown = int(x) + base if float(x).is_integer() and abs(x) < 2**62 else clip(repr(float(x)))
        raise _Bad(f"face {face} index {shown} out of range ({base}..{nv - 1 + base})")
    flat = flat.astype(np.int64)
    ntri = counts - 2
    if int(ntri.sum()) > MAX_COUNT:
        raise _Bad(f"{int(ntri.sum())} triangles, at most {MAX_COUNT} supported")
    # Fan (p0, pk, pk+1), k = 1..n-2, polygon after polygon: the same order as a per-face loop.
    poly = np.repeat(np.arange(len(counts)), ntri)
    first = offsets[:-1][poly]
    k = np.arange(len(poly)) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
    f = np.stack([flat[first], flat[first + k], flat[first + k + 1]], axis=1)
    vd = v.astype(np.float64)
    area2 = np.linalg.norm(np.cross(vd[f[:, 1]] - vd[f[:, 0]], vd[f[:, 2]] - vd[f[:, 0]]), axis=1)
    if not area2.sum() > 0.0:
        raise _Bad("every face has zero area")
    return v32, f.astype(np.int32)


# ------------------------------------------------------------------------- OBJ
def _parse_obj(raw: bytes):
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise _Bad(f"line {line}: not UTF-8 text (byte 0x{raw[e.start]:02x} at offset {e.start})") from None
    if "\0" in text:
        raise _Bad(f"line {text.count(chr(10), 0, text.index(chr(0))) + 1}: NUL byte in a text file")
    verts: list[float] = []
    counts: list[int] = []
    flat: list[int] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line or line[0] not in "vf \t":
            continue  # o, g, s, usemtl, comments: not needed
        parts = line.split()
        if not parts or parts[0] not in ("v", "f"):
            continue  # vt, vn, vp
        if parts[0] == "v":
            try:
                verts.extend((float(parts[1]), float(parts[2]), float(parts[3])))
            except (ValueError, IndexError):
                raise _Bad(f"line {lineno}: expected 'v x y z', got {clip(repr(line))}") from None
            continue
        nv = len(verts) // 3
        for tok in parts[1:]:
            try:
                i = int(tok.split("/", 1)[0])
            except ValueError:
                raise _Bad(f"line {lineno}: bad face index {clip(repr(tok))}") from None
            if i < 0:  # relative to the vertices read so far
                if i < -nv:
                    raise _Bad(f"line {lineno}: face {len(counts)} index {clip(str(i))} out of range "
                               f"(-{nv}..-1 here)")
                i = nv + i + 1
            flat.append(i - 1 if i <= 2**62 else 2**62)  # a huge index stays huge, and an int64
        counts.append(len(parts) - 1)
    v = np.array(verts, np.float64).reshape(-1, 3)
    return v, np.array(counts, np.int64), np.array(flat, np.int64), 1


# ------------------------------------------------------------------------- PLY
_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
              "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2",
              "uint16": "u2", "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8"}
_STRUCT = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}
_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")


def _ply_type(elem: str, prop: str, t: str, integer: bool = False) -> str:
    if t not in _PLY_TYPES:
        raise _Bad(f"header: element {elem}: property {prop}: type {clip(repr(t))} not supported "
                   f"(expected one of {sorted(set(_PLY_TYPES))})")
    if integer and _PLY_TYPES[t][0] == "f":
        raise _Bad(f"header: element {elem}: property {prop}: list counts and indices must be integers, got {t}")
    return _PLY_TYPES[t]


def _ply_header(raw: bytes):
    """``(format, [(name, count, [(prop, code) or (prop, count code, item code)])], body)``."""
    if not raw.startswith((b"ply\n", b"ply\r\n")):
        raise _Bad("not a PLY file (missing 'ply' magic line)")
    end = raw.find(b"end_header", 0, MAX_HEADER)
    if end < 0:
        raise _Bad(f"header: no end_header in the first {MAX_HEADER} bytes")
    try:
        lines = raw[:end].decode("ascii").splitlines()
    except UnicodeDecodeError as e:
        raise _Bad(f"header: not ASCII (byte 0x{raw[e.start]:02x} at offset {e.start})") from None
    nl = raw.find(b"\n", end)
    body = raw[nl + 1:] if nl >= 0 else b""
    fmt, elements = None, []
    for n, line in enumerate(lines[1:], 2):
        p = line.split()
        if not p or p[0] in ("comment", "obj_info"):
            continue
        if p[0] == "format" and len(p) >= 2:
            if p[1] not in _FORMATS:
                raise _Bad(f"header: format {clip(repr(p[1]))} not supported (expected one of {list(_FORMATS)})")
            fmt = p[1]
        elif p[0] == "element" and len(p) == 3:
            if not p[2].isdigit() or int(p[2]) > MAX_COUNT:
                raise _Bad(f"header: element {clip(p[1])}: count must be an integer in [0, {MAX_COUNT}], "
                           f"got {clip(repr(p[2]))}")
            elements.append((p[1], int(p[2]), []))
        elif p[0] == "property" and elements and (len(p) == 3 or (len(p) == 5 and p[1] == "list")):
            elem, props = elements[-1][0], elements[-1][2]
            if p[1] == "list":
                props.append((p[4], _ply_type(elem, p[4], p[2], True), _ply_type(elem, p[4], p[3])))
            else:
                props.append((p[2], _ply_type(elem, p[2], p[1])))
        else:
            raise _Bad(f"header line {n}: cannot read {clip(repr(line))}")
    if fmt is None:
        raise _Bad("header: no format line")
    return fmt, elements, body


def _parse_ply(raw: bytes):
    fmt, elements, body = _ply_header(raw)
    names = [e[0] for e in elements]
    if "vertex" not in names or "face" not in names:
        raise _Bad("PLY file needs 'vertex' and 'face' elements")
    for name, _, props in elements:
        if name == "vertex":
            pn = {p[0]: p for p in props}
            for c in "xyz":
                if c not in pn or len(pn[c]) != 2:
                    raise _Bad(f"header: element vertex: needs a scalar property {c}")
        if name == "face" and not any(len(p) == 3 for p in props):
            raise _Bad("header: element face has no list property "
                       "(expected 'property list uchar int vertex_indices')")
    reader = _PlyAscii(body) if fmt == "ascii" else _PlyBinary(body, "<" if fmt == "binary_little_endian" else ">")
    v = counts = flat = None
    for name, count, props in elements:
        if name == "face":
            lists = [p[0] for p in props if len(p) == 3]
            want = next((x for x in ("vertex_indices", "vertex_index") if x in lists), lists[0])
        else:
            want = None
        if want is not None and _float_items(props, want):
            raise _Bad(f"header: element face: property {want}: list counts and indices must be integers")
        cols, lst = reader.element(name, count, props, want)
        if name == "vertex":
            v = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float64)
        elif name == "face":
            counts, flat = lst
    return v, counts, flat, 0


def _float_items(props, want) -> bool:
    return next(p for p in props if p[0] == want)[2][0] == "f"


class _PlyBinary:
    """Reads binary PLY elements in order; ``element`` returns the scalar columns and,
    for ``want``, the list as ``(counts [N], flat items)``."""

    def __init__(self, body: bytes, bo: str):
        self.body, self.bo, self.off = body, bo, 0

    def _truncated(self, name: str, count: int):
        raise _Bad(f"element {name}: binary body truncated (header declares {count} rows, file ends "
                   f"at byte {len(self.body)} of the body)")

    def element(self, name, count, props, want):
        bo, body = self.bo, self.body
        scalars = [p for p in props if len(p) == 2]
        if len(scalars) == len(props):
            dt = np.dtype([(p[0], bo + p[1]) for p in props]) if props else np.dtype([])
            if self.off + dt.itemsize * count > len(body):
                self._truncated(name, count)
            arr = np.frombuffer(body, dt, count, self.off) if dt.itemsize else None
            self.off += dt.itemsize * count
            return ({p[0]: arr[p[0]] for p in props} if arr is not None else {}), None
        lists = [p for p in props if len(p) == 3]
        if len(lists) == 1 and count > 0:
            got = self._uniform(name, count, props)
            if got is not None:
                return got
        return self._rows(name, count, props, want)

    def _uniform(self, name, count, props):
        """Fast path: one list property whose length is the same in every row (all
        triangles, all quads): one structured dtype over the whole element."""
        bo, body = self.bo, self.body
        pre = sum(np.dtype(p[1]).itemsize for p in props[:next(i for i, p in enumerate(props) if len(p) == 3)])
        lp = next(p for p in props if len(p) == 3)
        ct = np.dtype(bo + lp[1])
        if self.off + pre + ct.itemsize > len(body):
            self._truncated(name, count)
        n = int(np.frombuffer(body, ct, 1, self.off + pre)[0])
        if n < 0:
            return None
        fields = [(p[0], bo + p[1]) if len(p) == 2 else [("__n", bo + p[1]), ("__items", bo + p[2], (n,))]
                  for p in props]
        dt = np.dtype([x for f in fields for x in (f if isinstance(f, list) else [f])])
        if self.off + dt.itemsize * count > len(body):
            return None  # maybe mixed sizes with a shorter average: let the row reader decide
        arr = np.frombuffer(body, dt, count, self.off)
        if not (arr["__n"] == n).all():
            return None
        self.off += dt.itemsize * count
        cols = {p[0]: arr[p[0]] for p in props if len(p) == 2}
        items = arr["__items"].reshape(-1).astype(np.int64) if n else np.zeros(0, np.int64)
        return cols, (np.full(count, n, np.int64), items)

    def _rows(self, name, count, props, want):
        """General path: walk the rows (mixed polygon sizes, several lists)."""
        bo, body, off = self.bo, self.body, self.off
        least = sum(np.dtype(p[1]).itemsize for p in props)  # a row of empty lists
        if off + least * count > len(body):  # before allocating per-row arrays of a made-up count
            self._truncated(name, count)
        codes = [(p[0], struct.Struct(bo + _STRUCT[p[1]]), None) if len(p) == 2 else
                 (p[0], struct.Struct(bo + _STRUCT[p[1]]), np.dtype(bo + p[2])) for p in props]
        scal = {p[0]: np.empty(count) for p in props if len(p) == 2}
        counts = np.empty(count, np.int64)
        chunks = []
        try:
            for r in range(count):
                for pname, st, it in codes:
                    (x,) = st.unpack_from(body, off)
                    off += st.size
                    if it is None:
                        scal[pname][r] = x
                        continue
                    if x < 0:
                        raise _Bad(f"element {name} row {r}: property {pname}: negative list length {x}")
                    if off + x * it.itemsize > len(body):
                        self._truncated(name, count)
                    if pname == want:
                        counts[r] = x
                        chunks.append(body[off:off + x * it.itemsize])
                    off += x * it.itemsize
        except struct.error:
            self._truncated(name, count)
        self.off = off
        it = next(c[2] for c in codes if c[0] == want) if want else None
        flat = np.frombuffer(b"".join(chunks), it).astype(np.int64) if want else None
        return scal, ((counts, flat) if want else None)


class _PlyAscii:
    """Reads ASCII PLY elements in order from the whitespace-separated tokens."""

    def __init__(self, body: bytes):
        self.tok, self.pos = body.split(), 0

    def _numbers(self, name, toks) -> np.ndarray:
        try:
            return np.array(toks, dtype=np.bytes_).astype(np.float64)
        except ValueError:
            bad = next(t for t in toks if not _is_number(t))
            raise _Bad(f"element {name}: expected a number, got {clip(repr(bad.decode('latin-1')))}") from None

    def element(self, name, count, props, want):
        width = len(props)
        if all(len(p) == 2 for p in props):
            toks = self.tok[self.pos:self.pos + count * width]
            if len(toks) < count * width:
                raise _Bad(f"element {name}: file ends early (header declares {count} rows)")
            self.pos += count * width
            a = self._numbers(name, toks).reshape(count, width)
            return {p[0]: a[:, i] for i, p in enumerate(props)}, None
        lists = [i for i, p in enumerate(props) if len(p) == 3]
        if len(lists) == 1 and count > 0:
            got = self._uniform(name, count, props, lists[0])
            if got is not None:
                return got
        return self._rows(name, count, props, want)

    def _uniform(self, name, count, props, li):
        """Fast path: one list whose length is the same in every row: one 2-D block."""
        if self.pos + li >= len(self.tok):
            raise _Bad(f"element {name}: file ends early (header declares {count} rows)")
        try:
            n = int(self.tok[self.pos + li])
        except ValueError:
            return None
        width = len(props) + n
        toks = self.tok[self.pos:self.pos + count * width]
        if n < 0 or len(toks) < count * width:
            return None
        a = self._numbers(name, toks).reshape(count, width)
        if not (a[:, li] == n).all():
            return None
        self.pos += count * width
        scalars = [i for i in range(len(props)) if i != li]
        cols = {props[i][0]: a[:, i if i < li else i + n] for i in scalars}
        return cols, (np.full(count, n, np.int64), a[:, li + 1:li + 1 + n].reshape(-1))

    def _rows(self, name, count, props, want):
        """General path: rows of different lengths, walked in Python."""
        tok, pos = self.tok, self.pos
        if pos + count * len(props) > len(tok):  # every row has a token per property at least
            raise _Bad(f"element {name}: file ends early (header declares {count} rows)")
        scal = {p[0]: np.empty(count) for p in props if len(p) == 2}
        counts, chunks = np.empty(count, np.int64), []
        for r in range(count):
            for p in props:
                if pos >= len(tok):
                    raise _Bad(f"element {name}: file ends early at row {r} (header declares {count} rows)")
                try:
                    x = float(tok[pos])
                except ValueError:
                    raise _Bad(f"element {name} row {r}: expected a number, got "
                               f"{clip(repr(tok[pos].decode('latin-1')))}") from None
                pos += 1
                if len(p) == 2:
                    scal[p[0]][r] = x
                    continue
                if not (x >= 0 and x.is_integer() and pos + x <= len(tok)):
                    raise _Bad(f"element {name} row {r}: property {p[0]}: bad list length {clip(repr(x))}")
                n = int(x)
                if p[0] == want:
                    counts[r] = n
                    chunks.append(tok[pos:pos + n])
                pos += n
        self.pos = pos
        flat = self._numbers(name, [t for c in chunks for t in c]) if want else None
        return scal, ((counts, flat) if want else None)


def _is_number(t: bytes) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False
