"""Fuzz suite: hundreds of malformed scene files and meshes, generated from the valid
scenes in data/scenes and a few procedural ones. Each must be a SceneError whose message
is one line (< 400 characters) naming the file and the key path of the damage, raised in
well under a second; the valid sources must keep loading to the same canonical text."""

from __future__ import annotations

import os
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
import yaml

from dpm_core.scene import dump_scene, load_mesh, load_scene
from scene_fuzz import (check_error, data_mutations, duplicate_key_cases, magnitude_cases, rng_subset,
                        text_cases, valid_sources)

_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)  # test files only: speed, not canonical bytes
SOURCES = valid_sources()
SCENES_DIR = Path(__file__).resolve().parents[2] / "data" / "scenes"


@pytest.fixture
def scene_dir(tmp_path):
    """A scene folder whose meshes/ is the committed evaluation scenes' (their files reference it)."""
    # hard links, not a symlink: a mesh path resolving outside the scene's folder is refused
    shutil.copytree(SCENES_DIR / "meshes", tmp_path / "meshes", copy_function=os.link)
    return tmp_path
DATA = {k: yaml.safe_load(v) for k, v in SOURCES.items()}

MUTATIONS = [(f"{src}:{what}@{kp}", src, d, kp) for src, data in DATA.items()
             for what, d, kp in data_mutations(data)]
MUTATIONS = rng_subset(MUTATIONS, 200, seed=13)
MAGNITUDES = [(f"{src}:{what}", src, d, kp) for src, data in DATA.items() for what, d, kp in magnitude_cases(data)]
DUPLICATES = [(f"{src}:{what}", src, text, kp) for src, data in DATA.items()
              for what, text, kp in duplicate_key_cases(data)]
DUPLICATES = rng_subset(DUPLICATES, 30, seed=14)
TEXTS = [(f"{src}:{what}", raw) for src in ("glass_ball", "proc7_3") for what, raw in text_cases(SOURCES[src])]


def test_sources_are_valid_and_canonical(scene_dir):
    """The generators start from scenes that load, and loading them changes nothing."""
    tmp_path = scene_dir
    for name, text in SOURCES.items():
        p = tmp_path / f"{name}.yaml"
        p.write_text(text)
        scene = load_scene(p)
        if name.startswith("proc"):
            assert dump_scene(scene) == text  # the procedural dump is already canonical
        assert dump_scene(load_scene(p)) == dump_scene(scene)
    assert len(MUTATIONS) + len(MAGNITUDES) + len(DUPLICATES) + len(TEXTS) >= 300


@pytest.mark.parametrize("case,src,data,key_path", MUTATIONS, ids=[m[0] for m in MUTATIONS])
def test_data_mutation(scene_dir, case, src, data, key_path):
    tmp_path = scene_dir
    p = tmp_path / "scene.yaml"
    p.write_text(yaml.dump(data, Dumper=_DUMPER, sort_keys=False))
    check_error(lambda: load_scene(p), str(p), key_path)


@pytest.mark.parametrize("case,src,data,key_path", MAGNITUDES, ids=[m[0] for m in MAGNITUDES])
def test_absurd_magnitude(scene_dir, case, src, data, key_path):
    tmp_path = scene_dir
    p = tmp_path / "scene.yaml"
    p.write_text(yaml.dump(data, Dumper=_DUMPER, sort_keys=False))
    check_error(lambda: load_scene(p), str(p), key_path)


@pytest.mark.parametrize("case,src,text,key_path", DUPLICATES, ids=[m[0] for m in DUPLICATES])
def test_duplicate_key(tmp_path, case, src, text, key_path):
    """A repeated key at any depth is an error, never a silent last-one-wins."""
    p = tmp_path / "scene.yaml"
    p.write_text(text)
    check_error(lambda: load_scene(p), str(p), key_path, contains="duplicate key")


def test_flow_yaml_without_duplicates_is_the_same_scene(scene_dir):
    tmp_path = scene_dir
    """The duplicate-key generator's emitter is faithful: without the duplicate it is the same scene."""
    from scene_fuzz import flow_yaml
    for name in ("water_pool", "proc7_3"):
        a, b = tmp_path / "flow.yaml", tmp_path / "block.yaml"
        a.write_text(flow_yaml(DATA[name]))
        b.write_text(SOURCES[name])
        assert dump_scene(load_scene(a)) == dump_scene(load_scene(b))


