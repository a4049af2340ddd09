"""Bitmap bump maps in the renderer against closed forms.

A height field h(u, v) over a surface with orthogonal tangents dp/du, dp/dv tilts the normal to
``n' = normalize(n - scale (dh/du dp/du / |dp/du|^2 + dh/dv dp/dv / |dp/dv|^2))`` (the surface
gradient of h, Mitsuba's bumpmap for orthogonal tangents). A linear ramp written as texels
``c (i + 0.5) / W`` is exactly ``h = c u`` under bilinear filtering, so its tilt is constant.
"""

import dataclasses
import math

import numpy as np
import pytest
from PIL import Image

from dpm_core.io.exr import write_exr
from dpm_core.render import build_device_scene, render_gbuffer, trace_photons_device
from dpm_core.render.photons import trace_photons_kernel
from dpm_core.render.raycast import cast_rays
from dpm_core.scene import load_scene, parse_scene, random_scene

LIGHT = {"corner": [-0.3, 2.9, -0.3], "edge_u": [0.6, 0, 0], "edge_v": [0, 0, 0.6], "power": [10, 10, 10]}
CAMERA = {"eye": [0, 3, 0.01], "look_at": [0, 0, 0], "fov": 40, "width": 8, "height": 8}


def ramp(W: int, H: int, cu: float, cv: float) -> np.ndarray:
    """Texels of h(u, v) = cu u + cv v (exact under bilinear filtering between texel centres)."""
    u = (np.arange(W) + 0.5) / W
    v = (np.arange(H) + 0.5) / H
    return (cu * u[None, :] + cv * v[:, None]).astype(np.float32)


def scene_with(tmp_path, shape: dict, texels: np.ndarray | None = None, name="h.exr"):
    if texels is not None:
        if name.endswith(".exr"):
            write_exr(tmp_path / name, {"Y": texels})
        else:
            Image.fromarray(texels).save(tmp_path / name)
    data = {"name": "t", "camera": CAMERA, "shapes": [shape], "lights": [LIGHT]}
    return build_device_scene(parse_scene(data, "t.yaml", tmp_path), "cpu")


def tilt(n, scale, gu, dpdu, gv=0.0, dpdv=(1, 0, 0)):
    n, dpdu, dpdv = (np.asarray(x, np.float64) for x in (n, dpdu, dpdv))
    m = n - scale * (gu * dpdu / (dpdu @ dpdu) + gv * dpdv / (dpdv @ dpdv))
    return m / np.linalg.norm(m)


QUAD = {"type": "quad", "corner": [-1, 0, 1], "edge_u": [2, 0, 0], "edge_v": [0, 0, -2],
        "material": {"type": "mirror", "reflectance": [1, 1, 1]}}


def down_rays(points):
    p = np.asarray(points, np.float64)
    return p + [0, 1, 0], np.tile([0, -1.0, 0], (len(p), 1))


@pytest.mark.parametrize("cu,cv", [(0.6, 0.0), (0.0, -0.8), (0.3, 0.5)])
def test_linear_ramp_on_a_quad_gives_the_constant_tilt_of_the_formula(tmp_path, cu, cv):
    scale = 0.25
    ds = scene_with(tmp_path, {**QUAD, "bump_map": {"file": "h.exr", "scale": scale, "wrap": "clamp"}},
                    ramp(16, 8, cu, cv))
    assert ds.has_bump_map
    pts = [[x, 0, z] for x in (-0.7, -0.1, 0.45, 0.8) for z in (0.7, 0.05, -0.6)]
    hits = cast_rays(ds, *down_rays(pts))
    want = tilt([0, 1, 0], scale, cu, [2, 0, 0], cv, [0, 0, -2])
    np.testing.assert_allclose(hits.ns, np.tile(want, (len(pts), 1)), atol=2e-6)
    np.testing.assert_allclose(hits.ng, np.tile([0, 1, 0], (len(pts), 1)), atol=1e-7)
    assert abs(want[0]) + abs(want[2]) > 0.05  # the test can fail: the tilt is not small


def test_constant_texture_leaves_the_normal_unchanged(tmp_path):
    tex = np.full((5, 7), 200, np.uint8)  # a real 8-bit PNG
    ds = scene_with(tmp_path, {**QUAD, "bump_map": {"file": "c.png", "scale": 50.0}}, tex, "c.png")
    hits = cast_rays(ds, *down_rays([[x, 0, z] for x in (-0.99, 0.0, 0.93) for z in (0.98, -0.3, -0.99)]))
    np.testing.assert_array_equal(hits.ns, np.tile(np.float32([0, 1, 0]), (9, 1)))


