"""Stages evaluate + report on a tiny real run folder: the glass-ball scene at 24x24 through the
real trace and gt stages (in-process, the same compose + validate as the entry points), every
classical method plus a learned one registered through the plugin hook, two time and two photon
budgets; then the report built from it."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from dpm_core.errors import InputError
from dpm_core.eval import methods as M
from dpm_core.eval import summary
from dpm_core.io import read_exr
from pipeline import config
from pipeline.stage import CONF_DIR, register_configs

ROOT = Path(__file__).resolve().parents[2]
EVAL = {"methods": ["pm_uniform", "pm_cone", "pm_epanechnikov", "ppm", "sppm", "appm", "unit"], "k": [8],
        "time_budgets_s": [0.01, 0.04], "photon_budgets": [2000, 8000], "calibration_paths": 20000,
        "pass_paths": 4000, "max_passes": 8, "plugins": ["test_evaluate_stage:register_unit"]}


def register_unit(evaluate_cfg) -> None:
    """A learned method with unit weights (exactly uniform PM at its K): the plugin hook's test."""
    M.register_learned("unit", lambda f, mask, **kw: np.ones(mask.shape, np.float32), k=int(evaluate_cfg.k[0]))


def make_cfg(out: Path, scene: Path, evaluate: dict | None = None, report: dict | None = None):
    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=["device=cpu", f"paths.out={out}", f"scenes.file={scene}",
                                           "trace.sets.train.seeds=0", "trace.sets.eval.seeds=0",
                                           "gt.paths=400000", "gt.paths_per_pass=20000"])
    # The evaluate/report settings of the test merged in, then typed and range-checked as at start-up
    cfg = OmegaConf.to_container(config.validate(cfg))
    cfg["evaluate"] = {**cfg.get("evaluate", {}), **(evaluate if evaluate is not None else EVAL)}
    cfg["report"] = {**cfg.get("report", {}), **(report or {"inset_px": 8})}
    return config.validate(OmegaConf.create(cfg))


def run(cfg, *stages: str) -> None:
    import importlib

    for s in stages:
        importlib.import_module(f"pipeline.{s}").run(cfg)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    src = yaml.safe_load((ROOT / "data" / "scenes" / "glass_ball.yaml").read_text())
    src["camera"]["width"] = src["camera"]["height"] = 24
    scene = root / "glass_ball.yaml"
    scene.write_text(yaml.safe_dump(src))
    out = root / "run"
    cfg = make_cfg(out, scene)
    try:
        run(cfg, "trace", "gt", "evaluate", "report")
    finally:
        M.unregister_learned("unit")
    return out, scene


def test_metrics_table(tiny):
    out, _ = tiny
    rows = pq.read_table(out / "eval" / "metrics.parquet").to_pylist()
    csv = pacsv.read_csv(out / "eval" / "metrics.csv").to_pylist()
    assert len(rows) == len(csv) == 7 * 4                     # methods x budgets, one scene
    assert {r["method"] for r in rows} == {"pm_uniform_k8", "pm_cone_k8", "pm_epanechnikov_k8", "ppm", "sppm",
                                          "appm", "unit"}
    for r in rows:
        assert r["relmse"] >= 0 and 0 < r["flip"] <= 1 and r["ssim"] <= 1 and math.isfinite(r["psnr"])
        assert r["t_total"] == pytest.approx(r["t_trace"] + r["t_search"] + r["t_estimate"])
        assert min(r["t_trace"], r["t_search"], r["t_estimate"]) >= 0 and not r["clipped"]
        if r["budget_kind"] == "photons" and r["family"] != "progressive":
            # paths from the calibration's photons per path (20k-path trace: ~2% noise)
            assert abs(r["photons"] / r["budget"] - 1) < 0.15, r
    by = {(r["method"], r["budget_kind"], r["budget"]): r for r in rows}
    for (m, kind, b), r in by.items():
        if m == "unit":   # w = 1 is exactly the uniform kernel at the same K and photons
            assert r["relmse"] == pytest.approx(by[("pm_uniform_k8", kind, b)]["relmse"], rel=1e-5)
    # The images: radiance EXR matches the metrics' input (relMSE recomputed from the files).
    d = out / "scenes" / "glass_ball"
    gt = read_exr(d / "gt.exr", ["RGB"])[0]["RGB"]
    mask = read_exr(d / "gbuffer.exr", ["mask.Y"])[0]["mask.Y"] > 0.5
    r = rows[0]
    img = read_exr(out / "eval" / "glass_ball" / f"{r['image']}.exr", ["RGB"])[0]["RGB"]
    from dpm_core.eval.metrics import relmse

    assert relmse(img, gt, mask) == pytest.approx(r["relmse"], rel=1e-5)
    for r in rows:
        for suffix in (".exr", ".png", "_err.png"):
            assert (out / "eval" / "glass_ball" / f"{r['image']}{suffix}").is_file()


