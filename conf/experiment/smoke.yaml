# @package _global_
# CPU smoke run: a few tiny scenes through every stage in minutes.
name: smoke
device: cpu
stages: [scenes, trace, gt, shard, train, evaluate, report]
k: 16
procedural:
  count: 3
  width: 32
  height: 32
  max_shapes: 4
  max_lights: 2
trace:
  chunk_paths: 65536
  sets:
    train: {paths: 20000, seeds: 2}
    eval: {paths: 20000, seeds: 1}
gt:
  paths: 400000
  paths_per_pass: 50000
  initial_radius_px: 2.0   # not the 0.5 default: 8 passes at 32x32 are noise-limited, not edge-bias-limited
shard:
  points_per_scene: 128
  k_max: 32
  row_group_rows: 256
  split: {train: 0.6, val: 0.4, test: 0.0, seed: 0}   # with seed 0: 2 train scenes, 1 val scene
train:
  batch_size: 64
  epochs: 2
  log_every: 1
evaluate:
  k: [16]
  time_budgets_s: [0.02, 0.08]
  photon_budgets: [2000, 8000]
  calibration_paths: 20000
  pass_paths: 5000
  max_passes: 8
  models: ["${paths.out}/models/*/model.safetensors"]   # the DPM the demo just trained