def test_quad_uv_places_the_texture_step_where_u_says(tmp_path):
    """A step between texel columns 2 and 3 of 8 has a non-zero gradient only for u in
    (2.5/8, 3.5/8), i.e. x in (-0.375, -0.125) on this quad (u = (x + 1) / 2); a PNG, raw values."""
    tex = np.zeros((4, 8), np.uint8)
    tex[:, 3:] = 255
    ds = scene_with(tmp_path, {**QUAD, "bump_map": {"file": "s.png", "scale": 0.01}}, tex, "s.png")
    xs = np.array([-0.6, -0.4, -0.3, -0.2, -0.13, -0.1, 0.2])
    hits = cast_rays(ds, *down_rays([[x, 0, 0.1] for x in xs]))
    tilted = np.abs(hits.ns[:, 0]) > 1e-4
    np.testing.assert_array_equal(tilted, (xs > -0.375) & (xs < -0.125))
    # inside the band, bilinear: dh/du = W * (f3 - f2) = 8
    np.testing.assert_allclose(hits.ns[2], tilt([0, 1, 0], 0.01, 8.0, [2, 0, 0]), atol=1e-6)


def test_nearest_filter_has_no_gradient(tmp_path):
    ds = scene_with(tmp_path, {**QUAD, "bump_map": {"file": "h.exr", "scale": 1.0, "filter": "nearest"}},
                    ramp(16, 8, 3.0, 1.0))
    hits = cast_rays(ds, *down_rays([[0.2, 0, 0.3]]))
    np.testing.assert_array_equal(hits.ns[0], np.float32([0, 1, 0]))


@pytest.mark.parametrize("wrap,expect", [("clamp", 0.0), ("repeat", -8.0 * 0.5), ("mirror", 0.0)])
def test_wrap_modes_at_the_edge(tmp_path, wrap, expect):
    """At u = 0.01 (q = -0.42 texels) the bilinear pair is (texel -1, texel 0): clamp and mirror
    give (f0, f0), repeat gives (f7, f0) -- a jump of -0.5 over one texel, dh/du = 8 * -0.5."""
    tex = np.zeros((2, 8), np.float32)
    tex[:, 7] = 0.5
    ds = scene_with(tmp_path, {**QUAD, "bump_map": {"file": "h.exr", "scale": 0.1, "wrap": wrap}}, tex)
    hits = cast_rays(ds, *down_rays([[-1 + 2 * 0.01, 0, 0.3]]))
    np.testing.assert_allclose(hits.ns[0], tilt([0, 1, 0], 0.1, expect, [2, 0, 0]), atol=1e-6)


def sphere_frame(R, d):
    """(r_hat, theta_hat, phi_hat, sin theta) of world direction ``d`` in the sphere's frame R."""
    l = R.T @ d
    th, ph = math.acos(l[2]), math.atan2(l[1], l[0])
    th_hat = R @ [math.cos(th) * math.cos(ph), math.cos(th) * math.sin(ph), -math.sin(th)]
    ph_hat = R @ [-math.sin(ph), math.cos(ph), 0.0]
    return d, np.asarray(th_hat), np.asarray(ph_hat), math.sin(th)


@pytest.mark.parametrize("axis", ["u", "v"])
def test_sphere_uv_ramp_tilts_along_phi_or_theta(tmp_path, axis):
    """Mitsuba's sphere: u = phi / 2 pi, v = theta / pi in the frame of ``rotation``; |dp/du| =
    2 pi r sin(theta), |dp/dv| = pi r. A ramp in u tilts by c s / (2 pi r sin theta) against
    phi_hat, a ramp in v by c s / (pi r) against theta_hat."""
    from dpm_core.render.geometry import euler_xyz_matrix

    r, c, s, rot = 0.7, 2.0, 0.3, (90.0, 0.0, 30.0)
    cu, cv = (c, 0.0) if axis == "u" else (0.0, c)
    ds = scene_with(tmp_path, {"type": "sphere", "center": [0.1, 0.2, -0.3], "radius": r, "rotation": list(rot),
                               "material": {"type": "mirror"},
                               "bump_map": {"file": "h.exr", "scale": s, "wrap": "clamp"}}, ramp(64, 32, cu, cv))
    R = euler_xyz_matrix(rot)
    dirs = np.array([[0.3, 0.9, 0.2], [-0.5, 0.5, 0.7], [0.6, 0.2, -0.77], [0.1, -0.3, 0.95]])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    pts = np.array([0.1, 0.2, -0.3]) + r * dirs
    hits = cast_rays(ds, pts + 2 * dirs, -dirs)
    for i, d in enumerate(dirs):
        rh, th, ph, sin_t = sphere_frame(R, d)
        m = rh - (c * s / (2 * math.pi * r * sin_t)) * ph if axis == "u" else rh - (c * s / (math.pi * r)) * th
        np.testing.assert_allclose(hits.ns[i], m / np.linalg.norm(m), atol=2e-5)
        assert np.linalg.norm(hits.ns[i] - rh) > 0.05