def test_report_builds_and_links_resolve(tiny):
    out, _ = tiny
    md = (out / "eval" / "report.md").read_text()
    for heading in ("## Summary", "## Scene glass_ball", "### Ground truth convergence", "### Equal photons",
                    "### Equal time (measured", "### Equal time (interpolated", "### Equal quality", "### Images",
                    "## Hardware and packages"):
        assert heading in md
    assert "Reference method: **unit**, the best learned method" in md
    assert "flip-evaluator" in md and "scikit-image" in md
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert {"glass_ball/curves.png", "glass_ball/grid.png"} <= set(links)
    for link in links:
        assert (out / "eval" / link).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    html = (out / "eval" / "report.html").read_text()
    assert html.count("<table>") == md.count("\n|---")       # same tables
    assert "<b>unit</b>" in html


def test_report_of_a_stopped_evaluation_still_names_code_and_device(tiny, tmp_path):
    """An evaluate run stopped after some scenes has no stage manifest; the report then takes the
    code version and hardware from the finished scenes' records and says the run stopped."""
    import shutil

    out, scene = tiny
    md = (out / "eval" / "report.md").read_text()
    assert "(code ?" not in md and "device cpu: " in md and "stopped before its end" not in md
    run2 = tmp_path / "run"
    shutil.copytree(out, run2)
    (run2 / "stages" / "evaluate" / "_manifest.json").unlink()
    run(make_cfg(run2, scene), "report")
    md2 = (run2 / "eval" / "report.md").read_text()
    head = md2.split("\n\n")[1]
    assert "(code ?" not in head and "device cpu: " in head and "stopped before its end" in head, head
    assert md2.split("## Summary")[1] == md.split("## Summary")[1]   # the same tables and text


def test_rerun_skips_and_keeps_the_table(tiny, capsys):
    out, scene = tiny
    before = (out / "eval" / "metrics.csv").read_bytes()
    cfg = make_cfg(out, scene)
    try:
        run(cfg, "evaluate")
    finally:
        M.unregister_learned("unit")
    assert "0 evaluated, 1 up to date" in capsys.readouterr().out
    assert (out / "eval" / "metrics.csv").read_bytes() == before


def test_tables_keep_the_scenes_of_earlier_runs(tiny, tmp_path):
    """A run on one scenes.file adds to eval/metrics.csv and eval/timing.csv: the scenes an
    earlier run evaluated (here a copy, renamed) stay in both tables while their gt.exr exists."""
    import shutil

    out, scene = tiny
    run2 = tmp_path / "run"
    shutil.copytree(out, run2)
    shutil.copytree(run2 / "scenes" / "glass_ball", run2 / "scenes" / "other")
    ev = run2 / "eval"
    shutil.copytree(ev / "glass_ball", ev / "other")
    for name in ("metrics", "timing"):
        t = pq.read_table(ev / "other" / f"{name}.parquet")
        pq.write_table(t.set_column(t.schema.get_field_index("scene"), "scene",
                                    pa.array(["other"] * len(t))), ev / "other" / f"{name}.parquet")
    cfg = make_cfg(run2, scene)
    try:
        run(cfg, "evaluate")
    finally:
        M.unregister_learned("unit")
    metrics = pacsv.read_csv(ev / "metrics.csv").to_pylist()
    assert {r["scene"] for r in metrics} == {"glass_ball", "other"}
    assert [r["scene"] for r in pacsv.read_csv(ev / "timing.csv").to_pylist()] == ["glass_ball", "other"]
    (run2 / "scenes" / "other" / "gt.exr").unlink()       # its ground truth gone: out of both tables
    cfg = make_cfg(run2, scene)
    try:
        run(cfg, "evaluate")
    finally:
        M.unregister_learned("unit")
    assert {r["scene"] for r in pacsv.read_csv(ev / "metrics.csv").to_pylist()} == {"glass_ball"}
    assert [r["scene"] for r in pacsv.read_csv(ev / "timing.csv").to_pylist()] == ["glass_ball"]


