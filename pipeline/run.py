"""Run several stages in order in one process: ``python -m pipeline.run stages=[scenes,trace]``.

Stages still meet only through the artifacts on disk; this runner just calls
each stage's ``run(cfg)`` with the same composed config.
"""

from __future__ import annotations

import importlib

from omegaconf import DictConfig

from .errors import UserError
from .stage import entry_point

# Known stages, in pipeline order.
STAGES = ("scenes", "trace", "gt", "shard", "train", "evaluate", "report")


def run(cfg: DictConfig) -> None:
    stages = list(cfg.stages)
    for s in stages:
        if s not in STAGES:
            raise UserError(f"stages: unknown stage {s!r} (expected some of {list(STAGES)})")
    for s in stages:
        importlib.import_module(f"pipeline.{s}").run(cfg)


main = entry_point(run)

if __name__ == "__main__":
    main()
