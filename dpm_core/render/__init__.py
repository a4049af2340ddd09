"""Warp renderer: scene upload, ray casting, camera G-buffer, photon tracing.

Runs on ``cpu`` and ``cuda``; see docs/render.md for the conventions.
"""

from .camera import GBuffer, gbuffer_preview, render_gbuffer
from .photons import (DevicePhotons, PhotonBuffers, iter_photon_chunks, trace_photons,
                      trace_photons_device)
from .raycast import RayHits, cast_rays
from .scene import DeviceScene, build_device_scene

__all__ = [
    "DeviceScene", "build_device_scene", "RayHits", "cast_rays", "GBuffer", "render_gbuffer",
    "gbuffer_preview", "DevicePhotons", "PhotonBuffers", "trace_photons", "trace_photons_device",
    "iter_photon_chunks",
]
