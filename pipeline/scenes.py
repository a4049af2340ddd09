"""Stage ``scenes``: write ``scenes/<scene_id>/scene.yaml`` for every scene.

Either ``procedural.count`` procedural scenes drawn with ``seed`` (scene ids
``p<seed>_<index>``), or the single user file ``scenes.file`` (scene id = the
file's stem; its meshes are copied beside it so the run folder is
self-contained). Usage::

    python -m pipeline.scenes procedural.count=20
    python -m pipeline.scenes scenes.file=data/scenes/mirror_caustic.yaml
"""

from __future__ import annotations

import time
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from dpm_core.scene import dump_scene, random_scene
from .artifacts import write_text_atomic
from .config import procedural_config
from .stage import (Stage, entry_point, import_user_scene, log, select_shard, user_scene_hashed,
                    user_scene_options)

NAME = "scenes"


def run(cfg: DictConfig) -> None:
    user_file = cfg.scenes.file
    # a scene depends on (seed, index, generator settings), not on how many are drawn
    generator = {k: v for k, v in OmegaConf.to_container(cfg.procedural, resolve=True).items() if k != "count"}
    hashed = {"file": None, "seed": int(cfg.seed), "procedural": generator}
    if user_file is not None:
        src = Path(str(user_file)).expanduser().resolve()
        hashed = user_scene_hashed(cfg, src)
    stage = Stage(NAME, cfg, hashed)
    if user_file is not None:
        t0 = time.time()
        scene_id, outputs = import_user_scene(stage.out, src, **user_scene_options(cfg))
        stage.record_scene(scene_id, {"source": src}, outputs, time.time() - t0)
        stage.finish()
        log(NAME, f"{scene_id}: imported -> {stage.scene_dir(scene_id)}")
        return

    pcfg = procedural_config(cfg)
    seed = int(cfg.seed)
    todo = select_shard(list(range(int(cfg.procedural.count))), cfg)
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