def write_square_obj(path, flip_winding=False):
    """Two triangles spanning [-1, 1]^2 in the xz-plane (normal +y), vt in [0, 1]^2."""
    f = "f 1/1 2/2 3/3\nf 1/1 3/3 4/4\n" if not flip_winding else "f 1/1 3/3 2/2\nf 1/1 4/4 3/3\n"
    path.write_text("v -1 0 1\nv 1 0 1\nv 1 0 -1\nv -1 0 -1\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n" + f)


def test_obj_uvs_are_interpolated_per_triangle(tmp_path):
    """OBJ vt with Mitsuba's v flip (v = 1 - vt_v): u runs along +x (dp/du = (2, 0, 0)), v along
    +z (dp/dv = (0, 0, 2)); a ramp gives the tilt of the formula on both triangles."""
    write_square_obj(tmp_path / "sq.obj")
    cu, cv, s = 0.4, 0.7, 0.5
    shape = {"type": "mesh", "file": "sq.obj", "material": {"type": "mirror"},
             "bump_map": {"file": "h.exr", "scale": s, "wrap": "clamp"}}
    ds = scene_with(tmp_path, shape, ramp(16, 16, cu, cv))
    pts = [[0.5, 0, 0.5], [-0.5, 0, -0.5], [0.7, 0, -0.6], [-0.8, 0, 0.2]]  # both triangles
    hits = cast_rays(ds, *down_rays(pts))
    want = tilt([0, 1, 0], s, cu, [2, 0, 0], cv, [0, 0, 2])
    np.testing.assert_allclose(hits.ns, np.tile(want, (len(pts), 1)), atol=2e-6)


def test_flip_invalid_normals_mirrors_the_normal_about_ns(tmp_path):
    """A grazing ray arriving against the tilt sees the bumped normal n' on its far side; Mitsuba
    mirrors it about ns: 2 (n' . ns) ns - n'."""
    ds = scene_with(tmp_path, {**QUAD, "bump_map": {"file": "h.exr", "scale": 1.0, "wrap": "clamp"}},
                    ramp(16, 8, 0.8, 0.0))
    nb = tilt([0, 1, 0], 1.0, 0.8, [2, 0, 0])  # leans towards -x
    d = np.array([-1.0, -0.05, 0.0])
    d /= np.linalg.norm(d)  # d . ns < 0, d . n' > 0: -d is below the bumped tangent plane
    assert d @ [0, 1, 0] < 0 < d @ nb
    hits = cast_rays(ds, [[0.2 + 1.0, 0.05, 0.1]], [d])
    want = 2 * nb[1] * np.array([0, 1.0, 0]) - nb
    np.testing.assert_allclose(hits.ns[0], want, atol=2e-6)


