"""GroundTruth: the PPM pass loop as an object (schedule, checkpoints, slot limit, half-paths
image, convergence), on the CPU.

The object must be exactly the loop it replaces (trace pass p with its seed, ``ppm_pass``), bit
for bit, and a run resumed from its checkpoint must continue exactly like an unbroken one."""

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
import warp as wp

import dpm_core.density as D
from dpm_core.density import GroundTruth, convergence, initial_radius, pass_schedule, pixel_footprint
from dpm_core.errors import ArtifactError
from density_helpers import Bump, up

SIGMA = 0.3


def grid_points(half=0.45, n=6):
    xs = np.linspace(-half, half, n)
    return np.array([[x, y, 0.0] for x in xs for y in xs], np.float32)


class BumpTracer:
    """Photons of the Gaussian bump, one per path (W per path: 1), reproducible from the seed;
    records every call."""

    def __init__(self):
        self.calls = []

    def __call__(self, n_paths, seed, pass_index):
        self.calls.append((n_paths, seed, pass_index))
        rng = np.random.default_rng(seed)
        pos = Bump(SIGMA).sample(rng, n_paths)
        flux = rng.uniform(0.5, 1.5, (n_paths, 3)).astype(np.float32)
        arr = lambda a: wp.array(a, dtype=wp.vec3, device="cpu")  # noqa: E731
        return SimpleNamespace(position=arr(pos), flux=arr(flux), normal=arr(up(n_paths)))


def seed_of_pass(p):
    return 1000 + 7 * p


def make(total=2500, per_pass=1000, tracer=None, **kw):
    pts = grid_points()
    return GroundTruth(pts, up(len(pts)), 0.1, alpha=2 / 3, total_paths=total, paths_per_pass=per_pass,
                       max_stored=5, device="cpu", trace=tracer or BumpTracer(), seed_of_pass=seed_of_pass, **kw)


def assert_same_state(a, b):
    for name, v in a.to_dict().items():
        np.testing.assert_array_equal(v, b.to_dict()[name], err_msg=name)


def test_passes_equal_the_ppm_pass_loop_bit_for_bit():
    tracer = BumpTracer()
    gt = make(tracer=tracer)
    assert (gt.n_passes, gt.passes, gt.done) == (3, 0, False)
    stored = []
    while not gt.done:
        stored.append(gt.step())
    # the schedule: two full passes and the remainder, each pass with its own seed
    assert tracer.calls == [(1000, 1000, 0), (1000, 1007, 1), (500, 1014, 2)]
    assert stored == [1000, 1000, 500] and gt.n_emitted == 2500 and gt.passes == 3
    # the loop it replaces
    pts = grid_points()
    ref = D.progressive_init(pts, up(len(pts)), 0.1, alpha=2 / 3, device="cpu")
    for n_paths, seed, p in tracer.calls:
        ph = BumpTracer()(n_paths, seed, p)
        D.ppm_pass(ref, ph.position, ph.flux, ph.normal, n_emitted=n_paths)
    for name, v in ref.to_dict().items():
        np.testing.assert_array_equal(gt.state.to_dict()[name], v, err_msg=name)
    np.testing.assert_array_equal(gt.radiance(0.5), D.radiance(ref, 0.5))
    with pytest.raises(RuntimeError, match="passes are done"):
        gt.step()


def test_checkpoint_round_trip_continues_identically(tmp_path):
    unbroken, resumed = make(total=5000), make(total=5000)
    for _ in range(2):
        unbroken.step()
        resumed.step()
    d = resumed.to_dict()
    assert all(isinstance(v, np.ndarray) for v in d.values())
    np.savez(tmp_path / "gt_state.npz", **d)  # through a real file, as the stage checkpoints
    with np.load(tmp_path / "gt_state.npz", allow_pickle=False) as z:
        back = GroundTruth.from_dict(z, trace=BumpTracer(), seed_of_pass=seed_of_pass, device="cpu")
    assert (back.passes, back.n_emitted, back.n_passes) == (2, 2000, 5)
    assert_same_state(back, resumed)
    while not unbroken.done:
        unbroken.step()
        back.step()
    assert back.done
    assert_same_state(back, unbroken)


@pytest.mark.parametrize("damage, field", [
    (lambda d: d.pop("tau"), "tau"),
    (lambda d: d.pop("paths_per_pass"), "paths_per_pass"),
    (lambda d: d.update(radius=d["radius"][:-1]), "radius"),
    (lambda d: d.update(count=d["count"].astype(np.float32)), "count"),
    (lambda d: d.update(position=d["position"][:, :2]), "position"),
    (lambda d: d.update(normal=d["normal"][:-3]), "normal"),  # Q is read from position
    (lambda d: d.update(grid_box=np.zeros(3)), "grid_box"),
    (lambda d: d.update(passes=np.asarray([1, 2])), "passes"),
    (lambda d: d.update(passes=np.asarray(9)), "passes"),
    (lambda d: d.update(n_emitted=np.asarray(1999)), "n_emitted"),
    (lambda d: d.update(paths_per_pass=np.asarray(0)), "paths_per_pass"),
    (lambda d: d.update(max_stored=np.asarray(2**30)), "paths_per_pass"),  # the slot limit
])
def test_damaged_checkpoint_raises_artifact_error_naming_the_array(damage, field):
    gt = make(total=5000)
    gt.step()
    gt.step()
    d = gt.to_dict()
    damage(d)
    with pytest.raises(ArtifactError, match=f"gt_state.npz: {field}: "):
        GroundTruth.from_dict(d, trace=BumpTracer(), seed_of_pass=seed_of_pass, device="cpu",
                              source="gt_state.npz")


