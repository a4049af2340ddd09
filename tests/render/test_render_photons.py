"""Photon tracing against closed forms: a planar mirror's image irradiance, energy in
a closed mirror box, Fresnel splitting by a slab, the focus of a ball lens; plus
the storage rule (light-specular paths only) and determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest
import warp as wp

from dpm_core.errors import InputError
from dpm_core.render import (SceneBuildOptions, TraceTuning, build_device_scene, iter_photon_chunks, trace_photons,
                              trace_photons_device)
from dpm_core.scene import model as m

CAM = m.Camera(eye=(0, 1, 5), look_at=(0, 0, 0))
BLACK = m.Diffuse((0.0, 0.0, 0.0))


def scene_of(shapes, lights) -> m.Scene:
    return m.Scene(camera=CAM, shapes=tuple(shapes), lights=tuple(lights))


def square_light(center, size, power, facing_up: bool) -> m.QuadLight:
    """Horizontal square light; edge order sets the emitting side (cross(edge_u, edge_v))."""
    c = np.asarray(center, np.float64) - [size / 2, 0, size / 2]
    eu, ev = ((0, 0, size), (size, 0, 0)) if facing_up else ((size, 0, 0), (0, 0, size))
    return m.QuadLight(corner=tuple(c), edge_u=eu, edge_v=ev, power=tuple(power))


def polygon_irradiance(x, n, verts, L):
    """Irradiance at ``x`` (normal ``n``) from a Lambertian polygon of radiance ``L``:
    E = L/2 * sum_i theta_i (n . g_i), theta_i the angle subtended by edge i and g_i the
    unit normal of the plane through x and that edge (Lambert's formula)."""
    r = np.asarray(verts, np.float64) - x
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    s = 0.0
    for i in range(len(r)):
        a, b = r[i], r[(i + 1) % len(r)]
        c = np.cross(a, b)
        s += math.acos(np.clip(a @ b, -1, 1)) * (n @ c) / np.linalg.norm(c)
    return np.asarray(L) * abs(s) / 2


def test_polygon_irradiance_formula():
    # an (almost) infinite emitter fills the hemisphere: E = pi L
    big = [[-1e4, 1, -1e4], [1e4, 1, -1e4], [1e4, 1, 1e4], [-1e4, 1, 1e4]]
    assert abs(polygon_irradiance(np.zeros(3), np.array([0, 1.0, 0]), big, 1.0) - math.pi) < 1e-3
    # a small square of area A at distance h on axis: E ~ L A / h^2
    a, h = 1e-2, 2.0
    sq = [[-a / 2, h, -a / 2], [a / 2, h, -a / 2], [a / 2, h, a / 2], [-a / 2, h, a / 2]]
    assert abs(polygon_irradiance(np.zeros(3), np.array([0, 1.0, 0]), sq, 1.0) / (a * a / h ** 2) - 1) < 1e-4


def disk_estimate(ps, x, r):
    """Uniform-kernel irradiance estimate on the floor y = 0 and its relative noise."""
    d2 = (ps.position[:, 0] - x[0]) ** 2 + (ps.position[:, 2] - x[2]) ** 2
    f = ps.flux[d2 < r * r].astype(np.float64)
    E = f.sum(0) / (ps.n_emitted * math.pi * r * r)
    rel = np.sqrt((f ** 2).sum(0)) / np.maximum(f.sum(0), 1e-300)
    return E, rel


@pytest.fixture(scope="module")
def mirror_scene():
    """Light at y = 1 facing up, mirror at y = 2, black floor at y = 0: the floor sees
    the light's mirror image at y = 3 (facing down), times the reflectance."""
    rho, power, size = np.array([0.9, 0.6, 0.3]), np.array([30.0, 60.0, 90.0]), 0.5
    shapes = [m.Quad(corner=(-20, 2, -20), edge_u=(40, 0, 0), edge_v=(0, 0, 40), material=m.Mirror(tuple(rho))),
              m.Quad(corner=(-20, 0, -20), edge_u=(40, 0, 0), edge_v=(0, 0, 40), material=BLACK)]
    ds = build_device_scene(scene_of(shapes, [square_light((0, 1, 0), size, power, facing_up=True)]))
    image = np.array([[-1, 3, -1], [1, 3, -1], [1, 3, 1], [-1, 3, 1]]) * [size / 2, 1, size / 2]
    L = power / (math.pi * size * size)
    return ds, rho, L, image


def test_planar_mirror_irradiance_matches_mirrored_light(mirror_scene):
    ds, rho, L, image = mirror_scene
    xs = [np.array([x, 0.0, z]) for x in np.linspace(-1.5, 1.5, 5) for z in np.linspace(-1.2, 1.2, 4)]
    r = 0.15
    rms = []
    for n_paths in (200_000, 3_200_000):
        ps = trace_photons(ds, n_paths, seed=11)
        assert ps.n_emitted == n_paths
        np.testing.assert_allclose(ps.position[:, 1], 0.0, atol=1e-4)   # only the floor stores
        rel_err = []
        for x in xs:
            E, noise = disk_estimate(ps, x, r)
            E_exact = rho * polygon_irradiance(x, np.array([0, 1.0, 0]), image, L)
            err = E / E_exact - 1
            rel_err.append(err)
            if n_paths > 1e6:
                assert np.all(np.abs(err) < 4.5 * noise + 2e-3), (x, E, E_exact, noise)
        rms.append(np.sqrt(np.mean(np.square(rel_err))))
    print(f"planar mirror: rms relative error {rms[0]:.4f} (2e5 paths), {rms[1]:.4f} (3.2e6 paths)")
    assert rms[1] < 0.03
    assert rms[1] < rms[0] / 2  # error shrinks ~ 1/sqrt(N): expected factor 4


def test_mirror_reflection_points_back_at_the_image():
    rho = (1.0, 1.0, 1.0)
    shapes = [m.Quad(corner=(-20, 2, -20), edge_u=(40, 0, 0), edge_v=(0, 0, 40), material=m.Mirror(rho)),
              m.Quad(corner=(-20, 0, -20), edge_u=(40, 0, 0), edge_v=(0, 0, 40), material=BLACK)]
    size, c = 1e-3, np.array([0.3, 1.0, -0.2])
    ds = build_device_scene(scene_of(shapes, [square_light(c, size, (1, 1, 1), facing_up=True)]))
    ps = trace_photons(ds, 20_000, seed=2)
    assert len(ps) > 15_000
    image = c * [1, 1, 1] + [0, 2, 0]  # mirrored in y = 2
    v = image - ps.position
    miss = np.linalg.norm(np.cross(v, ps.wi), axis=1)  # distance of the line (p, wi) from the image
    assert miss.max() < size + 1e-3
    np.testing.assert_allclose(np.linalg.norm(ps.wi, axis=1), 1.0, atol=1e-5)
    assert np.all(ps.normal[:, 1] == pytest.approx(1.0)) and np.all(ps.wi[:, 1] > 0)


@pytest.fixture(scope="module")
def mirror_box():
    """Closed box: diffuse ceiling (albedo a), mirror floor (rho), perfect mirror side
    walls; two lights just under the ceiling facing down. Every path reaches the ceiling
    through the floor mirror, so the k-th stored photon carries P rho^k a^(k-1) per path."""
    a, rho = np.array([0.5, 0.7, 0.9]), np.array([0.9, 0.6, 0.3])
    H = 0.6
    one = m.Mirror((1.0, 1.0, 1.0))
    shapes = [
        m.Quad(corner=(-1, H, -1), edge_u=(2, 0, 0), edge_v=(0, 0, 2), material=m.Diffuse(tuple(a))),
        m.Quad(corner=(-1, 0, -1), edge_u=(2, 0, 0), edge_v=(0, 0, 2), material=m.Mirror(tuple(rho))),
        m.Quad(corner=(-1, 0, -1), edge_u=(2, 0, 0), edge_v=(0, H, 0), material=one),
        m.Quad(corner=(-1, 0, 1), edge_u=(2, 0, 0), edge_v=(0, H, 0), material=one),
        m.Quad(corner=(-1, 0, -1), edge_u=(0, 0, 2), edge_v=(0, H, 0), material=one),
        m.Quad(corner=(1, 0, -1), edge_u=(0, 0, 2), edge_v=(0, H, 0), material=one),
    ]
    P_a, P_b = np.array([10.0, 0.0, 0.0]), np.array([0.0, 0.0, 30.0])
    lights = [square_light((-0.4, H - 1e-3, 0.1), 0.3, P_a, facing_up=False),
              square_light((0.5, H - 1e-3, -0.3), 0.2, P_b, facing_up=False)]
    return build_device_scene(scene_of(shapes, lights)), a, rho, P_a + P_b


@pytest.mark.parametrize("max_stored", [1, 3])
def test_closed_mirror_box_energy(mirror_box, max_stored):
    ds, a, rho, P = mirror_box
    N = 400_000
    ps = trace_photons(ds, N, seed=5, max_depth=256, max_stored=max_stored)
    expected = sum(P * rho ** k * a ** (k - 1) for k in range(1, max_stored + 1))
    got = ps.flux.astype(np.float64).sum(0) / N
    noise = np.sqrt((ps.flux.astype(np.float64) ** 2).sum(0)) / N * math.sqrt(max_stored)
    assert len(ps) <= max_stored * N
    np.testing.assert_array_less(np.abs(got - expected), 5 * noise + 3e-3 * expected + 1e-9)
    np.testing.assert_allclose(ps.position[:, 1], 0.6, atol=1e-4)  # all on the ceiling


def test_light_choice_and_initial_flux_is_power_over_probability(mirror_box):
    ds, a, rho, P = mirror_box
    N = 100_000
    ps = trace_photons(ds, N, seed=9, max_depth=1000, max_stored=1, rr_depth=1000)  # no roulette
    assert len(ps) == N          # closed box: every path stores its first ceiling photon
    total = P.sum()              # 40 W; light A (10 W red) is chosen with p = 1/4
    red = ps.flux[:, 0] > 0
    np.testing.assert_allclose(ps.flux[red], np.tile([total * rho[0], 0, 0], (red.sum(), 1)), rtol=1e-5)
    np.testing.assert_allclose(ps.flux[~red], np.tile([0, 0, total * rho[2]], ((~red).sum(), 1)), rtol=1e-5)
    assert abs(red.mean() - 0.25) < 4 * math.sqrt(0.25 * 0.75 / N)


def test_paths_whose_first_hit_is_diffuse_store_nothing():
    # Light faces down onto a white floor; a mirror hangs above the light's plane, so it is
    # reachable only after a diffuse bounce (L D S D paths exist but must not be stored).
    white = m.Diffuse((1.0, 1.0, 1.0))
    shapes = [m.Quad(corner=(-2, 0, -2), edge_u=(4, 0, 0), edge_v=(0, 0, 4), material=white),
              m.Quad(corner=(-2, 1.5, -2), edge_u=(4, 0, 0), edge_v=(0, 0, 4), material=m.Mirror((1, 1, 1))),
              m.Sphere(center=(1.0, 0.3, 1.0), radius=0.3, material=m.Dielectric(1.5))]
    ds = build_device_scene(scene_of(shapes, [square_light((-1.0, 1.0, -1.0), 0.2, (5, 5, 5), facing_up=False)]))
    assert len(trace_photons(ds, 50_000, seed=1)) > 0    # the ball's caustic (L S S D ...)
    no_ball = build_device_scene(scene_of(shapes[:2], [square_light((-1.0, 1.0, -1.0), 0.2, (5, 5, 5), facing_up=False)]))
    assert len(trace_photons(no_ball, 50_000, seed=1)) == 0


def _slab_reflectance(theta, n):
    ci = np.cos(theta)
    st = np.sin(theta) / n
    ct = np.sqrt(1 - st * st)
    rs = ((ci - n * ct) / (ci + n * ct)) ** 2
    rp = ((n * ci - ct) / (n * ci + ct)) ** 2
    R = 0.5 * (rs + rp)
    return 2 * R / (1 + R)  # non-absorbing slab, all internal reflections summed


@pytest.mark.parametrize("thin", [False, True])
def test_dielectric_slab_splits_by_fresnel_per_angle(thin):
    n = 1.5
    big = 4000.0
    slab = (m.Quad(corner=(-200, 1.5, -200), edge_u=(400, 0, 0), edge_v=(0, 0, 400), material=m.Dielectric(n))
            if thin else m.Box(center=(0, 1.5, 0), size=(400, 0.2, 400), material=m.Dielectric(n)))
    shapes = [slab,
              m.Quad(corner=(-big / 2, 4, -big / 2), edge_u=(big, 0, 0), edge_v=(0, 0, big), material=BLACK),
              m.Quad(corner=(-big / 2, 0, -big / 2), edge_u=(big, 0, 0), edge_v=(0, 0, big), material=BLACK)]
    ds = build_device_scene(scene_of(shapes, [square_light((0, 3, 0), 0.05, (1, 1, 1), facing_up=False)]))
    N = 1_000_000
    ps = trace_photons(ds, N, seed=3)
    up = ps.position[:, 1] > 2   # reached the ceiling: reflected by the slab
    assert len(ps) > 0.99 * N    # every path hits the slab, then ceiling or floor
    theta = np.arccos(np.clip(np.abs(ps.wi[:, 1]), 0, 1))  # a parallel slab keeps the angle
    edges = np.radians(np.arange(0, 80, 5.0))
    for lo, hi in zip(edges[:-1], edges[1:]):
        k = (theta >= lo) & (theta < hi)
        frac = up[k].mean()
        t = np.linspace(lo, hi, 201)
        w = np.cos(t) * np.sin(t)  # cosine emission density in theta
        exp = np.sum(_slab_reflectance(t, n) * w) / np.sum(w)
        sigma = math.sqrt(exp * (1 - exp) / k.sum())
        assert abs(frac - exp) < 4.5 * sigma + 1e-3, (math.degrees(lo), frac, exp, sigma)
    # and the flux is conserved (T = 1): the photons carry the light's power, 1 W per channel
    np.testing.assert_allclose(ps.flux.sum(0) / N, [1.0, 1.0, 1.0], rtol=1e-3)


def test_ball_lens_paraxial_focus():
    """Glass ball (radius R, index n) imaging a point source at distance s_o from its
    centre: paraxial image at s_i from the centre, 1/s_o + 1/s_i = 1/f with the ball
    lens focal length f = nR / (2(n - 1)) (principal planes through the centre)."""
    R, n, s_o = 1.0, 1.5, 5.0
    f = n * R / (2 * (n - 1))
    s_i = 1.0 / (1.0 / f - 1.0 / s_o)
    shapes = [m.Sphere(center=(0, 0, 0), radius=R, material=m.Dielectric(n)),
              m.Quad(corner=(-20, -20, -6), edge_u=(40, 0, 0), edge_v=(0, 40, 0), material=BLACK)]
    light = m.QuadLight(corner=(-5e-4, -5e-4, s_o), edge_u=(0, 1e-3, 0), edge_v=(1e-3, 0, 0), power=(1, 1, 1))
    ps = trace_photons(build_device_scene(scene_of(shapes, [light])), 1_000_000, seed=4)
    p, w = ps.position.astype(np.float64), ps.wi.astype(np.float64)
    behind = p[:, 2] < -5.9
    p, w = p[behind], w[behind]
    # where each photon's ray line crosses the optical axis (meridional rays: they all do)
    s = -np.einsum("ij,ij->i", p[:, :2], w[:, :2]) / np.maximum(np.einsum("ij,ij->i", w[:, :2], w[:, :2]), 1e-30)
    z_cross = p[:, 2] + s * w[:, 2]
    u = np.arcsin(np.clip(np.hypot(w[:, 0], w[:, 1]), 0, 1))  # angle to the axis
    sel = (u > 0.01) & (u < 0.2) & (z_cross < 0) & (z_cross > -4)
    assert sel.sum() > 2000
    # spherical aberration: z_cross(u) = -s_i + c2 u^2 + c4 u^4; the intercept is paraxial
    A = np.stack([np.ones(sel.sum()), u[sel] ** 2, u[sel] ** 4], 1)
    coef = np.linalg.lstsq(A, z_cross[sel], rcond=None)[0]
    print(f"ball lens: paraxial focus {-coef[0]:.4f} m from the centre, expected {s_i:.4f} m")
    assert abs(-coef[0] - s_i) < 0.005 * s_i, (-coef[0], s_i)
    assert coef[1] > 0  # marginal rays focus closer to the ball


def test_same_seed_same_bytes_and_chunking_invariance(mirror_box):
    ds = mirror_box[0]
    kw = dict(max_depth=32, max_stored=5)
    a = trace_photons(ds, 30_000, seed=42, **kw)
    b = trace_photons(ds, 30_000, seed=42, **kw)
    c = trace_photons(ds, 30_000, seed=42, chunk_paths=7_777, **kw)
    chunks = list(iter_photon_chunks(ds, 30_000, 42, 10_000, **kw))
    d = trace_photons(ds, 30_000, seed=43, **kw)
    for name in ("position", "wi", "flux", "normal"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes()
        assert getattr(a, name).tobytes() == getattr(c, name).tobytes()
        assert np.concatenate([getattr(x, name) for x in chunks]).tobytes() == getattr(a, name).tobytes()
    assert [x.n_emitted for x in chunks] == [10_000] * 3
    assert a.n_emitted == c.n_emitted == 30_000 and a.seed == 42
    assert len(d) != len(a) or not np.array_equal(d.position, a.position)
    # the device variant: a second pass continues the path index
    dev = trace_photons_device(ds, 20_000, 42, path_offset=10_000, **kw).to_host()
    tail = trace_photons(ds, 20_000, seed=42, path_offset=10_000, **kw)
    assert dev.position.tobytes() == tail.position.tobytes()
    assert dev.position.tobytes() == np.concatenate([x.position for x in chunks[1:]]).tobytes()


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not wp.is_cuda_available(), reason="needs a CUDA device"))])
def test_launch_configuration_does_not_change_photons(mirror_box, device):
    """Path regeneration: any number of threads, block size and (CUDA) register cap traces the
    same paths into the same slots."""
    ds = mirror_box[0] if device == "cpu" else build_device_scene(mirror_box[0].scene, device)
    ref = trace_photons_device(ds, 5_000, 9, max_depth=32).to_host()
    for threads, block_dim, cap in ((1, 256, None), (7, 256, None), (1024, 256, None), (1024, 64, None),
                                    (None, 256, 0), (None, 256, 64), (333, 128, 128)):
        tuning = TraceTuning(threads=threads, block_dim=block_dim, max_registers=cap)
        got = trace_photons_device(ds, 5_000, 9, max_depth=32, tuning=tuning).to_host()
        for name in ("position", "wi", "flux", "normal"):
            assert getattr(got, name).tobytes() == getattr(ref, name).tobytes(), (tuning, name)
    assert len(ref) > 0


