"""Mitsuba 3 ``bumpmap`` over a ``bitmap``: import, export, hostile files, and the bumped
shading normals against Mitsuba's own (where the ``mitsuba`` wheel is installed).

Closed forms: Mitsuba's rectangle maps [-1, 1]^2 to u = (x + 1) / 2, v = (y + 1) / 2 with
dp/du = to_world (2, 0, 0); a bitmap of W texels ``c (i + 0.5) / W`` is h = c u under bilinear
filtering, so a rectangle's bumped normal is n - scale c dp/du / |dp/du|^2, normalised.
"""

from __future__ import annotations

import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dpm_core.io.exr import write_exr
from dpm_core.scene import Mesh, Quad, SceneError, Sphere, load_scene
from dpm_core.scene.mitsuba import load_mitsuba, write_imported
from dpm_core.scene.texture import srgb_to_linear

from scene.test_mitsuba import LIGHT, ROOT, SENSOR  # the shared sensor and light


RAW = '<boolean name="raw" value="true"/>'
TO_UV = '<transform name="to_uv"><scale value="2"/></transform>'


def xml(tmp_path: Path, body: str, name: str = "s.xml") -> Path:
    p = tmp_path / name
    p.write_text(f'<scene version="3.0.0">{SENSOR}{body}{LIGHT}</scene>')
    return p


def bump(inner: str = '<bsdf type="conductor"/>', file: str = "h.png", scale: float = 0.1, extra: str = "") -> str:
    return (f'<bsdf type="bumpmap"><float name="scale" value="{scale}"/><texture type="bitmap" name="h">'
            f'<string name="filename" value="{file}"/>{extra}</texture>{inner}</bsdf>')


def png(path: Path, a: np.ndarray) -> None:
    Image.fromarray(a).save(path)


def one_line(e) -> str:
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_rectangle_bump_imports_as_a_quad_with_the_texture_baked(tmp_path):
    a = np.arange(12, dtype=np.uint8).reshape(3, 4) * 20
    png(tmp_path / "h.png", a)
    body = f'<shape type="rectangle">{bump(extra=RAW)}</shape>'
    body += f'<shape type="rectangle"><transform name="to_world"><translate z="1"/></transform>{bump()}</shape>'
    ms = load_mitsuba(xml(tmp_path, body))
    q_raw, q_srgb = ms.scene.shapes[:2]
    assert isinstance(q_raw, Quad) and q_raw.bump_map.scale == pytest.approx(0.1)
    assert (q_raw.bump_map.filter, q_raw.bump_map.wrap) == ("bilinear", "repeat")
    np.testing.assert_allclose(ms.textures[q_raw.bump_map.file], a / 255.0, rtol=1e-6)
    # raw = false (Mitsuba's default): an 8-bit PNG is sRGB-decoded first
    np.testing.assert_allclose(ms.textures[q_srgb.bump_map.file], srgb_to_linear(a / 255.0), rtol=1e-6, atol=1e-7)
    out = tmp_path / "out"
    written = write_imported(ms, out)
    assert q_raw.bump_map.file in written and (out / q_raw.bump_map.file).is_file()
    back = load_scene(out / "scene.yaml")  # the exported YAML loads with its textures beside it
    assert back.shapes[0].bump_map == q_raw.bump_map


def test_flipped_rectangle_transposes_the_texture(tmp_path):
    """flip_normals swaps the quad's edges (its normal must be Mitsuba's): its u is Mitsuba's v."""
    a = np.arange(6, dtype=np.uint8).reshape(2, 3) * 40
    png(tmp_path / "h.png", a)
    ms = load_mitsuba(xml(tmp_path, f'<shape type="rectangle"><boolean name="flip_normals" value="true"/>'
                          f'{bump(extra=RAW)}</shape>'))
    q = ms.scene.shapes[0]
    np.testing.assert_allclose(q.edge_u, [0, 2, 0])  # Mitsuba's dp/dv
    np.testing.assert_allclose(ms.textures[q.bump_map.file], a.T / 255.0, rtol=1e-6)


