# Root config shared by every stage entry point (python -m pipeline.<stage>).
# The groups' defaults are the dataclasses in pipeline/config.py (registered with Hydra's
# ConfigStore); `python -m pipeline.gt --cfg job` prints the composed config. Override from the
# command line, e.g. `python -m pipeline.scenes procedural.count=20`, or pick an experiment:
# `python -m pipeline.run experiment=smoke`. Everything is validated once at start-up.
defaults:
  - paths: default
  - scenes: default
  - procedural: default
  - photons: default
  - trace: default
  - gt: default
  - shard: default
  - model: dpm
  - train: default
  - evaluate: default
  - report: default
  - _self_
  - experiment: null
  - override hydra/launcher: basic

name: default          # experiment name: the run folder is data/runs/<name>
seed: 0                # base seed; each stage derives per-scene/per-pass seeds from it
device: auto           # auto | cpu | cuda[:N]
force: false           # redo work whose manifest says it is up to date
stages: [scenes, trace, gt]   # what `python -m pipeline.run` runs, in order
k: 50                  # K nearest photons per shading point (train; a model with k_range overrides it)

hydra:
  job:
    chdir: false
  run:
    # one folder per run (time and process id): a failed run never overwrites the record
    # of the last good one
    dir: ${dpm_logs:${paths.out}}/${hydra.job.name}/${now:%Y%m%d-%H%M%S}-${dpm_pid:}
  sweep:
    dir: ${dpm_logs:${paths.out}}/multirun/${hydra.job.name}/${now:%Y%m%d-%H%M%S}-${dpm_pid:}
    subdir: ${hydra.job.num}
