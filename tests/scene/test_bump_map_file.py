"""Scene files with bitmap bump maps (``bump_map``): loading, the round trip, the hash, mesh
UVs (OBJ vt, PLY u/v) and hostile textures and meshes: one line naming file and key path."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from dpm_core.io.exr import write_exr
from dpm_core.scene import SceneError, dump_scene, load_scene, parse_scene, scene_hash
from dpm_core.scene.meshuv import load_mesh_uv
from dpm_core.scene.mitsuba import ply_bytes
from dpm_core.scene.texture import load_height_map

LIGHT = {"corner": [-0.3, 2.9, -0.3], "edge_u": [0.6, 0, 0], "edge_v": [0, 0, 0.6], "power": [10, 10, 10]}
CAMERA = {"eye": [0, 3, 1], "look_at": [0, 0, 0], "width": 4, "height": 4}
QUAD = {"type": "quad", "corner": [-1, 0, 1], "edge_u": [2, 0, 0], "edge_v": [0, 0, -2]}
OBJ = "v -1 0 1\nv 1 0 1\nv 1 0 -1\nv -1 0 -1\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3 4/4\n"


def scene(tmp_path, shape):
    return parse_scene({"camera": CAMERA, "shapes": [shape], "lights": [LIGHT]}, "s.yaml", tmp_path)


def err(tmp_path, shape) -> str:
    with pytest.raises(SceneError) as e:
        scene(tmp_path, shape)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("s.yaml: shapes[0].")
    return msg


@pytest.fixture
def tex(tmp_path):
    Image.fromarray(np.array([[0, 64, 255], [10, 20, 30]], np.uint8)).save(tmp_path / "h.png")
    return "h.png"


def test_png_and_exr_textures_read_as_documented(tmp_path):
    Image.fromarray(np.array([[0, 51], [255, 102]], np.uint8)).save(tmp_path / "g.png")
    np.testing.assert_allclose(load_height_map(tmp_path / "g.png"), [[0, 0.2], [1, 0.4]], rtol=1e-6)
    Image.fromarray(np.array([[1000, 65535]], np.uint16)).save(tmp_path / "g16.png")
    np.testing.assert_allclose(load_height_map(tmp_path / "g16.png"), [[1000 / 65535, 1]], rtol=1e-6)
    rgb = np.zeros((1, 2, 3), np.uint8)
    rgb[0, 0] = (255, 0, 0)
    rgb[0, 1] = (0, 0, 255)
    Image.fromarray(rgb).save(tmp_path / "c.png")
    np.testing.assert_allclose(load_height_map(tmp_path / "c.png"), [[0.212671, 0.072169]], rtol=1e-6)
    write_exr(tmp_path / "y.exr", {"Y": np.array([[-1.5, 2.0, 3.25]], np.float32)})
    np.testing.assert_array_equal(load_height_map(tmp_path / "y.exr"), [[-1.5, 2.0, 3.25]])
    write_exr(tmp_path / "rgb.exr", {"RGB": np.ones((2, 2, 3), np.float32)})
    np.testing.assert_allclose(load_height_map(tmp_path / "rgb.exr"), np.ones((2, 2)), rtol=1e-6)


def test_bump_maps_load_dump_and_hash(tmp_path, tex):
    (tmp_path / "sq.obj").write_text(OBJ)
    shapes = [{**QUAD, "bump_map": {"file": tex, "scale": -0.5, "wrap": "mirror"}},
              {"type": "sphere", "center": [0, 1, 0], "radius": 0.5, "rotation": [10, 20, 30],
               "bump_map": {"file": tex, "filter": "nearest"}},
              {"type": "mesh", "file": "sq.obj", "bump_map": {"file": tex}}]
    s = parse_scene({"camera": CAMERA, "shapes": shapes, "lights": [LIGHT]}, "s.yaml", tmp_path)
    assert s.shapes[0].bump_map.scale == -0.5 and s.shapes[1].rotation == (10, 20, 30)
    (tmp_path / "s.yaml").write_text(dump_scene(s))
    again = load_scene(tmp_path / "s.yaml")
    assert again == s and dump_scene(again) == dump_scene(s)
    h = scene_hash(again)
    Image.fromarray(np.zeros((2, 3), np.uint8)).save(tmp_path / tex)
    assert scene_hash(load_scene(tmp_path / "s.yaml")) != h  # the texture's bytes are hashed


def test_a_sphere_without_rotation_dumps_as_before(tmp_path):
    s = scene(tmp_path, {"type": "sphere", "center": [0, 1, 0], "radius": 0.5})
    assert "rotation" not in dump_scene(s) and "bump_map" not in dump_scene(s)


def test_obj_and_ply_uvs_per_corner(tmp_path):
    """OBJ: the quad is fanned into (1, 2, 3), (1, 3, 4); v = 1 - vt_v (Mitsuba's flip). PLY u, v
    as they are."""
    (tmp_path / "sq.obj").write_text(OBJ)
    uv = load_mesh_uv(tmp_path / "sq.obj")
    np.testing.assert_array_equal(uv, [[[0, 1], [1, 1], [1, 0]], [[0, 1], [1, 0], [0, 0]]])
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    uv = np.array([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]])
    (tmp_path / "t.ply").write_bytes(ply_bytes(v, np.array([[0, 1, 2]]), uv))
    np.testing.assert_allclose(load_mesh_uv(tmp_path / "t.ply"), [[[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]]], rtol=1e-6)
    (tmp_path / "a.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                    "property float z\nproperty float s\nproperty float t\nelement face 1\n"
                                    "property list uchar int vertex_indices\nend_header\n"
                                    "0 0 0 0 0\n1 0 0 1 0\n0 1 0 0 1\n3 0 1 2\n")
    np.testing.assert_array_equal(load_mesh_uv(tmp_path / "a.ply"), [[[0, 0], [1, 0], [0, 1]]])


@pytest.mark.parametrize("shape, key, what", [
    ({"type": "box", "center": [0, 0, 0], "size": [1, 1, 1], "bump_map": {"file": "h.png"}}, "bump_map",
     "unknown key"),
    ({**QUAD, "bump": {"amplitude": 0.1}, "bump_map": {"file": "h.png"}}, "bump_map", "not both"),
    ({**QUAD, "bump_map": {"file": "h.png", "filter": "cubic"}}, "bump_map.filter", "expected one of"),
    ({**QUAD, "bump_map": {"file": "h.png", "wrap": "border"}}, "bump_map.wrap", "expected one of"),
    ({**QUAD, "bump_map": {"file": "h.png", "scale": 1.0e+7}}, "bump_map.scale", "must be <= 1e+06"),
    ({**QUAD, "bump_map": {"file": "h.png", "scale": float("nan")}}, "bump_map.scale", "must be finite"),
    ({**QUAD, "bump_map": {"scale": 1.0}}, "bump_map.file", "required key is missing"),
    ({**QUAD, "bump_map": {"file": "nope.png"}}, "bump_map.file", "texture file not found"),
    ({**QUAD, "bump_map": {"file": "../h.png"}}, "bump_map.file", "inside the scene's folder"),
    ({**QUAD, "bump_map": {"file": "h.jpg"}}, "bump_map.file", "expected an .png or .exr file"),
    ({**QUAD, "bump_map": {"file": "bad.png"}}, "bump_map.file", "bad.png: cannot decode PNG"),
    ({**QUAD, "bump_map": {"file": "nan.exr"}}, "bump_map.file", "nan.exr: 1 non-finite texels"),
    ({**QUAD, "bump_map": {"file": "z.exr"}}, "bump_map.file", "needs a Y channel or R, G, B"),
    ({**QUAD, "bump_map": {"file": "p.png"}}, "bump_map.file", "PNG mode 'P' not supported"),
    ({"type": "mesh", "file": "nouv.obj", "bump_map": {"file": "h.png"}}, "file",
     "nouv.obj: no texture coordinates"),
    ({"type": "mesh", "file": "half.obj", "bump_map": {"file": "h.png"}}, "file",
     "line 5: face 0 has a corner without texture coordinates"),
    ({"type": "mesh", "file": "far.obj", "bump_map": {"file": "h.png"}}, "file", "texture index 9 out of range"),
    ({"type": "mesh", "file": "nouv.ply", "bump_map": {"file": "h.png"}}, "file",
     "element vertex has no texture coordinates"),
])
def test_hostile_bump_maps(tmp_path, tex, shape, key, what):
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)
    import OpenEXR
    with OpenEXR.File({"type": OpenEXR.scanlineimage}, {"Y": np.array([[0, np.inf]], np.float32)}) as f:
        f.write(str(tmp_path / "nan.exr"))
    write_exr(tmp_path / "z.exr", {"Z": np.zeros((2, 2), np.float32)})
    Image.new("P", (2, 2)).save(tmp_path / "p.png")
    (tmp_path / "nouv.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "half.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2 3\n")
    (tmp_path / "far.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/9\n")
    (tmp_path / "nouv.ply").write_bytes(ply_bytes(np.eye(3, dtype=np.float32), np.array([[0, 1, 2]])))
    msg = err(tmp_path, shape)
    assert msg.startswith(f"s.yaml: shapes[0].{key}: ") and what in msg, msg


def test_huge_textures_are_refused_from_the_header(tmp_path, monkeypatch):
    import dpm_core.scene.texture as T

    Image.new("L", (40, 30)).save(tmp_path / "big.png")
    write_exr(tmp_path / "big.exr", {"Y": np.zeros((30, 40), np.float32)})
    monkeypatch.setattr(T, "MAX_TEXELS", 1000)
    for f in ("big.png", "big.exr"):
        with pytest.raises(SceneError, match=rf"{f}: 40 x 30 texels, at most 16384 per side and 1000 in all"):
            T.load_height_map(tmp_path / f)


def test_a_texture_too_large_on_disk_or_not_a_file_is_refused_unread(tmp_path, monkeypatch):
    import dpm_core.scene.texture as T

    Image.new("L", (8, 8)).save(tmp_path / "h.png")
    (tmp_path / "d.png").mkdir()
    monkeypatch.setattr(T, "MAX_TEXTURE_BYTES", 16)
    size = (tmp_path / "h.png").stat().st_size
    with pytest.raises(SceneError, match=rf"h.png: {size} bytes, at most 16 supported"):
        T.load_height_map(tmp_path / "h.png")
    with pytest.raises(SceneError, match=r"d.png: not a file"):
        T.load_height_map(tmp_path / "d.png")
