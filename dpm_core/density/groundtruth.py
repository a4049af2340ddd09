"""Progressive-photon-mapping ground truth as one object: state, pass schedule, checkpoints.

``GroundTruth`` runs PPM (``progressive.ppm_pass``, float64 state) at fixed shading points over
``n_passes = ceil(total_paths / paths_per_pass)`` passes; pass p traces ``paths_of_pass(p)`` fresh
light paths (``paths_per_pass``, the last pass the remainder) with the seed ``seed_of_pass(p)``,
gathers them and updates the state. Because pass p's photons depend only on (seed, scene, p),
a run resumed from ``to_dict()`` reaches the same state, bit for bit, as an unbroken one.

The density layer knows no renderer: photons come from the ``trace`` callable,
``trace(n_paths, seed, pass_index)``, returning an object whose ``position``, ``flux`` and
``normal`` are [n_photons] wp.arrays of vec3 on the state's device (world m, W per emitted path,
unit surface normal), e.g. ``dpm_core.render.trace_photons_device`` with one ``PhotonBuffers``
reused by every pass. The photons never leave the device.

Units: radii in metres, radiance in W m^-2 sr^-1 (``radiance``), as in ``progressive``.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from dpm_core.density.progressive import ProgressiveState, ppm_pass, progressive_init, radiance
from dpm_core.errors import ArtifactError

PHOTON_SLOTS = 2**31  # int32 photon slots of one trace launch: paths x max_stored must stay below
SCHEDULE = ("total_paths", "paths_per_pass", "max_stored")

Trace = Callable[[int, int, int], object]


def pixel_footprint(camera, position: np.ndarray) -> np.ndarray:
    """Side length (m) of one pixel's footprint at world points ``position`` [Q, 3],
    ``2 |x - eye| tan(fov/2) / height`` (``camera``: anything with ``eye`` (m), ``fov`` (vertical,
    degrees) and ``height`` (pixels), e.g. ``dpm_core.scene.Camera``); the distance along a
    specular camera path is approximated by the straight distance to the eye."""
    d = np.linalg.norm(np.asarray(position, np.float64) - np.asarray(camera.eye), axis=-1)
    return 2.0 * d * math.tan(math.radians(camera.fov) / 2.0) / camera.height


def initial_radius(camera, position: np.ndarray, radius_px: float) -> np.ndarray:
    """Initial PPM radius (m) per shading point: ``radius_px`` pixel footprints, at least 1 um."""
    return np.maximum(radius_px * pixel_footprint(camera, position), 1e-6)


def pass_schedule(total_paths: int, paths_per_pass: int, max_stored: int) -> int:
    """Number of passes of the schedule, after checking it: ``total_paths``, ``paths_per_pass`` and
    ``max_stored`` >= 1, and the largest pass's photon slots (paths x ``max_stored``) below 2^31,
    the trace's int32 limit. Raises ValueError naming the parameter."""
    for name, v in (("total_paths", total_paths), ("paths_per_pass", paths_per_pass), ("max_stored", max_stored)):
        if int(v) != v or v < 1:
            raise ValueError(f"{name}: expected an integer >= 1, got {v}")
    if min(paths_per_pass, total_paths) * max_stored >= PHOTON_SLOTS:
        raise ValueError(f"paths_per_pass: at most {(PHOTON_SLOTS - 1) // max_stored} paths per pass "
                         f"(x max_stored={max_stored} photon slots < 2^31), got {paths_per_pass}")
    return math.ceil(total_paths / paths_per_pass)


