"""Interface IORs (``Dielectric.ext_ior``) and Beer-Lambert absorption (``absorption``) against
closed forms, on real Warp kernels: Fresnel and Snell at a glass/water interface, a camera ray
through an absorbing slab immersed in water, the flux an absorbing slab transmits and reflects
per angle; plus the scene-file side (defaults not dumped, bad values refused) and the rule that
an open mesh keeps its winding."""

from __future__ import annotations

import dataclasses
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import warp as wp

from dpm_core.render import build_device_scene, cast_rays, render_gbuffer, trace_photons
from dpm_core.render.camera import camera_record
from dpm_core.render.geometry import is_closed, signed_volume, tessellate_sphere
from dpm_core.render.materials import interface_event
from dpm_core.scene import SceneError, dump_scene, load_mesh, load_scene, parse_scene
from dpm_core.scene import model as m
from dpm_core.scene.io import scene_to_dict

BLACK = m.Diffuse((0.0, 0.0, 0.0))
N_GLASS, N_WATER = 1.5, 1.33


def fresnel_closed_form(cos1, n1, n2):
    """Unpolarised reflectance of light going from index n1 into n2 (Fresnel equations in the
    indices themselves), 1 beyond the critical angle; and cos of the refraction angle."""
    sin2 = n1 / n2 * np.sqrt(1 - cos1 ** 2)
    tir = sin2 >= 1
    cos2 = np.sqrt(np.clip(1 - sin2 ** 2, 0, 1))
    rs = (n1 * cos1 - n2 * cos2) / (n1 * cos1 + n2 * cos2)
    rp = (n2 * cos1 - n1 * cos2) / (n2 * cos1 + n1 * cos2)
    return np.where(tir, 1.0, 0.5 * (rs ** 2 + rp ** 2)), cos2


