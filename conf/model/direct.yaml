# Direct baseline (the paper's ablation): the DPM extractor and context, a head that regresses the
# mu-law tone-mapped radiance itself (given the log of albedo / (pi^2 N r^2) as a scale input).
arch: direct
extractor: [64, 64, 32]
predictor: [64, 32]
any_k: false
mu: 5000.0
