"""Mitsuba 3 XML import: parsing hardening, Mitsuba's semantics, mapping, export, rendering.

Expected values are closed forms of Mitsuba's documented definitions (rectangle [-1,1]^2 at
z = 0 facing +z, cube [-1,1]^3, camera looking along local +z with local +x = image left,
fov along x by default), not numbers read back from the importer.
"""

from __future__ import annotations

import math
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from dpm_core.scene import Box, Dielectric, Diffuse, Mesh, Mirror, Quad, SceneError, Sphere, load_scene
from dpm_core.scene.mitsuba import load_mitsuba, write_imported
from dpm_core.scene.mitsuba.bsdf import IOR_TABLE

FILES = Path(__file__).parent / "mitsuba_files"
ROOT = Path(__file__).resolve().parents[2]

SENSOR = """<sensor type="perspective"><float name="fov" value="60"/>
  <transform name="to_world"><lookat origin="0, 0, 5" target="0, 0, 0" up="0, 1, 0"/></transform>
  <film type="hdrfilm"><integer name="width" value="8"/><integer name="height" value="8"/></film></sensor>"""
LIGHT = """<shape type="rectangle"><transform name="to_world"><translate z="-3"/></transform>
  <emitter type="area"><rgb name="radiance" value="1"/></emitter></shape>"""
# a scene needs at least one surface besides its lights (dpm_core.scene validation)
FLOOR = """<shape type="rectangle"><transform name="to_world"><translate z="-9"/></transform></shape>"""


def xml(tmp_path: Path, body: str, name: str = "s.xml", sensor: bool = True, light: bool = True) -> Path:
    p = tmp_path / name
    p.write_text(f'<scene version="3.0.0">{SENSOR if sensor else ""}{body}{LIGHT + FLOOR if light else ""}</scene>')
    return p


def shapes(tmp_path, body, **kw):
    """The shapes the body became (without the FLOOR that xml() appends)."""
    return load_mitsuba(xml(tmp_path, body), **kw).scene.shapes[:-1]