@wp.kernel
def _event_kernel(d: wp.array(dtype=wp.vec3), ng: wp.vec3, ior: float, ext_ior: float,
                  F: wp.array(dtype=float), wt: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    f, wr, t = interface_event(d[i], ng, ng, ior, ext_ior, 0)
    F[i] = f
    wt[i] = t


@pytest.mark.parametrize("entering", [True, False])
def test_fresnel_and_snell_at_a_glass_water_interface(entering):
    # glass inside (ior 1.5), water on the side ng = +z points to (ext_ior 1.33)
    th = np.radians(np.arange(0.0, 89.0, 0.5))
    dz = -np.cos(th) if entering else np.cos(th)   # entering: travelling against ng, from the water
    d = np.stack([np.sin(th), np.zeros_like(th), dz], -1)
    F, wt = wp.empty(len(th), dtype=float), wp.empty(len(th), dtype=wp.vec3)
    wp.launch(_event_kernel, dim=len(th), inputs=[wp.array(d, dtype=wp.vec3), wp.vec3(0.0, 0.0, 1.0),
                                                  N_GLASS, N_WATER], outputs=[F, wt], device="cpu")
    F, wt = F.numpy(), wt.numpy().astype(np.float64)
    n1, n2 = (N_WATER, N_GLASS) if entering else (N_GLASS, N_WATER)
    exp, _ = fresnel_closed_form(np.cos(th), n1, n2)
    # float32 directions: near the critical angle dF/dtheta is unbounded, so a looser bound there
    near = np.abs(np.degrees(th) - math.degrees(math.asin(N_WATER / N_GLASS))) < 1.0
    np.testing.assert_allclose(F[~near], exp[~near], atol=2e-6)
    np.testing.assert_allclose(F[near], exp[near], atol=1e-4)
    assert F[0] == pytest.approx(((N_GLASS - N_WATER) / (N_GLASS + N_WATER)) ** 2, rel=1e-5)  # normal incidence
    ok = F < 1
    # Snell: n1 sin(theta_1) = n2 sin(theta_2), transmitted into the other half space
    np.testing.assert_allclose(n2 * np.hypot(wt[ok, 0], wt[ok, 1]), n1 * np.sin(th[ok]), atol=3e-6)
    assert np.all(np.sign(wt[ok, 2]) == np.sign(dz[ok]))
    if entering:
        assert ok.all()   # from the optically thinner side there is no total internal reflection
    else:  # leaving the glass into water: total internal reflection past asin(1.33 / 1.5)
        crit = math.degrees(math.asin(N_WATER / N_GLASS))
        np.testing.assert_array_equal(ok, np.degrees(th) < crit)


def _slab_box(y_mid, thickness, material, width=400.0):
    return m.Box(center=(0, y_mid, 0), size=(width, thickness, width), material=material)


def test_camera_ray_through_an_absorbing_slab_in_water():
    """G-buffer of a floor seen through a glass slab (y in [0.8, 1.2]) whose outside is water:
    the floor point is displaced by Snell with n_water / n_glass, and the albedo throughput is
    (1 - F)^2 exp(-sigma d / cos theta_t) (the same F at both faces)."""
    sigma = np.array([0.5, 2.0, 6.0])
    glass = m.Dielectric(ior=N_GLASS, ext_ior=N_WATER, absorption=tuple(sigma))
    floor = m.Quad(corner=(-20, 0, -20), edge_u=(40, 0, 0), edge_v=(0, 0, 40), material=m.Diffuse((0.5, 0.5, 0.5)))
    cam = m.Camera(eye=(0.1, 3.0, 0.2), look_at=(0.3, 0.0, -0.1), fov=50.0, width=9, height=7)
    light = m.QuadLight(corner=(0, 5, 0), edge_u=(1, 0, 0), edge_v=(0, 0, 1), power=(1, 1, 1))
    sc = m.Scene(camera=cam, shapes=(_slab_box(1.0, 0.4, glass, 40.0), floor), lights=(light,))
    gb = render_gbuffer(build_device_scene(sc, eps=1e-6))  # default eps, 1e-5 of the 40 m slab, would shift it
    c = camera_record(cam)
    f, r, u = (np.array([*v], np.float64) for v in (c.forward, c.right, c.up))
    cols, rows = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    x = 2 * (cols + 0.5) / cam.width - 1
    y = 1 - 2 * (rows + 0.5) / cam.height
    d = f + x[..., None] * r + y[..., None] * u
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    eye = np.asarray(cam.eye)
    cos1 = -d[..., 1]
    F, cos2 = fresnel_closed_form(cos1, N_WATER, N_GLASS)
    p1 = eye + ((1.2 - eye[1]) / d[..., 1])[..., None] * d          # top face
    horiz = d[..., [0, 2]] / np.linalg.norm(d[..., [0, 2]], axis=-1, keepdims=True)
    tan2 = np.sqrt(1 - cos2 ** 2) / cos2
    p2 = p1.copy()                                                   # bottom face, after Snell
    p2[..., [0, 2]] += 0.4 * tan2[..., None] * horiz
    p2[..., 1] = 0.8
    p3 = p2 + (0.8 / cos1)[..., None] * d                            # same direction below the slab
    assert gb.mask.all()
    np.testing.assert_allclose(gb.position, p3, atol=2e-5)
    exp_alb = 0.5 * ((1 - F) ** 2)[..., None] * np.exp(-sigma * (0.4 / cos2)[..., None])
    np.testing.assert_allclose(gb.albedo, exp_alb, rtol=2e-5)


def _slab_flux(theta, n_ext, n, sigma, d):
    """Per emitted path at incidence theta: flux an absorbing parallel slab of index n in a
    medium n_ext transmits and reflects, every internal reflection summed:
    T = (1 - R)^2 a / (1 - R^2 a^2), Rs = R + (1 - R)^2 R a^2 / (1 - R^2 a^2), a = exp(-sigma d / cos t)."""
    R, cos_t = fresnel_closed_form(np.cos(theta), n_ext, n)
    a = np.exp(-np.outer(d / cos_t, sigma))
    R = R[:, None]
    g = 1 - R ** 2 * a ** 2
    return (1 - R) ** 2 * a / g, R + (1 - R) ** 2 * R * a ** 2 / g


@pytest.mark.parametrize("n_ext", [1.0, N_WATER])
def test_absorbing_slab_transmits_fresnel_times_beer_lambert(n_ext):
    n, thick, sigma = N_GLASS, 0.2, np.array([0.5, 2.0, 8.0])
    big = 400.0
    slab = _slab_box(1.5, thick, m.Dielectric(ior=n, ext_ior=n_ext, absorption=tuple(sigma)))
    shapes = [slab,
              m.Quad(corner=(-big / 2, 4, -big / 2), edge_u=(big, 0, 0), edge_v=(0, 0, big), material=BLACK),
              m.Quad(corner=(-big / 2, 0, -big / 2), edge_u=(big, 0, 0), edge_v=(0, 0, big), material=BLACK)]
    light = m.QuadLight(corner=(-0.025, 3, -0.025), edge_u=(0.05, 0, 0), edge_v=(0, 0, 0.05), power=(1, 1, 1))
    cam = m.Camera(eye=(0, 1, 5), look_at=(0, 0, 0))
    # eps explicit: the default, 1e-5 of the 400 m planes, would shorten the path inside the slab
    ds = build_device_scene(m.Scene(camera=cam, shapes=tuple(shapes), lights=(light,)), eps=1e-5)
    N = 600_000
    ps = trace_photons(ds, N, seed=11, rr_depth=16)  # no roulette: internal reflections die out by R^2
    theta = np.arccos(np.clip(np.abs(ps.wi[:, 1]), 0, 1))  # a parallel slab keeps the angle
    flux = ps.flux.astype(np.float64)
    for side, sel in (("transmitted", ps.position[:, 1] < 1), ("reflected", ps.position[:, 1] > 2)):
        for lo, hi in zip(np.radians(np.arange(0, 75, 15.0)), np.radians(np.arange(15, 90, 15.0))):
            k = sel & (theta >= lo) & (theta < hi)
            t = np.linspace(lo, hi, 401)
            w = 2 * np.cos(t) * np.sin(t) * (t[1] - t[0])  # probability of the emitted angle (cosine)
            T, Rs = _slab_flux(t, n_ext, n, sigma, thick)
            exp = ((T if side == "transmitted" else Rs) * w[:, None]).sum(0)
            got = flux[k].sum(0) / N
            se = np.sqrt(np.maximum((flux[k] ** 2).sum(0) / N - got ** 2, 0) / N)
            assert np.all(np.abs(got - exp) < 4.5 * se + 1e-4), (side, math.degrees(lo), got, exp, se)


def test_new_fields_are_not_dumped_at_their_defaults_and_are_validated():
    base = {"camera": {"eye": [0, 1, 5], "look_at": [0, 0, 0]},
            "lights": [{"type": "quad", "corner": [0, 2, 0], "edge_u": [1, 0, 0], "edge_v": [0, 0, 1],
                        "power": [1, 1, 1]}]}

    def scene(mat):
        return parse_scene({**base, "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 1,
                                                 "material": {"type": "dielectric", **mat}}]}, "s.yaml")

    plain = scene({"ior": 1.5})
    assert "ext_ior" not in dump_scene(plain) and "absorption" not in dump_scene(plain)
    wine = scene({"ior": 1.33, "ext_ior": 1.5, "absorption": [1, 20, 30]})
    out = scene_to_dict(wine)["shapes"][0]["material"]
    assert out["ext_ior"] == 1.5 and out["absorption"] == [1.0, 20.0, 30.0]
    assert parse_scene({**base, "shapes": scene_to_dict(wine)["shapes"]}, "s.yaml") == wine
    with pytest.raises(SceneError, match=r"s\.yaml: shapes\[0\]\.material\.ext_ior: must be >= 1"):
        scene({"ior": 1.5, "ext_ior": 0.5})
    with pytest.raises(SceneError, match=r"s\.yaml: shapes\[0\]\.material\.absorption: must be >= 0"):
        scene({"ior": 1.5, "absorption": [0, -1, 0]})