class GroundTruth:
    """PPM ground truth at Q fixed shading points, driven pass by pass.

    Args:
        position, normal: [Q,3] shading points and unit normals (world, m); a zero normal
            disables a point.
        radius0: initial radius (m), scalar or [Q] (e.g. ``initial_radius``).
        alpha: PPM fraction of new photons kept, 0 < alpha <= 1.
        total_paths, paths_per_pass: emitted light paths in all and per pass.
        max_stored: photons stored per path by the tracer (bounds a pass's photon slots).
        device: Warp device of the state.
        trace: ``trace(n_paths, seed, pass_index)`` -> photons (module doc).
        seed_of_pass: ``seed_of_pass(p)`` -> the seed of pass p.
    """

    def __init__(self, position, normal, radius0, *, alpha: float, total_paths: int, paths_per_pass: int,
                 max_stored: int, device: str, trace: Trace, seed_of_pass: Callable[[int], int]):
        self._setup(total_paths, paths_per_pass, max_stored, trace, seed_of_pass)
        self.state = progressive_init(position, normal, radius0, alpha=alpha, device=device)

    def _setup(self, total_paths, paths_per_pass, max_stored, trace, seed_of_pass) -> None:
        self.n_passes = pass_schedule(total_paths, paths_per_pass, max_stored)
        self.total_paths, self.paths_per_pass, self.max_stored = int(total_paths), int(paths_per_pass), int(max_stored)
        self.trace, self.seed_of_pass = trace, seed_of_pass

    # ------------------------------------------------------------------ schedule

    @property
    def passes(self) -> int:
        """Passes done."""
        return self.state.passes

    @property
    def n_emitted(self) -> int:
        """Light paths emitted by the passes done."""
        return self.state.n_emitted

    @property
    def done(self) -> bool:
        return self.state.passes >= self.n_passes

    def paths_of_pass(self, p: int) -> int:
        """Light paths of pass p: ``paths_per_pass``, the last pass the remainder."""
        return min(self.paths_per_pass, self.total_paths - p * self.paths_per_pass)

    def emitted_after(self, passes: int) -> int:
        """Light paths emitted by the first ``passes`` passes."""
        return min(passes * self.paths_per_pass, self.total_paths)

    def __len__(self) -> int:
        return len(self.state)

    # ------------------------------------------------------------------ estimation

    def step(self) -> int:
        """Run the next pass (trace fresh paths with ``seed_of_pass(p)``, PPM update); returns
        the number of photons it stored."""
        if self.done:
            raise RuntimeError(f"GroundTruth.step: all {self.n_passes} passes are done")
        p = self.state.passes
        n_paths = self.paths_of_pass(p)
        photons = self.trace(n_paths, self.seed_of_pass(p), p)
        ppm_pass(self.state, photons.position, photons.flux, photons.normal, n_emitted=n_paths)
        return int(photons.position.shape[0])

    def radiance(self, albedo, n_emitted_total: int | None = None) -> np.ndarray:
        """Outgoing radiance L = albedo / pi * E (W m^-2 sr^-1), float64 [Q,3] on the host;
        ``albedo`` scalar, [3] or [Q,3]; ``n_emitted_total`` defaults to the paths emitted."""
        return radiance(self.state, albedo, n_emitted_total)

    # ------------------------------------------------------------------ checkpoints

    def to_dict(self) -> dict:
        """Everything needed to resume, as numpy arrays: the state's (``ProgressiveState.to_dict``)
        and the schedule's (``total_paths``, ``paths_per_pass``, ``max_stored``, 0-d int64)."""
        d = self.state.to_dict()
        d.update({name: np.asarray(getattr(self, name), np.int64) for name in SCHEDULE})
        return d

    @classmethod
    def from_dict(cls, d, *, trace: Trace, seed_of_pass: Callable[[int], int], device: str,
                  source: str = "checkpoint") -> "GroundTruth":
        """The object ``to_dict`` saved, continuing at its next pass. ``d``: a dict or an
        ``np.load`` archive. A missing array, a wrong shape or dtype, or counters that contradict
        the schedule raise ``ArtifactError`` naming ``source`` and the array."""
        arrays = check_checkpoint(d, source)
        try:
            n_passes = pass_schedule(*(int(arrays[name]) for name in SCHEDULE))
        except ValueError as e:
            raise ArtifactError(f"{source}: {e}") from None
        passes, n_emitted = int(arrays["passes"]), int(arrays["n_emitted"])
        if not 0 <= passes <= n_passes:
            raise ArtifactError(f"{source}: passes: expected 0..{n_passes}, got {passes}")
        gt = cls.__new__(cls)
        gt._setup(*(int(arrays[name]) for name in SCHEDULE), trace, seed_of_pass)
        gt.state = ProgressiveState.from_dict(arrays, device=device)
        if n_emitted != gt.emitted_after(passes):
            raise ArtifactError(f"{source}: n_emitted: expected {gt.emitted_after(passes)} after {passes} "
                                f"passes of the schedule, got {n_emitted}")
        return gt


# name -> (dtype, trailing shape); the leading dimension of the per-point arrays is Q
_POINT_ARRAYS = {"position": (np.float32, (3,)), "normal": (np.float32, (3,)), "tau": (np.float64, (3,)),
                 "radius": (np.float64, ()), "count": (np.float64, ()), "radius0": (np.float64, ()),
                 "psi": (np.float64, ()), "lap": (np.float64, ())}
_SCALARS = {"alpha": "f", "plane_tolerance": "f", "cell_width": "f", "passes": "i", "n_emitted": "i",
            **{name: "i" for name in SCHEDULE}}


def check_checkpoint(d, source: str = "checkpoint") -> dict:
    """The arrays of a ``GroundTruth.to_dict`` checkpoint (a dict or an ``np.load`` archive), read
    and checked: every array present with its dtype and shape ([Q,3] / [Q] per point, 0-d
    counters, ``grid_box`` [2,3]). Raises ``ArtifactError`` naming ``source`` and the array."""
    keys = set(d.keys() if hasattr(d, "keys") else d.files)
    out = {}

    def get(name):
        if name not in keys:
            raise ArtifactError(f"{source}: {name}: missing (not a GroundTruth checkpoint, or truncated)")
        return np.asarray(d[name])

    position = get("position")
    q = position.shape[0] if position.ndim == 2 else 0
    for name, (dtype, tail) in _POINT_ARRAYS.items():
        a = get(name)
        if a.shape != (q, *tail) or a.dtype != dtype:
            raise ArtifactError(f"{source}: {name}: expected {np.dtype(dtype).name} {[q, *tail]} (Q = {q} shading "
                                f"points, from position), got {a.dtype.name} {list(a.shape)}")
        out[name] = a
    for name, kind in _SCALARS.items():
        a = get(name)
        if a.shape != () or a.dtype.kind not in ("iu" if kind == "i" else "f"):
            raise ArtifactError(f"{source}: {name}: expected a {'integer' if kind == 'i' else 'float'} scalar, "
                                f"got {a.dtype.name} {list(a.shape)}")
        out[name] = a
    box = get("grid_box")
    if box.shape != (2, 3) or box.dtype.kind != "f":
        raise ArtifactError(f"{source}: grid_box: expected float [2, 3], got {box.dtype.name} {list(box.shape)}")
    out["grid_box"] = box
    return out


__all__ = ["GroundTruth", "check_checkpoint", "initial_radius", "pass_schedule", "pixel_footprint"]