@pytest.mark.parametrize("case,raw", TEXTS, ids=[t[0] for t in TEXTS])
def test_text_damage(tmp_path, case, raw):
    p = tmp_path / "scene.yaml"
    p.write_bytes(raw)
    msg = check_error(lambda: load_scene(p), str(p))
    if "alias" in case or "anchor" in case:
        assert "anchors and aliases are not allowed" in msg
    if case.endswith("deep-text") or case.endswith("deep-map"):
        assert "nest" in msg  # ours (> 32 levels) or libyaml's own limit


def test_unreadable_files(tmp_path):
    check_error(lambda: load_scene(tmp_path / "missing.yaml"), str(tmp_path / "missing.yaml"), contains="cannot read")
    check_error(lambda: load_scene(tmp_path), str(tmp_path), contains="cannot read")
    check_error(lambda: load_scene(str(tmp_path / "a\0b.yaml")), str(tmp_path / "a\\x00b.yaml"))


# ------------------------------------------------------------------ meshes
TETRA_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
TETRA_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int64)


def ply(fmt: str, vertex_props: str = "property float x\nproperty float y\nproperty float z\n",
        face_props: str = "property list uchar int vertex_indices\n", nv: int = 4, nf: int = 4,
        extra: str = "") -> bytes:
    return (f"ply\nformat {fmt} 1.0\n{extra}element vertex {nv}\n{vertex_props}element face {nf}\n{face_props}"
            f"end_header\n").encode()


def bin_faces(faces, count="B", index="<i") -> bytes:
    return b"".join(struct.pack(count, len(f)) + struct.pack(f"{index[0]}{len(f)}{index[1]}", *f) for f in faces)


V_BIN = TETRA_V.astype("<f4").tobytes()
ASCII_V = "0 0 0\n1 0 0\n0 1 0\n0 0 1\n"
ASCII_F = "3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n"