def one_line(e: pytest.ExceptionInfo) -> str:
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def rot(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    t = math.radians(deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


# ------------------------------------------------------------------ transforms
def test_transform_ops_compose_in_document_order(tmp_path):
    # translate, then rotate 90 about y, then scale 2: p -> 2 Ry (p + t); the cube stays a Box
    (box,) = shapes(tmp_path, """<shape type="cube"><transform name="to_world">
        <translate x="1"/><rotate y="1" angle="90"/><scale value="2"/></transform></shape>""")
    assert isinstance(box, Box)
    np.testing.assert_allclose(box.center, 2 * rot([0, 1, 0], 90) @ [1, 0, 0], atol=1e-12)  # (0, 0, -2)
    np.testing.assert_allclose(box.size, [4, 4, 4])
    np.testing.assert_allclose(box.rotation, [0, 90, 0], atol=1e-9)


def test_rotate_axis_angle_matrix_and_value_forms(tmp_path):
    # 120 degrees about the unit (1,1,1)/sqrt(3) cycles the axes x -> y -> z -> x
    u = "0.5773502691896258"
    q1, q2, q3, q4 = shapes(tmp_path, f"""
      <shape type="rectangle"><transform name="to_world"><rotate x="{u}" y="{u}" z="{u}" angle="120"/></transform></shape>
      <shape type="rectangle"><transform name="to_world"><rotate value="{u} {u} {u}" angle="120"/></transform></shape>
      <shape type="rectangle"><transform name="to_world">
        <matrix value="0 -1 0 1  1 0 0 2  0 0 1 3  0 0 0 1"/></transform></shape>
      <shape type="cube"><transform name="to_world"><rotate z="1" angle="90"/><rotate x="1" angle="90"/></transform></shape>""")
    for q in (q1, q2):
        np.testing.assert_allclose(q.corner, [0, -1, -1], atol=1e-12)  # (-1,-1,0) -> (0,-1,-1)
        np.testing.assert_allclose(q.edge_u, [0, 2, 0], atol=1e-12)
        np.testing.assert_allclose(q.edge_v, [0, 0, 2], atol=1e-12)
    # matrix: corner M(-1,-1,0) = (2, 1, 3); edges M(2,0,0) = (0,2,0), M(0,2,0) = (-2,0,0); normal +z
    np.testing.assert_allclose(q3.corner, [2, 1, 3])
    assert np.cross(q3.edge_u, q3.edge_v) @ [0, 0, 1] > 0
    assert {tuple(q3.edge_u), tuple(q3.edge_v)} == {(0.0, 2.0, 0.0), (-2.0, 0.0, 0.0)}
    # Rz(90) first, then Rx(90): in the project's R = Rz Ry Rx convention the same matrix
    from dpm_core.render.geometry import euler_xyz_matrix
    np.testing.assert_allclose(euler_xyz_matrix(q4.rotation), rot([1, 0, 0], 90) @ rot([0, 0, 1], 90), atol=1e-12)


def test_nonuniform_and_sheared_shapes_become_baked_meshes(tmp_path):
    ms = load_mitsuba(xml(tmp_path, """
      <shape type="sphere"><transform name="to_world"><scale x="1" y="2" z="1"/></transform></shape>
      <shape type="cube"><transform name="to_world"><matrix value="1 0.5 0  0 1 0  0 0 1"/>
        <translate x="3"/></transform></shape>
      <shape type="sphere"><float name="radius" value="0.5"/><transform name="to_world">
        <scale value="3"/><translate y="1"/></transform></shape>"""))
    ell, cube, sph = ms.scene.shapes[:-1]
    assert isinstance(ell, Mesh) and isinstance(cube, Mesh)
    assert sph == Sphere(center=(0.0, 1.0, 0.0), radius=1.5, material=Diffuse((0.5,) * 3))
    v, f = ms.meshes[ell.file]
    np.testing.assert_allclose(np.linalg.norm(v / [1, 2, 1], axis=1), 1, atol=1e-6)  # x^2 + y^2/4 + z^2 = 1
    v, f = ms.meshes[cube.file]
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    shear = np.array([[1, 0.5, 0], [0, 1, 0], [0, 0, 1]])
    want = {tuple(np.round(c, 6)) for c in corners @ shear.T + [3, 0, 0]}
    assert {tuple(np.round(x, 6)) for x in v.astype(float)} == want
    assert len(f) == 12


def test_disk_and_open_cylinder(tmp_path):
    ms = load_mitsuba(xml(tmp_path, """
      <shape type="disk"><transform name="to_world"><scale value="0.5"/><rotate x="1" angle="-90"/></transform></shape>
      <shape type="cylinder"><point name="p0" x="0" y="0" z="0"/><point name="p1" x="0" y="2" z="0"/>
        <float name="radius" value="0.25"/></shape>
      <shape type="disk"><boolean name="flip_normals" value="true"/></shape>"""))
    disk, cyl, flipped = ms.scene.shapes[:-1]
    v, f = ms.meshes[disk.file][0].astype(float), ms.meshes[disk.file][1]
    assert np.abs(v[:, 1]).max() < 1e-6 and np.linalg.norm(v, axis=1).max() == pytest.approx(0.5, abs=1e-6)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert (n[:, 1] > 0).all()  # +z rotated by -90 about x is +y
    v, f = ms.meshes[cyl.file][0].astype(float), ms.meshes[cyl.file][1]
    np.testing.assert_allclose(np.hypot(v[:, 0], v[:, 2]), 0.25, atol=1e-6)
    assert set(np.round(v[:, 1], 6)) == {0.0, 2.0}
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    c = v[f].mean(axis=1)
    assert np.abs(n[:, 1]).max() < 1e-9  # open: no cap faces, every face parallel to the axis
    assert (np.einsum("ij,ij->i", n[:, [0, 2]], c[:, [0, 2]]) > 0).all()  # outward
    v, f = ms.meshes[flipped.file][0].astype(float), ms.meshes[flipped.file][1]
    assert (np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])[:, 2] < 0).all()


# ----------------------------------------------------------------- sensor
@pytest.mark.parametrize("axis, tan_v", [
    ("x", math.tan(math.radians(30)) * 100 / 200), ("y", math.tan(math.radians(30))),
    ("diagonal", math.tan(math.radians(30)) * 100 / math.hypot(200, 100)),
    ("smaller", math.tan(math.radians(30))), ("larger", math.tan(math.radians(30)) / 2)])
def test_sensor_fov_axis_converted_to_vertical(tmp_path, axis, tan_v):
    p = tmp_path / "c.xml"
    p.write_text(f"""<scene version="3.0.0"><sensor type="perspective"><float name="fov" value="60"/>
      <string name="fov_axis" value="{axis}"/><transform name="to_world">
      <lookat origin="1, 2, 3" target="1, 2, 0" up="0, 1, 0"/></transform>
      <film type="hdrfilm"><integer name="width" value="200"/><integer name="height" value="100"/></film>
      </sensor>{LIGHT}{FLOOR}</scene>""")
    cam = load_mitsuba(p).scene.camera
    assert cam.fov == pytest.approx(math.degrees(2 * math.atan(tan_v)), rel=1e-12)
    assert (cam.width, cam.height, cam.eye) == (200, 100, (1.0, 2.0, 3.0))
    np.testing.assert_allclose(np.subtract(cam.look_at, cam.eye), [0, 0, -1])
    np.testing.assert_allclose(cam.up, [0, 1, 0])


