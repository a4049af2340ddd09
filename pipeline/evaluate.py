"""Stage ``evaluate``: every method at every photon budget on every scene with ground truth.

Reads ``scene.yaml``, ``gbuffer.exr`` and ``gt.exr`` of each scene (scenes without ``gt.exr`` are
left out, and said so). Per scene: compile (untimed warm-up), calibrate the tracer (paths/s and
stored photons/path on this device), turn ``evaluate.time_budgets_s`` and
``evaluate.photon_budgets`` into emitted paths, then for each budget run the methods of
``evaluate.methods`` (:mod:`dpm_core.eval.methods`) on the same device and score them against the
ground truth (:mod:`dpm_core.eval.metrics`: relMSE, PSNR, SSIM, HDR-FLIP over shading points).

Writes ``eval/<scene>/metrics.parquet`` and, with ``evaluate.images``, per method and budget
``eval/<scene>/<method>__<budget>.exr`` (RGB radiance), ``.png`` (tone-mapped with the ground
truth's exposure) and ``_err.png`` (per-pixel relMSE, log colour scale); ``eval/<scene>/gt.png``;
then all scenes' rows in ``eval/metrics.parquet`` and ``eval/metrics.csv``. Usage::

    python -m pipeline.evaluate device=cuda evaluate.k=[50,500]
"""

from __future__ import annotations

import glob
import importlib
import math
import os
import platform
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
from omegaconf import DictConfig, OmegaConf

from dpm_core.eval import methods as M
from dpm_core.eval.learned import register_model
from dpm_core.eval.metrics import METRICS, compute_metrics, exposure, relmse_map, tonemap
from dpm_core.io import read_exr, write_exr
from dpm_core.render import build_device_scene
from dpm_core.scene import load_scene
from .artifacts import atomic_path, package_versions
from .config import path_settings
from .errors import UserError
from .images import write_png
from .stage import Stage, derive_seed, entry_point, log, select_scenes, stage_device, verify_inputs

NAME = "evaluate"
EXTRA_PACKAGES = ("scipy", "matplotlib", "scikit-image", "flip-evaluator")


def _settings(cfg: DictConfig, e) -> M.Settings:
    for key in ("k", "time_budgets_s", "photon_budgets"):   # lists: config.validate checks scalars only
        for v in e[key]:
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise UserError(f"evaluate.{key}: every entry must be a finite number > 0, got {v}")
    bad = sorted(set(e.metrics) - set(METRICS))
    if bad:
        raise UserError(f"evaluate.metrics: unknown {bad} (known: {list(METRICS)})")
    if not (len(e.time_budgets_s) or len(e.photon_budgets)):
        raise UserError("evaluate.time_budgets_s/photon_budgets: no budget to evaluate")
    for spec in e.plugins:   # each registers learned methods with dpm_core.eval.methods.register_learned
        mod, _, fn = str(spec).partition(":")
        try:
            getattr(importlib.import_module(mod), fn)(e)
        except (ImportError, AttributeError) as err:
            raise UserError(f"evaluate.plugins: cannot load {spec!r} ({err})") from None
    return M.Settings(ks=tuple(int(k) for k in e.k), pass_paths=int(e.pass_paths), max_passes=int(e.max_passes),
                      radius_px=float(e.radius_px), alpha=float(e.alpha), chunk_paths=int(e.chunk_paths),
                      trace_kw=path_settings(cfg))


