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
it. Usage::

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

from dpm_core.density import ProgressiveState, radiance
from dpm_core.io import read_exr, write_exr
from dpm_core.groundtruth import init_state, ppm_ground_truth_pass
from dpm_core.render import PhotonBuffers, build_device_scene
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


def _check(cfg: DictConfig) -> None:
    g, max_stored = cfg.gt, int(cfg.photons.max_stored)
    slots = min(int(g.paths_per_pass), int(g.paths)) * max_stored
    if slots >= 2**31:
        raise UserError(f"gt.paths_per_pass: at most {(2**31 - 1) // max_stored} paths per pass "
                        f"(x photons.max_stored={max_stored} photon slots < 2^31), got {g.paths_per_pass}")


def _save_checkpoint(path: Path, state: ProgressiveState, rows: list, key: str) -> None:
    with atomic_path(path) as tmp:
        np.savez(tmp, **state.to_dict(), log=np.array(rows, np.float64).reshape(-1, len(LOG_COLUMNS)),
                 key=np.array(key))


def _load_checkpoint(path: Path, key: str, device: str, n_points: int) -> tuple[ProgressiveState, list] | None:
    """The checkpointed state if it belongs to this config and G-buffer and is intact, else None."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            d = {k: z[k] for k in z.files}
        if any(len(d[n]) != n_points for n in ProgressiveState.ARRAYS):
            return None
        return ProgressiveState.from_dict(d, device=device), [list(r) for r in d["log"]]
    except Exception:  # noqa: BLE001 -- truncated, bit-flipped (BadZipFile, zlib.error, EOFError...), missing arrays
        return None  # damaged or from another version: start over


def run(cfg: DictConfig) -> None:
    _check(cfg)
    device = stage_device(cfg)
    g = cfg.gt
    budget_keys = ("time_budget_s", "checkpoint_every_s")
    # The time budget and checkpoint cadence do not change a converged image's definition
    # (paths, seeds, alpha do), so they stay out of the hash.
    trace_kw = path_settings(cfg)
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
        resumed = _load_checkpoint(ckpt, key, device, int(mask.sum())) if ckpt.exists() and not stage.force else None
        if resumed is not None:
            state, rows = resumed
            log(NAME, f"{scene_id}: resuming at pass {state.passes} ({state.n_emitted:.3g} paths)")
        else:
            if ckpt.exists() and not stage.force:
                log(NAME, f"{scene_id}: {ckpt.name} is unreadable or from another config/G-buffer; starting over")
            state = init_state(scene.camera, position, normal, float(g.initial_radius_px), float(g.alpha), device)
            rows = []
        dscene = build_device_scene(scene, device)
        buffers = PhotonBuffers(device)
        total, per_pass = int(g.paths), int(g.paths_per_pass)
        n_passes = math.ceil(total / per_pass)
        t0, last_ckpt, start = time.time(), time.time(), state.n_emitted
        wall0 = rows[-1][-1] if rows else 0.0
        prev = radiance(state, albedo, max(state.n_emitted, 1)) if state.n_emitted else None
        tty = sys.stderr.isatty()
        bar = tqdm(total=n_passes, initial=state.passes, desc=f"gt {scene_id}", unit="pass",
                   file=sys.stderr, disable=not tty, dynamic_ncols=True)
        while state.passes < n_passes:
            p = state.passes
            m = min(per_pass, total - p * per_pass)
            photons = ppm_ground_truth_pass(dscene, state, m, derive_seed(cfg.seed, scene_id, NAME, p),
                                            buffers, **trace_kw)
            elapsed = time.time() - t0
            if p % int(g.log_every) == 0 or state.passes == n_passes:
                cur = radiance(state, albedo)
                change = (float(np.abs(cur - prev).sum() / max(np.abs(cur).sum(), 1e-300))
                          if prev is not None else math.nan)
                prev = cur
                mean_r = float(state.radius.numpy().mean()) if len(state) else 0.0
                rows.append([p, state.n_emitted, photons, mean_r, change, wall0 + elapsed])
                status = f"{(state.n_emitted - start) / max(elapsed, 1e-9):.3g} paths/s, mean R {mean_r:.3g} m"
                bar.set_postfix_str(status)
                if not tty and (state.passes % max(1, n_passes // 10) == 0 or state.passes == n_passes):
                    log(NAME, f"{scene_id}: pass {state.passes}/{n_passes}, {status}")  # logs get no bar
            bar.update(1)
            budget = g.time_budget_s
            if time.time() - last_ckpt >= float(g.checkpoint_every_s) or (budget and elapsed >= float(budget)):
                _save_checkpoint(ckpt, state, rows, key)
                last_ckpt = time.time()
            if budget and elapsed >= float(budget):
                log(NAME, f"{scene_id}: time budget {budget} s reached after {state.passes} passes")
                break
        bar.close()

        L = np.zeros(mask.shape + (3,), np.float32)
        R = np.zeros(mask.shape, np.float32)
        N = np.zeros(mask.shape, np.float32)
        if len(state):
            L[mask] = radiance(state, albedo)
            R[mask], N[mask] = state.radius.numpy(), state.count.numpy()
        write_exr(d / "gt.exr", {"RGB": L, "radius.Y": R, "count.Y": N},
                  {"n_emitted": str(state.n_emitted), "passes": state.passes, "alpha": float(g.alpha)})
        write_png(d / "gt_preview.png", preview_srgb8(L, mask))
        csv = ",".join(LOG_COLUMNS) + "\n" + "".join(
            f"{int(r[0])},{int(r[1])},{int(r[2])},{r[3]:.9g},{r[4]:.6g},{r[5]:.4f}\n" for r in rows)
        write_text_atomic(d / "gt_convergence.csv", csv)
        complete = state.passes >= n_passes
        if complete:
            ckpt.unlink(missing_ok=True)
        # else: stopped by the time budget; the checkpoint stays, and the next run (with a
        # larger budget or none) resumes from it instead of counting the scene as done.
        log(NAME, f"{scene_id}: {state.n_emitted:.4g} paths in {state.passes} passes, "
                  f"{(state.n_emitted - start) / max(time.time() - t0, 1e-9):.3g} paths/s in this run")
        return ["gt.exr", "gt_preview.png", "gt_convergence.csv"], {"n_emitted": state.n_emitted,
                                                                    "passes": state.passes, "complete": complete}

    done, skipped = for_each_scene(stage, lambda d: {"scene": d / "scene.yaml", "gbuffer": d / "gbuffer.exr"},
                                   work)
    stage.finish()
    log(NAME, f"{done} converged, {skipped} up to date -> {stage.out / 'scenes'}")


main = entry_point(run)

if __name__ == "__main__":
    main()
