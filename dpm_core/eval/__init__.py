"""Evaluation of radiance estimators: metrics against a ground truth, a registry of timed methods
(classical PM/PPM/SPPM/APPM and learned ones through a hook), speed-accuracy curves and the
per-scene comparisons a report is made of.

* :mod:`.metrics` -- relMSE, PSNR, SSIM, HDR-FLIP over shading points; display tone mapping.
* :mod:`.methods` -- ``Budget`` (one photon budget at a scene's shading points), ``select`` /
  ``classical_methods`` / ``register_learned``; each method returns radiance and a time split
  (tracing, neighbour search, estimation).
* :mod:`.curves` -- log-log interpolation on the monotone envelope, inverse, Pareto front.
* :mod:`.summary` -- reference method, equal-photon / equal-time / equal-quality tables, text.
* :mod:`.figures` -- speed-accuracy plots and image grids (matplotlib).
"""

from dpm_core.eval.curves import cost_to_reach, cost_to_reach_bound, envelope, error_at, pareto_front
from dpm_core.eval.methods import Budget, Method, Points, Result, Settings, register_learned, select
from dpm_core.eval.metrics import METRICS, RELMSE_EPS, compute_metrics, flip_hdr, psnr, relmse, ssim

__all__ = [
    "METRICS", "RELMSE_EPS", "Budget", "Method", "Points", "Result", "Settings", "compute_metrics",
    "cost_to_reach", "cost_to_reach_bound", "envelope", "error_at", "flip_hdr", "pareto_front", "psnr",
    "register_learned", "relmse", "select", "ssim",
]
