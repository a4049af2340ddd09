"""Stage ``gt``: progressive photon mapping ground truth per scene.

Reads ``scene.yaml`` and ``gbuffer.exr``; runs PPM passes of
``gt.paths_per_pass`` fresh light paths each (pass p uses its own seed) at the
G-buffer's shading points with float64 state, until ``gt.paths`` paths were
emitted or ``gt.time_budget_s`` passed. Writes ``gt.exr`` (RGB caustic
radiance W m^-2 sr^-1, radius.Y in m, count.Y = the PPM count N; metadata
n_emitted, passes), ``gt_convergence.csv`` and ``gt_preview.png``.

The per-point state is checkpointed to ``gt_state.npz`` (at most every
``gt.checkpoint_every_s`` seconds); a killed job resumes from it, and because
pass p's photons depend only on (seed, scene, p), the final image equals an
uninterrupted run's. A run stopped by the time budget writes its image, keeps
the checkpoint and records the scene as incomplete, so the next run continues
it. A damaged checkpoint, or one for another G-buffer (its shading points are
gone), starts the scene over; one for another gt configuration is refused, never
replaced without ``force=true`` (it may hold hours of passes; the hash covers gt, trace,
seed and device).

Convergence, in the scene's manifest record (``convergence``, read by the report):
``dpm_core.density.convergence``, rounded to 6 decimals, null where undefined,
with the initial radius in pixel footprints: the final radius in pixel footprints
(median and 90th percentile over the lit shading points, those with non-zero
radiance: unlit points keep the initial radius) and the relative L1 change of
the image over the last doubling of paths, ``sum |L - L_half| / sum |L|``,
L_half being the image after the first pass that reached half the paths
(``GroundTruth.record_half``; in the checkpoint too, so a resumed run has it).
Usage::

    python -m pipeline.gt gt.paths=1000000000 device=cuda
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from dpm_core.density import GroundTruth, convergence, initial_radius, pixel_footprint, relative_change
from dpm_core.io import read_exr, write_exr
from dpm_core.render import PhotonBuffers, build_device_scene, trace_photons_device
from dpm_core.scene import load_scene
from dpm_core.tonemap import preview_srgb8
from .artifacts import atomic_path, file_hash, write_text_atomic
from .config import path_settings
from .errors import UserError
from .images import write_png
from .stage import Stage, derive_seed, entry_point, for_each_scene, log, stage_device

NAME = "gt"
GBUFFER = ["position.XYZ", "normal.XYZ", "albedo.RGB", "mask.Y"]
LOG_COLUMNS = ("pass", "emitted_paths", "photons", "mean_radius", "rel_change", "wall_s")


def _save_checkpoint(path: Path, gt: GroundTruth, rows: list, key: str) -> None:
    with atomic_path(path) as tmp:
        np.savez(tmp, **gt.to_dict(), log=np.array(rows, np.float64).reshape(-1, len(LOG_COLUMNS)),
                 key=np.array(key))


def _load_checkpoint(path: Path, key: str, **gt_kw) -> tuple[GroundTruth, list] | None:
    """The checkpointed ground truth if it belongs to this config and G-buffer and is intact
    (``GroundTruth.from_dict`` checks every array), else None: the scene starts over. ``key`` is
    ``<config hash>:<G-buffer hash>``; an intact checkpoint of this G-buffer under another config
    hash raises UserError instead (module doc)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            got = str(z["key"]) if "key" in z.files else ""
            if got != key:
                (got_cfg, _, got_gb), (cfg, _, gb) = got.partition(":"), key.partition(":")
                if got_gb == gb and got_cfg:
                    raise UserError(f"{path}: key: a stopped ground truth of another gt configuration "
                                    f"({got_cfg}, this run {cfg}); rerun with that configuration to finish it, "
                                    f"or force=true starts over and replaces it")
                return None
            gt = GroundTruth.from_dict(z, source=path.name, **gt_kw)
            rows = [list(r) for r in z["log"]]
    except UserError:
        raise
    except Exception:  # noqa: BLE001 -- truncated or bit-flipped zips raise BadZipFile, zlib.error, EOFError...
        return None
    return gt, rows


