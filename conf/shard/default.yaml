# Stage `shard`: K_max nearest photons of sampled shading points -> Parquet training shards
# (schema: dpm_core/io/shards.py). Runs on the run's `device`.
points_per_scene: 4096   # shading points drawn per scene AND per photon set (with replacement)
k_max: 500               # neighbours stored per point; any K <= k_max can be taken at load time
caustic_fraction: 0.5    # share of the points drawn among pixels with non-zero ground truth
search_radius: null      # metres; null = unbounded kNN (r = K-th distance, or farthest photon)
roles: [train, eval]     # trace photon-set roles to shard
split:                   # by scene (hash of split.seed + scene id); hand-authored scenes: test
  train: 0.8
  val: 0.1
  test: 0.1
  seed: 0
row_group_rows: 2048     # rows per Parquet row group (the loader's unit of work: a piece)
file_target_mb: 256      # a scene's rows are cut into files of about this (uncompressed) size
compression: zstd        # Parquet codec (zstd | lz4 | snappy | none)