def test_focal_length_uses_the_35mm_diagonal(tmp_path):
    p = tmp_path / "c.xml"
    p.write_text(f"""<scene version="3.0.0"><sensor type="perspective">
      <string name="focal_length" value="50mm"/><film type="hdrfilm"><integer name="width" value="400"/>
      <integer name="height" value="200"/></film></sensor>{LIGHT}{FLOOR}</scene>""")
    cam = load_mitsuba(p).scene.camera
    tan_d = math.hypot(36, 24) / 100
    assert cam.fov == pytest.approx(math.degrees(2 * math.atan(tan_d * 200 / math.hypot(400, 200))))


def test_mirrored_or_scaled_sensor_is_refused(tmp_path):
    for op, what in (('<scale x="-1"/>', "mirror-imaged"), ('<scale value="2"/>', "rigid")):
        p = tmp_path / "m.xml"
        p.write_text(f"""<scene version="3.0.0"><sensor type="perspective"><transform name="to_world">
          {op}</transform></sensor>{LIGHT}</scene>""")
        with pytest.raises(SceneError) as e:
            load_mitsuba(p)
        assert what in one_line(e) and "scene/sensor[0]/to_world" in str(e.value)


# ------------------------------------------------------------ materials, IORs
def test_named_and_numeric_iors(tmp_path):
    sph, cube, quad = shapes(tmp_path, """
      <shape type="sphere"><bsdf type="dielectric"><string name="int_ior" value="water"/></bsdf></shape>
      <shape type="cube"><bsdf type="dielectric"><string name="int_ior" value="BK7"/>
        <float name="ext_ior" value="1.0"/><rgb name="specular_transmittance" value="0.9 0.8 0.7"/></bsdf></shape>
      <shape type="rectangle"><bsdf type="thindielectric"><float name="int_ior" value="1.6"/></bsdf></shape>""")
    assert sph.material == Dielectric(ior=1.3330 / 1.000277)
    assert cube.material == Dielectric(ior=1.5046, transmittance=(0.9, 0.8, 0.7))
    assert isinstance(quad, Quad) and quad.material == Dielectric(ior=1.6 / 1.000277)
    assert IOR_TABLE["benzene"] == 1.501 and IOR_TABLE["diamond"] == 2.419


def test_air_bubble_in_water_inverts_mesh_winding_and_is_refused_on_a_sphere(tmp_path):
    bubble = """<bsdf type="dielectric"><string name="int_ior" value="air"/>
                <string name="ext_ior" value="water"/></bsdf>"""
    ms = load_mitsuba(xml(tmp_path, f'<shape type="obj"><string name="filename" value="tri.obj"/>{bubble}</shape>',
                          ) if (tmp_path / "tri.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n") else None)
    (mesh,) = ms.scene.shapes[:-1]
    assert mesh.material == Dielectric(ior=1.3330 / 1.000277)
    np.testing.assert_array_equal(ms.meshes[mesh.file][1], [[0, 2, 1]])  # reversed: the outside is the denser side
    assert any("ext_ior 1.333 is not air" in w for w in ms.warnings)
    # An analytic sphere cannot be inside out: it becomes a tessellated mesh, with a warning.
    ms = load_mitsuba(xml(tmp_path, f'<shape type="sphere">{bubble}</shape>'))
    (mesh,) = ms.scene.shapes[:-1]
    v, f = ms.meshes[mesh.file][0].astype(float), ms.meshes[mesh.file][1]
    assert isinstance(mesh, Mesh) and any("scene/shape[0]" in w and "tessellated" in w for w in ms.warnings)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert (np.einsum("ij,ij->i", n, v[f].mean(axis=1)) < 0).all()  # wound inward


def test_conductors_map_to_mirrors(tmp_path):
    a, b, c, d = shapes(tmp_path, """
      <shape type="sphere"><bsdf type="conductor"/></shape>
      <shape type="sphere"><bsdf type="conductor"><string name="material" value="Au"/>
        <rgb name="specular_reflectance" value="0.5"/></bsdf></shape>
      <shape type="sphere"><bsdf type="conductor"><rgb name="eta" value="0.2 1.0 1.5"/>
        <rgb name="k" value="3 2 0"/></bsdf></shape>
      <shape type="sphere"><bsdf type="roughconductor"><float name="alpha" value="0.005"/></bsdf></shape>""")
    assert a.material == Mirror((1.0, 1.0, 1.0)) and d.material == Mirror((1.0, 1.0, 1.0))
    assert b.material == Mirror((0.5, 0.383, 0.168))
    f0 = [((n - 1) ** 2 + k ** 2) / ((n + 1) ** 2 + k ** 2) for n, k in ((0.2, 3), (1.0, 2), (1.5, 0))]
    np.testing.assert_allclose(c.material.reflectance, f0)  # (0.2 -> 0.8^2+9 / 1.2^2+9, 0.5, 0.04)