def test_open_mesh_keeps_its_winding_closed_mesh_is_flipped_outward(tmp_path):
    v, f, _ = tessellate_sphere(1.0, 16, 32)
    lower = f[np.all(v[f][:, :, 1] < 1e-9, axis=1)]   # the lower hemisphere: an open bowl
    assert is_closed(v, f) and is_closed(v, f[:, [0, 2, 1]]) and not is_closed(v, lower)
    assert signed_volume(v, lower[:, [0, 2, 1]]) < 0  # the closed-mesh rule would flip the bowl
    for name, faces in (("ball_in.obj", f[:, [0, 2, 1]]), ("bowl_in.obj", lower[:, [0, 2, 1]])):
        with open(tmp_path / name, "w") as fh:
            fh.writelines(f"v {a} {b} {c}\n" for a, b, c in v)
            fh.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces)
    cam = m.Camera(eye=(0, 1, 5), look_at=(0, 0, 0))
    light = m.QuadLight(corner=(0, 5, 0), edge_u=(1, 0, 0), edge_v=(0, 0, 1), power=(1, 1, 1))
    down = np.tile([0.0, -1.0, 0.0], (5, 1))
    o = np.array([[0.1, 3, 0.2], [-0.3, 3, 0.1], [0.0, 3, -0.4], [0.5, 3, 0.5], [0.2, 3, 0.0]])
    for name in ("ball_in.obj", "bowl_in.obj"):
        sc = m.Scene(camera=cam, shapes=(m.Mesh(file=name),), lights=(light,), root=str(tmp_path))
        h = cast_rays(build_device_scene(sc), o, down)
        assert np.all(h.prim == 0)
        # closed ball wound inside-out: flipped, ng outward. Open bowl, hit on its inner bottom:
        # the file's inward winding is kept, ng towards the centre (flipped it would point out)
        radial = np.einsum("ij,ij->i", h.ng, h.position / np.linalg.norm(h.position, axis=1, keepdims=True))
        assert np.all(radial > 0.99 if name == "ball_in.obj" else radial < -0.99), (name, radial)