# (id, file name, bytes, expected part of the message)
BAD_MESHES = [
    ("obj-empty", "m.obj", b"", "empty file"),
    ("obj-blank", "m.obj", b"\n \n\t\n", "empty file"),
    ("obj-garbage", "m.obj", bytes(range(256)) * 8, "not UTF-8"),
    ("obj-nul", "m.obj", TETRA_OBJ.encode().replace(b"v 1", b"v \0 1", 1), "NUL byte"),
    ("obj-latin1", "m.obj", b"# caf\xe9\n" + TETRA_OBJ.encode(), "line 1: not UTF-8"),
    ("obj-nan", "m.obj", TETRA_OBJ.replace("v 1 0 0", "v nan 0 0").encode(), "vertex 1 must be finite"),
    ("obj-inf", "m.obj", TETRA_OBJ.replace("v 0 1 0", "v 0 -inf 0").encode(), "vertex 2 must be finite"),
    ("obj-f32-overflow", "m.obj", TETRA_OBJ.replace("v 0 0 1", "v 0 0 1e39").encode(), "vertex 3 must be finite"),
    ("obj-index-range", "m.obj", (TETRA_OBJ + "f 1 2 99\n").encode(), "face 4 index 99 out of range (1..4)"),
    ("obj-index-huge", "m.obj", (TETRA_OBJ + "f 1 2 99999999999999999999999\n").encode(), "face 4 index"),
    ("obj-index-5000-digits", "m.obj", (TETRA_OBJ + "f 1 2 " + "9" * 5000 + "\n").encode(), "bad face index"),
    ("obj-index-zero", "m.obj", (TETRA_OBJ + "f 0 1 2\n").encode(), "face 4 index 0 out of range"),
    ("obj-relative-range", "m.obj", (TETRA_OBJ + "f -1 -2 -9\n").encode(), "index -9 out of range"),
    ("obj-two-vertices", "m.obj", (TETRA_OBJ + "f 1 2\n").encode(), "face 4 has 2 vertices, need >= 3"),
    ("obj-no-faces", "m.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
    ("obj-no-vertices", "m.obj", b"f 1 2 3\n", "no vertices"),
    ("obj-bad-token", "m.obj", (TETRA_OBJ + "f 1 a 2\n").encode(), "bad face index 'a'"),
    ("obj-short-vertex", "m.obj", b"v 0 0\n" + TETRA_OBJ.encode(), "line 1: expected 'v x y z'"),
    ("obj-zero-area", "m.obj", b"v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", "zero area"),
    ("ply-magic", "m.ply", b"plx\n" + ply("ascii")[4:] + (ASCII_V + ASCII_F).encode(), "not a PLY file"),
    ("ply-no-end-header", "m.ply", ply("ascii").replace(b"end_header", b"end_headr"), "no end_header"),
    ("ply-non-ascii-header", "m.ply", ply("ascii", extra="comment caf\u00e9\n") + (ASCII_V + ASCII_F).encode(),
     "header: not ASCII"),
    ("ply-float128", "m.ply", ply("binary_little_endian", vertex_props="property float128 x\nproperty float y\n"
                                  "property float z\n") + b"\0" * 200, "type 'float128' not supported"),
    ("ply-face-no-list", "m.ply", ply("ascii", face_props="property int vertex_indices\n")
     + (ASCII_V + "0\n1\n2\n3\n").encode(), "element face has no list property"),
    ("ply-float-index", "m.ply", ply("ascii", face_props="property list uchar float vertex_indices\n")
     + (ASCII_V + ASCII_F).encode(), "must be integers"),
    ("ply-format", "m.ply", ply("binary_middle_endian") + V_BIN, "format 'binary_middle_endian' not supported"),
    ("ply-count-text", "m.ply", ply("ascii").replace(b"vertex 4", b"vertex four"), "count must be an integer"),
    ("ply-count-huge", "m.ply", ply("ascii").replace(b"vertex 4", b"vertex 99999999999999999999"),
     "count must be an integer"),
    ("ply-no-z", "m.ply", ply("ascii", vertex_props="property float x\nproperty float y\n")
     + (ASCII_V + ASCII_F).encode(), "needs a scalar property z"),
    ("ply-no-face-element", "m.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n0 0 0\n", "needs 'vertex' and 'face'"),
    ("ply-header-junk", "m.ply", ply("ascii").replace(b"end_header", b"frobnicate 3\nend_header") + b"0",
     "cannot read 'frobnicate 3'"),
    ("ply-truncated-vertices", "m.ply", ply("binary_little_endian") + V_BIN[:20], "element vertex: binary body truncated"),
    ("ply-truncated-faces", "m.ply", ply("binary_little_endian") + V_BIN + bin_faces(TETRA_F)[:30],
     "element face: binary body truncated"),
    ("ply-billion-faces", "m.ply", ply("binary_little_endian", nf=10**9) + V_BIN + bin_faces(TETRA_F),
     "element face: binary body truncated"),
    ("ply-index-uint32", "m.ply", ply("binary_little_endian", face_props="property list uchar uint vertex_indices\n")
     + V_BIN + bin_faces([[0, 1, 2], [0, 1, 3], [0, 3, 2], [1, 2, 4_000_000_000]], index="<I"),
     "face 3 index 4000000000 out of range (0..3)"),
    ("ply-index-negative", "m.ply", ply("binary_little_endian") + V_BIN + bin_faces([[0, 1, 2]] * 3 + [[0, -5, 1]]),
     "face 3 index -5 out of range"),
    ("ply-two-vertex-face", "m.ply", ply("binary_little_endian") + V_BIN + bin_faces([[0, 1, 2]] * 3 + [[0, 1]]),
     "face 3 has 2 vertices"),
    ("ply-mixed-range", "m.ply", ply("binary_little_endian", nf=3) + V_BIN
     + bin_faces([[0, 1, 2, 3], [0, 1, 2], [0, 1, 2, 9]]), "face 2 index 9 out of range (0..3)"),
    ("ply-negative-list-length", "m.ply", ply("binary_little_endian", face_props="property list char int vertex_indices\n")
     + V_BIN + bin_faces([[0, 1, 2]] * 3, count="b") + struct.pack("b", -3), "negative list length"),
    ("ply-nan", "m.ply", ply("binary_little_endian") + np.array([[0, 0, 0], [np.nan, 0, 0], [0, 1, 0], [0, 0, 1]],
                                                                 "<f4").tobytes() + bin_faces(TETRA_F),
     "vertex 1 must be finite"),
    ("ply-double-overflow", "m.ply", ply("binary_big_endian", vertex_props="property double x\nproperty double y\n"
                                         "property double z\n") + np.array([[0, 0, 0], [1e300, 0, 0], [0, 1, 0],
                                                                            [0, 0, 1]], ">f8").tobytes()
     + bin_faces(TETRA_F, index=">i"), "vertex 1 must be finite (in float32)"),
    ("ply-ascii-huge-index", "m.ply", ply("ascii") + (ASCII_V + ASCII_F[:-8] + "3 0 1 99999999999999999999999\n").encode(),
     "out of range (0..3)"),
    ("ply-ascii-fraction", "m.ply", ply("ascii") + (ASCII_V + ASCII_F.replace("3 1 2 3", "3 1 2 1.5")).encode(),
     "face 3 index 1.5 out of range"),
    ("ply-ascii-garbage", "m.ply", ply("ascii") + (ASCII_V.replace("1 0 0", "1 zero 0") + ASCII_F).encode(),
     "expected a number, got 'zero'"),
    ("ply-ascii-short", "m.ply", ply("ascii") + ASCII_V.encode(), "file ends early"),
    ("ply-zero-faces", "m.ply", ply("ascii", nf=0) + ASCII_V.encode(), "no faces"),
    ("ply-empty", "m.ply", b"", "empty file"),
    ("ply-garbage", "m.ply", bytes(range(256)) * 8, "not a PLY file"),
]


def _mesh_scene(tmp_path, mesh_file: str, **mesh):
    data = yaml.safe_load(SOURCES["glass_ball"])
    i = len(data["shapes"])
    data["shapes"].append({"type": "mesh", "file": mesh_file, "scale": 0.5, "translate": [0.0, 0.5, 0.0],
                           "material": {"type": "dielectric", "ior": 1.5}, **mesh})
    p = tmp_path / "scene.yaml"
    p.write_text(yaml.dump(data, Dumper=_DUMPER, sort_keys=False))
    return p, i


def test_valid_meshes_load_through_the_scene(tmp_path):
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "t.obj").write_text(TETRA_OBJ)
    (tmp_path / "meshes" / "t.ply").write_bytes(ply("binary_little_endian") + V_BIN + bin_faces(TETRA_F))
    (tmp_path / "meshes" / "a.ply").write_bytes(ply("ascii") + (ASCII_V + ASCII_F).encode())
    for name in ("t.obj", "t.ply", "a.ply"):
        v, f = load_mesh(tmp_path / "meshes" / name)
        np.testing.assert_array_equal(v, TETRA_V)
        np.testing.assert_array_equal(f, TETRA_F)
        p, i = _mesh_scene(tmp_path, f"meshes/{name}")
        assert load_scene(p).shapes[i].file == f"meshes/{name}"