def test_twosided_diffuse_spectrum_and_default(tmp_path):
    a, b, c = shapes(tmp_path, """
      <shape type="sphere"><bsdf type="twosided"><bsdf type="diffuse">
        <spectrum name="reflectance" value="0.25"/></bsdf></bsdf></shape>
      <shape type="sphere"><bsdf type="diffuse"><rgb name="reflectance" value="0.1, 0.2, 0.3"/></bsdf></shape>
      <shape type="sphere"/>""")
    assert a.material == Diffuse((0.25,) * 3) and b.material == Diffuse((0.1, 0.2, 0.3))
    assert c.material == Diffuse((0.5,) * 3)  # Mitsuba's default BSDF


@pytest.mark.parametrize("body, path, nearest", [
    ("""<shape type="sphere"><bsdf type="diffuse"><texture name="reflectance" type="bitmap">
        <string name="filename" value="a.png"/></texture></bsdf></shape>""",
     "scene/shape[0]/bsdf/texture", "constant <rgb"),
    ("""<shape type="cube"><bsdf type="bumpmap"><texture type="bitmap"><string name="filename"
        value="h.png"/></texture><bsdf type="diffuse"/></bsdf></shape>""", "scene/shape[0]/bsdf/texture",
     "sphere, rectangle, obj or ply"),
    ("""<shape type="sphere"><bsdf type="roughdielectric"/></shape>""", "scene/shape[0]/bsdf", "dielectric"),
    ("""<shape type="sphere"><bsdf type="roughconductor"/></shape>""", "scene/shape[0]/bsdf", "conductor"),
    ("""<shape type="sphere"><bsdf type="diffuse"><spectrum name="reflectance" value="400:0.1, 700:0.5"/>
        </bsdf></shape>""", "scene/shape[0]/bsdf/reflectance", "<rgb>"),
    ("""<shape type="sphere"><bsdf type="thindielectric"/></shape>""", "scene/shape[0]/bsdf", "rectangle"),
    ("""<emitter type="constant"/>""", "scene/emitter[0]", "area"),
    ("""<shape type="sphere"><emitter type="area"><rgb name="radiance" value="1"/></emitter></shape>""",
     "scene/shape[0]/emitter", "rectangle"),
    ("""<shape type="shapegroup"/>""", "scene/shape[0]", "PLY"),
])
def test_unsupported_elements_error_or_lenient_skip(tmp_path, body, path, nearest):
    with pytest.raises(SceneError) as e:
        load_mitsuba(xml(tmp_path, body))
    msg = one_line(e)
    assert msg.startswith(str(tmp_path / "s.xml")) and f": {path}: " in msg and nearest in msg
    ms = load_mitsuba(xml(tmp_path, body), lenient=True)
    assert len(ms.warnings) == 1 and path in ms.warnings[0]


def test_lenient_bumpmap_keeps_the_nested_bsdf(tmp_path):
    ms = load_mitsuba(xml(tmp_path, """<shape type="sphere"><bsdf type="bumpmap"><texture type="checkerboard"/>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.3"/></bsdf></bsdf></shape>"""), lenient=True)
    assert ms.scene.shapes[0].material == Diffuse((0.3,) * 3)


# -------------------------------------------------------------- emitters
def test_area_light_power_and_side(tmp_path):
    p = tmp_path / "l.xml"
    p.write_text(f"""<scene version="3.0.0">{SENSOR}
      <shape type="rectangle"><transform name="to_world"><scale x="0.5" y="0.25"/><rotate x="1" angle="90"/>
        <translate y="2"/></transform><emitter type="area"><rgb name="radiance" value="1 2 3"/></emitter>
        <bsdf type="diffuse"/></shape>
      <shape type="rectangle"><boolean name="flip_normals" value="true"/>
        <emitter type="area"><rgb name="radiance" value="1"/></emitter></shape>{FLOOR}</scene>""")
    down, flipped = load_mitsuba(p).scene.lights
    area = 1.0 * 0.5  # (2 * 0.5) x (2 * 0.25)
    np.testing.assert_allclose(down.power, np.array([1, 2, 3]) * math.pi * area)
    n = np.cross(down.edge_u, down.edge_v)
    np.testing.assert_allclose(n / np.linalg.norm(n), rot([1, 0, 0], 90) @ [0, 0, 1], atol=1e-12)  # (0,-1,0)
    assert np.cross(flipped.edge_u, flipped.edge_v)[2] < 0