@pytest.mark.parametrize("seed", [-1, 2**32, 2**70])
def test_seed_outside_the_uint32_key_is_refused(mirror_box, seed):
    """The tracer keys its random numbers by a uint32: seed 2^32 would repeat seed 0's photons
    (two "independent" photon sets identical), so a seed outside [0, 2^32) is an error."""
    with pytest.raises(ValueError, match=r"seed: must be in \[0, 2\^32\)"):
        trace_photons(mirror_box[0], 10, seed=seed)


def test_gbuffer_needs_a_camera_depth_of_at_least_one(mirror_box):
    from dpm_core.render import render_gbuffer

    with pytest.raises(ValueError, match="max_depth: must be >= 1"):
        render_gbuffer(mirror_box[0], max_depth=0)


@pytest.mark.parametrize("bad", [dict(threads=0), dict(threads=1.5), dict(block_dim=0), dict(block_dim=2048),
                                 dict(max_registers=-1), dict(max_registers=8), dict(max_registers=256)])
def test_trace_tuning_rejects_values_no_launch_can_take(bad):
    (field, value), = bad.items()
    with pytest.raises(ValueError, match=f"TraceTuning.{field}"):
        TraceTuning(**bad)


def test_torus_free_kernel_variant_gives_the_same_photons():
    """A scene without tori is traced by the megakernel compiled without the torus solver
    (fewer registers); the variant compiled for tori gives it the same bytes. The flag that
    picks the variant comes from the scene's shapes."""
    import dataclasses

    from dpm_core.scene import random_scene

    ds = build_device_scene(random_scene(3, 10), "cpu")
    assert not ds.has_torus and not any(isinstance(s, m.Torus) for s in ds.scene.shapes)
    assert build_device_scene(random_scene(3, 0), "cpu").has_torus  # index 0 holds tori
    ref = trace_photons_device(ds, 4_000, 11).to_host()
    got = trace_photons_device(dataclasses.replace(ds, has_torus=True), 4_000, 11).to_host()
    for name in ("position", "wi", "flux", "normal"):
        assert getattr(got, name).tobytes() == getattr(ref, name).tobytes(), name
    assert len(ref) > 0


