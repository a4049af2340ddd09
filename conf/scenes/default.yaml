# Which scenes a run works on. Procedural: `count` scenes drawn with the root
# `seed`. Or one user file: `scenes.file=path/scene.yaml` (replaces the set).
count: 4
file: null
# Split the scenes over jobs: this job takes scene i when i % num_shards == shard
# (null = all). Every per-scene stage honours it, e.g. a Slurm fan-out:
#   python -m pipeline.scenes -m hydra/launcher=slurm scenes.num_shards=50 'scenes.shard=range(0,50)'
shard: null
num_shards: 1
procedural:            # dpm_core.scene.ProceduralConfig
  width: 64
  height: 64
  min_shapes: 1
  max_shapes: 16
  min_lights: 1
  max_lights: 4
  p_specular: 0.6
  p_dielectric: 0.6
  p_bump: 0.5
  room_size: [4.0, 8.0]
  light_power: [20.0, 200.0]