@pytest.mark.parametrize("case,name,raw,expect", BAD_MESHES, ids=[b[0] for b in BAD_MESHES])
def test_bad_mesh(tmp_path, case, name, raw, expect):
    """Standalone: names the mesh file. Through a scene: the scene file, shapes[i].file, the mesh."""
    (tmp_path / "meshes").mkdir()
    mesh = tmp_path / "meshes" / name
    mesh.write_bytes(raw)
    check_error(lambda: load_mesh(mesh), str(mesh), contains=expect)
    p, i = _mesh_scene(tmp_path, f"meshes/{name}")
    msg = check_error(lambda: load_scene(p), str(p), f"shapes[{i}].file", contains=expect)
    assert msg.startswith(f"{p}: shapes[{i}].file: meshes/{name}: "), msg


@pytest.mark.parametrize("case,file,fields,key,expect", [
    ("outside", "../t.obj", {}, "file", "must be a path inside"),
    ("absolute", "/etc/t.obj", {}, "file", "must be a path inside"),
    ("suffix", "meshes/t.stl", {}, "file", "expected an .obj or .ply file"),
    ("missing", "meshes/nope.obj", {}, "file", "mesh file not found"),
    ("directory", "meshes/dir.obj", {}, "file", "mesh file not found"),
    ("nul-path", "meshes/t\0.obj", {}, "file", "printable string"),
    ("empty-path", "", {}, "file", "must be a path inside"),
    ("scale-tiny", "meshes/t.obj", {"scale": 1e-9}, "scale", "must be >= 1e-06 m"),
    ("scale-huge", "meshes/t.obj", {"scale": 1e7}, "scale", "must be <= 1e+06 m"),
    ("scale-zero", "meshes/t.obj", {"scale": 0.0}, "scale", "must be > 0"),
    ("reach", "meshes/big.obj", {"scale": 1e5}, "scale", "the mesh reaches 1e+07 m"),
    ("translate", "meshes/t.obj", {"translate": [2e6, 0.0, 0.0]}, "translate", "must be within +-1e+06 m"),
])
def test_mesh_reference(tmp_path, case, file, fields, key, expect):
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "t.obj").write_text(TETRA_OBJ)
    (tmp_path / "meshes" / "big.obj").write_text(TETRA_OBJ.replace("v 0 0 1", "v 0 0 100"))
    (tmp_path / "meshes" / "dir.obj").mkdir()
    p, i = _mesh_scene(tmp_path, file, **fields)
    check_error(lambda: load_scene(p), str(p), f"shapes[{i}].{key}", contains=expect)


def test_mesh_checks_need_the_scene_folder():
    """parse_scene without a root cannot see meshes (a notebook building scenes in memory)."""
    from dpm_core.scene import parse_scene
    data = yaml.safe_load(SOURCES["glass_ball"])
    data["shapes"].append({"type": "mesh", "file": "nowhere.obj"})
    assert parse_scene(data).shapes[-1].file == "nowhere.obj"