def test_half_image_is_taken_once_at_half_the_paths_and_checkpointed():
    """record_half keeps the image of the first pass that reached half the paths (2000 of 2500
    here, not 1000) and never overwrites it; to_dict/from_dict carry it; a checkpoint without one
    (written before the half image was kept there) resumes and takes it at its next pass."""
    albedo = np.float64([0.5, 0.6, 0.7])
    gt = make(total=2500)
    gt.step()
    gt.record_half(albedo)
    assert gt.half_image is None and gt.half_emitted == 0 and "half_image" not in gt.to_dict()
    gt.step()
    gt.record_half(albedo)
    assert gt.half_emitted == 2000
    np.testing.assert_array_equal(gt.half_image, gt.radiance(albedo))
    kept = gt.half_image.copy()
    d = gt.to_dict()
    assert d["half_image"].dtype == np.float64 and d["half_emitted"].shape == () and int(d["half_emitted"]) == 2000
    back = GroundTruth.from_dict(d, trace=BumpTracer(), seed_of_pass=seed_of_pass, device="cpu")
    assert back.half_emitted == 2000
    np.testing.assert_array_equal(back.half_image, kept)
    for g in (gt, back):
        g.step()
        g.record_half(albedo)
        np.testing.assert_array_equal(g.half_image, kept)   # the last pass does not replace it
    old = {k: v for k, v in d.items() if not k.startswith("half_")}
    late = GroundTruth.from_dict(old, trace=BumpTracer(), seed_of_pass=seed_of_pass, device="cpu")
    assert late.half_image is None
    late.step()
    late.record_half(albedo)
    assert late.half_emitted == 2500


@pytest.mark.parametrize("damage, field", [
    (lambda d: d.update(half_image=d["half_image"][:-1]), "half_image"),
    (lambda d: d.update(half_image=d["half_image"].astype(np.float32)), "half_image"),
    (lambda d: d.pop("half_emitted"), "half_emitted"),
    (lambda d: d.update(half_emitted=np.asarray(2000.0)), "half_emitted"),
    (lambda d: d.update(half_emitted=np.asarray(1000)), "half_emitted"),   # before half of 2500
    (lambda d: d.update(half_emitted=np.asarray(2500)), "half_emitted"),   # after the passes done
])
def test_damaged_half_image_raises_artifact_error_naming_it(damage, field):
    gt = make(total=2500)
    for _ in range(2):
        gt.step()
        gt.record_half(1.0)
    d = gt.to_dict()
    damage(d)
    with pytest.raises(ArtifactError, match=f"gt_state.npz: {field}: "):
        GroundTruth.from_dict(d, trace=BumpTracer(), seed_of_pass=seed_of_pass, device="cpu",
                              source="gt_state.npz")


def ground_truth_with(radius, tau, half_image=None, half_emitted=1000):
    """A finished 2-pass GroundTruth (2000 paths) at the 36 grid points with the given per-point
    radius [Q] (m) and tau [Q,3] (W), and optionally a half image taken after ``half_emitted``."""
    gt = make(total=2000)
    gt.step()
    gt.step()
    d = gt.to_dict()
    d.update(radius=np.asarray(radius, np.float64), tau=np.asarray(tau, np.float64))
    if half_image is not None:
        d.update(half_image=np.asarray(half_image, np.float64), half_emitted=np.asarray(half_emitted))
    return GroundTruth.from_dict(d, trace=BumpTracer(), seed_of_pass=seed_of_pass, device="cpu")


