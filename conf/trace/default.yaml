# Stage `trace`: camera G-buffer and light-specular photon sets per scene.
max_depth: 16          # photon path bounces before a path is cut (Russian roulette acts earlier)
rr_depth: 3            # bounce from which Russian roulette may end a path
max_stored: 5          # photons stored per path at most (paper: 5)
camera_depth: 8        # specular bounces a camera ray may follow to its shading point
chunk_paths: 1048576   # paths per launch; stored photons stream to disk chunk by chunk
# Photon sets written per scene: `photons/<paths>_<seed>.parquet`, `seeds` independent sets
# of `paths` emitted light paths each (the estimator's N). The paper traces ~0.8M paths
# (15k-125k light-specular photons) for evaluation and uses 0.3M-4M photons for training.
sets:
  train: {paths: 1000000, seeds: 4}
  eval: {paths: 800000, seeds: 1}
