# Root config shared by every stage entry point (python -m pipeline.<stage>).
# Override from the command line, e.g. `python -m pipeline.scenes scenes.count=20`,
# or pick an experiment: `python -m pipeline.run experiment=smoke`.
defaults:
  - paths: default
  - scenes: default
  - trace: default
  - gt: default
  - shard: default
  - _self_
  - experiment: null
  - override hydra/launcher: basic

name: default          # experiment name: the run folder is data/runs/<name>
seed: 0                # base seed; each stage derives per-scene/per-pass seeds from it
device: auto           # auto | cpu | cuda[:N]
force: false           # redo work whose manifest says it is up to date
stages: [scenes, trace, gt]   # what `python -m pipeline.run` runs, in order

hydra:
  job:
    chdir: false
  run:
    dir: ${paths.out}/logs/${hydra.job.name}
  sweep:
    dir: ${paths.out}/logs/multirun/${hydra.job.name}
    subdir: ${hydra.job.num}