def test_sphere_keeps_its_rotation_for_the_uv_frame(tmp_path):
    png(tmp_path / "h.png", np.zeros((2, 2), np.uint8))
    ms = load_mitsuba(xml(tmp_path, f"""<shape type="sphere"><transform name="to_world"><scale value="0.5"/>
        <rotate x="1" angle="90"/><translate y="1"/></transform>{bump()}</shape>"""))
    s = ms.scene.shapes[0]
    assert isinstance(s, Sphere) and s.radius == pytest.approx(0.5)
    np.testing.assert_allclose(s.rotation, (90, 0, 0), atol=1e-9)
    np.testing.assert_allclose(s.center, (0, 1, 0), atol=1e-12)


def test_obj_bump_bakes_uvs_into_the_ply(tmp_path):
    """OBJ vt (v flipped, Mitsuba's default) become per-vertex PLY u, v; a vertex with two vt is split."""
    (tmp_path / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\nvt 0.5 0.5\n"
                                    "f 1/1 2/2 3/3\nf 2/5 4/4 3/3\n")
    png(tmp_path / "h.png", np.zeros((2, 2), np.uint8))
    ms = load_mitsuba(xml(tmp_path, f'<shape type="obj"><string name="filename" value="m.obj"/>{bump()}</shape>'))
    mesh = ms.scene.shapes[0]
    assert isinstance(mesh, Mesh) and mesh.bump_map is not None
    v, f = ms.meshes[mesh.file]
    uv = ms.mesh_uvs[mesh.file]
    assert len(v) == 5  # vertex 2 carries two UVs
    corners = {tuple(np.round(v[i], 6)) + tuple(np.round(uv[i], 6)) for i in f.ravel()}
    assert (1, 0, 0, 1, 1) in corners and (1, 0, 0, 0.5, 0.5) in corners and (0, 1, 0, 0, 0) in corners
    out = tmp_path / "out"
    write_imported(ms, out)
    from dpm_core.scene.meshuv import load_mesh_uv
    np.testing.assert_allclose(load_mesh_uv(out / mesh.file), uv[f], atol=1e-7)


@pytest.mark.parametrize("body, path, nearest", [
    (f'<shape type="cube">{bump()}</shape>', "scene/shape[0]/bsdf/texture", "sphere, rectangle, obj or ply"),
    (f'<shape type="disk">{bump()}</shape>', "scene/shape[0]/bsdf/texture", "sphere, rectangle, obj or ply"),
    (f'<shape type="sphere"><transform name="to_world"><scale x="2"/></transform>{bump()}</shape>',
     "scene/shape[0]/bsdf/texture", "sphere, rectangle"),
    ('<shape type="rectangle"><bsdf type="bumpmap"><texture type="checkerboard"/><bsdf type="diffuse"/></bsdf>'
     '</shape>', "scene/shape[0]/bsdf/texture", "bitmap"),
    (f'<shape type="rectangle">{bump(extra=TO_UV)}'
     '</shape>', "scene/shape[0]/bsdf/texture/to_uv", "no to_uv"),
])
def test_unsupported_bump_maps_error_or_lenient_skip(tmp_path, body, path, nearest):
    png(tmp_path / "h.png", np.zeros((2, 2), np.uint8))
    with pytest.raises(SceneError) as e:
        load_mitsuba(xml(tmp_path, body))
    msg = one_line(e)
    assert msg.startswith(str(tmp_path / "s.xml")) and f": {path}: " in msg and nearest in msg
    ms = load_mitsuba(xml(tmp_path, body), lenient=True)
    assert sum(f"{path}: " in w for w in ms.warnings) == 1 and not ms.textures


