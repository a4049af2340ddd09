"""Progressive-photon-mapping ground truth: one pass = trace fresh light paths on the
device, gather them at the fixed shading points, update the float64 state.

The stage ``gt`` drives the passes (seeds, checkpoints, logs); this module holds
the arithmetic so a notebook can run the same loop.
"""

from __future__ import annotations

import math

import numpy as np

from dpm_core.density import ProgressiveState, ppm_pass, progressive_init
from dpm_core.render import DeviceScene, PhotonBuffers, trace_photons_device
from dpm_core.scene import Camera


def pixel_footprint(camera: Camera, position: np.ndarray) -> np.ndarray:
    """Side length (m) of one pixel's footprint at world points ``position`` [Q, 3],
    ``2 |x - eye| tan(fov/2) / height`` -- the distance along a specular camera
    path is approximated by the straight distance to the eye."""
    d = np.linalg.norm(np.asarray(position, np.float64) - np.asarray(camera.eye), axis=-1)
    return 2.0 * d * math.tan(math.radians(camera.fov) / 2.0) / camera.height


def init_state(camera: Camera, position: np.ndarray, normal: np.ndarray, radius_px: float,
               alpha: float, device: str) -> ProgressiveState:
    """PPM state at Q shading points, initial radius ``radius_px`` pixel footprints."""
    r0 = np.maximum(radius_px * pixel_footprint(camera, position), 1e-6)
    return progressive_init(position, normal, r0, alpha=alpha, device=device)


def ppm_ground_truth_pass(dscene: DeviceScene, state: ProgressiveState, n_paths: int, seed: int,
                          buffers: PhotonBuffers, **trace_kw) -> int:
    """Trace ``n_paths`` fresh light paths with ``seed`` and apply one PPM update;
    the photons never leave the device. Returns the number of stored photons."""
    ph = trace_photons_device(dscene, n_paths, seed, buffers=buffers, **trace_kw)
    ppm_pass(state, ph.position, ph.flux, ph.normal, n_emitted=n_paths)
    return ph.n_photons