# ----------------------------------------------- defaults, refs, includes
def test_cornell_fixture_defaults_include_ref():
    ms = load_mitsuba(FILES / "cornell.xml")
    s = ms.scene
    assert s.camera.width == 32 and ms.params["ball_r"] == "0.3"
    floor, wall, tri, ball, cube = s.shapes
    assert floor.material == wall.material == Diffuse((0.7, 0.7, 0.7))  # <ref> to the twosided "white"
    np.testing.assert_allclose(np.cross(floor.edge_u, floor.edge_v) / 4, [0, 1, 0], atol=1e-12)
    assert ball == Sphere(center=(-0.4, 0.3, 0.0), radius=0.3, material=Dielectric(ior=1.5046 / 1.000277))
    assert isinstance(cube, Box) and cube.material.reflectance == (1.0, 0.766, 0.336)
    np.testing.assert_allclose(cube.size, [0.4, 0.8, 0.4])
    np.testing.assert_allclose(cube.rotation, [0, 30, 0], atol=1e-9)
    v, f = ms.meshes[tri.file]  # included file's relative path ../meshes/tri.obj, flip_normals
    np.testing.assert_array_equal(f, [[0, 2, 1]])
    ms2 = load_mitsuba(FILES / "cornell.xml", params={"res": 16, "ball_r": 0.5})
    assert ms2.scene.camera.width == 16 and ms2.scene.shapes[3].radius == 0.5


def test_undefined_parameter_and_unknown_ref(tmp_path):
    with pytest.raises(SceneError) as e:
        load_mitsuba(xml(tmp_path, '<shape type="sphere"><float name="radius" value="$r"/></shape>'))
    assert "undefined parameter $r" in one_line(e) and "scene/shape[0]/float" in str(e.value)
    with pytest.raises(SceneError) as e:
        load_mitsuba(xml(tmp_path, '<shape type="sphere"><ref id="nope"/></shape>'))
    assert "scene/shape[0]/ref" in one_line(e) and "'nope'" in str(e.value)


def test_ref_cycle_is_an_error(tmp_path):
    with pytest.raises(SceneError) as e:
        load_mitsuba(xml(tmp_path, """<bsdf type="twosided" id="a"><ref id="b"/></bsdf>
            <bsdf type="twosided" id="b"><ref id="a"/></bsdf><shape type="sphere"><ref id="a"/></shape>"""))
    assert "cycle" in one_line(e)


# ------------------------------------------------------------- serialized
def serialized_mesh(verts, faces, name: str, version: int = 4, double: bool = False) -> bytes:
    """One mesh in Mitsuba's documented layout (header, then a zlib stream)."""
    flags = 0x2000 if double else 0x1000
    body = struct.pack("<I", flags)
    if version == 4:
        body += name.encode() + b"\0"
    body += struct.pack("<QQ", len(verts), len(faces))
    body += np.asarray(verts, "<f8" if double else "<f4").tobytes() + np.asarray(faces, "<u4").tobytes()
    return struct.pack("<HH", 0x041C, version) + zlib.compress(body)


def serialized_file(meshes, version: int = 4) -> bytes:
    out, offsets = b"", []
    for v, f, name, dbl in meshes:
        offsets.append(len(out))
        out += serialized_mesh(v, f, name, version, dbl)
    fmt = "<Q" if version == 4 else "<I"
    return out + b"".join(struct.pack(fmt, o) for o in offsets) + struct.pack("<I", len(meshes))


TRI = ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
QUAD = ([[0, 0, 1], [2, 0, 1], [2, 2, 1], [0, 2, 1]], [[0, 1, 2], [0, 2, 3]])


@pytest.mark.parametrize("version", [3, 4])
def test_serialized_shape_index_and_to_world(tmp_path, version):
    (tmp_path / "m.serialized").write_bytes(serialized_file([(*TRI, "tri", False), (*QUAD, "quad", True)], version))
    ms = load_mitsuba(xml(tmp_path, """
      <shape type="serialized"><string name="filename" value="m.serialized"/></shape>
      <shape type="serialized"><string name="filename" value="m.serialized"/><integer name="shape_index" value="1"/>
        <transform name="to_world"><translate x="10"/></transform></shape>"""))
    a, b = ms.scene.shapes[:-1]
    np.testing.assert_array_equal(ms.meshes[a.file][0], TRI[0])
    np.testing.assert_array_equal(ms.meshes[b.file][0], np.array(QUAD[0]) + [10, 0, 0])
    np.testing.assert_array_equal(ms.meshes[b.file][1], QUAD[1])


