"""Camera G-buffer against analytic pixel positions."""

from __future__ import annotations

import math

import numpy as np

from dpm_core.render import SceneBuildOptions, build_device_scene, gbuffer_preview, render_gbuffer
from dpm_core.scene import ProceduralConfig, random_scene
from dpm_core.scene import model as m

LIGHT = (m.QuadLight(corner=(0, 9, 0), edge_u=(0, 0, 1), edge_v=(1, 0, 0), power=(1, 1, 1)),)


def pixel_dirs(eye, look_at, up, fov, W, H):
    """Camera rays written out from the Camera definition (vertical fov, row 0 on top)."""
    f = np.subtract(look_at, eye, dtype=np.float64)
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    th = math.tan(math.radians(fov) / 2)
    j, i = np.meshgrid(np.arange(W), np.arange(H))
    x = (2 * (j + 0.5) / W - 1) * th * W / H
    y = (1 - 2 * (i + 0.5) / H) * th
    d = f + x[..., None] * r + y[..., None] * u
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def test_camera_sees_floor_at_expected_points():
    cam = m.Camera(eye=(0.3, 1.0, 0.5), look_at=(0.0, 0.5, -3.0), up=(0, 1, 0), fov=50.0, width=20, height=14)
    floor = m.Quad(corner=(-10, 0, 10), edge_u=(20, 0, 0), edge_v=(0, 0, -20), material=m.Diffuse((0.2, 0.4, 0.6)))
    gb = render_gbuffer(build_device_scene(m.Scene(camera=cam, shapes=(floor,), lights=LIGHT)))
    d = pixel_dirs(cam.eye, cam.look_at, cam.up, cam.fov, cam.width, cam.height)
    down = d[..., 1] < 0
    t = -cam.eye[1] / np.where(down, d[..., 1], -1)
    p = np.asarray(cam.eye) + t[..., None] * d
    exp_mask = down & (np.abs(p[..., 0]) < 10) & (np.abs(p[..., 2]) < 10)
    assert gb.position.shape == (14, 20, 3) and gb.mask.shape == (14, 20)
    assert exp_mask[-1].all() and not exp_mask[0].all()   # the horizon is in the picture
    np.testing.assert_array_equal(gb.mask, exp_mask.astype(np.float32))
    np.testing.assert_allclose(gb.position[exp_mask], p[exp_mask], atol=2e-4 * np.abs(t[exp_mask, None]).max())
    np.testing.assert_allclose(gb.normal[exp_mask], np.tile([0, 1, 0], (exp_mask.sum(), 1)), atol=1e-6)
    np.testing.assert_allclose(gb.albedo[exp_mask], np.tile([0.2, 0.4, 0.6], (exp_mask.sum(), 1)), atol=1e-6)
    assert np.all(gb.albedo[~exp_mask] == 0)


def test_camera_in_mirror_sees_floor_behind_it_times_reflectance():
    cam = m.Camera(eye=(0.0, 1.0, 3.0), look_at=(0.0, 0.6, 0.0), fov=60.0, width=24, height=18)
    rho, alb = np.array([0.5, 0.7, 0.9]), np.array([0.8, 0.6, 0.4])
    mirror = m.Quad(corner=(-50, 0.02, 0), edge_u=(100, 0, 0), edge_v=(0, 50, 0), material=m.Mirror(tuple(rho)))
    floor = m.Quad(corner=(-50, 0, -50), edge_u=(0, 0, 100), edge_v=(100, 0, 0), material=m.Diffuse(tuple(alb)))
    gb = render_gbuffer(build_device_scene(m.Scene(camera=cam, shapes=(mirror, floor), lights=LIGHT)))
    d = pixel_dirs(cam.eye, cam.look_at, cam.up, cam.fov, cam.width, cam.height)
    eye = np.asarray(cam.eye)
    # rays that reach z = 0 above the mirror's lower edge reflect (z flips) before the floor
    t_m = eye[2] / -d[..., 2]
    y_m = eye[1] + t_m * d[..., 1]
    via_mirror = y_m > 0.02
    d_after = np.where(via_mirror[..., None], d * [1, 1, -1], d)
    o_after = np.where(via_mirror[..., None], eye + t_m[..., None] * d, eye)
    down = d_after[..., 1] < 0
    t_f = -o_after[..., 1] / np.where(down, d_after[..., 1], -1)
    p = o_after + t_f[..., None] * d_after
    assert via_mirror.any() and (via_mirror & down).any() and (~via_mirror & down).any()
    safe = np.abs(y_m - 0.02) > 0.05  # keep away from the mirror's lower edge
    exp_mask = down
    np.testing.assert_array_equal(gb.mask[safe], exp_mask[safe].astype(np.float32))
    k = safe & exp_mask
    np.testing.assert_allclose(gb.position[k], p[k], atol=2e-3)
    exp_alb = np.where(via_mirror[..., None], alb * rho, alb)
    np.testing.assert_allclose(gb.albedo[k], exp_alb[k], atol=1e-6)
    assert np.all(gb.position[k & via_mirror][:, 2] > 0)  # behind the mirror's surface: in the room


def test_glass_pane_folds_fresnel_and_transmittance_into_albedo():
    n, T = 1.5, np.array([0.9, 0.8, 0.7])
    cam = m.Camera(eye=(0, 0, 5), look_at=(0, 0, 0), fov=10.0, width=3, height=3)
    pane = m.Quad(corner=(-5, -5, 1), edge_u=(10, 0, 0), edge_v=(0, 10, 0), material=m.Dielectric(n, tuple(T)))
    wall = m.Quad(corner=(-5, -5, 0), edge_u=(10, 0, 0), edge_v=(0, 10, 0), material=m.Diffuse((0.5, 0.5, 0.5)))
    ball = m.Sphere(center=(0, 0, -3), radius=1.0, material=m.Dielectric(n, tuple(T)))
    gb = render_gbuffer(build_device_scene(m.Scene(camera=cam, shapes=(pane, wall, ball), lights=LIGHT)))
    R = ((n - 1) / (n + 1)) ** 2
    # centre pixel: normal incidence through a thin pane (slab reflectance 2R / (1 + R))
    np.testing.assert_allclose(gb.albedo[1, 1], 0.5 * T * (1 - 2 * R / (1 + R)), rtol=1e-4)
    np.testing.assert_allclose(gb.position[1, 1], [0, 0, 0], atol=1e-4)


def test_preview_and_mechanisms_agree_on_a_procedural_room():
    sc = random_scene(3, 1, ProceduralConfig(width=40, height=30))
    a = render_gbuffer(build_device_scene(sc))
    t = render_gbuffer(build_device_scene(sc, options=SceneBuildOptions(analytic=False)))
    assert a.mask.mean() > 0.5
    assert np.mean(a.mask == t.mask) > 0.97
    both = (a.mask > 0) & (t.mask > 0)
    close = np.linalg.norm(a.position - t.position, axis=-1) < 1e-2
    assert close[both].mean() > 0.9
    img = gbuffer_preview(a)
    assert img.shape == (30, 80, 3) and img.dtype == np.uint8
    assert np.all(img[:, :40][a.mask == 0] == 0) and np.all(img[:, 40:][a.mask == 0] == 0)
    np.testing.assert_allclose(np.linalg.norm(a.normal[a.mask > 0], axis=-1), 1.0, atol=1e-5)
