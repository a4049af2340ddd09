"""Ray-shape intersection against analytic answers, for every shape type."""

from __future__ import annotations

import math

import numpy as np
import pytest

import warp as wp
from dpm_core.render import SceneBuildOptions, build_device_scene, cast_rays
from dpm_core.render.geometry import euler_xyz_matrix, tessellate_sphere
from dpm_core.render.bump import gradient_noise, gradient_noise_grad
from dpm_core.scene import model as m

CAM = m.Camera(eye=(0, 0, 10), look_at=(0, 0, 0))
LIGHT = (m.QuadLight(corner=(0, 9, 0), edge_u=(0, 0, 1), edge_v=(1, 0, 0), power=(1, 1, 1)),)


def scene_of(*shapes, root=None) -> m.Scene:
    return m.Scene(camera=CAM, shapes=tuple(shapes), lights=LIGHT, root=root)


def unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_euler_convention():
    # rotation = (rx, ry, rz) applies x first, then y, then z (fixed axes)
    R = euler_xyz_matrix((0, 90, 0))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 0, -1], atol=1e-12)
    R = euler_xyz_matrix((90, 0, 90))
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, 1], atol=1e-12)   # y -x-> z -z-> z
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)   # x -x-> x -z-> y


def test_sphere_outside_and_inside(rng):
    c, r = np.array([0.3, -0.2, 0.1]), 0.7
    ds = build_device_scene(scene_of(m.Sphere(center=tuple(c), radius=r)))
    o = c + unit(rng.normal(size=(200, 3))) * rng.uniform(1.5, 6.0, (200, 1))
    target = c + rng.uniform(-0.5, 0.5, (200, 3)) * r
    d = unit(target - o)
    h = cast_rays(ds, o, d)
    oc = o - c
    b = np.einsum("ij,ij->i", oc, d)
    disc = b * b - (np.einsum("ij,ij->i", oc, oc) - r * r)
    hit = disc > 0
    assert hit.mean() > 0.9
    t_exp = -b - np.sqrt(np.where(hit, disc, 0))
    assert np.all(h.prim[hit] == 0) and np.all(h.prim[~hit] == -1)
    np.testing.assert_allclose(h.t[hit], t_exp[hit], atol=2e-5)
    np.testing.assert_allclose(h.ng[hit], unit(h.position[hit] - c), atol=1e-5)
    # from inside: the far root, normal still outward
    o_in = c + rng.uniform(-0.3, 0.3, (100, 3))
    d_in = unit(rng.normal(size=(100, 3)))
    h = cast_rays(ds, o_in, d_in)
    oc = o_in - c
    b = np.einsum("ij,ij->i", oc, d_in)
    t_exp = -b + np.sqrt(b * b - (np.einsum("ij,ij->i", oc, oc) - r * r))
    np.testing.assert_allclose(h.t, t_exp, atol=2e-5)
    assert np.all(np.einsum("ij,ij->i", h.ng, d_in) > 0)


def test_quad_inside_outside_and_two_sided():
    corner, eu, ev = np.array([0.0, 0.0, 0.0]), np.array([2.0, 0.0, 0.0]), np.array([0.5, 0.0, -1.0])  # skewed
    ds = build_device_scene(scene_of(m.Quad(corner=tuple(corner), edge_u=tuple(eu), edge_v=tuple(ev))))
    n = unit(np.cross(eu, ev))
    uv = np.array([[0.5, 0.5], [0.01, 0.99], [0.99, 0.01], [1.02, 0.5], [0.5, -0.02], [-0.01, 0.3]])
    pts = corner + uv[:, :1] * eu + uv[:, 1:] * ev
    inside = np.all((uv >= 0) & (uv <= 1), axis=1)
    for side in (1.0, -1.0):  # from above and from below
        o = pts + side * 3.0 * n + np.array([0.1, 0.0, 0.05])
        d = unit(pts - o)
        h = cast_rays(ds, o, d)
        assert np.array_equal(h.prim >= 0, inside)
        np.testing.assert_allclose(h.position[inside], pts[inside], atol=1e-5)
        np.testing.assert_allclose(h.ng[inside], np.tile(n, (inside.sum(), 1)), atol=1e-6)