@pytest.mark.parametrize("damage, expect", [
    (lambda b: b[:20], "truncated"), (lambda b: b"\x00\x00" + b[2:], "format id"),
    (lambda b: b[:4] + b"garbage" + b[11:], "zlib"),
])
def test_damaged_serialized_is_one_line(tmp_path, damage, expect):
    (tmp_path / "m.serialized").write_bytes(damage(serialized_file([(*QUAD, "quad", False)])))
    with pytest.raises(SceneError) as e:
        load_mitsuba(xml(tmp_path, '<shape type="serialized"><string name="filename" value="m.serialized"/></shape>'))
    assert expect in one_line(e) and "scene/shape[0]" in str(e.value)


def test_serialized_index_out_of_range(tmp_path):
    (tmp_path / "m.serialized").write_bytes(serialized_file([(*TRI, "tri", False)]))
    with pytest.raises(SceneError) as e:
        load_mitsuba(xml(tmp_path, """<shape type="serialized"><string name="filename" value="m.serialized"/>
            <integer name="shape_index" value="3"/></shape>"""))
    assert "out of range" in one_line(e)


# ------------------------------------------------------------------ hostile
@pytest.mark.parametrize("name, expect", [
    ("billion_laughs.xml", "DTD and entity declarations are not allowed"),
    ("external_entity.xml", "DTD and entity declarations are not allowed"),
    ("include_escape.xml", "include must stay inside the scene's folder"),
    ("huge_int.xml", "scene/sensor[0]/film/width: expected an integer"),
    ("missing_mesh.xml", "mesh file not found"),
])
def test_hostile_xml_is_one_line_error(name, expect, tmp_path):
    with pytest.raises(SceneError) as e:
        load_mitsuba(FILES / "hostile" / name)
    assert expect in one_line(e) and name in str(e.value)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "pipeline.export_scene", str(FILES / "hostile" / name), str(out)],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.startswith("error: ") and r.stderr.count("\n") == 1
    assert not out.exists()


@pytest.mark.parametrize("body, expect", [
    ('<shape type="sphere"><float name="radius" value="1e999"/></shape>', "scene/shape[0]/radius: value: must be finite"),
    ('<shape type="sphere"><float name="radius" value="0"/></shape>', "scene/shape[0]/radius: must be > 0"),
    ('<include filename="nope.xml"/>', "scene/include[0]: included file not found"),
    ('<include filename="s.xml"/>', "include cycle"),
    ('<shape type="rectangle"><transform name="to_world"><lookat origin="0,0,0" target="1,0,0"/></transform></shape>',
     "lookat needs an up attribute"),
    ('<shape type="rectangle"><transform name="to_world"><scale x="0"/></transform></shape>', "singular"),
    ('<shape type="obj"><string name="filename" value="/etc/hosts"/></shape>', "inside the scene's folder"),
])
def test_bad_values_name_the_element(tmp_path, body, expect):
    with pytest.raises(SceneError) as e:
        load_mitsuba(xml(tmp_path, body))
    assert expect in one_line(e)


def test_missing_file_is_one_line():
    with pytest.raises(SceneError, match="nowhere.xml: cannot read"):
        load_mitsuba(FILES / "nowhere.xml")


def test_deep_nesting_and_oversize_are_refused(tmp_path, monkeypatch):
    from dpm_core.scene.mitsuba import xmltree
    monkeypatch.setattr(xmltree, "MAX_XML_BYTES", 1000)
    with pytest.raises(SceneError, match="larger than"):
        load_mitsuba(xml(tmp_path, "<!--" + "x" * 1000 + "-->"))
    monkeypatch.undo()
    p = tmp_path / "deep.xml"
    p.write_text('<scene version="3.0.0">' + "<bsdf type='twosided'>" * 100 + "</bsdf>" * 100 + "</scene>")
    with pytest.raises(SceneError) as e:
        load_mitsuba(p)
    assert "nested deeper" in one_line(e)
    p = tmp_path / "version.xml"
    p.write_text('<scene version="0.6.0"/>')
    with pytest.raises(SceneError, match='expected version="3.x"'):
        load_mitsuba(p)


# ------------------------------------------------------------ export + load
def test_export_cli_writes_a_loadable_scene(tmp_path):
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "pipeline.export_scene", str(FILES / "cornell.xml"), str(out),
                        "--param", "res=20"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    scene = load_scene(out / "scene.yaml")
    ms = load_mitsuba(FILES / "cornell.xml", params={"res": "20"})
    assert scene == ms.scene and scene.camera.width == 20
    from dpm_core.scene import load_mesh
    v, f = load_mesh(out / ms.scene.shapes[2].file)
    np.testing.assert_array_equal(v, ms.meshes[ms.scene.shapes[2].file][0])
    np.testing.assert_array_equal(f, ms.meshes[ms.scene.shapes[2].file][1])


