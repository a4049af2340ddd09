# DPM (Zhu et al. 2020, Sec. 4): 3-layer per-photon extractor to 32 channels, max+mean context,
# 3-layer kernel predictor -> one softplus weight per photon. Widths are ours (not in the paper).
arch: dpm
extractor: [64, 64, 32]   # per-photon Linear+ReLU widths (the last is the feature size)
predictor: [64, 32]       # hidden widths of the kernel predictor (its output layer adds 1)
any_k: false              # log K as an extra input (see dpm_any_k)
mu: 5000.0                # mu-law constant of the tone map
