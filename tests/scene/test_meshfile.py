"""Mesh readers: exact round trips of known geometry, fan triangulation order, the
OBJ/PLY syntax variants real files use, and the speed of a 150k-triangle mesh."""

from __future__ import annotations

import struct
import time

import numpy as np
import pytest

from dpm_core.scene import load_mesh

N_TRI = 150_000


def _random_mesh(seed: int = 0):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(N_TRI // 2, 3)).astype(np.float32)
    f = rng.integers(0, len(v), size=(N_TRI, 3)).astype(np.int32)
    return v, f


def _ply_header(fmt: str, nv: int, nf: int, index: str = "int") -> bytes:
    return (f"ply\nformat {fmt} 1.0\nelement vertex {nv}\nproperty float x\nproperty float y\nproperty float z\n"
            f"element face {nf}\nproperty list uchar {index} vertex_indices\nend_header\n").encode()


@pytest.mark.parametrize("order", ["<", ">"])
def test_binary_ply_150k_triangles_is_exact_and_fast(tmp_path, order):
    v, f = _random_mesh()
    rec = np.zeros(len(f), dtype=[("n", "u1"), ("i", f"{order}i4", (3,))])
    rec["n"], rec["i"] = 3, f
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    p = tmp_path / "m.ply"
    p.write_bytes(_ply_header(fmt, len(v), len(f)) + v.astype(f"{order}f4").tobytes() + rec.tobytes())
    t0 = time.perf_counter()
    v2, f2 = load_mesh(p)
    elapsed = time.perf_counter() - t0
    np.testing.assert_array_equal(v2, v)
    np.testing.assert_array_equal(f2, f)
    assert elapsed < 1.5, elapsed  # vectorised: ~0.1 s; a per-face Python loop took ~2 s


def test_obj_150k_triangles_is_exact_and_fast(tmp_path):
    v, f = _random_mesh(1)
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in v.astype(np.float64).tolist()]
    lines += [f"f {a}/{a}/{a} {b}//{b} {c}" for a, b, c in (f + 1).tolist()]
    p = tmp_path / "m.obj"
    p.write_text("\n".join(lines) + "\n")
    t0 = time.perf_counter()
    v2, f2 = load_mesh(p)
    elapsed = time.perf_counter() - t0
    np.testing.assert_array_equal(v2, v)
    np.testing.assert_array_equal(f2, f)
    assert elapsed < 6.0, elapsed  # ~1 s on a loaded machine


def test_fan_triangulation_of_mixed_polygons(tmp_path):
    """A pentagon (p0..p4) fans into (p0 p1 p2), (p0 p2 p3), (p0 p3 p4), in file order, in
    binary PLY (row reader), ASCII PLY and OBJ alike."""
    v = np.array([[np.cos(a), np.sin(a), 0.0] for a in np.linspace(0, 2 * np.pi, 6)[:5]] + [[0, 0, 1]], np.float32)
    polys = [[0, 1, 2, 3, 4], [0, 1, 5], [1, 2, 5, 4]]
    want = [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 1, 5], [1, 2, 5], [1, 5, 4]]
    body = b"".join(struct.pack("<B", len(q)) + struct.pack(f"<{len(q)}i", *q) for q in polys)
    (tmp_path / "b.ply").write_bytes(_ply_header("binary_little_endian", 6, 3) + v.astype("<f4").tobytes() + body)
    ascii_rows = "\n".join(" ".join(map(str, r)) for r in v.tolist()) + "\n"
    ascii_rows += "\n".join(f"{len(q)} " + " ".join(map(str, q)) for q in polys) + "\n"
    (tmp_path / "a.ply").write_bytes(_ply_header("ascii", 6, 3) + ascii_rows.encode())
    obj = "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in v.tolist())
    obj += "".join("f " + " ".join(str(i + 1) for i in q) + "\n" for q in polys)
    (tmp_path / "m.obj").write_text(obj)
    for name in ("b.ply", "a.ply", "m.obj"):
        v2, f2 = load_mesh(tmp_path / name)
        np.testing.assert_array_equal(v2, v)
        assert f2.tolist() == want, name


def test_obj_syntax_variants(tmp_path):
    """Indented lines, CRLF, tabs, vt/vn/o/g/s lines, negative (relative) indices."""
    text = ("# a quad\r\no q\r\n  v 0 0 0\r\nv\t1 0 0\r\nv 1 1 0 1.0\r\nv 0 1 0\r\nvt 0 0\r\nvn 0 0 1\r\n"
            "g grp\r\ns off\r\nusemtl m\r\n  f -4/1/1 -3/1/1 -2/1/1 -1/1/1\r\n")
    (tmp_path / "q.obj").write_bytes(text.encode())
    v, f = load_mesh(tmp_path / "q.obj")
    assert v.tolist() == [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    assert f.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_ply_extra_elements_and_properties_are_skipped(tmp_path):
    """Normals, colours, an edge element and a second list property do not disturb the read."""
    head = ("ply\nformat binary_little_endian 1.0\ncomment made by hand\nelement vertex 3\nproperty double x\n"
            "property double y\nproperty double z\nproperty uchar red\nelement face 1\n"
            "property list uchar uint vertex_indices\nproperty list uchar float texcoord\n"
            "element edge 1\nproperty int vertex1\nproperty int vertex2\nend_header\n").encode()
    verts = b"".join(struct.pack("<dddB", *p, 255) for p in [(0, 0, 0), (2, 0, 0), (0, 2, 0)])
    face = struct.pack("<B3I", 3, 0, 1, 2) + struct.pack("<B6f", 6, *range(6))
    (tmp_path / "x.ply").write_bytes(head + verts + face + struct.pack("<ii", 0, 1))
    v, f = load_mesh(tmp_path / "x.ply")
    assert v.tolist() == [[0, 0, 0], [2, 0, 0], [0, 2, 0]] and f.tolist() == [[0, 1, 2]]
