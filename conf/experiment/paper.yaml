# @package _global_
# Paper scale (Zhu et al. 2020, Sec. 5): 500 procedural scenes, 512x512 shading
# points each, ground truth from ~1e9 photon paths per scene. Meant for GPUs and
# a cluster: combine with hydra/launcher=slurm and a scenes.shard sweep.
name: paper
device: cuda
procedural:
  count: 500
  width: 512
  height: 512
trace:
  sets:
    train: {paths: 10000000, seeds: 4}
    eval: {paths: 800000, seeds: 1}
gt:
  paths: 1000000000
  paths_per_pass: 16777216   # measured fastest on an H100 (docs/benchmarks.md; ~4 GB of photon slots)
