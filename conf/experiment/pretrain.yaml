# @package _global_
# The committed pretrained weights (data/models/): what one GPU can generate and train in a few
# minutes. Procedural scenes at 128x128, photon sets of the paper's sparse sizes, ground truth from
# 2e8 paths per scene, shards at K_max = 500 (any K <= 500 is taken at load time). Then e.g.
#   python -m pipeline.run experiment=pretrain                       # scenes .. shard
#   python -m pipeline.train experiment=pretrain model=dpm k=50 train.max_steps=3000
name: pretrain
device: cuda
stages: [scenes, trace, gt, shard]
procedural:
  count: 96
  width: 128
  height: 128
trace:
  chunk_paths: 4194304
  sets:
    train: {paths: 4000000, seeds: 2}
    eval: {paths: 800000, seeds: 1}
gt:
  paths: 200000000
  paths_per_pass: 16777216
shard:
  points_per_scene: 2048
  k_max: 500
  roles: [train, eval]
  split: {train: 0.85, val: 0.15, test: 0.0, seed: 0}
train:
  batch_size: 2000
  epochs: 1000
  num_workers: 4
  checkpoint_every: 100000
  log_every: 20
  progress: false