def test_mirror_bounce_is_weighted_by_the_shadowing_term(tmp_path):
    """Camera -> bumped mirror -> diffuse floor: the G-buffer albedo is the floor's albedo times
    Estevez et al.'s term 2 / (1 + sqrt(1 + alpha^2 tan^2 theta_o)), alpha^2 = tan^2 theta_n / 8."""
    from dpm_core.render.camera import camera_record

    cu, s = 0.3, 3.0
    tex = ramp(16, 8, cu, 0.0)
    write_exr(tmp_path / "h.exr", {"Y": tex})
    mirror = {"type": "quad", "corner": [-1, 1, -1], "edge_u": [2, 0, 0], "edge_v": [0, 0, 2],
              "material": {"type": "mirror"}, "bump_map": {"file": "h.exr", "scale": s, "wrap": "clamp"}}
    floor = {"type": "quad", "corner": [-50, -1, 50], "edge_u": [100, 0, 0], "edge_v": [0, 0, -100],
             "material": {"type": "diffuse", "albedo": [0.5, 0.5, 0.5]}}
    cam = {"eye": [0, 0, 0], "look_at": [0.3, 1, 0.1], "fov": 1, "width": 1, "height": 1}
    data = {"name": "t", "camera": cam, "shapes": [mirror, floor], "lights": [LIGHT]}
    ds = build_device_scene(parse_scene(data, "t.yaml", tmp_path), "cpu")
    gb = render_gbuffer(ds)
    ns = np.array([0, -1.0, 0])  # the mirror faces down: cross((2,0,0), (0,0,2)) = -y
    nb = tilt(ns, s, cu, [2, 0, 0])
    rec = camera_record(ds.scene.camera)
    d = np.array([rec.forward[i] for i in range(3)], np.float64)
    wo = d - 2 * (d @ nb) * nb
    cn, co = nb @ ns, wo @ ns
    a2 = min(0.125 * (1 - cn ** 2) / cn ** 2, 1.0)
    G = 2 / (1 + math.sqrt(1 + a2 * (1 - co ** 2) / co ** 2))
    assert gb.mask[0, 0] == 1 and G < 0.999
    np.testing.assert_allclose(gb.albedo[0, 0], 0.5 * G, rtol=1e-5)


def test_scenes_without_bump_maps_take_the_unchanged_kernel_variant(tmp_path):
    """No bitmap bump map: the scene picks the variant without UV code, and the bump-map variant
    gives it the same photon bytes (its extra code is only reached through prim_bump_map)."""
    ds = build_device_scene(random_scene(3, 10), "cpu")
    assert not ds.has_bump_map
    assert trace_photons_kernel(False, 0) is trace_photons_kernel(False, 0, False)
    assert trace_photons_kernel(False, 0, True) is not trace_photons_kernel(False, 0)
    for f in ("glass_ball.yaml", "mirror_caustic.yaml"):
        assert not build_device_scene(load_scene(f"data/scenes/{f}"), "cpu").has_bump_map
    ref = trace_photons_device(ds, 3_000, 5).to_host()
    got = trace_photons_device(dataclasses.replace(ds, has_bump_map=True), 3_000, 5).to_host()
    for name in ("position", "wi", "flux", "normal"):
        assert getattr(got, name).tobytes() == getattr(ref, name).tobytes(), name
    assert len(ref) > 0


def test_bumped_mirror_photons_are_finite_and_deterministic(tmp_path):
    """A photon trace through a bitmap-bumped mirror: finite, unit wi/normals, same bytes twice,
    and different from the unbumped mirror (the bump reaches the photons)."""
    rng = np.random.default_rng(1)
    tex = rng.random((8, 8)).astype(np.float32)
    write_exr(tmp_path / "h.exr", {"Y": tex})
    mirror = {"type": "quad", "corner": [-1, 1, 1], "edge_u": [2, 0, 0], "edge_v": [0, 0, -2],
              "material": {"type": "mirror"}, "bump_map": {"file": "h.exr", "scale": 0.05}}
    floor = {"type": "quad", "corner": [-5, 0, 5], "edge_u": [10, 0, 0], "edge_v": [0, 0, -10]}
    light = {"corner": [-0.3, 0.5, 0.3], "edge_u": [0.6, 0, 0], "edge_v": [0, 0, -0.6], "power": [10, 10, 10]}
    data = {"name": "t", "camera": CAMERA, "shapes": [mirror, floor], "lights": [light]}
    ds = build_device_scene(parse_scene(data, "t.yaml", tmp_path), "cpu")
    a, b = (trace_photons_device(ds, 3_000, 9).to_host() for _ in range(2))
    assert len(a) > 100 and a.position.tobytes() == b.position.tobytes()
    assert np.isfinite(a.flux).all() and np.isfinite(a.position).all()
    np.testing.assert_allclose(np.linalg.norm(a.wi, axis=1), 1.0, atol=1e-5)
    flat = dict(data, shapes=[{k: v for k, v in mirror.items() if k != "bump_map"}, floor])
    c = trace_photons_device(build_device_scene(parse_scene(flat, "t.yaml", tmp_path), "cpu"), 3_000, 9).to_host()
    assert len(c) > 100 and c.position.tobytes() != a.position.tobytes()
