"""Density estimation from photons: kNN search, classical kernel estimates, the learned-kernel
estimator form, progressive estimators (PPM, SPPM, APPM) and the PPM ground truth
(``GroundTruth``). See docs/density.md.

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
from dpm_core.density.groundtruth import (GroundTruth, convergence, initial_radius, pass_schedule, pixel_footprint,
                                          relative_change)
from dpm_core.density.knn import (KnnResult, KnnTuning, default_variant, gather_neighbours, knn, knn_hashgrid,
                                  knn_kdtree)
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
    "DEFAULT_MIN_RADIUS", "GroundTruth", "KnnResult", "KnnTuning", "ProgressiveState", "appm_pass",
    "cone_estimate", "convergence", "default_variant", "epanechnikov_estimate", "gather_neighbours", "initial_radius",
    "irradiance", "kernel_estimate", "kernel_value", "knn", "knn_hashgrid", "knn_kdtree", "learned_estimate",
    "normalisation", "pass_schedule", "pixel_footprint", "ppm_accumulate", "ppm_pass", "progressive_init",
    "radiance", "relative_change", "second_moment", "sppm_pass", "uniform_estimate",
]