def hardware(device: str) -> dict:
    import warp as wp

    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                   if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    from importlib import metadata

    pk = package_versions()
    for name in EXTRA_PACKAGES:
        try:
            pk[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pk[name] = "absent"
    return {"device": device, "device_name": wp.get_device(device).name, "cpu": cpu, "cpu_count": os.cpu_count(),
            "python": platform.python_version(), "platform": platform.platform(), "packages": pk}


def _error_png(emap: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per-pixel relMSE on a log10 colour scale from 1e-4 (black) to 1 (yellow), magma."""
    from matplotlib import colormaps

    t = np.clip((np.log10(np.maximum(emap, 1e-12)) + 4.0) / 4.0, 0.0, 1.0)
    rgb = colormaps["magma"](t)[..., :3]
    return (np.where(mask[..., None], rgb, 0.0) * 255 + 0.5).astype(np.uint8)


def evaluate_scene(stage: Stage, sid: str, e, settings: M.Settings, methods: list[M.Method]) -> tuple[list, list, dict]:
    """Rows (one per method and budget), written files (relative to the run's ``eval/<sid>/``),
    and the calibration record of one scene."""
    d, out = stage.scene_dir(sid), stage.out / "eval" / sid
    scene = load_scene(d / "scene.yaml")
    gb, _ = read_exr(d / "gbuffer.exr", ["position.XYZ", "normal.XYZ", "albedo.RGB", "mask.Y"])
    gt = read_exr(d / "gt.exr", ["RGB"])[0]["RGB"]
    mask = gb["mask.Y"] > 0.5
    if gt.shape[:2] != mask.shape:
        raise UserError(f"{d / 'gt.exr'}: RGB: expected {mask.shape} pixels like gbuffer.exr, got {gt.shape[:2]} "
                        f"(rerun gt)")
    dscene = build_device_scene(scene, stage.device)
    pts = M.Points(gb["position.XYZ"][mask], gb["normal.XYZ"][mask], gb["albedo.RGB"][mask], scene.camera, stage.device)
    M.warm_up(dscene, pts, methods, settings)
    rate, ppp, cal_paths = M.calibrate(dscene, int(e.calibration_paths), derive_seed(stage.cfg.seed, sid, NAME, "cal"),
                                       settings, float(e.calibration_s), int(e.max_paths))
    budgets = [("time", float(t)) for t in e.time_budgets_s] + [("photons", float(p)) for p in e.photon_budgets]
    scale = exposure(gt, mask)
    write_png(out / "gt.png", tonemap(gt, scale, mask))
    files, rows = ["gt.png"], []
    for kind, value in budgets:
        paths = M.budget_paths(kind, value, rate, ppp, int(e.max_paths))
        clipped = paths >= int(e.max_paths)   # more paths than evaluate.max_paths allows
        b = M.Budget(dscene, pts, paths, derive_seed(stage.cfg.seed, sid, NAME, kind, value), settings)
        tag = f"{kind}{value:g}"
        for m in methods:
            r = m.run(b)
            img = M.scatter(r.radiance, mask)
            if not np.isfinite(img).all():
                raise RuntimeError(f"{sid}: {m.name} at {tag} gave non-finite radiance")
            scores = compute_metrics(img, gt, mask, tuple(e.metrics))
            rows.append({"scene": sid, "method": m.name, "family": m.family, "k": r.info.get("k", 0),
                         "passes": r.info.get("passes", 0), "budget_kind": kind, "budget": value,
                         "paths": paths, "clipped": clipped, "photons": r.photons, "t_trace": r.t_trace, "t_search": r.t_search,
                         "t_estimate": r.t_estimate, "t_total": r.t_total, **scores,
                         "image": f"{m.name}__{tag}" if e.images else ""})
            if e.images:
                write_exr(out / f"{m.name}__{tag}.exr", {"RGB": img}, {"method": m.name, "paths": paths})
                write_png(out / f"{m.name}__{tag}.png", tonemap(img, scale, mask))
                write_png(out / f"{m.name}__{tag}_err.png", _error_png(relmse_map(img, gt, mask), mask))
                files += [f"{m.name}__{tag}{s}" for s in (".exr", ".png", "_err.png")]
        log(NAME, f"{sid}: {tag}: {paths} paths{' (clipped at evaluate.max_paths)' if clipped else ''}, {rows[-1]['photons']} photons (last method), "
                  + ", ".join(f"{x['method']} {x['relmse']:.3g}" for x in rows[-len(methods):]))
    _write_table(out / "metrics.parquet", rows)
    return rows, files + ["metrics.parquet"], {"paths_per_s": rate, "photons_per_path": ppp,
                                               "calibration_paths": cal_paths}


def _write_table(path: Path, rows: list[dict], csv: Path | None = None) -> None:
    table = pa.Table.from_pylist(rows)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    if csv is not None:
        with atomic_path(csv) as tmp:
            pacsv.write_csv(table, tmp)


def run(cfg: DictConfig) -> None:
    device = stage_device(cfg)
    e = cfg.evaluate
    settings = _settings(cfg, e)
    learned = []
    for pattern in e.models:   # trained networks: each a learned method at its K (any-K: every evaluate.k)
        files = sorted(glob.glob(str(Path(str(pattern)).expanduser())))
        if not files:
            raise UserError(f"evaluate.models: {pattern}: no such model file")
        for f in files:
            learned += register_model(f, ks=tuple(int(k) for k in e.k), device=device)
    try:
        methods = M.select(list(e.methods) + learned, settings)
    except ValueError as err:
        raise UserError(f"evaluate.methods: {err}") from None
    hashed = {NAME: OmegaConf.to_container(e, resolve=True), "photons": settings.trace_kw,
              "methods": {m.name: m.params for m in methods},   # learned methods' tags (weights)
              "seed": int(cfg.seed), "device": device}
    stage = Stage(NAME, cfg, hashed, device=device)
    ids = select_scenes(stage)
    todo = [s for s in ids if (stage.scene_dir(s) / "gt.exr").is_file()]
    if len(todo) < len(ids):
        log(NAME, f"no gt.exr (not evaluated): {', '.join(s for s in ids if s not in todo)}")
    if not todo:
        raise UserError(f"{stage.out / 'scenes'}: no scene has gt.exr (run the gt stage first)")
    done = 0
    for sid in todo:
        d = stage.scene_dir(sid)
        inputs = {"scene": d / "scene.yaml", "gbuffer": d / "gbuffer.exr", "gt": d / "gt.exr"}
        verify_inputs(stage, sid, inputs)
        if stage.scene_done(sid, inputs):
            stage.skipped(sid)
            continue
        t0 = time.time()
        rows, files, cal = evaluate_scene(stage, sid, e, settings, methods)
        rel = [f"../../eval/{sid}/{f}" for f in files]   # outputs live under <out>/eval/<sid>/
        stage.record_scene(sid, inputs, rel, time.time() - t0, **cal)
        done += 1
    tables = [pq.read_table(p) for p in sorted((stage.out / "eval").glob("*/metrics.parquet"))
              if (stage.scene_dir(p.parent.name) / "gt.exr").is_file()]
    rows = pa.concat_tables(tables, promote_options="default").to_pylist() if tables else []
    _write_table(stage.out / "eval" / "metrics.parquet", rows, stage.out / "eval" / "metrics.csv")
    stage.finish(hardware=hardware(device))
    log(NAME, f"{done} evaluated, {len(todo) - done} up to date -> {stage.out / 'eval'}")


main = entry_point(run)

if __name__ == "__main__":
    main()