def test_an_image_too_small_for_ssim_or_without_shading_points_is_refused_before_any_tracing(tmp_path, capsys):
    """A 2x2 camera: SSIM's smallest window does not fit; a camera that sees no surface: no metric
    is defined. Each error names the G-buffer and comes before the scene's photons are traced."""
    src = yaml.safe_load((ROOT / "data" / "scenes" / "glass_ball.yaml").read_text())
    src["camera"]["width"] = src["camera"]["height"] = 2
    scene = tmp_path / "glass_ball.yaml"
    scene.write_text(yaml.safe_dump(src))
    out = tmp_path / "run"
    run(make_cfg(out, scene), "trace", "gt")
    with pytest.raises(InputError, match=re.escape("gbuffer.exr: 2x2 pixels: SSIM needs at least 3x3 (leave ssim "
                                                   "out of evaluate.metrics)")):
        run(make_cfg(out, scene, {**EVAL, "methods": ["ppm"], "plugins": []}), "evaluate")
    assert not (out / "eval" / "glass_ball").exists()
    run(make_cfg(out, scene, {**EVAL, "methods": ["ppm"], "plugins": [], "metrics": ["relmse", "psnr"]}), "evaluate")
    assert (out / "eval" / "metrics.parquet").is_file()

    # the camera outside the room, looking away: no shading point at all
    src["camera"].update(width=4, height=4, eye=[0.0, 2.0, 50.0], look_at=[0.0, 2.0, 100.0])
    scene.write_text(yaml.safe_dump(src))
    out = tmp_path / "away"
    capsys.readouterr()
    run(make_cfg(out, scene), "trace", "gt")
    assert "glass_ball: no lit shading point (a black image), change over the last doubling not measured" in \
        "".join(capsys.readouterr())
    with pytest.raises(InputError, match=re.escape("gbuffer.exr: mask: no shading points (the camera sees no "
                                                   "surface); nothing to evaluate")):
        run(make_cfg(out, scene, {**EVAL, "methods": ["ppm"], "plugins": []}), "evaluate")


def test_bad_config_and_missing_inputs(tiny, tmp_path):
    out, scene = tiny
    cases = [({**EVAL, "methods": ["pm_gauss"]}, "evaluate.methods: unknown method 'pm_gauss'"),
             ({**EVAL, "k": [0]}, "evaluate.k: every entry"),
             ({**EVAL, "metrics": ["mse"]}, "evaluate.metrics: unknown"),
             ({**EVAL, "plugins": ["no_such_module:f"]}, "evaluate.plugins: cannot load"),
             ({**EVAL, "radius_px": -1.0}, "evaluate.radius_px: must be in (0, 1e+06], got -1.0"),
             ({**EVAL, "max_pases": 3}, "evaluate.max_pases")]
    try:
        for ev, msg in cases:
            with pytest.raises(InputError, match=re.escape(msg)):
                run(make_cfg(out, scene, ev), "evaluate")
    finally:
        M.unregister_learned("unit")
    with pytest.raises(InputError, match=re.escape("report.metric: expected one of")):
        run(make_cfg(out, scene, report={"metric": "mse"}), "report")
    with pytest.raises(InputError, match="report.reference: reference method 'dpm'"):
        run(make_cfg(out, scene, report={"reference": "dpm"}), "report")
    fresh = tmp_path / "fresh"
    with pytest.raises(InputError, match="metrics.parquet: missing"):
        run(make_cfg(fresh, scene), "report")
    with pytest.raises(InputError, match="no scene has gt.exr"):
        run(make_cfg(fresh, scene, {**EVAL, "plugins": [], "methods": ["ppm"]}), "trace", "evaluate")


def test_reference_falls_back_to_the_best_classical_method():
    rows = [{"method": m, "family": f, "budget_kind": "photons", "budget": b, "photons": b, "t_total": b / 1e4,
             "relmse": e * (b / 1e3) ** -0.5} for m, f, e in (("pm_a", "pm", 2.0), ("ppm", "progressive", 1.0))
            for b in (1e3, 4e3, 16e3)]
    ref, why = summary.pick_reference(rows, "relmse")
    assert ref == "ppm" and "no learned method" in why
    q = summary.equal_quality(rows, "ppm", "relmse")
    # pm_a = 2x ppm's error on a slope -1/2 law: it needs 4x the photons for the same error.
    assert q[-1]["photons"]["pm_a"][0] == ">" and q[0]["photons"]["pm_a"][2] == pytest.approx(4.0)