def _slab(o, d, half):
    with np.errstate(divide="ignore"):
        inv = 1.0 / d
    t1, t2 = (-half - o) * inv, (half - o) * inv
    tn, tf = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
    hit = (tn <= tf) & (tf > 0)
    return hit, np.where(tn > 0, tn, tf)


def test_rotated_box(rng):
    center, size, rot = np.array([1.0, 0.5, -0.5]), np.array([1.0, 0.4, 2.0]), (30.0, 45.0, 60.0)
    ds = build_device_scene(scene_of(m.Box(center=tuple(center), size=tuple(size), rotation=rot)))
    R = euler_xyz_matrix(rot)
    o = center + unit(rng.normal(size=(300, 3))) * 4.0
    d = unit(center + rng.uniform(-1.2, 1.2, (300, 3)) - o)
    h = cast_rays(ds, o, d)
    hit, t = _slab((o - center) @ R, d @ R, size / 2)
    assert 0.2 < hit.mean() < 0.95
    assert np.array_equal(h.prim >= 0, hit)
    np.testing.assert_allclose(h.t[hit], t[hit], atol=2e-5)
    # the normal is the face axis of the hit point, in world
    pl = (h.position[hit] - center) @ R
    k = np.argmax(np.abs(pl) / (size / 2), axis=1)
    nl = np.zeros_like(pl)
    nl[np.arange(len(k)), k] = np.sign(pl[np.arange(len(k)), k])
    np.testing.assert_allclose(h.ng[hit], nl @ R.T, atol=1e-5)


def test_cylinder_side_caps_and_rim():
    r, hgt = 0.5, 2.0
    ds = build_device_scene(scene_of(m.Cylinder(center=(0, 0, 0), radius=r, height=hgt, rotation=(90, 0, 0))))
    # rotation (90, 0, 0): the local y axis (the cylinder axis) becomes world z
    # side: rays along world y toward the axis
    o = np.array([[0.0, 3.0, 0.2], [0.1, -3.0, -0.9], [0.0, 3.0, 1.01]])
    d = np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    h = cast_rays(ds, o, d)
    np.testing.assert_allclose(h.t[:2], [3.0 - r, 3.0 - math.sqrt(r * r - 0.01)], atol=1e-5)
    np.testing.assert_allclose(h.ng[0], [0, 1, 0], atol=1e-5)
    assert h.prim[2] == -1  # passes beyond the cap
    # caps: rays along the axis
    o = np.array([[0.2, 0.1, 5.0], [0.0, -0.3, -5.0], [0.0, 0.51, 5.0]])
    d = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    h = cast_rays(ds, o, d)
    np.testing.assert_allclose(h.t[:2], [4.0, 4.0], atol=1e-5)
    np.testing.assert_allclose(h.ng[:2], [[0, 0, 1], [0, 0, -1]], atol=1e-5)
    assert h.prim[2] == -1  # just outside the rim


