"""Damaged artifacts: every artifact type truncated, bit-flipped, replaced by a valid file of
other content, or deleted. A rerun either fails with a one-line error naming the file or redoes
the work and ends with exactly the undamaged result -- never exit 0 with a changed result.

Stages run in-process through the same compose + validate as their entry points (the CLI's
exit 2 for these errors is tested in tests/pipeline/test_*_stage.py)."""

from __future__ import annotations

import hashlib
import importlib
import os
import shutil
import socket
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from dpm_core.errors import InputError
from pipeline import config
from pipeline.stage import CONF_DIR, register_configs

TINY = ("device=cpu", "procedural.count=1", "procedural.width=12", "procedural.height=12",
        "procedural.max_shapes=2", "procedural.max_lights=1", "trace.sets.train.paths=4000",
        "trace.sets.train.seeds=1", "trace.sets.eval.paths=3000", "trace.sets.eval.seeds=1",
        "gt.paths=40000", "gt.paths_per_pass=10000", "gt.checkpoint_every_s=0")


def run_stages(out: Path, *overrides: str, stages=("scenes", "trace", "gt")) -> None:
    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=[*TINY, f"paths.out={out}", *overrides])
    cfg = config.validate(cfg)
    for s in stages:
        importlib.import_module(f"pipeline.{s}").run(cfg)


def digests(out: Path) -> dict[str, str]:
    d = next((out / "scenes").iterdir())
    files = [d / "scene.yaml", d / "gbuffer.exr", d / "gt.exr", *sorted((d / "photons").glob("*.parquet"))]
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    out = tmp_path_factory.mktemp("baseline") / "run"
    run_stages(out)
    return out, digests(out)


def _artifact(out: Path, kind: str) -> Path:
    d = next((out / "scenes").iterdir())
    if kind == "photons":
        return sorted((d / "photons").glob("*.parquet"))[0]
    return d / kind


def _other(out: Path, kind: str) -> Path:
    """A valid file of the same type with other content."""
    d = next((out / "scenes").iterdir())
    return {"scene.yaml": Path(__file__).resolve().parents[2] / "data" / "scenes" / "rings.yaml",
            "gbuffer.exr": d / "gt.exr", "gt.exr": d / "gbuffer.exr",
            "photons": sorted((d / "photons").glob("*.parquet"))[1]}[kind]


def _damage(path: Path, how: str, other: Path) -> None:
    data = path.read_bytes()
    if how == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif how == "flip":
        i = len(data) // 2
        path.write_bytes(data[:i] + bytes([data[i] ^ 0x40]) + data[i + 1:])
    elif how == "replace":
        shutil.copyfile(other, path)
    else:
        path.unlink()


@pytest.mark.parametrize("how", ["truncate", "flip", "replace", "delete"])
@pytest.mark.parametrize("kind", ["scene.yaml", "gbuffer.exr", "photons", "gt.exr"])
def test_damaged_artifact_is_redone_or_refused(baseline, tmp_path, kind, how):
    src, want = baseline
    out = tmp_path / "run"
    shutil.copytree(src, out)
    target = _artifact(out, kind)
    _damage(target, how, _other(out, kind))
    try:
        run_stages(out)
    except InputError as e:
        msg = str(e)
        assert "\n" not in msg and str(target.name) in msg, msg
        return
    assert digests(out) == want   # a correct redo


@pytest.mark.parametrize("kind", ["gbuffer.exr", "photons"])
def test_a_later_stage_refuses_a_changed_input(baseline, tmp_path, kind):
    """gt (or any reader) never uses an input that differs from what its producer wrote."""
    src, _ = baseline
    out = tmp_path / "run"
    shutil.copytree(src, out)
    target = _artifact(out, kind)
    _damage(target, "replace", _other(out, kind))
    if kind == "gbuffer.exr":
        with pytest.raises(InputError, match=f"{target}: changed since stage trace wrote it"):
            run_stages(out, "force=true", stages=("gt",))
    else:
        from pipeline.stage import Stage, verify_inputs
        register_configs()
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            cfg = config.validate(compose("config", overrides=[*TINY, f"paths.out={out}"]))
        with pytest.raises(InputError, match="changed since stage trace wrote it"):
            verify_inputs(Stage("shard", cfg, {}), target.parent.parent.name, {"photons": target})


def test_deleted_scene_file_is_an_error_not_a_silent_skip(baseline, tmp_path):
    src, _ = baseline
    out = tmp_path / "run"
    shutil.copytree(src, out)
    target = _artifact(out, "scene.yaml")
    target.unlink()
    with pytest.raises(InputError, match=f"{target}: missing, but .* records the scene"):
        run_stages(out, stages=("trace",))


@pytest.mark.parametrize("how", ["truncate", "flip", "garbage", "missing_array", "wrong_shape"])
def test_damaged_checkpoint_starts_over_to_the_same_image(baseline, tmp_path, how):
    import numpy as np

    src, want = baseline
    out = tmp_path / "run"
    shutil.copytree(src, out)
    d = _artifact(out, "gt.exr").parent
    # an interrupted run: the time budget stops gt after its first pass and keeps the checkpoint
    run_stages(out, "force=true", "gt.time_budget_s=1e-9", stages=("gt",))
    ckpt = d / "gt_state.npz"
    assert ckpt.exists()
    if how in ("truncate", "flip"):
        _damage(ckpt, how, ckpt)
    elif how == "garbage":
        ckpt.write_bytes(os.urandom(4096))
    else:
        with np.load(ckpt) as z:
            arrays = {k: z[k] for k in z.files}
        if how == "missing_array":
            arrays.pop("radius")
        else:
            arrays["radius"] = arrays["radius"][:-1]
        np.savez(ckpt, **arrays)
    run_stages(out, stages=("gt",))
    assert digests(out) == want
    assert not ckpt.exists()


def test_stopped_checkpoint_of_another_gt_config_is_refused_not_replaced(baseline, tmp_path):
    """A stopped ground truth may hold hours of passes: a rerun under another gt configuration
    names the file and the field and keeps it byte for byte; the original configuration then
    finishes it to the undamaged image, and force=true would start over."""
    from pipeline.errors import UserError

    src, want = baseline
    out = tmp_path / "run"
    shutil.copytree(src, out)
    ckpt = _artifact(out, "gt.exr").parent / "gt_state.npz"
    run_stages(out, "force=true", "gt.time_budget_s=1e-9", stages=("gt",))
    before = ckpt.read_bytes()
    with pytest.raises(UserError, match=r"gt_state\.npz: key: .*another gt configuration.*force=true"):
        run_stages(out, "gt.alpha=0.6", stages=("gt",))
    assert ckpt.read_bytes() == before
    run_stages(out, stages=("gt",))
    assert digests(out) == want and not ckpt.exists()


def test_killed_runs_temporaries_are_cleaned_live_ones_kept(baseline, tmp_path):
    src, _ = baseline
    out = tmp_path / "run"
    shutil.copytree(src, out)
    d = _artifact(out, "gt.exr").parent
    host = socket.gethostname().replace("-", "_")
    dead = d / f".gt.exr.tmp-{host}-{2**22 + 12345}-abcd.exr"   # above Linux's default pid_max
    live = d / f".gt.exr.tmp-{host}-{os.getpid()}-efgh.exr"
    foreign = d / ".gt.exr.tmp-otherhost-1-ijkl.exr"
    for p in (dead, live, foreign):
        p.write_bytes(b"x" * 100)
    run_stages(out, stages=("gt",))
    assert not dead.exists() and live.exists() and foreign.exists()
