"""Stages trace + gt through the real CLI: closed-form mirror caustic, resume after SIGKILL."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from pipeline_helpers import ROOT, run_cli
from dpm_core.io.exr import read_exr

pytestmark = pytest.mark.integration  # runs the real CLI in subprocesses

from mirror_caustic import analytic_floor_radiance, mirror_scene  # noqa: E402  (tests/, via conftest)

MIRROR_SCENE = mirror_scene(12)


def _scene_file(tmp_path):
    p = tmp_path / "mirror_closed_form.yaml"
    p.write_text(yaml.safe_dump(MIRROR_SCENE))
    return p


NO_SETS = ("trace.sets.train.seeds=0", "trace.sets.eval.seeds=0", "device=cpu")


def _gt(out):
    d = out / "scenes" / "mirror_closed_form"
    img, header = read_exr(d / "gt.exr", ["RGB", "radius.Y", "count.Y"])
    gb, _ = read_exr(d / "gbuffer.exr", ["position.XYZ", "mask.Y"])
    return img, header, gb


def test_gt_converges_to_closed_form_mirror_caustic(tmp_path):
    src = _scene_file(tmp_path)
    errors = []
    for paths in (100_000, 1_600_000):
        out = tmp_path / f"run{paths}"
        run_cli("pipeline.run", "stages=[trace,gt]", f"scenes.file={src}", f"paths.out={out}", *NO_SETS,
                f"gt.paths={paths}", "gt.paths_per_pass=100000", "gt.initial_radius_px=3")
        img, header, gb = _gt(out)
        assert int(header["n_emitted"]) == paths and gb["mask.Y"].min() == 1.0
        pos = gb["position.XYZ"].reshape(-1, 3)
        np.testing.assert_allclose(pos[:, 1], 0.0, atol=1e-5)   # every pixel sees the floor
        want = analytic_floor_radiance(pos[:, 0].astype(np.float64), pos[:, 2].astype(np.float64))
        got = img["RGB"].reshape(-1, 3).astype(np.float64)
        rel = np.abs(got - want[:, None]) / want[:, None]
        errors.append(float(rel.mean()))
        # Grey light, grey mirror: the channels agree.
        np.testing.assert_allclose(got[:, 0], got[:, 2], rtol=1e-6)
    coarse, fine = errors
    print("mean relative error vs closed form:", errors)
    assert fine < 0.05, errors        # converged within 5% per pixel on average
    assert fine < 0.7 * coarse, errors  # and the error shrinks with photons


def test_gt_killed_midway_resumes_to_identical_image(tmp_path):
    src = _scene_file(tmp_path)
    common = (f"scenes.file={src}", *NO_SETS, "gt.paths=1200000", "gt.paths_per_pass=20000",
              "gt.checkpoint_every_s=0")
    clean, killed = tmp_path / "clean", tmp_path / "killed"
    run_cli("pipeline.run", "stages=[trace,gt]", f"paths.out={clean}", *common)
    run_cli("pipeline.run", "stages=[trace]", f"paths.out={killed}", *common)
    ckpt = killed / "scenes" / "mirror_closed_form" / "gt_state.npz"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.gt", f"paths.out={killed}", *common], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and not ckpt.exists():
        time.sleep(0.01)
    time.sleep(0.05)   # a pass or two after the first checkpoint, well before the 60th
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "gt finished before it could be killed"
    assert ckpt.exists() and not (killed / "scenes" / "mirror_closed_form" / "gt.exr").exists()
    with np.load(ckpt, allow_pickle=False) as z:
        assert 0 < int(z["passes"]) < 60
    resumed = run_cli("pipeline.gt", f"paths.out={killed}", *common)
    assert "resuming at pass" in resumed.stdout
    a, ha, _ = _gt(clean)
    b, hb, _ = _gt(killed)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert ha["n_emitted"] == hb["n_emitted"] == "1200000" and ha["passes"] == hb["passes"] == 60
    assert not ckpt.exists()
    log_a = np.loadtxt(clean / "scenes/mirror_closed_form/gt_convergence.csv", delimiter=",", skiprows=1)
    log_b = np.loadtxt(killed / "scenes/mirror_closed_form/gt_convergence.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(log_a[:, :4], log_b[:, :4])   # all but the wall clock
    rec = [json.loads((o / "scenes/mirror_closed_form/_manifest.json").read_text())["gt"]["convergence"]
           for o in (clean, killed)]
    assert rec[0] == rec[1] and rec[0]["half_emitted"] == 600_000


def test_gt_records_its_convergence_over_the_last_doubling(tmp_path):
    """The record's change over the last doubling is sum |L - L_half| / sum |L| with L_half the
    image of a run of half the paths (the same passes), and its final radius is the gt.exr radius
    in pixel footprints (median over the lit points)."""
    from dpm_core.density import pixel_footprint
    from dpm_core.scene import load_scene

    src = _scene_file(tmp_path)
    imgs = {}
    for paths in (40_000, 80_000):
        out = tmp_path / f"run{paths}"
        run_cli("pipeline.run", "stages=[trace,gt]", f"scenes.file={src}", f"paths.out={out}", *NO_SETS,
                f"gt.paths={paths}", "gt.paths_per_pass=10000", "gt.initial_radius_px=1.5")
        imgs[paths] = _gt(out)
    rec = json.loads((tmp_path / "run80000/scenes/mirror_closed_form/_manifest.json").read_text())["gt"]["convergence"]
    full, half = (imgs[p][0]["RGB"].astype(np.float64) for p in (80_000, 40_000))
    change = np.abs(full - half).sum() / np.abs(full).sum()
    assert rec["half_emitted"] == 40_000 and rec["emitted"] == 80_000 and rec["initial_radius_px"] == 1.5
    assert rec["change_last_doubling"] == pytest.approx(change, rel=1e-4) and 0 < change < 1
    gb = imgs[80_000][2]
    lit = (full.sum(2) > 0) & (gb["mask.Y"] > 0.5)
    px = imgs[80_000][0]["radius.Y"][lit] / pixel_footprint(load_scene(src).camera, gb["position.XYZ"][lit])
    assert rec["lit_points"] == lit.sum() > 100
    assert rec["radius_px_median"] == pytest.approx(float(np.median(px)), rel=1e-5) and rec["radius_px_median"] < 1.5


def test_gt_rejects_bad_config_and_missing_inputs(tmp_path):
    proc = run_cli("pipeline.gt", f"paths.out={tmp_path}", "gt.alpha=1.5", check=False)
    assert proc.returncode == 2 and "gt.alpha: must be in (0, 1], got 1.5" in proc.stderr
    proc = run_cli("pipeline.gt", f"paths.out={tmp_path}", "gt.paths=1000000000", "gt.paths_per_pass=500000000",
                   check=False)
    assert proc.returncode == 2 and "gt.paths_per_pass: at most 429496729 paths per pass" in proc.stderr
    proc = run_cli("pipeline.gt", f"paths.out={tmp_path}", check=False)
    assert proc.returncode == 2 and "no scenes to work on" in proc.stderr
    run_cli("pipeline.scenes", f"paths.out={tmp_path}", "procedural.count=1")
    proc = run_cli("pipeline.gt", f"paths.out={tmp_path}", "device=cpu", check=False)
    assert proc.returncode == 2 and "gbuffer.exr: missing input 'gbuffer' of stage gt" in proc.stderr


def test_gt_time_budget_stops_early_and_the_next_run_continues(tmp_path):
    src = _scene_file(tmp_path)
    common = (f"scenes.file={src}", *NO_SETS, "gt.paths=100000000", "gt.paths_per_pass=20000",
              f"paths.out={tmp_path / 'run'}")
    run_cli("pipeline.run", "stages=[trace,gt]", *common, "gt.time_budget_s=0.5")
    d = tmp_path / "run" / "scenes" / "mirror_closed_form"
    _, header, _ = _gt(tmp_path / "run")
    first = int(header["passes"])
    assert 0 < first < 5000 and (d / "gt_state.npz").exists()
    again = run_cli("pipeline.gt", *common, "gt.time_budget_s=0.5")
    assert "resuming at pass" in again.stdout
    assert "0 complete, 1 stopped by gt.time_budget_s (mirror_closed_form: rerun to resume)" in again.stdout
    # stopped long before half the paths: no earlier image to measure the change against
    assert "change over the last doubling not measured (no image at fewer paths yet" in again.stdout
    _, header, _ = _gt(tmp_path / "run")
    assert int(header["passes"]) > first and int(header["n_emitted"]) == 20000 * int(header["passes"])


@pytest.mark.slow
def test_gt_error_falls_at_the_ppm_rate(tmp_path):
    """PPM's error against the closed form falls at least about as fast as its asymptotic rate
    N^(-1/3) (alpha = 2/3; early on the shrinking bias makes it faster: observed slope -0.55):
    a fit over 1x, 16x and 256x the paths (half a minute on the CPU: `make test-all`)."""
    src = _scene_file(tmp_path)
    paths, errs = [100_000, 1_600_000, 25_600_000], []
    for p in paths:
        out = tmp_path / f"run{p}"
        run_cli("pipeline.run", "stages=[trace,gt]", f"scenes.file={src}", f"paths.out={out}", *NO_SETS,
                f"gt.paths={p}", f"gt.paths_per_pass={p // 16}", "gt.initial_radius_px=3")
        img, _, gb = _gt(out)
        pos = gb["position.XYZ"].reshape(-1, 3).astype(np.float64)
        want = analytic_floor_radiance(pos[:, 0], pos[:, 2])
        errs.append(float((np.abs(img["RGB"].reshape(-1, 3)[:, 0] - want) / want).mean()))
    slope = np.polyfit(np.log(paths), np.log(errs), 1)[0]
    print("mean relative error", errs, "slope", slope)
    assert slope < -0.25, (errs, slope)
    assert errs[-1] < 0.01, errs


def test_gt_ignores_a_corrupt_checkpoint_and_says_so(tmp_path):
    src = _scene_file(tmp_path)
    common = (f"scenes.file={src}", *NO_SETS, "gt.paths=40000", "gt.paths_per_pass=20000",
              f"paths.out={tmp_path / 'run'}")
    run_cli("pipeline.run", "stages=[trace]", *common)
    ckpt = tmp_path / "run" / "scenes" / "mirror_closed_form" / "gt_state.npz"
    ckpt.write_bytes(b"not a checkpoint")
    proc = run_cli("pipeline.gt", *common)
    assert "gt_state.npz is damaged or from another G-buffer; starting over" in proc.stdout
    _, header, _ = _gt(tmp_path / "run")
    assert header["n_emitted"] == "40000" and not ckpt.exists()


def test_half_paths_image_survives_the_checkpoint(tmp_path):
    """A run killed after half its paths resumes with the half-paths image it had taken: the
    stage's checkpoint file keeps everything ``GroundTruth.to_dict`` holds (the library checks the
    arrays, tests/density/test_groundtruth.py); a damaged half image makes the checkpoint count as
    damaged (None: the scene starts over)."""
    from types import SimpleNamespace

    import warp as wp

    from dpm_core.density import GroundTruth
    from pipeline.gt import _load_checkpoint, _save_checkpoint

    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-1, 1, (50, 1)), np.zeros((50, 1)), rng.uniform(-1, 1, (50, 1))].astype(np.float32)
    up = np.tile(np.float32([0, 1, 0]), (50, 1))

    def trace(n, seed, p):
        r = np.random.default_rng(seed)
        pos = np.c_[r.uniform(-1, 1, (n, 1)), np.zeros((n, 1)), r.uniform(-1, 1, (n, 1))].astype(np.float32)
        a = lambda x: wp.array(x, dtype=wp.vec3, device="cpu")  # noqa: E731
        return SimpleNamespace(position=a(pos), flux=a(np.ones((n, 3), np.float32)), normal=a(np.tile(up[:1], (n, 1))))

    kw = dict(device="cpu", trace=trace, seed_of_pass=lambda p: p)
    gt = GroundTruth(pts, up, 0.3, alpha=2 / 3, total_paths=4000, paths_per_pass=1000, max_stored=5, **kw)
    for _ in range(3):
        gt.step()
        gt.record_half(np.ones(3))
    assert gt.half_emitted == 2000 and gt.half_image.shape == (50, 3)
    ckpt = tmp_path / "gt_state.npz"
    rows = [[2, 3000, 3000, 0.3, 0.1, 1.5]]
    _save_checkpoint(ckpt, gt, rows, "k")
    back, back_rows = _load_checkpoint(ckpt, "k", **kw)
    assert back.half_emitted == 2000 and np.array_equal(back.half_image, gt.half_image) and back_rows == rows
    gt.half_image = np.zeros((49, 3))
    _save_checkpoint(ckpt, gt, rows, "k")
    assert _load_checkpoint(ckpt, "k", **kw) is None
