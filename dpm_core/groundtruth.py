"""Compatibility shim, to be deleted once the ``gt`` stage drives
``dpm_core.density.groundtruth.GroundTruth`` (issue 12): the old per-pass functions,
delegating to the density layer. New code uses ``GroundTruth``.
"""

from __future__ import annotations

import numpy as np

from dpm_core.density import ProgressiveState, ppm_pass, progressive_init
from dpm_core.density.groundtruth import initial_radius, pixel_footprint
from dpm_core.render import DeviceScene, PhotonBuffers, trace_photons_device
from dpm_core.scene import Camera

__all__ = ["init_state", "pixel_footprint", "ppm_ground_truth_pass"]


def init_state(camera: Camera, position: np.ndarray, normal: np.ndarray, radius_px: float,
               alpha: float, device: str) -> ProgressiveState:
    """PPM state at Q shading points, initial radius ``radius_px`` pixel footprints."""
    return progressive_init(position, normal, initial_radius(camera, position, radius_px), alpha=alpha,
                            device=device)


def ppm_ground_truth_pass(dscene: DeviceScene, state: ProgressiveState, n_paths: int, seed: int,
                          buffers: PhotonBuffers, **trace_kw) -> int:
    """Trace ``n_paths`` fresh light paths with ``seed`` and apply one PPM update (what
    ``GroundTruth.step`` does); returns the number of stored photons."""
    ph = trace_photons_device(dscene, n_paths, seed, buffers=buffers, **trace_kw)
    ppm_pass(state, ph.position, ph.flux, ph.normal, n_emitted=n_paths)
    return ph.n_photons