def test_convergence_closed_form():
    """A constant image: tau = T R^2 gives L = albedo T / (pi^2 N) at every lit point. Its change
    over the last doubling is sum |L - L_half| / sum |L| = |1 - c| for L_half = c L (0 for the same
    image, 1 for twice it, 1/2 for half of it); the final radius is read in pixel footprints over
    the lit points only (here R = k footprints, k = 1..10: median 5.5, p90 9.1)."""
    q, n_lit, T, albedo = 36, 10, 3.0, 0.8
    k = np.arange(1.0, n_lit + 1)
    footprint = np.full(q, 0.01)
    radius = np.full(q, 7.0)                      # unlit points: a huge radius that must not count
    radius[:n_lit] = k * footprint[:n_lit]
    tau = np.zeros((q, 3))
    tau[:n_lit] = T * radius[:n_lit, None] ** 2
    L = np.zeros((q, 3))
    L[:n_lit] = albedo * T / (math.pi**2 * 2000)
    np.testing.assert_allclose(ground_truth_with(radius, tau).radiance(albedo), L, rtol=1e-14)
    for c, want in ((1.0, 0.0), (2.0, 1.0), (0.5, 0.5)):
        got = convergence(ground_truth_with(radius, tau, c * L), albedo, footprint)
        assert got["change_last_doubling"] == pytest.approx(want, abs=1e-14), c
        assert got["radius_px_median"] == pytest.approx(5.5, rel=1e-14)
        assert got["radius_px_p90"] == pytest.approx(9.1, rel=1e-14)
        assert (got["lit_points"], got["half_emitted"], got["emitted"]) == (n_lit, 1000, 2000)
    # undefined: no half image; a half image of the last pass itself; a black image
    none = convergence(ground_truth_with(radius, tau), albedo, footprint)
    assert none["half_emitted"] is None and math.isnan(none["change_last_doubling"])
    assert none["radius_px_median"] == pytest.approx(5.5, rel=1e-14)
    same = convergence(ground_truth_with(radius, tau, L, half_emitted=2000), albedo, footprint)
    assert same["half_emitted"] == 2000 and math.isnan(same["change_last_doubling"])
    black = convergence(ground_truth_with(radius, np.zeros((q, 3)), L), albedo, footprint)
    assert black["lit_points"] == 0 and math.isnan(black["radius_px_median"]) and math.isnan(black["radius_px_p90"])
    assert math.isnan(black["change_last_doubling"])


def test_photon_slot_limit_is_checked_once_for_the_largest_pass():
    # paths_per_pass * max_stored must stay below 2^31 (int32 slots of one trace launch)
    limit = (2**31 - 1) // 5
    assert pass_schedule(10 * limit, limit, 5) == 10
    with pytest.raises(ValueError, match="paths_per_pass: at most 429496729 paths per pass"):
        pass_schedule(10 * limit, limit + 1, 5)
    with pytest.raises(ValueError, match="paths_per_pass"):
        make(total=2**31, per_pass=2**31 // 5 + 1)
    # a pass size beyond the total is clipped to the total: only the real pass counts
    assert pass_schedule(1000, 2**40, 5) == 1
    for bad in ({"total": 0}, {"per_pass": 0}):
        with pytest.raises(ValueError, match="total_paths|paths_per_pass"):
            make(**bad)


def test_pixel_footprint_closed_form():
    # fov 90 deg, 2 pixels high: a pixel spans tan(45 deg) * d = d at distance d
    cam = SimpleNamespace(eye=(0.0, 0.0, 0.0), fov=90.0, height=2)
    pos = np.array([[0.0, 0.0, 3.0], [4.0, 0.0, 3.0]])
    np.testing.assert_allclose(pixel_footprint(cam, pos), [3.0, 5.0], rtol=1e-15)
    np.testing.assert_allclose(initial_radius(cam, pos, 2.0), [6.0, 10.0], rtol=1e-15)
    assert initial_radius(cam, np.zeros((1, 3)), 2.0)[0] == 1e-6  # a point at the eye: the floor


def test_real_tracer_equals_the_old_loop():
    """With the renderer's photons (the trace callable the gt stage builds): GroundTruth == the
    old trace_photons_device + ppm_pass loop, bit for bit, photons never leaving the device."""
    from dpm_core.render import PhotonBuffers, build_device_scene, render_gbuffer, trace_photons_device
    from dpm_core.scene import random_scene

    scene = random_scene(0, 0)
    scene = dataclasses.replace(scene, camera=dataclasses.replace(scene.camera, width=12, height=12))
    ds = build_device_scene(scene, "cpu")
    gb = render_gbuffer(ds)
    m = gb.mask > 0.5
    pos, nrm = gb.position[m], gb.normal[m]
    r0 = initial_radius(scene.camera, pos, 8.0)
    buffers = PhotonBuffers("cpu")
    kw = dict(max_depth=8, max_stored=5, rr_depth=3)

    def trace(n_paths, seed, pass_index):
        return trace_photons_device(ds, n_paths, seed, buffers=buffers, **kw)

    gt = GroundTruth(pos, nrm, r0, alpha=2 / 3, total_paths=3000, paths_per_pass=1000, max_stored=5,
                     device="cpu", trace=trace, seed_of_pass=seed_of_pass)
    stored = [gt.step() for _ in range(gt.n_passes)]
    ref = D.progressive_init(pos, nrm, r0, alpha=2 / 3, device="cpu")
    ref_stored = []
    for p in range(3):
        ph = trace_photons_device(ds, 1000, seed_of_pass(p), buffers=buffers, **kw)
        D.ppm_pass(ref, ph.position, ph.flux, ph.normal, n_emitted=1000)
        ref_stored.append(ph.n_photons)
    assert stored == ref_stored and sum(stored) > 0
    for name, v in ref.to_dict().items():
        np.testing.assert_array_equal(gt.state.to_dict()[name], v, err_msg=name)
    assert math.isfinite(float(gt.radiance(gb.albedo[m]).sum()))
