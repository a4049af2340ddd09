# Stage `gt`: progressive photon mapping (Hachisuka et al. 2008) ground truth over the
# scene's shading points, in passes of fresh photon paths, float64 state, checkpointed.
paths: 100000000       # emitted light paths in total (paper: ~1e9 per scene)
paths_per_pass: 1048576
time_budget_s: null    # stop early after this many seconds (the image is still consistent)
alpha: 0.6666666667    # PPM radius-reduction parameter
initial_radius_px: 2.0 # initial radius, in pixel footprints at each shading point
checkpoint_every_s: 60 # write the per-point state at most this often (and at the end)
log_every: 1           # passes between convergence-log rows (each costs a [Q] copy to the host)
