"""Stage ``shard``: photon neighbourhoods of sampled shading points to Parquet training shards.

Per scene and per photon set of the ``shard.roles`` of ``trace`` (the files listed in the scene
manifest's ``trace.photon_sets``): sample ``shard.points_per_scene`` valid pixels (seeded by
(seed, scene, set); ``shard.caustic_fraction`` of them among pixels with non-zero ground truth,
the rest uniform, with the importance weights recorded), find their ``shard.k_max`` nearest
photons on the run's device, preprocess them (``dpm_core.nn.features``) and write one row per
point (schema: ``dpm_core.io.shards``). Pixels that are masked out or whose ``gt.exr`` value is
not finite are never drawn; their counts go to the scene manifest.

Splits are by scene: ``train``/``val``/``test`` by a hash of (``shard.split.seed``, scene id)
against the configured fractions; hand-authored scenes (ids other than ``p<seed>_<index>``) are
always ``test``. Output: ``shards/<split>/part-<scene_id>-<n>.parquet`` (one scene's rows, dealt
by row group into files of about ``shard.file_target_mb``, all written at once by one thread
each while the device computes the next chunk), each written atomically, then recorded in the
scene's manifest: a killed run resumes at the first unrecorded scene and, since every draw is
seeded, gives the same bytes. Files are per scene so that ``scenes.num_shards`` jobs never
write the same file. Usage::

    python -m pipeline.shard shard.points_per_scene=4096 shard.k_max=500 device=cuda
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from dpm_core.io import read_exr
from dpm_core.io.atomic import TMP_MARK
from dpm_core.io.photons import read_photons
from dpm_core.io.shards import ParallelShardWriter, row_bytes
from dpm_core.nn.features import neighbourhood_chunks, sample_points
from .artifacts import read_json
from .config import SPLITS
from .errors import UserError
from .stage import Stage, derive_seed, entry_point, for_each_scene, log, stage_device

NAME = "shard"
PROCEDURAL_ID = re.compile(r"p\d+_\d+")


def split_of(scene_id: str, s: DictConfig) -> str:
    """The scene's split: hashed for procedural scenes, ``test`` for hand-authored ones."""
    if not PROCEDURAL_ID.fullmatch(scene_id):
        return "test"
    u = derive_seed(s.split.seed, "split", scene_id) / 2**31
    return "train" if u < float(s.split.train) else ("val" if u < float(s.split.train) + float(s.split.val) else "test")


def _photon_files(d: Path, roles) -> list[tuple[str, str]]:
    """(role, file) of the scene's photon sets of these roles, from the trace manifest entry."""
    rec = (read_json(d / "_manifest.json") or {}).get("trace") or {}
    sets = rec.get("photon_sets")
    if sets is None:
        raise UserError(f"{d / '_manifest.json'}: trace.photon_sets: missing (run the trace stage first)")
    return [(str(r), f) for r in roles for f in sets.get(str(r), [])]


