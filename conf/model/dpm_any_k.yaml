# One DPM for every K (beyond the paper): K drawn per batch from k_range, log K an input.
arch: dpm
extractor: [64, 64, 32]
predictor: [64, 32]
any_k: true
mu: 5000.0
k_range: [8, 500]         # inclusive; overrides the top-level k (needs shards with K_max >= 500)
