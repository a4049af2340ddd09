"""The analytic torus (PRIM_TORUS) against closed forms and the implicit equation.

Torus in its local frame (axis y): ``F(p) = (|p|^2 + R^2 - r^2)^2 - 4 R^2 (p_x^2 + p_z^2) = 0``;
its exact signed distance is ``sqrt((rho - R)^2 + y^2) - r``. Reference checks run in float64
numpy on the float32 rays that the kernel receives."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dpm_core.render import SceneBuildOptions, build_device_scene, cast_rays, trace_photons
from dpm_core.render.geometry import euler_xyz_matrix
from dpm_core.scene import model as m
from dpm_core.scene import random_scene

CAM = m.Camera(eye=(0, 0, 10), look_at=(0, 0, 0))
LIGHT = (m.QuadLight(corner=(0, 9, 0), edge_u=(0, 0, 1), edge_v=(1, 0, 0), power=(1, 1, 1)),)
R_, r_ = 1.0, 0.3


def torus_scene(center=(0.0, 0.0, 0.0), R=R_, r=r_, rot=(0.0, 0.0, 0.0), material=m.Diffuse(), **kw):
    t = m.Torus(center=tuple(center), major_radius=R, minor_radius=r, rotation=tuple(rot), material=material)
    return build_device_scene(m.Scene(camera=CAM, shapes=(t,), lights=LIGHT), **kw)


def unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def f32(x):
    return np.asarray(x, np.float32).astype(np.float64)


def implicit(p, R, r):
    q = np.sum(p * p, -1) + R * R - r * r
    return q * q - 4 * R * R * (p[..., 0] ** 2 + p[..., 2] ** 2)


def sdist(p, R, r):
    return np.hypot(np.hypot(p[..., 0], p[..., 2]) - R, p[..., 1]) - r


def to_local(x, center, rot):
    return (np.asarray(x, np.float64) - center) @ euler_xyz_matrix(rot)


def check_hits(h, o, d, center, rot, R, r, n_samples=4000):
    """Closed-form checks of every ray (o, d float32, world): a hit lies on the surface
    (implicit equation to a tight relative tolerance), its normal is the analytic one,
    and dense sampling of the signed distance along the ray's chord through the bounding
    sphere finds no crossing before the hit (for a miss: none at all). ``margin`` is the
    float32 resolution of the ray (t and the direction: ~1e-7 t); a sample counts as a
    crossing when it lies deeper than that on the other side. Returns the hit mask."""
    o, d = f32(o), unit(f32(d))
    R, r = float(f32(R)), float(f32(r))  # the radii the kernel sees
    ol, dl = to_local(o, center, rot), d @ euler_xyz_matrix(rot)
    hit = h.prim >= 0
    rb = (R + r) * 1.001
    b = np.einsum("ij,ij->i", ol, dl)
    c = np.einsum("ij,ij->i", ol, ol) - rb * rb
    disc = b * b - c
    assert np.all(disc[hit] > 0)
    sq = np.sqrt(np.maximum(disc, 0))
    ta, tb = np.maximum(-b - sq, 0.0), np.maximum(-b + sq, 0.0)
    margin = 1e-6 * (R + r) + 2e-7 * np.maximum(tb, 1.0)
    t = np.where(hit, h.t, tb).astype(np.float64)
    p = ol + t[:, None] * dl
    # on the surface: |F| relative to its two terms, and the distance
    q = np.sum(p * p, -1) + R * R - r * r
    rel = np.abs(implicit(p, R, r)) / (q * q + 4 * R * R * (p[:, 0] ** 2 + p[:, 2] ** 2))
    assert np.all(rel[hit] < 4 * margin[hit] / (R + r)), rel[hit].max()
    assert np.all(np.abs(sdist(p[hit], R, r)) < margin[hit])
    # normal: normalize(p - R * rho_hat), local, outward (float32 p: ~1e-7 (R + r) / r)
    pp = to_local(h.position[hit], center, rot)
    rho_hat = unit(pp * [1, 0, 1])
    n_exp = unit(pp - R * rho_hat) @ euler_xyz_matrix(rot).T
    np.testing.assert_allclose(h.ng[hit], n_exp, atol=1e-5 + 2e-7 * (R + r) / r)
    np.testing.assert_allclose(h.ns[hit], h.ng[hit], atol=1e-6)
    # the side the ray starts on (outside unless it starts in the bounding sphere), then
    # dense samples of the chord up to the hit
    sd0 = sdist(ol, R, r)
    inside = c < 0
    assert np.all(np.abs(sd0[inside]) > margin[inside]), "a ray starts on the surface"
    side = np.where(inside, np.sign(sd0), 1.0)
    s = np.linspace(0.0, 1.0, n_samples)[None, :]
    ts = ta[:, None] + s * (np.minimum(t, tb) - ta)[:, None]
    sd = sdist(ol[:, None, :] + ts[..., None] * dl[:, None, :], R, r)
    before = ts < (t - margin)[:, None]
    crossed = np.any(before & (side[:, None] * sd < -margin[:, None]), axis=1)
    assert not np.any(crossed), np.nonzero(crossed)
    return hit


def test_axial_rays_through_the_hole_miss_and_through_the_tube_hit(rng):
    center, rot = np.array([0.2, 1.0, -0.3]), (30.0, 50.0, 10.0)
    ds = torus_scene(center, rot=rot)
    Rm = euler_xyz_matrix(rot)
    axis = Rm[:, 1]
    phi = rng.uniform(0, 2 * math.pi, 50)
    radial = np.stack([np.cos(phi), np.zeros(50), np.sin(phi)], -1) @ Rm.T
    rho = rng.uniform(0, (R_ - r_) * 0.99, 50)
    h = cast_rays(ds, center + rho[:, None] * radial + 4 * axis, np.tile(-axis, (50, 1)))
    assert np.all(h.prim == -1)
    h = cast_rays(ds, center + rho[:, None] * radial - 4 * axis, np.tile(axis, (50, 1)))
    assert np.all(h.prim == -1)
    # parallel to the axis through the tube's core circle: enters at y = r
    h = cast_rays(ds, center + R_ * radial + 4 * axis, np.tile(-axis, (50, 1)))
    np.testing.assert_allclose(h.t, 4 - r_, atol=2e-6)
    np.testing.assert_allclose(h.ng, np.tile(axis, (50, 1)), atol=1e-5)


def test_equatorial_rays_hit_at_R_minus_r_and_R_plus_r(rng):
    center, rot = np.array([-0.4, 0.7, 0.25]), (70.0, 20.0, -35.0)
    ds = torus_scene(center, rot=rot)
    Rm = euler_xyz_matrix(rot)
    phi = rng.uniform(0, 2 * math.pi, 64)
    u = np.stack([np.cos(phi), np.zeros(64), np.sin(phi)], -1) @ Rm.T  # in the equatorial plane
    # from the centre outward: the inner equator at R - r, normal pointing back at the centre
    h = cast_rays(ds, np.tile(center, (64, 1)), u)
    np.testing.assert_allclose(h.t, R_ - r_, atol=1e-6)
    np.testing.assert_allclose(h.ng, -u, atol=1e-5)
    # from outside toward the centre: the outer equator at D - (R + r)
    D = 5.0
    h = cast_rays(ds, center + D * u, -u)
    np.testing.assert_allclose(h.t, D - R_ - r_, atol=2e-6)
    np.testing.assert_allclose(h.ng, u, atol=1e-5)
    # from the core circle (inside the tube), both ways: r
    for sgn in (1.0, -1.0):
        h = cast_rays(ds, center + R_ * u, sgn * u)
        np.testing.assert_allclose(h.t, r_, atol=1e-6)
        np.testing.assert_allclose(h.ng, sgn * u, atol=1e-5)


@pytest.mark.parametrize("rot", [(0.0, 0.0, 0.0), (35.0, 120.0, -20.0)])
def test_random_rays_hit_the_nearest_root(rng, rot):
    center = np.array([0.3, -0.2, 0.5])
    ds = torus_scene(center, rot=rot)
    n = 1500
    o = center + unit(rng.normal(size=(n, 3))) * rng.uniform(1.5, 6.0, (n, 1))
    d = unit(center + rng.uniform(-1.4, 1.4, (n, 3)) - o)
    h = cast_rays(ds, o, d)
    hit = check_hits(h, o, d, center, rot, R_, r_)
    assert 0.3 < hit.mean() < 0.9
    # rays that start inside the bounding sphere, in the hole and inside the tube
    o = center + rng.uniform(-1.2, 1.2, (n, 3)) * [1, 0.3, 1] @ euler_xyz_matrix(rot).T
    d = unit(rng.normal(size=(n, 3)))
    h = cast_rays(ds, o, d)
    check_hits(h, o, d, center, rot, R_, r_)


def test_small_torus_far_rays(rng):
    # a torus ~1e-3 of the scene, rays from ~800 and ~8e4 torus sizes away
    R, r, center = 0.01, 0.003, np.array([0.3, 0.2, -0.1])
    ds = torus_scene(center, R=R, r=r)
    for dist in (10.0, 1000.0):
        o = center + unit(rng.normal(size=(500, 3))) * dist
        d = unit(center + rng.uniform(-1.0, 1.0, (500, 3)) * (R + r) * [1, 0.4, 1] - o)
        h = cast_rays(ds, o, d)
        hit = check_hits(h, o, d, center, (0, 0, 0), R, r)
        assert 0.3 < hit.mean() < 0.95


def test_thin_tube(rng):
    # r = 1e-3 R: rays aimed at the tube from all sides
    R, r = 1.0, 1e-3
    ds = torus_scene(R=R, r=r)
    n = 1000
    o = unit(rng.normal(size=(n, 3))) * 3.0
    phi = rng.uniform(0, 2 * math.pi, n)
    d = unit(np.stack([np.cos(phi), np.zeros(n), np.sin(phi)], -1) + rng.uniform(-1.5, 1.5, (n, 3)) * r - o)
    h = cast_rays(ds, o, d)
    hit = check_hits(h, o, d, np.zeros(3), (0, 0, 0), R, r, n_samples=20000)
    assert 0.4 < hit.mean() < 0.95


def test_grazing_rays_match_closed_forms():
    """Near-tangent rays, against closed forms evaluated for the float32 inputs the kernel
    sees (near tangency t depends on r like sqrt(r - y): 1e-8 in r moves t by ~3e-6)."""
    ds = torus_scene()
    R_, r_ = float(f32(1.0)), float(f32(0.3))
    x0 = 0.2
    for delta in (1e-2, 1e-3, 1e-4, 1e-5):
        # just below the top circle (y = r): the line x = x0, y meets rho = R + sqrt(r^2 - y^2)
        y = f32(r_ - delta * r_)
        h = cast_rays(ds, [[x0, y, -5.0]], [[0, 0, 1.0]])
        w = math.sqrt(r_ * r_ - float(y) ** 2)
        t_exp = 5.0 - math.sqrt((R_ + w) ** 2 - f32(x0) ** 2)
        assert h.prim[0] == 0 and abs(h.t[0] - t_exp) < 2e-6, (delta, h.t[0], t_exp)
        # just above: a miss
        assert cast_rays(ds, [[x0, r_ + delta * r_, -5.0]], [[0, 0, 1.0]]).prim[0] == -1
        # just inside / outside the outer equator, in the equatorial plane
        xe = f32(R_ + r_ - delta * r_)
        h = cast_rays(ds, [[xe, 0.0, -5.0]], [[0, 0, 1.0]])
        t_exp = 5.0 - math.sqrt((R_ + r_) ** 2 - xe ** 2)
        assert h.prim[0] == 0 and abs(h.t[0] - t_exp) < 2e-6, (delta, h.t[0], t_exp)
        assert cast_rays(ds, [[R_ + r_ + delta * r_, 0.0, -5.0]], [[0, 0, 1.0]]).prim[0] == -1
        # from the centre, just inside the hole's rim: crosses the inner equator at a small angle
        xi = f32(R_ - r_ - delta * r_)
        h = cast_rays(ds, [[xi, 0.0, 0.0]], [[0, 0, 1.0]])
        t_exp = math.sqrt((R_ - r_) ** 2 - xi ** 2)
        assert h.prim[0] == 0 and abs(h.t[0] - t_exp) < 2e-6, (delta, h.t[0], t_exp)


def _surface(rng, n, center, rot, R, r):
    u, w = rng.uniform(0, 2 * math.pi, n), rng.uniform(0, 2 * math.pi, n)  # whole tube, saddle included
    nl = np.stack([np.cos(w) * np.cos(u), np.sin(w), np.cos(w) * np.sin(u)], -1)
    pl = np.stack([(R + r * np.cos(w)) * np.cos(u), r * np.sin(w), (R + r * np.cos(w)) * np.sin(u)], -1)
    Rm = euler_xyz_matrix(rot)
    return center + pl @ Rm.T, nl @ Rm.T


def _hemisphere(rng, n_dir, min_cos=0.0):
    v = unit(rng.normal(size=n_dir.shape))
    v = np.where(np.einsum("ij,ij->i", v, n_dir)[:, None] < 0, -v, v)
    c = np.einsum("ij,ij->i", v, n_dir)
    low = c < min_cos
    v[low] = unit(v[low] + (min_cos - c[low, None] + 0.05) * n_dir[low])
    return v


def test_rays_spawned_on_the_surface_inside_and_outside(rng):
    """Secondary rays start eps off the surface (spawn_origin): refracted into the tube they
    must leave it (ng . d > 0) further than eps away, with the tube interior all the way;
    leaving outward they never report their own surface (entering hits only, t >> eps)."""
    center, rot = np.array([0.1, 0.4, -0.2]), (25.0, 65.0, 5.0)
    ds = torus_scene(center, rot=rot, material=m.Dielectric(1.5))
    eps = ds.eps
    n = 2000
    p, ng = _surface(rng, n, center, rot, R_, r_)
    # refraction into the tube: Snell with eta = 1/1.5 of a random incident direction
    wi = _hemisphere(rng, ng)                          # towards where the ray came from
    cos_i = np.einsum("ij,ij->i", wi, ng)
    eta = 1 / 1.5
    cos_t = np.sqrt(1 - eta * eta * (1 - cos_i ** 2))
    d_in = unit(-eta * wi + (eta * cos_i - cos_t)[:, None] * ng)
    o_in = p - eps * ng
    h = cast_rays(ds, o_in, d_in)
    assert np.all(h.prim == 0)
    assert np.all(np.einsum("ij,ij->i", h.ng, d_in) > 0)            # an exit
    assert np.all(h.t > 10 * eps)
    check_hits(h, o_in, d_in, center, rot, R_, r_)
    # any direction into the tube, grazing ones included (e.g. after total internal reflection)
    d_graze = _hemisphere(rng, -ng)
    h = cast_rays(ds, o_in, d_graze)
    assert np.all(h.prim == 0) and np.all(np.einsum("ij,ij->i", h.ng, d_graze) > 0)
    check_hits(h, o_in, d_graze, center, rot, R_, r_)
    # leaving outward (reflection), including the saddle where the ray may hit the torus again
    d_out = _hemisphere(rng, ng)
    o_out = p + eps * ng
    h = cast_rays(ds, o_out, d_out)
    hit = check_hits(h, o_out, d_out, center, rot, R_, r_)
    assert 0.05 < hit.mean() < 0.6
    assert np.all(np.einsum("ij,ij->i", h.ng[hit], d_out[hit]) < 0)  # an entry
    assert np.all(h.t[hit] > 10 * eps)
    # not offset at all (the surface point itself): still not its own origin
    d_far = _hemisphere(rng, ng, min_cos=0.1)
    h = cast_rays(ds, p, d_far)
    hit = h.prim >= 0
    assert np.all(h.t[hit] > 10 * eps) and np.all(np.einsum("ij,ij->i", h.ng[hit], d_far[hit]) < 0)


def test_procedural_scenes_need_no_bvh():
    n_tori = 0
    for seed, index in [(0, 0), (0, 1), (0, 4), (0, 5), (1, 0), (2, 3)]:
        sc = random_scene(seed, index)
        n_tori += sum(isinstance(s, m.Torus) for s in sc.shapes)
        ds = build_device_scene(sc)
        assert ds.n_triangles == 0 and ds.data.has_mesh == 0
        assert ds.n_analytic == len(sc.shapes)
    assert n_tori >= 6
    # the tessellated baseline still puts the tori into the BVH
    t = build_device_scene(random_scene(0, 0), options=SceneBuildOptions(analytic=False, torus_segments=16))
    assert t.n_analytic == 0 and t.n_triangles > 0


def test_glass_and_mirror_tori_photons_agree_with_tessellation():
    """Caustics of a glass and a mirror torus on a floor: stored photons per path and the
    binned floor flux agree between the analytic torus and its 96-segment tessellation,
    within the Monte Carlo noise of independent seeds."""
    floor = m.Quad(corner=(-3, 0, 3), edge_u=(6, 0, 0), edge_v=(0, 0, -6), material=m.Diffuse((0.8, 0.8, 0.8)))
    tori = (m.Torus(center=(-0.7, 1.0, 0.0), major_radius=0.5, minor_radius=0.18, rotation=(50, 20, 0),
                    material=m.Dielectric(1.5)),
            m.Torus(center=(0.8, 0.9, 0.2), major_radius=0.45, minor_radius=0.15, rotation=(20, 0, 30),
                    material=m.Mirror((0.9, 0.9, 0.9))))
    light = m.QuadLight(corner=(-0.5, 3.0, -0.5), edge_u=(1, 0, 0), edge_v=(0, 0, 1), power=(1, 1, 1))
    sc = m.Scene(camera=CAM, shapes=(floor,) + tori, lights=(light,))
    a = build_device_scene(sc)
    t = build_device_scene(sc, options=SceneBuildOptions(analytic=False, torus_segments=96))
    assert a.n_triangles == 0 and t.n_triangles > 10000
    N = 400_000
    pa, pt = trace_photons(a, N, seed=1), trace_photons(t, N, seed=2)
    stats = []
    for ps in (pa, pt):
        on_floor = ps.position[:, 1] < 1e-3
        ij = np.clip(((ps.position[on_floor][:, [0, 2]] + 2.0) / 4.0 * 8).astype(int), 0, 7)
        k = ij[:, 0] * 8 + ij[:, 1]
        f = ps.flux[on_floor, 0].astype(np.float64)
        stats.append((len(ps) / N, np.bincount(k, f, 64) / N, np.bincount(k, f * f, 64) / N ** 2))
    (na, fa, va), (nt, ft, vt) = stats
    assert na > 0.05
    assert abs(na - nt) < 5 * math.sqrt((na + nt) / N) + 0.01 * na   # photons per path (Poisson bound)
    sig = np.sqrt(va + vt)
    busy = fa > 0.02 * fa.max()
    assert busy.sum() >= 10
    z = (fa - ft)[busy] / sig[busy]
    assert np.max(np.abs(z)) < 5.0 and abs(np.mean(z)) < 1.0, z
    np.testing.assert_allclose(fa.sum(), ft.sum(), rtol=0.03)