def run(cfg: DictConfig) -> None:
    s = cfg.shard   # cross-field checks (split fractions, roles, codec): config.validate
    device = stage_device(cfg)
    k_max, search = int(s.k_max), (math.inf if s.search_radius is None else float(s.search_radius))
    hashed = {"shard": OmegaConf.to_container(s, resolve=True), "seed": int(cfg.seed), "device": device}
    stage = Stage(NAME, cfg, hashed, device=device)
    shards = stage.out / "shards"
    per_file = max(1, int(float(s.file_target_mb) * 2**20 // row_bytes(k_max)))
    totals = {k: 0 for k in SPLITS}

    def inputs(d: Path) -> dict[str, Path]:
        files = {f"photons:{f}": d / f for _, f in _photon_files(d, s.roles)}
        return {"gbuffer": d / "gbuffer.exr", "gt": d / "gt.exr", **files}

    def work(scene_id: str, d: Path) -> tuple[list[str], dict]:
        gb, _ = read_exr(d / "gbuffer.exr", ["position.XYZ", "normal.XYZ", "albedo.RGB", "mask.Y"])
        gt, _ = read_exr(d / "gt.exr", ["RGB"], allow_nan=True)
        H, W = gb["mask.Y"].shape[:2]
        flat = lambda a: a.reshape(H * W, -1)  # noqa: E731
        L, mask = flat(gt["RGB"]), gb["mask.Y"].reshape(-1) > 0.5
        finite = np.isfinite(L).all(1)
        valid, caustic = mask & finite, (L > 0).any(1) & finite
        split = split_of(scene_id, s)
        gt_complete = bool(((read_json(d / "_manifest.json") or {}).get("gt") or {}).get("complete", True))
        if not gt_complete:
            log(NAME, f"{scene_id}: warning: gt stopped at its time budget; its rows carry a noisier target")
        sets = []
        for role, name in _photon_files(d, s.roles):
            rng = np.random.default_rng(derive_seed(cfg.seed, scene_id, NAME, name))
            idx, weight = sample_points(valid, caustic, int(s.points_per_scene), float(s.caustic_fraction), rng)
            angle = rng.uniform(0.0, 2.0 * math.pi, len(idx)).astype(np.float32)
            sets.append((role, name, idx, weight, angle))
        n_rows = sum(len(x[2]) for x in sets)
        # this scene's files of an earlier config (other split or size) and temporaries of a killed
        # run; only this scene's: parallel jobs (scenes.num_shards) write other scenes' files
        mine = re.compile(rf"\.?part-{re.escape(scene_id)}-\d+\.parquet({re.escape(TMP_MARK)}.*)?")
        for old in shards.glob(f"*/*part-{scene_id}-*"):
            if mine.fullmatch(old.name):
                old.unlink()
        # files of about file_target_mb, each a whole number of row groups, all written at once
        # (one thread each; row group i goes to file i % n_files) while the device computes
        rg = int(s.row_group_rows)
        n_files = min(math.ceil(n_rows / per_file), math.ceil(n_rows / rg)) if n_rows else 0
        rels = [f"shards/{split}/part-{scene_id}-{part}.parquet" for part in range(n_files)]
        if n_files:                                                    # no rows (no photon sets): no file
            with ParallelShardWriter([stage.out / r for r in rels], k_max, rg, search_radius=search,
                                     compression=str(s.compression), scene_id=scene_id, split=split) as w:
                for role, name, idx, weight, angle in sets:
                    photons = read_photons(d / name)
                    pos, nrm = flat(gb["position.XYZ"])[idx], flat(gb["normal.XYZ"])[idx]
                    per_row = dict(scene_id=np.full(len(idx), scene_id), pixel=np.stack([idx // W, idx % W], 1),
                                   photon_set=np.full(len(idx), name), role=np.full(len(idx), role),
                                   n_emitted=np.full(len(idx), photons.n_emitted),
                                   n_photons=np.full(len(idx), len(photons)), albedo=flat(gb["albedo.RGB"])[idx],
                                   normal=nrm, position=pos, gt=L[idx], weight=weight, angle=angle)
                    for lo, hi, rows in neighbourhood_chunks(pos, nrm, photons, k_max, angle, search_radius=search,
                                                             device=device):
                        w.write({**rows, **{c: v[lo:hi] for c, v in per_row.items()}})
        outputs = [f"../../{r}" for r in rels]                         # manifest outputs are scene-relative
        totals[split] += n_rows
        log(NAME, f"{scene_id} -> {split}: {n_rows} rows, {int((~mask).sum())} masked and "
                  f"{int((mask & ~finite).sum())} non-finite pixels skipped, {int(caustic.sum())} caustic")
        return outputs, {"split": split, "rows": n_rows, "masked_pixels": int((~mask).sum()),
                         "nonfinite_pixels": int((mask & ~finite).sum()), "caustic_pixels": int(caustic.sum()), "gt_complete": gt_complete}

    done, skipped = for_each_scene(stage, inputs, work)
    stage.finish(rows_written=totals)
    log(NAME, f"{done} sharded, {skipped} up to date -> {shards}")


main = entry_point(run)

if __name__ == "__main__":
    main()