def test_write_imported_leaves_unchanged_files_alone(tmp_path):
    ms = load_mitsuba(FILES / "cornell.xml")
    names = write_imported(ms, tmp_path)
    assert names == ["meshes/002_tri.ply", "scene.yaml"]
    before = {n: (tmp_path / n).stat().st_mtime_ns for n in names}
    write_imported(ms, tmp_path)
    assert {n: (tmp_path / n).stat().st_mtime_ns for n in names} == before
    assert not [p for p in tmp_path.rglob("*") if ".tmp-" in p.name]


# -------------------------------------------------------------- rendering
def mitsuba_rays(xml_path: Path):
    """Pixel-centre rays of the file's perspective sensor from Mitsuba's definition
    (local +z forward, +x image left, +y up, fov along x), with the lookat matrix built
    here independently of the importer."""
    o, t, up = np.array([0.5, 2, 3.0]), np.array([0, 0, -0.5]), np.array([0, 1.0, 0])
    d = (t - o) / np.linalg.norm(t - o)
    left = np.cross(up, d)
    left /= np.linalg.norm(left)
    W, H, fov = 12, 8, 50.0
    tx = math.tan(math.radians(fov) / 2)
    col, row = np.meshgrid(np.arange(W), np.arange(H))
    x = (1 - 2 * (col + 0.5) / W) * tx
    y = (1 - 2 * (row + 0.5) / H) * tx * H / W
    dirs = x[..., None] * left + y[..., None] * np.cross(d, left) + d
    return o, dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)


def test_imported_floor_renders_where_rays_meet_the_plane():
    from dpm_core.render import build_device_scene, render_gbuffer
    ms = load_mitsuba(FILES / "floor.xml")
    gb = render_gbuffer(build_device_scene(ms.scene, "cpu"))
    o, d = mitsuba_rays(FILES / "floor.xml")
    tt = -o[1] / d[..., 1]
    p = o + tt[..., None] * d
    inside = (tt > 0) & (np.abs(p[..., 0]) <= 2) & (np.abs(p[..., 2]) <= 2)
    assert inside.sum() > 20 and np.array_equal(gb.mask > 0, inside)
    np.testing.assert_allclose(gb.position[inside], p[inside], atol=1e-4)
    np.testing.assert_allclose(gb.normal[inside], np.broadcast_to([0, 1, 0], p[inside].shape), atol=1e-5)


def test_against_mitsuba_itself(tmp_path):
    mi = pytest.importorskip("mitsuba", reason="the mitsuba wheel (dev extra) is not installed")
    mi.set_variant("scalar_rgb")
    from dpm_core.render import build_device_scene, render_gbuffer
    (tmp_path / "tri.obj").write_text("v -0.5 0 0\nv 0.5 0 0\nv 0 1 0.2\nf 1 2 3\n")
    p = xml(tmp_path, """
      <shape type="rectangle"><transform name="to_world"><scale x="2" y="1.5"/><rotate x="1" angle="-90"/>
        <rotate y="1" angle="20"/></transform></shape>
      <shape type="sphere"><point name="center" x="-0.6" y="0.4" z="0.2"/><float name="radius" value="0.4"/></shape>
      <shape type="cube"><transform name="to_world"><scale value="0.3"/><rotate x="1" y="2" z="0.5" angle="35"/>
        <translate x="0.7" y="0.5" z="-0.3"/></transform></shape>
      <shape type="cube"><transform name="to_world"><matrix value="0.2 0.1 0  0 0.2 0  0 0 0.2"/>
        <translate x="0.1" y="1.2" z="-0.8"/></transform></shape>
      <shape type="obj"><string name="filename" value="tri.obj"/><transform name="to_world">
        <translate x="0.2" y="0.0" z="0.6"/></transform></shape>""", light=True)
    text = p.read_text().replace('<float name="fov" value="60"/>', '<float name="fov" value="55"/>').replace(
        'origin="0, 0, 5" target="0, 0, 0"', 'origin="1.5, 2.5, 3.5" target="0, 0.3, 0"').replace(
        '<integer name="width" value="8"/>', '<integer name="width" value="24"/>').replace(
        '<integer name="height" value="8"/>', '<integer name="height" value="16"/>')
    p.write_text(text)
    ms = load_mitsuba(p)
    out = tmp_path / "out"
    write_imported(ms, out)
    gb = render_gbuffer(build_device_scene(load_scene(out / "scene.yaml"), "cpu"))
    msc = mi.load_file(str(p))
    sensor = msc.sensors()[0]
    H, W = gb.mask.shape
    pos, nrm, hit = np.zeros((H, W, 3)), np.zeros((H, W, 3)), np.zeros((H, W), bool)
    for r in range(H):
        for c in range(W):
            ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f((c + 0.5) / W, (r + 0.5) / H), mi.Point2f(0.5, 0.5))
            si = msc.ray_intersect(ray)
            while si.is_valid() and si.shape.is_emitter():  # the project's lights are not surfaces
                si = msc.ray_intersect(si.spawn_ray(ray.d))
            if si.is_valid():
                hit[r, c] = True
                pos[r, c] = np.array(si.p)
                n = np.array(si.n)
                nrm[r, c] = -n if n @ np.array(ray.d) > 0 else n
    both = hit & (gb.mask > 0)
    assert hit.sum() > 0.5 * H * W and (hit != (gb.mask > 0)).sum() <= 1  # at most one grazing pixel
    np.testing.assert_allclose(gb.position[both], pos[both], atol=1e-4)
    np.testing.assert_allclose(gb.normal[both], nrm[both], atol=1e-4)


