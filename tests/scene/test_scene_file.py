"""Scene files: round trip, strict validation naming the key path, meshes."""

import math

import numpy as np
import pytest
import yaml

from dpm_core.scene import (Dielectric, Mesh, Mirror, SceneError, dump_scene, load_mesh, load_scene,
                            parse_scene, random_scene, scene_hash)

ROOT_SCENE = {
    "name": "t",
    "camera": {"eye": [0, 1, 3], "look_at": [0, 0, 0], "fov": 40, "width": 8, "height": 6},
    "shapes": [
        {"type": "quad", "corner": [-1, 0, 1], "edge_u": [2, 0, 0], "edge_v": [0, 0, -2],
         "material": {"type": "diffuse", "albedo": [0.5, 0.5, 0.5]}},
        {"type": "sphere", "center": [0, 0.5, 0], "radius": 0.5,
         "material": {"type": "dielectric", "ior": 1.5}, "bump": {"amplitude": 0.1, "frequency": 3, "seed": 7}},
    ],
    "lights": [{"corner": [-0.2, 2, -0.2], "edge_u": [0.4, 0, 0], "edge_v": [0, 0, 0.4], "radiance": [10, 10, 10]}],
}


def _write(tmp_path, data, name="scene.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data))
    return p


def test_round_trip_hand_written(tmp_path):
    s = load_scene(_write(tmp_path, ROOT_SCENE))
    s2 = parse_scene(yaml.safe_load(dump_scene(s)))
    assert s2 == s
    assert dump_scene(s2) == dump_scene(s)
    assert isinstance(s.shapes[1].material, Dielectric)


def test_radiance_becomes_power():
    s = parse_scene(ROOT_SCENE)
    area = 0.4 * 0.4
    # Lambertian emitter: Phi = L * pi * A.
    assert s.lights[0].power == pytest.approx((10 * math.pi * area,) * 3)


@pytest.mark.parametrize("index", range(8))
def test_round_trip_procedural(index):
    s = random_scene(5, index)
    text = dump_scene(s)
    assert dump_scene(parse_scene(yaml.safe_load(text))) == text
    assert parse_scene(yaml.safe_load(text)) == s


def _bad(path, value):
    d = yaml.safe_load(yaml.safe_dump(ROOT_SCENE))
    node = d
    keys = path.split(".")
    for k in keys[:-1]:
        node = node[int(k)] if k.isdigit() else node[k]
    last = keys[-1]
    if last.isdigit():
        node[int(last)] = value
    else:
        node[last] = value
    return d


@pytest.mark.parametrize("path,value,message", [
    ("shapes.1.radius", -1, "shapes[1].radius: must be > 0, got -1"),
    ("shapes.1.radius", "big", "shapes[1].radius: expected a number, got 'big'"),
    ("shapes.1.radius", float("nan"), "shapes[1].radius: must be finite, got nan"),
    ("shapes.0.material.albedo", [0.5, 1.5, 0.5], "shapes[0].material.albedo: must be in [0, 1] per channel"),
    ("shapes.1.material.ior", 1.0, "shapes[1].material.ior: must be > 1, got 1.0"),
    ("shapes.1.colour", 3, "shapes[1].colour: unknown key"),
    ("shapes.1.type", "cone", "shapes[1].type: expected one of"),
    ("camera.eye", [0, 1], "camera.eye: expected a list of 3 numbers"),
    ("camera.width", 0, "camera.width: must be >= 1 pixels, got 0"),
    ("camera.fov", 200, "camera.fov: must be <= 179 degrees, got 200"),
    ("lights.0.power", [1, 1, 1], "lights[0].power: give exactly one of power or radiance"),
])
def test_validation_names_key_path(path, value, message):
    with pytest.raises(SceneError) as e:
        parse_scene(_bad(path, value), file="bad.yaml")
    assert str(e.value).startswith("bad.yaml: ")
    assert message in str(e.value)


def test_missing_required_key():
    d = yaml.safe_load(yaml.safe_dump(ROOT_SCENE))
    del d["shapes"][1]["radius"]
    with pytest.raises(SceneError, match=r"shapes\[1\]\.radius: required key is missing"):
        parse_scene(d, file="x.yaml")


OBJ = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n"


def test_mesh_obj_and_ply(tmp_path):
    (tmp_path / "q.obj").write_text(OBJ)
    v, f = load_mesh(tmp_path / "q.obj")
    assert v.shape == (4, 3) and f.tolist() == [[0, 1, 2], [0, 2, 3]]
    ply = ("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
           "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
           "0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    (tmp_path / "q.ply").write_text(ply)
    v2, f2 = load_mesh(tmp_path / "q.ply")
    np.testing.assert_array_equal(v2, v)
    np.testing.assert_array_equal(f2, f)
    # Binary PLY, same geometry.
    head = ("ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
            "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n").encode()
    body = v.astype("<f4").tobytes() + bytes([4]) + np.array([0, 1, 2, 3], "<i4").tobytes()
    (tmp_path / "b.ply").write_bytes(head + body)
    v3, f3 = load_mesh(tmp_path / "b.ply")
    np.testing.assert_array_equal(v3, v)
    np.testing.assert_array_equal(f3, f)


def test_mesh_errors(tmp_path):
    (tmp_path / "bad.obj").write_text("v 0 0 0\nf 1 2 3\n")
    with pytest.raises(SceneError, match=r"bad.obj: face 0 index 2 out of range \(1\.\.1\)"):
        load_mesh(tmp_path / "bad.obj")
    (tmp_path / "junk.obj").write_text("v zero 0 0\n")
    with pytest.raises(SceneError, match="junk.obj: line 1: expected 'v x y z'"):
        load_mesh(tmp_path / "junk.obj")


def test_mesh_path_checks(tmp_path):
    sub = tmp_path / "scene"
    sub.mkdir()
    (tmp_path / "outside.obj").write_text(OBJ)
    d = yaml.safe_load(yaml.safe_dump(ROOT_SCENE))
    d["shapes"].append({"type": "mesh", "file": "../outside.obj"})
    with pytest.raises(SceneError, match=r"shapes\[2\]\.file: must be a path inside the scene's folder"):
        load_scene(_write(sub, d))
    d["shapes"][-1]["file"] = "missing.obj"
    with pytest.raises(SceneError, match=r"shapes\[2\]\.file: mesh file not found"):
        load_scene(_write(sub, d))
    (sub / "m.obj").write_text(OBJ)
    d["shapes"][-1]["file"] = "m.obj"
    s = load_scene(_write(sub, d))
    assert isinstance(s.shapes[2], Mesh)
    # The hash covers the mesh bytes: editing the mesh changes the scene's identity.
    h = scene_hash(s)
    (sub / "m.obj").write_text(OBJ + "v 2 2 2\n")
    assert scene_hash(load_scene(sub / "scene.yaml")) != h


def test_invalid_yaml(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("camera: [1, 2\n")
    with pytest.raises(SceneError, match="broken.yaml: line"):
        load_scene(p)


def test_procedural_is_reproducible_and_valid():
    for i in range(30):
        a, b = dump_scene(random_scene(11, i)), dump_scene(random_scene(11, i))
        assert a == b
        s = random_scene(11, i)
        n_obj = len(s.shapes) - 6
        assert 1 <= n_obj <= 16
        assert any(isinstance(x.material, (Mirror, Dielectric)) for x in s.shapes[6:])
        assert 1 <= len(s.lights) <= 4
        # Camera inside the room, looking down at the floor (y = 0).
        floor = s.shapes[0]
        half = abs(floor.edge_u[0]) / 2
        assert abs(s.camera.eye[0]) < half and abs(s.camera.eye[2]) < half and s.camera.eye[1] > 0
        assert s.camera.look_at[1] == 0.0
        # Every light faces down, into the room.
        for light in s.lights:
            assert np.cross(light.edge_u, light.edge_v)[1] < 0
    assert dump_scene(random_scene(11, 0)) != dump_scene(random_scene(12, 0))


def test_committed_evaluation_scenes_load():
    from pathlib import Path

    files = sorted((Path(__file__).resolve().parents[2] / "data" / "scenes").glob("*.yaml"))
    assert len(files) >= 5
    for f in files:
        s = load_scene(f)
        assert any(isinstance(x.material, (Mirror, Dielectric)) for x in s.shapes), f
        assert dump_scene(parse_scene(yaml.safe_load(dump_scene(s)))) == dump_scene(s)
