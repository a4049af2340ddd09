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
then all scenes' rows in ``eval/metrics.parquet`` and ``eval/metrics.csv``.

Where the time goes is logged per scene and written to ``eval/<scene>/timing.csv`` and
``eval/timing.csv`` (also in the scene's manifest record), wall seconds per phase, each piece
of work counted once (:class:`dpm_core.eval.methods.Budget`'s ``wall``): ``setup`` (scene,
G-buffer and ground truth read, device scene built), ``warm_up``, ``calibrate``, ``trace``
(every budget's photon map, traced once and shared by PM, PPM/SPPM/APPM and the learned
methods), ``search`` (kNN per K, progressive gathers), ``estimate`` (kernel sums, networks,
progressive radiance), ``metrics_images`` (scoring and image files, on this process's
critical path) and ``metrics_images_cpu`` (the same work's own seconds: with
``evaluate.workers`` > 0 it runs in worker processes while the device works on the next
methods, and only the wait at the end of the scene is on the critical path). Usage::

    python -m pipeline.evaluate device=cuda evaluate.k=[50,500]
"""

from __future__ import annotations

import glob
import importlib
import multiprocessing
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
from dpm_core.eval.metrics import METRICS, SSIM_MIN_PX, compute_metrics, exposure, relmse_map, tonemap
from dpm_core.io import read_exr, write_exr
from dpm_core.render import build_device_scene
from dpm_core.scene import load_scene
from .artifacts import atomic_path, code_version, package_versions
from .config import path_settings
from .errors import UserError
from .images import write_png
from .stage import Stage, derive_seed, entry_point, log, select_scenes, stage_device, verify_inputs

# OpenMP threads that spin-wait after a parallel region (torch's, flip-evaluator's) steal the cores
# from the next library's threads: FLIP took 0.8 s instead of 0.1 s a 64x64 image after the networks
# ran (measured). Passive waiting must be set before the first OpenMP runtime loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

NAME = "evaluate"
PHASES = ("setup", "warm_up", "calibrate", "trace", "search", "estimate", "metrics_images", "metrics_images_cpu")
EXTRA_PACKAGES = ("scipy", "matplotlib", "scikit-image", "flip-evaluator")


def _settings(cfg: DictConfig, e) -> M.Settings:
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


def _score(img: np.ndarray, gt: np.ndarray, mask: np.ndarray, metrics: tuple, scale: float, out: Path | None,
           name: str, tag: str, paths: int) -> tuple[dict, list[str], float]:
    """Metrics of one image and, with ``out``, its EXR, PNG and error map: ``(scores, files,
    seconds)``. A plain function of arrays, so a worker process can run it."""
    t0 = time.perf_counter()
    scores = compute_metrics(img, gt, mask, metrics)
    files = []
    if out is not None:
        write_exr(out / f"{name}__{tag}.exr", {"RGB": img}, {"method": name, "paths": paths})
        write_png(out / f"{name}__{tag}.png", tonemap(img, scale, mask))
        write_png(out / f"{name}__{tag}_err.png", _error_png(relmse_map(img, gt, mask), mask))
        files = [f"{name}__{tag}{s}" for s in (".exr", ".png", "_err.png")]
    return scores, files, time.perf_counter() - t0


class _Inline:
    """The executor interface, run at once in this process (``evaluate.workers=0``)."""

    class _Done:
        def __init__(self, value):
            self._value = value

        def result(self):
            return self._value

    def submit(self, fn, *args):
        return self._Done(fn(*args))

    def shutdown(self, wait=True, cancel_futures=False):
        pass


def _worker_init(threads: int) -> None:
    os.environ["OMP_NUM_THREADS"] = str(threads)   # read when flip-evaluator's OpenMP loads
    import importlib

    for name in ("flip_evaluator", "skimage.metrics", "matplotlib.colormaps"):   # seconds of imports, paid
        try:                                                                    # while the scene is set up
            importlib.import_module(name)
        except ImportError:   # a metric that needs it raises when asked for, as inline
            pass


def make_pool(workers: int):
    """Worker processes for scoring and image files (spawned: the parent holds a CUDA context),
    each with its share of the cores for FLIP's OpenMP; ``workers=0``: inline."""
    if workers <= 0:
        return _Inline()
    from concurrent.futures import ProcessPoolExecutor

    threads = max(1, (os.cpu_count() or 1) // (workers + 1))
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_worker_init, initargs=(threads,))
    for _ in range(workers):   # start the workers now (they import while the first scene loads)
        pool.submit(int)
    return pool


def resolve_workers(workers: int, device: str) -> int:
    """``evaluate.workers``; -1 = automatic: none on the CPU (the cores run the kernels being
    timed), else all cores but two, up to 16 (scoring overlaps the device's work; HDR-FLIP, one
    thread each, is most of it: ~10 core-seconds a 512x512 image with 9 exposures, measured on the
    dev box)."""
    if workers >= 0:
        return workers
    return 0 if device == "cpu" else max(1, min(16, (os.cpu_count() or 2) - 2))


def evaluate_scene(stage: Stage, sid: str, e, settings: M.Settings, methods: list[M.Method],
                   pool=None) -> tuple[list, list, dict]:
    """Rows (one per method and budget), written files (relative to the run's ``eval/<sid>/``),
    and the calibration record of one scene, with its per-phase wall times (``timing``)."""
    pool = pool if pool is not None else _Inline()
    T = dict.fromkeys(PHASES, 0.0)
    t0 = time.perf_counter()
    d, out = stage.scene_dir(sid), stage.out / "eval" / sid
    scene = load_scene(d / "scene.yaml")
    gb, _ = read_exr(d / "gbuffer.exr", ["position.XYZ", "normal.XYZ", "albedo.RGB", "mask.Y"])
    gt = read_exr(d / "gt.exr", ["RGB"])[0]["RGB"]
    mask = gb["mask.Y"] > 0.5
    if gt.shape[:2] != mask.shape:
        raise UserError(f"{d / 'gt.exr'}: RGB: expected {mask.shape} pixels like gbuffer.exr, got {gt.shape[:2]} "
                        f"(rerun gt)")
    if not mask.any():   # every metric is over the shading points
        raise UserError(f"{d / 'gbuffer.exr'}: mask: no shading points (the camera sees no surface); "
                        "nothing to evaluate")
    if "ssim" in e.metrics and min(mask.shape) < SSIM_MIN_PX:   # before any tracing, not at the first score
        raise UserError(f"{d / 'gbuffer.exr'}: {mask.shape[1]}x{mask.shape[0]} pixels: SSIM needs at least "
                        f"{SSIM_MIN_PX}x{SSIM_MIN_PX} (leave ssim out of evaluate.metrics)")
    dscene = build_device_scene(scene, stage.device)
    pts = M.Points(gb["position.XYZ"][mask], gb["normal.XYZ"][mask], gb["albedo.RGB"][mask], scene.camera, stage.device)
    t1 = time.perf_counter()
    M.warm_up(dscene, pts, methods, settings)
    t2 = time.perf_counter()
    rate, ppp, cal_paths = M.calibrate(dscene, int(e.calibration_paths), derive_seed(stage.cfg.seed, sid, NAME, "cal"),
                                       settings, float(e.calibration_s), int(e.max_paths))
    T["setup"], T["warm_up"], T["calibrate"] = t1 - t0, t2 - t1, time.perf_counter() - t2
    budgets = [("time", float(t)) for t in e.time_budgets_s] + [("photons", float(p)) for p in e.photon_budgets]
    scale = exposure(gt, mask)
    write_png(out / "gt.png", tonemap(gt, scale, mask))
    files, rows, jobs = ["gt.png"], [], []
    kinds = M.progressive_of(methods)
    for kind, value in budgets:
        paths = M.budget_paths(kind, value, rate, ppp, int(e.max_paths))
        clipped = paths >= int(e.max_paths)   # more paths than evaluate.max_paths allows
        b = M.Budget(dscene, pts, paths, derive_seed(stage.cfg.seed, sid, NAME, kind, value), settings, kinds)
        tag = f"{kind}{value:g}"
        for m in methods:
            r = m.run(b)
            ts = time.perf_counter()
            img = M.scatter(r.radiance, mask)
            if not np.isfinite(img).all():
                raise RuntimeError(f"{sid}: {m.name} at {tag} gave non-finite radiance")
            jobs.append(pool.submit(_score, img, gt, mask, tuple(e.metrics), scale, out if e.images else None,
                                    m.name, tag, paths))
            rows.append({"scene": sid, "method": m.name, "family": m.family, "k": r.info.get("k", 0),
                         "passes": r.info.get("passes", 0), "budget_kind": kind, "budget": value,
                         "paths": paths, "clipped": clipped, "photons": r.photons, "t_trace": r.t_trace, "t_search": r.t_search,
                         "t_estimate": r.t_estimate, "t_total": r.t_total,
                         "image": f"{m.name}__{tag}" if e.images else ""})
            T["metrics_images"] += time.perf_counter() - ts
        for phase in ("trace", "search", "estimate"):
            T[phase] += b.wall[phase]
    ts = time.perf_counter()
    for row, job in zip(rows, jobs):   # in submission order: the same rows as scoring inline
        scores, written, cpu_s = job.result()
        scores = {k: scores[k] for k in METRICS}
        row.update(scores)
        files += written
        T["metrics_images_cpu"] += cpu_s
    T["metrics_images"] += time.perf_counter() - ts
    for kind, value in budgets:
        tag = f"{kind}{value:g}"
        rs = [r for r in rows if r["budget_kind"] == kind and r["budget"] == value]
        log(NAME, f"{sid}: {tag}: {rs[0]['paths']} paths{' (clipped at evaluate.max_paths)' if rs[0]['clipped'] else ''}, "
                  f"{rs[-1]['photons']} photons (last method), " + ", ".join(f"{x['method']} {x['relmse']:.3g}" for x in rs))
    rows = [{**{k: v for k, v in r.items() if k != "image"}, "image": r["image"]} for r in rows]   # column order
    _write_table(out / "metrics.parquet", rows)
    timing = {k: round(v, 4) for k, v in T.items()}
    _write_table(out / "timing.parquet", [{"scene": sid, **timing}], out / "timing.csv")
    log(NAME, f"{sid}: wall s by phase: " + ", ".join(f"{k} {v:.3g}" for k, v in timing.items()))
    return rows, files + ["metrics.parquet", "timing.parquet", "timing.csv"], {
        "paths_per_s": rate, "photons_per_path": ppp, "calibration_paths": cal_paths, "timing": timing}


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
    fused = bool(e.fused)
    for pattern in e.models:   # trained networks: each a learned method at its K (any-K: every evaluate.k)
        files = sorted(glob.glob(str(Path(str(pattern)).expanduser())))
        if not files:
            raise UserError(f"evaluate.models: {pattern}: no such model file")
        for f in files:
            learned += register_model(f, ks=tuple(int(k) for k in e.k), device=device, fused=fused,
                                      kernel=str(e.fused_kernel))
    try:
        methods = M.select(list(e.methods) + learned, settings)
    except ValueError as err:
        raise UserError(f"evaluate.methods: {err}") from None
    # evaluate.workers only moves the scoring to other processes: the rows are the same
    hashed = {NAME: {k: v for k, v in OmegaConf.to_container(e, resolve=True).items() if k != "workers"},
              "photons": settings.trace_kw,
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
    hw = hardware(device)
    pool = make_pool(resolve_workers(int(e.workers), device))
    try:
        done = _run_scenes(stage, todo, e, settings, methods, pool, hw)
    except BaseException:   # a stop (SIGINT, a time limit) drops the stopped scene's queued scoring
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    _combine(stage)
    stage.finish(hardware=hw)
    log(NAME, f"{done} evaluated, {len(todo) - done} up to date -> {stage.out / 'eval'}")


def _combine(stage: Stage) -> None:
    """``eval/metrics.{parquet,csv}`` and ``eval/timing.{parquet,csv}`` from the tables of every
    evaluated scene that still has its ground truth, whichever run evaluated it (a run on one
    ``scenes.file`` adds to the tables, it does not replace them): rewritten after every scene, so
    a run stopped partway leaves a table of the scenes it did."""
    ev = stage.out / "eval"
    for name in ("metrics", "timing"):
        tables = [pq.read_table(p) for p in sorted(ev.glob(f"*/{name}.parquet"))
                  if (stage.scene_dir(p.parent.name) / "gt.exr").is_file()]
        rows = pa.concat_tables(tables, promote_options="default").to_pylist() if tables else []
        _write_table(ev / f"{name}.parquet", rows, ev / f"{name}.csv")


def _run_scenes(stage: Stage, todo: list[str], e, settings: M.Settings, methods: list[M.Method], pool,
                hw: dict) -> int:
    """Evaluate the scenes not up to date. Each scene's record carries the hardware and code
    version, so a run stopped before its stage manifest still says where its rows came from."""
    done = 0
    code = code_version()
    for sid in todo:
        d = stage.scene_dir(sid)
        inputs = {"scene": d / "scene.yaml", "gbuffer": d / "gbuffer.exr", "gt": d / "gt.exr"}
        verify_inputs(stage, sid, inputs)
        if stage.scene_done(sid, inputs):
            stage.skipped(sid)
            continue
        t0 = time.time()
        rows, files, cal = evaluate_scene(stage, sid, e, settings, methods, pool)
        rel = [f"../../eval/{sid}/{f}" for f in files]   # outputs live under <out>/eval/<sid>/
        stage.record_scene(sid, inputs, rel, time.time() - t0, **cal, hardware=hw, code_version=code)
        _combine(stage)
        done += 1
    return done


main = entry_point(run)

if __name__ == "__main__":
    main()