@pytest.mark.integration
@pytest.mark.skipif("evaluate" not in config.GROUPS, reason="evaluate/report not registered in pipeline.config yet")
def test_cli_bad_values_exit_2_with_one_line(tiny):
    import subprocess
    import sys

    out, scene = tiny
    for override, msg in (("evaluate.k=[0]", "error: evaluate.k: every entry must be a finite number > 0, got 0"),
                          ("+evaluate.bogus=1", "error: evaluate.bogus: unknown key"),
                          ("report.metric=mse", "error: report.metric: expected one of"),
                          ("evaluate.fused_kernel=cuda", "error: evaluate.fused_kernel: expected one of")):
        stage = "report" if override.startswith("report") else "evaluate"
        p = subprocess.run([sys.executable, "-m", f"pipeline.{stage}", "device=cpu", f"paths.out={out}",
                            f"scenes.file={scene}", override], cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert p.returncode == 2, (override, p.stderr[-2000:])
        assert p.stderr.strip().splitlines()[-1].startswith(msg), (override, p.stderr[-2000:])


def test_phase_split_is_written_and_adds_up(tiny):
    """eval/timing.csv: one row per scene, every phase, each piece of work counted once, so the
    phases add up to no more than the scene's recorded wall time."""
    import json

    out, _ = tiny
    rows = pacsv.read_csv(out / "eval" / "timing.csv").to_pylist()
    assert [r["scene"] for r in rows] == ["glass_ball"]
    from pipeline.evaluate import PHASES

    t = rows[0]
    assert set(PHASES) <= set(t) and all(t[p] >= 0 for p in PHASES) and t["trace"] > 0 and t["search"] > 0
    rec = json.loads((out / "scenes" / "glass_ball" / "_manifest.json").read_text())["evaluate"]
    critical = sum(t[p] for p in PHASES if p != "metrics_images_cpu")
    assert rec["timing"] == {p: pytest.approx(t[p], abs=1e-4) for p in PHASES}
    assert critical <= rec["wall_s"] + 1e-3
    assert t["metrics_images_cpu"] <= t["metrics_images"] + 1e-3     # inline on the CPU: the same work


def test_worker_processes_give_the_same_rows_and_images(tiny, tmp_path):
    """evaluate.workers moves scoring and image files to other processes: the rows (times aside)
    and the image bytes are those of scoring inline."""
    import shutil

    out, scene = tiny
    got = {}
    for workers in (0, 2):
        dst = tmp_path / f"w{workers}"
        shutil.copytree(out / "scenes", dst / "scenes")
        cfg = make_cfg(dst, scene, {**EVAL, "methods": ["pm_cone", "appm"], "time_budgets_s": [],
                                    "photon_budgets": [3000], "calibration_s": 0.0, "workers": workers})
        run(cfg, "evaluate")
        rows = pq.read_table(dst / "eval" / "metrics.parquet").to_pylist()
        files = {p.name: p.read_bytes() for p in (dst / "eval" / "glass_ball").glob("*.png")}
        got[workers] = ([{k: v for k, v in r.items() if not k.startswith("t_")} for r in rows], files)
    assert got[0][0] == got[2][0] and len(got[0][0]) == 2
    assert got[0][1] == got[2][1] and len(got[0][1]) == 1 + 2 * 2


def _sleep(s):
    import time

    time.sleep(s)


def test_a_stop_does_not_wait_for_queued_scoring(tiny, tmp_path, monkeypatch):
    """A stop (SIGINT from a time limit) mid-scene ends the stage at once: the stopped scene's
    scoring still queued in the worker processes is dropped, not waited for (an H200 run waited
    70-100 s and lost its report)."""
    import shutil
    import time

    from pipeline import evaluate

    out, scene = tiny
    dst = tmp_path / "stop"
    shutil.copytree(out / "scenes", dst / "scenes")
    cfg = make_cfg(dst, scene, {**EVAL, "methods": ["pm_cone"], "time_budgets_s": [], "photon_budgets": [3000],
                                "calibration_s": 0.0, "workers": 1})

    def stopped(stage, todo, e, settings, methods, pool, hw):
        for _ in range(4):
            pool.submit(_sleep, 30)   # one running, three queued
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate, "_run_scenes", stopped)
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        evaluate.run(cfg)
    assert time.monotonic() - t0 < 25    # not the 4 x 30 s the queue holds