def huge_png_header(w: int, h: int) -> bytes:
    """A PNG whose IHDR declares w x h (no decodable data): the size must be refused unread."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 16)) + chunk(b"IEND", b""))


@pytest.mark.parametrize("name, content, field, what", [
    ("h.png", None, "filename", "texture file not found"),
    ("h.png", b"not a png at all", "filename", "cannot decode PNG"),
    ("h.png", huge_png_header(60000, 60000), "filename", "image too large"),  # Pillow's bomb check
    ("h.png", huge_png_header(20000, 100), "filename", "20000 x 100 texels, at most 16384 per side"),
    ("h.png", "truncated", "filename", "cannot decode PNG"),
    ("h.exr", "nan", "filename", "non-finite"),
    ("h.tga", b"xx", "filename", "expected a .png or .exr file"),
    ("../h.png", None, "filename", "inside the scene's folder"),
])
def test_hostile_bitmaps_are_one_line_naming_the_element(tmp_path, name, content, field, what):
    sub = tmp_path / "scene"
    sub.mkdir()
    target = sub / name
    if content == "truncated":
        png(target, (np.arange(64 * 64) % 251).astype(np.uint8).reshape(64, 64))
        target.write_bytes(target.read_bytes()[:60])
    elif content == "nan":
        write_exr(sub / "ok.exr", {"Y": np.zeros((2, 2), np.float32)})
        import OpenEXR
        with OpenEXR.File({"type": OpenEXR.scanlineimage},
                          {"Y": np.array([[0, np.nan]], np.float32)}) as f:
            f.write(str(target))
    elif content is not None:
        target.write_bytes(content)
    p = xml(sub, f'<shape type="rectangle">{bump(file=name)}</shape>')
    with pytest.raises(SceneError) as e:
        load_mitsuba(p, lenient=True)  # a bad file is an error even when lenient
    msg = one_line(e)
    assert msg.startswith(str(p)) and "scene/shape[0]/bsdf/texture/" + field in msg and what in msg, msg


@pytest.mark.integration
def test_export_cli_refuses_a_missing_bitmap_and_writes_nothing(tmp_path):
    p = xml(tmp_path, f'<shape type="rectangle">{bump(file="gone.png")}</shape>')
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "pipeline.export_scene", str(p), str(out)], cwd=ROOT,
                       capture_output=True, text=True)
    lines = [x for x in r.stderr.splitlines() if x.startswith("error:")]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "scene/shape[0]/bsdf/texture/filename" in lines[0] and "gone.png" in lines[0]
    assert not out.exists()


# ------------------------------------------------------------ against Mitsuba 3.9.1
def mitsuba_bumped_normals(mi, path: Path, origins, dirs):
    """Mitsuba's bump-mapped shading normal of each ray's hit: the half vector of -d and the
    direction its (nested specular) BSDF reflects into. NaN rows where Mitsuba misses."""
    scene = mi.load_file(str(path))
    out = np.full((len(dirs), 3), np.nan)
    pos = np.full((len(dirs), 3), np.nan)
    for i, (o, d) in enumerate(zip(origins, dirs)):
        si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o), mi.Vector3f(*d)))
        if not si.is_valid() or si.shape.is_emitter():
            continue
        bs, _ = si.bsdf().sample(mi.BSDFContext(), si, 0.0, mi.Point2f(0.5, 0.5))
        h = np.array(si.to_world(bs.wo)) - np.asarray(d)
        out[i], pos[i] = h / np.linalg.norm(h), np.array(si.p)
    return out, pos


def test_bumped_normals_match_mitsuba(tmp_path):
    mi = pytest.importorskip("mitsuba", reason="the mitsuba wheel (dev extra) is not installed")
    mi.set_variant("scalar_rgb")
    from dpm_core.render import build_device_scene
    from dpm_core.render.raycast import cast_rays

    rng = np.random.default_rng(7)
    png(tmp_path / "h.png", (rng.random((10, 14)) * 255).astype(np.uint8))
    png(tmp_path / "g.png", (rng.random((6, 5, 3)) * 255).astype(np.uint8))  # RGB: luminance
    # a curved OBJ patch with non-orthogonal UVs
    g = np.linspace(-1, 1, 5)
    X, Y = np.meshgrid(g, g)
    V = np.stack([X.ravel(), Y.ravel(), (0.3 * X + 0.1 * Y).ravel()], 1)  # planar: both renderers' smooth
    # normals are the face normal (Mitsuba weights vertex normals by angle, the project by area)
    UV = np.stack([0.5 + 0.4 * X.ravel() + 0.1 * Y.ravel(), 0.5 + 0.35 * Y.ravel()], 1)
    faces = [(r * 5 + c, r * 5 + c + 1, r * 5 + c + 6, r * 5 + c + 5) for r in range(4) for c in range(4)]
    obj = "".join(f"v {a} {b} {c}\n" for a, b, c in V) + "".join(f"vt {a} {1 - b}\n" for a, b in UV)
    obj += "".join("f " + " ".join(f"{i + 1}/{i + 1}" for i in q) + "\n" for q in faces)
    (tmp_path / "patch.obj").write_text(obj)
    raw = RAW
    body = f"""
      <shape type="sphere"><transform name="to_world"><scale value="0.6"/><rotate x="1" angle="50"/>
        <rotate y="1" angle="30"/>
        <translate x="-1.2" y="0.3"/></transform>{bump(scale=0.05, extra=raw)}</shape>
      <shape type="rectangle"><transform name="to_world"><scale x="0.7" y="0.5"/><rotate y="1" angle="25"/>
        <translate x="1.1" y="0.6" z="0.2"/></transform>{bump(scale=0.2, extra=raw)}</shape>
      <shape type="rectangle"><boolean name="flip_normals" value="true"/><transform name="to_world">
        <scale x="0.5" y="0.8"/><rotate x="1" angle="150"/><translate x="0.1" y="-1.1"/></transform>
        {bump(file="g.png", scale=0.1, extra='<string name="wrap_mode" value="mirror"/>')}</shape>
      <shape type="rectangle"><transform name="to_world"><scale value="0.4"/><translate x="1.2" y="-1" z="0.5"/>
        </transform>{bump(inner='<bsdf type="dielectric"/>', scale=0.1, extra=raw)}</shape>
      <shape type="obj"><string name="filename" value="patch.obj"/><transform name="to_world"><scale value="0.5"/>
        <rotate x="1" angle="20"/><translate x="0.1" y="0.4" z="0.3"/></transform>
        {bump(scale=0.04, extra='<string name="wrap_mode" value="clamp"/>')}</shape>"""
    p = xml(tmp_path, body)
    ms = load_mitsuba(p)
    assert not ms.warnings
    out = tmp_path / "out"
    write_imported(ms, out)
    ds = build_device_scene(load_scene(out / "scene.yaml"), "cpu")
    assert ds.has_bump_map
    n = 600
    targets = rng.uniform([-1.8, -1.6, -0.3], [1.8, 1.3, 0.6], (n, 3))
    origins = targets + rng.normal(0, 0.4, (n, 3)) + [0, 0, 4]
    dirs = targets - origins
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    want, pos = mitsuba_bumped_normals(mi, p, origins, dirs)
    hits = cast_rays(ds, origins, dirs)
    both = np.isfinite(want[:, 0]) & (hits.prim >= 0) & (np.linalg.norm(hits.position - pos, axis=1) < 1e-4)
    assert both.sum() > 200
    err = np.linalg.norm(hits.ns[both] - want[both], axis=1)
    assert err.max() < 1e-4, np.sort(err)[-5:]  # measured: 4.2e-6 over 294 rays
    assert len(np.unique(hits.prim[both])) == 5  # every shape was compared
    tilt = np.linalg.norm(hits.ns[both] - hits.ng[both] * np.sign(np.sum(hits.ns[both] * hits.ng[both], 1))[:, None],
                          axis=1)
    assert np.median(tilt) > 0.01  # the bumps are not negligible