def test_mesh_mechanism_traces_finite_photons_with_a_bounded_count():
    """Every shape tessellated into the BVH (``SceneBuildOptions(analytic=False)``): the tracer
    still stores finite photons, at most ``max_stored`` per path, with unit ``wi`` and normals."""
    from dpm_core.scene import random_scene

    ds = build_device_scene(random_scene(3, 10), "cpu", options=SceneBuildOptions(analytic=False, bvh_leaf_size=2))
    assert ds.n_analytic == 0 and ds.n_triangles > 0
    ps = trace_photons_device(ds, 2_000, 11, max_stored=5).to_host()
    assert 0 < len(ps) <= 5 * 2_000
    assert all(np.isfinite(getattr(ps, f)).all() for f in ("position", "wi", "flux", "normal"))
    np.testing.assert_allclose(np.linalg.norm(ps.wi, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(ps.normal, axis=1), 1.0, atol=1e-5)


def _light(power, corner=(0.0, 2.0, 0.0)):
    return m.QuadLight(corner=corner, edge_u=(0.5, 0, 0), edge_v=(0, 0, 0.5), power=power)


FLOOR = m.Quad(corner=(-2, 0, -2), edge_u=(4, 0, 0), edge_v=(0, 0, 4))


@pytest.mark.parametrize("lights, where", [
    ((_light((1e300, 1.0, 1.0)),), r"lights\[0\]\.power"),                 # overflows on conversion
    ((_light((1, 1, 1)), _light((math.inf, 1, 1))), r"lights\[1\]\.power"),
    ((_light((1, 1, 1)), _light((1, 1, 1), corner=(math.nan, 2, 0))), r"lights\[1\]\.corner"),
    # each power is finite in float32, but Phi = power / p_light (p_light = 1e-9 / total) is not
    ((_light((3e38, 3e38, 3e38)), _light((1e-9, 0, 0))), r"lights\[1\]\.power: photon flux"),
])
def test_build_refuses_light_values_that_overflow_float32(lights, where):
    """A light whose power (or the photon flux Phi derived from it) is not finite in float32
    would give infinite or NaN photon flux: refused, naming the light and the field."""
    with pytest.raises(InputError, match=where):
        build_device_scene(scene_of([FLOOR], lights))


@pytest.mark.parametrize("shape, where", [
    (m.Sphere(center=(0, 1, 0), radius=1e39), r"shapes\[1\]\.radius"),
    (m.Box(center=(0, math.nan, 0), size=(1, 1, 1)), r"shapes\[1\]\.center"),
    (m.Sphere(center=(0, 1, 0), radius=0.5, material=m.Dielectric(ior=1e300)), r"shapes\[1\]\.material\.ior"),
    (m.Torus(center=(0, 1, 0), major_radius=1.0, minor_radius=0.2, bump=m.Bump(frequency=math.inf)),
     r"shapes\[1\]\.bump\.frequency"),
])
def test_build_refuses_shape_parameters_that_overflow_float32(shape, where):
    with pytest.raises(InputError, match=where):
        build_device_scene(scene_of([FLOOR, shape], [_light((1, 1, 1))]))


def test_build_refuses_mesh_vertices_that_overflow_float32(tmp_path):
    """A mesh scaled beyond float32 (every value in the file and the scale finite): refused,
    naming the shape and its mesh file (NaN in the file itself is the mesh loader's error)."""
    (tmp_path / "tri.obj").write_text("v 0 0 0\nv 1e10 0 0\nv 0 1 0\nf 1 2 3\n")
    big = m.Mesh(file="tri.obj", scale=1e30)  # both finite in float32, their product is not
    sc = m.Scene(camera=CAM, shapes=(FLOOR, big), lights=(_light((1, 1, 1)),), root=str(tmp_path))
    with pytest.raises(InputError, match=r"shapes\[1\] \(mesh tri.obj\): vertices"):
        build_device_scene(sc)