@pytest.mark.parametrize("sensor", [
    '<float name="fov" value="70"/>',
    '<float name="fov" value="40"/><string name="fov_axis" value="y"/>',
    '<float name="fov" value="50"/><string name="fov_axis" value="diagonal"/>',
    '<float name="fov" value="50"/><string name="fov_axis" value="smaller"/>',
    '<string name="focal_length" value="35mm"/>'])
def test_camera_rays_match_mitsuba(tmp_path, sensor):
    mi = pytest.importorskip("mitsuba", reason="the mitsuba wheel (dev extra) is not installed")
    mi.set_variant("scalar_rgb")
    from dpm_core.render.camera import camera_record
    p = tmp_path / "cam.xml"
    p.write_text(f"""<scene version="3.0.0"><sensor type="perspective">{sensor}<transform name="to_world">
      <lookat origin="1, 2, 3" target="-0.5, 0.2, 0" up="0.1, 1, 0"/><rotate z="1" angle="10"/></transform>
      <film type="hdrfilm"><integer name="width" value="9"/><integer name="height" value="5"/></film></sensor>
      {LIGHT}{FLOOR}</scene>""")
    cam = load_mitsuba(p).scene.camera
    rec = camera_record(cam)
    f, r, u = (np.array([v[0], v[1], v[2]]) for v in (rec.forward, rec.right, rec.up))
    sensor_mi = mi.load_file(str(p)).sensors()[0]
    for row in range(cam.height):
        for col in range(cam.width):
            # the G-buffer kernel's pixel-centre ray (dpm_core.render.camera.camera_ray)
            x = 2 * (col + 0.5) / cam.width - 1
            y = 1 - 2 * (row + 0.5) / cam.height
            d = f + x * r + y * u
            ray, _ = sensor_mi.sample_ray(0.0, 0.5, mi.Point2f((col + 0.5) / cam.width, (row + 0.5) / cam.height),
                                          mi.Point2f(0.5, 0.5))
            np.testing.assert_allclose(d / np.linalg.norm(d), np.array(ray.d), atol=1e-6)
            # Mitsuba starts the ray on its near plane: the origin lies on the same line from the eye
            np.testing.assert_allclose(np.cross(np.array(ray.o) - cam.eye, np.array(ray.d)), 0, atol=1e-6)


def test_light_side_matches_mitsuba(tmp_path):
    mi = pytest.importorskip("mitsuba", reason="the mitsuba wheel (dev extra) is not installed")
    mi.set_variant("scalar_rgb")
    p = tmp_path / "l.xml"
    p.write_text(f"""<scene version="3.0.0">{SENSOR}
      <shape type="rectangle"><transform name="to_world"><scale x="0.5" y="0.3"/><rotate x="1" y="0.3" angle="120"/>
        <translate y="2"/></transform><emitter type="area"><rgb name="radiance" value="1"/></emitter></shape>
      <shape type="rectangle"><boolean name="flip_normals" value="true"/><transform name="to_world">
        <scale x="-1"/><rotate y="1" angle="30"/></transform>
        <emitter type="area"><rgb name="radiance" value="1"/></emitter></shape>{FLOOR}</scene>""")
    lights = load_mitsuba(p).scene.lights
    found = [(shape, shape.sample_position(0.0, mi.Point2f(0.5, 0.5))) for shape in mi.load_file(str(p)).shapes()
             if shape.is_emitter()]
    assert len(found) == len(lights) == 2
    for light in lights:
        centre = np.add(light.corner, np.add(light.edge_u, light.edge_v) / 2)
        shape, ps = min(found, key=lambda x: np.linalg.norm(np.array(x[1].p) - centre))  # Mitsuba's own order differs
        np.testing.assert_allclose(np.array(ps.p), centre, atol=1e-6)
        n = np.cross(light.edge_u, light.edge_v)
        np.testing.assert_allclose(n / np.linalg.norm(n), np.array(ps.n), atol=1e-6)
        assert np.linalg.norm(n) == pytest.approx(shape.surface_area(), rel=1e-6)
