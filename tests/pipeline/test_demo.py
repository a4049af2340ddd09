"""`make demo` in miniature: the embedded smoke experiment through the real runner."""

import json

import pytest

from pipeline_helpers import run_cli
from dpm_core.io.exr import read_exr
from dpm_core.io.photons import read_photons

pytestmark = pytest.mark.integration  # runs the real CLI in subprocesses


def test_smoke_experiment_end_to_end(tmp_path):
    run_cli("pipeline.run", "experiment=smoke", f"paths.out={tmp_path}")
    scenes = sorted((tmp_path / "scenes").iterdir())
    assert len(scenes) == 3
    for d in scenes:
        rec = json.loads((d / "_manifest.json").read_text())
        assert set(rec) == {"scenes", "trace", "gt", "shard", "evaluate"}
        for f in ("scene.yaml", "gbuffer.exr", "preview.png", "gt.exr", "gt_preview.png", "gt_convergence.csv"):
            assert (d / f).is_file(), f
        assert not (d / "gt_state.npz").exists()
        gt, header = read_exr(d / "gt.exr", ["RGB", "radius.Y", "count.Y"])
        assert int(header["n_emitted"]) == 400_000
        assert (gt["RGB"] >= 0).all() and gt["RGB"].max() > 0   # every smoke scene has a caustic
        for files in rec["trace"]["photon_sets"].values():
            for f in files:
                assert read_photons(d / f).n_emitted == 20_000
    shards = sorted((tmp_path / "shards").glob("*/*.parquet"))
    assert len(shards) == 3                                  # one file per scene at smoke size
    model = tmp_path / "models" / "dpm_k16"
    for f in ("model.safetensors", "train_log.csv", "loss_curve.png", "_manifest.json"):
        assert (model / f).is_file(), f
    report = (tmp_path / "eval" / "report.md").read_text()
    assert "dpm_k16" in report                                   # the trained DPM was evaluated
    assert (tmp_path / "eval" / "metrics.csv").is_file()
    for stage in ("scenes", "trace", "gt", "shard", "evaluate", "report"):
        assert (tmp_path / "stages" / stage / "_manifest.json").is_file()
    # The demo is resumable: a second run does nothing.
    again = run_cli("pipeline.run", "experiment=smoke", f"paths.out={tmp_path}")
    assert "0 traced, 3 up to date" in again.stdout and "0 complete, 0 stopped by gt.time_budget_s, 3 up to date" in again.stdout
    assert "0 sharded, 3 up to date" in again.stdout and "0 evaluated, 3 up to date" in again.stdout
