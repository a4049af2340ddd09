"""Stage shard through the real CLI on a smoke run: schema, counts, estimates from the rows, a
rerun that skips, and a SIGKILL mid-stage + rerun that gives the same bytes."""

import json
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from pipeline_helpers import ROOT, run_cli
from dpm_core.density import uniform_estimate
from dpm_core.io import read_exr
from dpm_core.io.shards import open_shard, read_shard
from dpm_core.nn.data import ShardDataset, ShardLoader

SMOKE = ("experiment=smoke", "procedural.count=2", "shard.points_per_scene=64", "shard.k_max=16")
# a smaller smoke run than the demo's: 2 scenes, 1 train + 1 eval photon set, 1e5 gt paths
RUN = ("experiment=smoke", "procedural.count=2", "trace.sets.train.seeds=1", "gt.paths=100000")
SETS_PER_SCENE = 2


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """scenes + trace + gt of the smoke experiment, made once; tests copy it."""
    out = tmp_path_factory.mktemp("smoke") / "run"
    run_cli("pipeline.run", *RUN, "stages=[scenes,trace,gt]", f"paths.out={out}")
    return out


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def _files(out):
    return sorted(p.relative_to(out) for p in (out / "shards").rglob("*.parquet"))


def test_shard_stage_schema_counts_and_estimates(smoke_run, tmp_path):
    out = _copy(smoke_run, tmp_path / "run")
    run_cli("pipeline.shard", *SMOKE, f"paths.out={out}")
    scenes = sorted(p.name for p in (out / "scenes").iterdir())
    files = _files(out)
    assert len(files) == len(scenes) and all(f.parts[1] in ("train", "val", "test") for f in files)
    total = 0
    for f in files:
        _, info = open_shard(out / f)
        assert info.k_max == 16 and max(info.row_groups) <= 256
        rows = read_shard(out / f)
        sid = rows["scene_id"][0]
        assert f.name == f"part-{sid}-0.parquet" and (rows["scene_id"] == sid).all()
        rec = json.loads((out / "scenes" / sid / "_manifest.json").read_text())
        assert rec["shard"]["rows"] == len(rows["radius"]) == 64 * SETS_PER_SCENE
        assert rec["shard"]["split"] == f.parts[1]
        total += len(rows["radius"])
        # ground truth and G-buffer values are those of the recorded pixel
        gt, _ = read_exr(out / "scenes" / sid / "gt.exr", ["RGB"])
        r, c = rows["pixel"].T
        np.testing.assert_array_equal(rows["gt"], gt["RGB"][r, c])
        assert (rows["n_emitted"] == 20_000).all() and rows["features"].dtype == np.float16
        # weights: mean 1 over each photon set's sample of the scene
        for name in np.unique(rows["photon_set"]):
            np.testing.assert_allclose(rows["weight"][rows["photon_set"] == name].mean(), 1.0, rtol=1e-5)
        # the row alone gives the classical estimate: uniform kernel with the kNN bandwidth
        full = rows["valid"] == 16
        E = uniform_estimate(rows["flux"][full], rows["distance"][full].astype(np.float64) ** 2, 20_000)
        mine = rows["flux"][full].astype(np.float64).sum(1) / (20_000 * np.pi * rows["radius"][full, None] ** 2.0)
        np.testing.assert_allclose(E, mine, rtol=1e-5)
        assert np.isfinite(rows["features"]).all() and np.abs(rows["features"]).max() <= 1
    manifest = json.loads((out / "stages" / "shard" / "_manifest.json").read_text())
    assert sum(manifest["rows_written"].values()) == total == 64 * SETS_PER_SCENE * len(scenes)
    # the loader streams the stage's output
    ds = ShardDataset(out / "shards" / files[0].parts[1], batch_size=32, k=(4, 16))
    batches = list(ShardLoader(ds, device="cpu"))   # unpacked on the training device
    assert len(batches) == len(ds) > 0 and all(b.features.shape[1] == b.k for b in batches)
    again = run_cli("pipeline.shard", *SMOKE, f"paths.out={out}")
    assert f"0 sharded, {len(scenes)} up to date" in again.stdout


def test_kill_mid_stage_and_rerun_gives_identical_shards(smoke_run, tmp_path):
    clean = _copy(smoke_run, tmp_path / "clean")
    killed = _copy(smoke_run, tmp_path / "killed")
    run_cli("pipeline.shard", *SMOKE, f"paths.out={clean}")
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.shard", *SMOKE, f"paths.out={killed}"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    manifests = list((killed / "scenes").glob("*/_manifest.json"))
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and not any(
            "shard" in json.loads(m.read_text()) for m in manifests):
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    recorded = [m for m in manifests if "shard" in json.loads(m.read_text())]
    if proc.returncode != -signal.SIGKILL or len(recorded) == len(manifests):
        # finished before the kill landed: undo the last scene's record so the rerun still resumes
        m = manifests[-1]
        rec = json.loads(m.read_text())
        rec.pop("shard", None)
        m.write_text(json.dumps(rec))
    resumed = run_cli("pipeline.shard", *SMOKE, f"paths.out={killed}")
    assert "up to date" in resumed.stdout
    assert _files(clean) == _files(killed)
    for f in _files(clean):
        assert (clean / f).read_bytes() == (killed / f).read_bytes(), f


def test_train_with_an_empty_split_says_where_the_scenes_went(smoke_run, tmp_path):
    """Every scene hashed to val: train's error names the split counts, not "run shard first"."""
    out = _copy(smoke_run, tmp_path / "run")
    split = ("shard.split.train=0", "shard.split.val=1", "shard.split.test=0")
    run_cli("pipeline.shard", *SMOKE, *split, f"paths.out={out}")
    p = run_cli("pipeline.train", *SMOKE, *split, f"paths.out={out}", "k=8", check=False)
    assert p.returncode == 2, p.stderr[-2000:]
    assert p.stderr.strip().splitlines()[-1] == (
        f"error: {out / 'shards' / 'train'}: no shard files: the shard stage put 0 scenes in train, 2 in val "
        "and 0 in test (shard.split, by a hash of the scene id; hand-authored scenes are test only): use more "
        "scenes (procedural.count) or other shard.split fractions")


def test_split_is_by_scene_hash_and_hand_authored_scenes_are_test():
    from omegaconf import OmegaConf
    from pipeline.shard import split_of
    s = OmegaConf.create({"split": {"train": 0.8, "val": 0.1, "test": 0.1, "seed": 0}})
    ids = [f"p0_{i:05d}" for i in range(4000)]
    got = [split_of(i, s) for i in ids]
    assert abs(got.count("train") / 4000 - 0.8) < 0.03 and abs(got.count("val") / 4000 - 0.1) < 0.02
    assert got == [split_of(i, s) for i in ids]                          # stable
    assert got != [split_of(i, OmegaConf.merge(s, {"split": {"seed": 1}})) for i in ids]
    assert {split_of(n, s) for n in ("glass_ball", "rings", "p0_1x", "water_pool")} == {"test"}