def _record(conv: dict, radius0_px: float) -> dict:
    """The manifest's convergence record (module doc) from ``convergence``'s dict."""
    f = lambda v: round(v, 6) if math.isfinite(v) else None  # noqa: E731  (JSON has no NaN)
    return {**conv, "initial_radius_px": radius0_px,
            **{k: f(conv[k]) for k in ("radius_px_median", "radius_px_p90", "change_last_doubling")}}


def _passes(gt: GroundTruth, albedo: np.ndarray, rows: list, g: DictConfig, scene_id: str,
            save: callable) -> None:
    """Run passes until done or the time budget; log rows, progress, checkpoints via ``save``."""
    t0, last_ckpt, start = time.time(), time.time(), gt.n_emitted
    wall0 = rows[-1][-1] if rows else 0.0
    prev = gt.radiance(albedo) if gt.n_emitted else None
    tty = sys.stderr.isatty()
    bar = tqdm(total=gt.n_passes, initial=gt.passes, desc=f"gt {scene_id}", unit="pass",
               file=sys.stderr, disable=not tty, dynamic_ncols=True)
    budget = float(g.time_budget_s) if g.time_budget_s is not None else None
    while not gt.done:
        p = gt.passes
        photons = gt.step()
        gt.record_half(albedo)
        elapsed = time.time() - t0
        if p % int(g.log_every) == 0 or gt.done:
            cur = gt.radiance(albedo)
            change = relative_change(cur, prev) if prev is not None else math.nan
            prev = cur
            mean_r = float(gt.state.radius.numpy().mean()) if len(gt) else 0.0
            rows.append([p, gt.n_emitted, photons, mean_r, change, wall0 + elapsed])
            status = f"{(gt.n_emitted - start) / max(elapsed, 1e-9):.3g} paths/s, mean R {mean_r:.3g} m"
            bar.set_postfix_str(status)
            if not tty and (gt.passes % max(1, gt.n_passes // 10) == 0 or gt.done):
                log(NAME, f"{scene_id}: pass {gt.passes}/{gt.n_passes}, {status}")  # logs get no bar
        bar.update(1)
        over = budget is not None and elapsed >= budget
        if time.time() - last_ckpt >= float(g.checkpoint_every_s) or over:
            save(rows)
            last_ckpt = time.time()
        if over:
            log(NAME, f"{scene_id}: time budget {budget} s reached after {gt.passes} passes")
            break
    bar.close()
    log(NAME, f"{scene_id}: {gt.n_emitted:.4g} paths in {gt.passes} passes, "
              f"{(gt.n_emitted - start) / max(time.time() - t0, 1e-9):.3g} paths/s in this run")


def _write(d: Path, gt: GroundTruth, mask: np.ndarray, albedo: np.ndarray, rows: list, alpha: float) -> None:
    L = np.zeros(mask.shape + (3,), np.float32)
    R = np.zeros(mask.shape, np.float32)
    N = np.zeros(mask.shape, np.float32)
    if len(gt):
        L[mask] = gt.radiance(albedo)
        R[mask], N[mask] = gt.state.radius.numpy(), gt.state.count.numpy()
    write_exr(d / "gt.exr", {"RGB": L, "radius.Y": R, "count.Y": N},
              {"n_emitted": str(gt.n_emitted), "passes": gt.passes, "alpha": alpha})
    write_png(d / "gt_preview.png", preview_srgb8(L, mask))
    csv = ",".join(LOG_COLUMNS) + "\n" + "".join(
        f"{int(r[0])},{int(r[1])},{int(r[2])},{r[3]:.9g},{r[4]:.6g},{r[5]:.4f}\n" for r in rows)
    write_text_atomic(d / "gt_convergence.csv", csv)


def run(cfg: DictConfig) -> None:
    device = stage_device(cfg)
    g = cfg.gt
    trace_kw = path_settings(cfg)
    # The time budget and checkpoint cadence do not change a converged image's definition
    # (paths, seeds, alpha do), so they stay out of the hash.
    budget_keys = ("time_budget_s", "checkpoint_every_s")
    hashed = {"gt": {k: v for k, v in OmegaConf.to_container(g, resolve=True).items() if k not in budget_keys},
              "trace": trace_kw, "seed": int(cfg.seed), "device": device}
    stage = Stage(NAME, cfg, hashed, device=device)

    def work(scene_id: str, d: Path) -> tuple[list[str], dict]:
        scene = load_scene(d / "scene.yaml")
        layers, _ = read_exr(d / "gbuffer.exr", GBUFFER)
        mask = layers["mask.Y"] > 0.5
        position, normal = layers["position.XYZ"][mask], layers["normal.XYZ"][mask]
        albedo = layers["albedo.RGB"][mask]
        key = f"{stage.config_hash}:{file_hash(d / 'gbuffer.exr')}"
        ckpt = d / "gt_state.npz"
        dscene = build_device_scene(scene, device)
        buffers = PhotonBuffers(device)  # one set of trace buffers for every pass
        run_kw = dict(device=device, seed_of_pass=lambda p: derive_seed(cfg.seed, scene_id, NAME, p),
                      trace=lambda n, seed, p: trace_photons_device(dscene, n, seed, buffers=buffers, **trace_kw))
        resumed = _load_checkpoint(ckpt, key, **run_kw) if ckpt.exists() and not stage.force else None
        if resumed is not None:
            gt, rows = resumed
            log(NAME, f"{scene_id}: resuming at pass {gt.passes} ({gt.n_emitted:.3g} paths)")
        else:
            if ckpt.exists() and not stage.force:
                log(NAME, f"{scene_id}: {ckpt.name} is damaged or from another G-buffer; starting over")
            gt = GroundTruth(position, normal, initial_radius(scene.camera, position, float(g.initial_radius_px)),
                             alpha=float(g.alpha), total_paths=int(g.paths), paths_per_pass=int(g.paths_per_pass),
                             max_stored=trace_kw["max_stored"], **run_kw)
            rows = []
        _passes(gt, albedo, rows, g, scene_id, lambda r: _save_checkpoint(ckpt, gt, r, key))
        _write(d, gt, mask, albedo, rows, float(g.alpha))
        if gt.done:
            ckpt.unlink(missing_ok=True)
        else:  # stopped by the time budget: the checkpoint stays, and the next run (with a
            # larger budget or none) resumes from it instead of counting the scene as done.
            stopped.append(scene_id)
        conv = _record(convergence(gt, albedo, pixel_footprint(scene.camera, position)), float(g.initial_radius_px))
        change = conv["change_last_doubling"]
        change = change if change is not None else "not measured (no image at fewer paths yet, or a black image)"
        radius = (f"final radius {conv['radius_px_median']} px (median of {conv['lit_points']} lit points, "
                  f"p90 {conv['radius_px_p90']})" if conv["lit_points"] else "no lit shading point (a black image)")
        log(NAME, f"{scene_id}: {radius}, change over the last doubling {change}")
        return ["gt.exr", "gt_preview.png", "gt_convergence.csv"], {"n_emitted": gt.n_emitted,
                                                                    "passes": gt.passes, "complete": gt.done,
                                                                    "convergence": conv}

    stopped: list[str] = []
    done, skipped = for_each_scene(stage, lambda d: {"scene": d / "scene.yaml", "gbuffer": d / "gbuffer.exr"},
                                   work)
    stage.finish()
    budget = f" ({', '.join(stopped)}: rerun to resume)" if stopped else ""
    log(NAME, f"{done - len(stopped)} complete, {len(stopped)} stopped by gt.time_budget_s{budget}, "
              f"{skipped} up to date -> {stage.out / 'scenes'}")


main = entry_point(run)

if __name__ == "__main__":
    main()
