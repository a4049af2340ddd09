# DPM-L: DPM with 4x the channels in every layer (paper: better, about 3x slower).
arch: dpm_l
extractor: [256, 256, 128]
predictor: [256, 128]
any_k: false
mu: 5000.0
