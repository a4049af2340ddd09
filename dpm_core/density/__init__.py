"""Density estimation from photons: kNN search, classical kernel estimates, the DPM estimator
form, and progressive estimators (PPM, SPPM, APPM). See docs/density.md.

Units everywhere: positions m, flux W per emitted path, irradiance W/m^2, radiance W/m^2/sr.
"""

from dpm_core.density.kernels import (
    DEFAULT_MIN_RADIUS,
    cone_estimate,
    epanechnikov_estimate,
    kernel_estimate,
    kernel_value,
    learned_estimate,
    normalisation,
    second_moment,
    uniform_estimate,
)
from dpm_core.density.knn import KnnResult, gather_neighbours, knn, knn_hashgrid, knn_kdtree
from dpm_core.density.progressive import (
    ProgressiveState,
    appm_pass,
    irradiance,
    ppm_accumulate,
    ppm_pass,
    progressive_init,
    radiance,
    sppm_pass,
)

__all__ = [
    "DEFAULT_MIN_RADIUS", "KnnResult", "ProgressiveState", "appm_pass", "cone_estimate",
    "epanechnikov_estimate", "gather_neighbours", "irradiance", "kernel_estimate", "kernel_value", "knn", "knn_hashgrid",
    "knn_kdtree", "learned_estimate", "normalisation", "ppm_accumulate", "ppm_pass",
    "progressive_init", "radiance", "second_moment", "sppm_pass", "uniform_estimate",
]