# ------------------------------------------------------------------ the evaluation scenes
EVAL_SCENES = ("glass_egg", "red_wine", "rings", "water_pool", "water_pool_deep", "complex_glass")
SCENES_DIR = Path(__file__).resolve().parents[2] / "data" / "scenes"


def test_eval_scene_meshes_regenerate_byte_for_byte(tmp_path):
    """The committed meshes and scene files are what tools/make_eval_scenes.py writes: byte for
    byte where numpy's float64 sin/cos are those of the machine that wrote them; elsewhere
    (another SIMD sin/cos can differ in the last bit) the YAML text and faces must still be
    identical and the float32 vertices within 2 ulp of the mesh's extent. Not 2 ulp of each
    coordinate: one that cancels to ~1e-17 (a knot vertex, seen on an AMD EPYC VM) differs by 1e9 of its
    own ulp between machines while its error is float64 rounding of terms of the mesh's size."""
    spec = importlib.util.spec_from_file_location("make_eval_scenes", SCENES_DIR.parents[1] / "tools" / "make_eval_scenes.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    tool.main(["--out", str(tmp_path)])
    made = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    assert len(made) == len(EVAL_SCENES) + len(list((tmp_path / "meshes").glob("*.ply")))
    for rel in made:
        new, old = (tmp_path / rel).read_bytes(), (SCENES_DIR / rel).read_bytes()
        if new != old:
            assert rel.suffix == ".ply", rel
            (v1, f1), (v0, f0) = load_mesh(tmp_path / rel), load_mesh(SCENES_DIR / rel)
            np.testing.assert_array_equal(f1, f0)
            atol = 2 * np.spacing(np.abs(v0).max())
            np.testing.assert_allclose(v1, v0, rtol=0, atol=atol, err_msg=str(rel))
    knot = load_mesh(SCENES_DIR / "meshes" / "knot.ply")
    assert len(knot[1]) >= 100_000 and is_closed(*knot)


@pytest.mark.parametrize("name", EVAL_SCENES)
def test_eval_scene_has_a_visible_object_and_a_caustic(name):
    """At 32 x 32 and 40k paths: the camera sees shading points, specular paths store photons on
    diffuse receivers, everything finite; the dielectric meshes the renderer treats as closed
    bodies are closed (interfaces are open by design: wine/glass, wine/air, the glass above it)."""
    sc = load_scene(SCENES_DIR / f"{name}.yaml")
    assert (sc.camera.width, sc.camera.height) == (512, 512)
    sc = dataclasses.replace(sc, camera=dataclasses.replace(sc.camera, width=32, height=32))
    ds = build_device_scene(sc)
    gb = render_gbuffer(ds)
    ps = trace_photons(ds, 40_000, seed=5)
    assert gb.mask.mean() > 0.9 and np.isfinite(gb.albedo).all() and np.isfinite(gb.position).all()
    assert len(ps) > 100, len(ps)
    for a in (ps.position, ps.flux, ps.wi, ps.normal):
        assert np.isfinite(a).all()
    assert np.all(ps.flux >= 0) and ps.flux.sum() > 0
    # pixels reached through a specular surface (throughput below the receivers' albedo): the object is in view
    assert (gb.albedo.sum(-1)[gb.mask > 0] < 0.6 * gb.albedo.sum(-1)[gb.mask > 0].max()).any()
    for s in sc.shapes:
        if isinstance(s, m.Mesh) and isinstance(s.material, m.Dielectric) and s.material.ext_ior == 1.0 \
                and name != "red_wine":
            assert is_closed(*load_mesh(SCENES_DIR / s.file)), s.file