@pytest.mark.parametrize("analytic", [True, False])
def test_torus_analytic_and_within_tessellation_tolerance(rng, analytic):
    R_, r = 1.0, 0.3
    center, rot = np.array([0.0, 0.5, 0.0]), (40.0, 10.0, 0.0)
    ds = build_device_scene(scene_of(m.Torus(center=tuple(center), major_radius=R_, minor_radius=r, rotation=rot)),
                            options=SceneBuildOptions(analytic=analytic, torus_segments=48))
    assert (ds.n_analytic, ds.n_triangles == 0) == ((1, True) if analytic else (0, False))
    Rm = euler_xyz_matrix(rot)
    u = rng.uniform(0, 2 * math.pi, 400)
    w = rng.uniform(-math.radians(80), math.radians(80), 400)  # outer part of the tube
    nl = np.stack([np.cos(w) * np.cos(u), np.sin(w), np.cos(w) * np.sin(u)], -1)
    pl = np.stack([(R_ + r * np.cos(w)) * np.cos(u), r * np.sin(w), (R_ + r * np.cos(w)) * np.sin(u)], -1)
    p, n = center + pl @ Rm.T, nl @ Rm.T
    h = cast_rays(ds, p + 2.0 * n, -n)
    assert np.all(h.prim == 0)
    if analytic:
        # the exact surface (float32 t) and the exact normal, geometric and shading
        assert np.max(np.abs(h.t - 2.0)) <= 2e-6
        np.testing.assert_allclose(h.position, p, atol=2e-6)
        np.testing.assert_allclose(h.ng, n, atol=2e-6)
        np.testing.assert_allclose(h.ns, n, atol=2e-6)
    else:
        # sagitta bounds of the 48 x 208 tessellation, around the tube and around the ring
        n_major = math.ceil(48 * (R_ + r) / r)
        tol = r * (1 - math.cos(math.pi / 48)) + (R_ + r) * (1 - math.cos(math.pi / n_major)) + 1e-5
        assert np.max(np.abs(h.t - 2.0)) <= tol
        assert np.min(np.einsum("ij,ij->i", h.ns, n)) > math.cos(math.pi / 48)  # smooth normals
    # through the hole along the axis: a miss
    axis = Rm @ [0.0, 1.0, 0.0]
    assert cast_rays(ds, [center + 3 * axis], [-axis]).prim[0] == -1


def _write_obj(path, v, f):
    lines = [f"v {a:.9g} {b:.9g} {c:.9g}" for a, b, c in v] + [f"f {i + 1} {j + 1} {k + 1}" for i, j, k in f]
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("inside_out", [False, True])
def test_obj_mesh_transform_and_smooth_normals(tmp_path, rng, inside_out):
    v, f, _ = tessellate_sphere(1.0, 24, 48)
    if inside_out:
        f = f[:, [0, 2, 1]]  # wound inside-out: the loader must still give outward normals
    _write_obj(tmp_path / "ball.obj", v, f)
    scale, translate, rot = 0.5, np.array([0.2, 1.0, -0.3]), (10.0, 20.0, 30.0)
    sc = scene_of(m.Mesh(file="ball.obj", translate=tuple(translate), rotation=rot, scale=scale), root=str(tmp_path))
    ds = build_device_scene(sc)
    assert ds.n_triangles == len(f)
    dirs = unit(rng.normal(size=(300, 3)))
    o = translate + 3.0 * dirs
    h = cast_rays(ds, o, -dirs)
    assert np.all(h.prim == 0)
    # within the chord error of a 24 x 48 UV sphere (scaled)
    tol = scale * (1 - math.cos(math.pi / 24)) + 1e-5
    assert np.max(np.abs(h.t - (3.0 - scale))) <= tol
    assert np.all(np.einsum("ij,ij->i", h.ng, dirs) > 0.95)  # outward
    err_s = np.arccos(np.clip(np.einsum("ij,ij->i", h.ns, unit(h.position - translate)), -1, 1))
    err_g = np.arccos(np.clip(np.einsum("ij,ij->i", h.ng, unit(h.position - translate)), -1, 1))
    assert err_s.mean() < 0.3 * err_g.mean()  # interpolated vertex normals beat the facets


