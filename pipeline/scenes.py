"""Stage ``scenes``: write ``scenes/<scene_id>/scene.yaml`` for every scene.

Either ``scenes.count`` procedural scenes drawn with ``seed`` (scene ids
``p<seed>_<index>``), or the single user file ``scenes.file`` (scene id = the
file's stem; its meshes are copied beside it so the run folder is
self-contained). Usage::

    python -m pipeline.scenes scenes.count=20
    python -m pipeline.scenes scenes.file=data/scenes/mirror_caustic.yaml
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from dpm_core.scene import ProceduralConfig, dump_scene, random_scene
from .artifacts import write_text_atomic
from .errors import UserError
from .stage import Stage, entry_point, import_user_scene, log, select_shard

NAME = "scenes"


def procedural_config(cfg: DictConfig) -> ProceduralConfig:
    p = OmegaConf.to_container(cfg.scenes.procedural, resolve=True)
    known = {f.name for f in dataclasses.fields(ProceduralConfig)}
    for key in p:
        if key not in known:
            raise UserError(f"scenes.procedural.{key}: unknown key (expected one of {sorted(known)})")
    p = {k: tuple(v) if isinstance(v, list) else v for k, v in p.items()}
    try:
        return ProceduralConfig(**p)
    except ValueError as e:
        raise UserError(str(e)) from None


def run(cfg: DictConfig) -> None:
    user_file = cfg.scenes.file
    hashed = {"file": None, "count": int(cfg.scenes.count), "seed": int(cfg.seed),
              "procedural": OmegaConf.to_container(cfg.scenes.procedural, resolve=True)}
    if user_file is not None:
        src = Path(str(user_file)).expanduser().resolve()
        hashed = {"file": str(src)}
    stage = Stage(NAME, cfg, hashed)
    if user_file is not None:
        t0 = time.time()
        scene_id, outputs = import_user_scene(stage.out, src)
        stage.record_scene(scene_id, {"source": src}, outputs, time.time() - t0)
        stage.finish()
        log(NAME, f"{scene_id}: imported -> {stage.scene_dir(scene_id)}")
        return

    if int(cfg.scenes.count) < 1:
        raise UserError(f"scenes.count: must be >= 1, got {cfg.scenes.count}")
    pcfg = procedural_config(cfg)
    seed = int(cfg.seed)
    todo = select_shard(list(range(int(cfg.scenes.count))), cfg)
    made = 0
    for index in todo:
        scene_id = f"p{seed}_{index:05d}"
        if stage.scene_done(scene_id, {}):
            stage.skipped(scene_id)
            continue
        t0 = time.time()
        text = dump_scene(random_scene(seed, index, pcfg))
        write_text_atomic(stage.scene_dir(scene_id) / "scene.yaml", text)
        stage.record_scene(scene_id, {}, ["scene.yaml"], time.time() - t0, seed=seed, index=index)
        made += 1
    path = stage.finish()
    log(NAME, f"{made} written, {len(todo) - made} up to date -> {stage.out / 'scenes'} ({path.name})")


main = entry_point(run)

if __name__ == "__main__":
    main()
