"""Warp renderer: scene upload, ray casting, camera G-buffer, photon tracing.

Runs on ``cpu`` and ``cuda``; see docs/render.md for the conventions. ``SceneBuildOptions``
and ``TraceTuning`` hold the knobs that exist for comparisons and benchmarks; their defaults
are what every stage uses.
"""

from .camera import GBuffer, gbuffer_preview, render_gbuffer
from .photons import (DevicePhotons, PhotonBuffers, TraceTuning, iter_photon_chunks, trace_photons,
                      trace_photons_device)
from .raycast import RayHits, cast_rays
from .scene import DeviceScene, SceneBuildOptions, build_device_scene

__all__ = [
    "DeviceScene", "SceneBuildOptions", "build_device_scene", "RayHits", "cast_rays", "GBuffer", "render_gbuffer",
    "gbuffer_preview", "DevicePhotons", "PhotonBuffers", "TraceTuning", "trace_photons",
    "trace_photons_device", "iter_photon_chunks",
]