def test_bump_map_is_a_deterministic_tilt(rng):
    bump = m.Bump(amplitude=0.3, frequency=5.0, seed=7)
    ds = build_device_scene(scene_of(m.Sphere(center=(0, 0, 0), radius=1.0, bump=bump)))
    plain = build_device_scene(scene_of(m.Sphere(center=(0, 0, 0), radius=1.0)))
    dirs = unit(rng.normal(size=(200, 3)))
    h1, h2, h0 = cast_rays(ds, 3 * dirs, -dirs), cast_rays(ds, 3 * dirs, -dirs), cast_rays(plain, 3 * dirs, -dirs)
    assert np.array_equal(h1.ns, h2.ns)                      # same point, same normal
    np.testing.assert_allclose(h1.ng, h0.ng, atol=1e-6)      # geometry untouched
    np.testing.assert_allclose(h0.ns, h0.ng, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(h1.ns, axis=1), 1.0, atol=1e-5)
    cos = np.einsum("ij,ij->i", h1.ns, h1.ng)
    assert np.all(cos > 0) and np.mean(cos < 0.999) > 0.5     # tilted, never flipped
    # hitting the same point from another direction gives the same normal
    p = h1.position[:20]
    o2 = p + 2.0 * unit(h1.ng[:20] + 0.3 * unit(rng.normal(size=(20, 3))))
    h3 = cast_rays(ds, o2, p - o2)
    np.testing.assert_allclose(h3.position, p, atol=1e-4)
    np.testing.assert_allclose(h3.ns, h1.ns[:20], atol=2e-3)


def test_tessellated_scene_agrees_with_analytic(rng):
    shapes = (m.Sphere(center=(0, 0, 0), radius=0.5), m.Box(center=(1.5, 0, 0), size=(0.6, 0.8, 0.5), rotation=(0, 30, 0)),
              m.Cylinder(center=(-1.5, 0, 0), radius=0.3, height=0.9), m.Quad(corner=(-3, -1, -3), edge_u=(6, 0, 0), edge_v=(0, 0, 6)))
    a = build_device_scene(scene_of(*shapes))
    t = build_device_scene(scene_of(*shapes), options=SceneBuildOptions(analytic=False))
    assert a.n_triangles == 0 and t.n_analytic == 0 and t.n_triangles > 1000
    o = rng.uniform(-2.5, 2.5, (500, 3)) + [0, 0, 5]
    d = unit(rng.uniform(-2, 2, (500, 3)) * [1, 0.5, 0] + [0, -0.3, -5] - o + o * [0, 0, 0])
    ha, ht = cast_rays(a, o, d), cast_rays(t, o, d)
    same = ha.prim == ht.prim
    assert same.mean() > 0.97
    both = same & (ha.prim >= 0)
    assert np.median(np.abs(ha.t[both] - ht.t[both])) < 2e-3


@wp.kernel
def _noise_probe(seed: wp.uint32, x: wp.array(dtype=wp.vec3), value: wp.array(dtype=float),
                 grad: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    value[i] = gradient_noise(seed, x[i])
    grad[i] = gradient_noise_grad(seed, x[i])


def _noise(seed, pts):
    x = wp.array(np.asarray(pts, np.float32), dtype=wp.vec3)
    v, g = wp.empty(len(pts), dtype=float), wp.empty(len(pts), dtype=wp.vec3)
    wp.launch(_noise_probe, dim=len(pts), inputs=[wp.uint32(seed), x], outputs=[v, g])
    return v.numpy().astype(np.float64), g.numpy().astype(np.float64)


def test_bump_noise_gradient_is_the_derivative_of_the_noise(rng):
    """The analytic gradient used by bump maps equals central differences of the noise."""
    pts = rng.uniform(-20, 20, (300, 3))
    _, g = _noise(11, pts)
    h = 1e-2
    fd = np.zeros_like(g)
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        fd[:, a] = (_noise(11, pts + e)[0] - _noise(11, pts - e)[0]) / (2 * h)
    np.testing.assert_allclose(g, fd, atol=2e-3 + 2e-3 * np.abs(fd).max())
    # Gradient noise is zero at lattice points, bounded, and not constant.
    v_lattice, _ = _noise(11, np.round(pts))
    np.testing.assert_allclose(v_lattice, 0.0, atol=1e-6)
    v, _ = _noise(11, pts)
    assert np.abs(v).max() < 1.5 and v.std() > 0.05
    assert not np.allclose(_noise(12, pts)[0], v)      # the seed matters

