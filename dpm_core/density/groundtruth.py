"""Progressive-photon-mapping ground truth as one object: state, pass schedule, checkpoints,
convergence.

``GroundTruth`` runs PPM (``progressive.ppm_pass``, float64 state) at fixed shading points over
``n_passes = ceil(total_paths / paths_per_pass)`` passes; pass p traces ``paths_of_pass(p)`` fresh
light paths (``paths_per_pass``, the last pass the remainder) with the seed ``seed_of_pass(p)``,
gathers them and updates the state. Because pass p's photons depend only on (seed, scene, p),
a run resumed from ``to_dict()`` reaches the same state, bit for bit, as an unbroken one.

Convergence over the last doubling of paths: ``record_half`` keeps the image L_half after the
first pass that reached half the paths (``half_image``, checkpointed with the state), and
``convergence`` compares the final image with it and reads the final radius in pixel footprints.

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
from dpm_core.render.photons import PHOTON_SLOTS   # the tracer's int32 slots per launch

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
        self.half_image: np.ndarray | None = None  # L_half, [Q,3] float64 W m^-2 sr^-1 (``record_half``)
        self.half_emitted = 0                      # the paths emitted when it was taken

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

    def record_half(self, albedo) -> None:
        """Keep ``radiance(albedo)`` as ``half_image`` (and ``half_emitted``) once the passes done
        have emitted at least half of ``total_paths``; call it after every ``step`` (before half, and
        once an image is kept, it does nothing). A run resumed past half from a checkpoint without
        one (older checkpoints) takes it at its next pass instead."""
        if self.half_image is None and 2 * self.n_emitted >= self.total_paths:
            self.half_image, self.half_emitted = self.radiance(albedo), self.n_emitted

    # ------------------------------------------------------------------ checkpoints

    def to_dict(self) -> dict:
        """Everything needed to resume, as numpy arrays: the state's (``ProgressiveState.to_dict``),
        the schedule's (``total_paths``, ``paths_per_pass``, ``max_stored``, 0-d int64) and, once
        ``record_half`` kept it, ``half_image`` ([Q,3] float64) and ``half_emitted`` (0-d int64)."""
        d = self.state.to_dict()
        d.update({name: np.asarray(getattr(self, name), np.int64) for name in SCHEDULE})
        if self.half_image is not None:
            d.update(half_image=self.half_image, half_emitted=np.asarray(self.half_emitted, np.int64))
        return d

    @classmethod
    def from_dict(cls, d, *, trace: Trace, seed_of_pass: Callable[[int], int], device: str,
                  source: str = "checkpoint") -> "GroundTruth":
        """The object ``to_dict`` saved, continuing at its next pass. ``d``: a dict or an
        ``np.load`` archive. A missing array, a wrong shape or dtype, or counters that contradict
        the schedule raise ``ArtifactError`` naming ``source`` and the array. The half image is
        optional (without it, ``record_half`` takes one at the next pass)."""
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
        if "half_image" in arrays:
            half = int(arrays["half_emitted"])
            if not gt.total_paths <= 2 * half <= 2 * n_emitted:
                raise ArtifactError(f"{source}: half_emitted: expected {math.ceil(gt.total_paths / 2)}..{n_emitted} "
                                    f"(half of total_paths .. n_emitted), got {half}")
            gt.half_image, gt.half_emitted = arrays["half_image"], half
        return gt


def relative_change(L: np.ndarray, ref: np.ndarray) -> float:
    """``sum |L - ref| / sum |L|`` over every point and channel (0 for two black images): how
    much an image moved since ``ref``, the ground truth's convergence measure."""
    return float(np.abs(L - ref).sum() / max(float(np.abs(L).sum()), 1e-300))


def convergence(gt: GroundTruth, albedo, footprint: np.ndarray) -> dict:
    """How converged ``gt`` is, as a dict:

    - ``radius_px_median``, ``radius_px_p90``: the final radius R in pixel footprints
      (``footprint``: [Q] m per shading point, e.g. ``pixel_footprint``), median and 90th
      percentile over the lit shading points, those with non-zero radiance (an unlit point keeps
      its initial radius, which says nothing of convergence); ``lit_points``: how many.
    - ``change_last_doubling``: the relative L1 change of the image over the last doubling of
      paths, ``sum |L - L_half| / sum |L|`` over every point and channel, L = ``radiance(albedo)``
      and L_half = ``gt.half_image`` (``record_half``); ``half_emitted`` (None without a half
      image) and ``emitted``: the paths of L_half and L.

    Floats are NaN where undefined: no lit point; no half image, none taken before the last pass
    (``half_emitted == emitted``) or a black image."""
    L = gt.radiance(albedo) if len(gt) and gt.n_emitted else np.zeros((len(gt), 3))
    lit = np.abs(L).sum(1) > 0
    px = gt.state.radius.numpy()[lit] / np.maximum(np.asarray(footprint)[lit], 1e-300)
    total = float(np.abs(L).sum())
    half = gt.half_image
    change = (relative_change(L, half)
              if half is not None and total > 0 and gt.half_emitted < gt.n_emitted else math.nan)
    return {"radius_px_median": float(np.median(px)) if px.size else math.nan,
            "radius_px_p90": float(np.percentile(px, 90)) if px.size else math.nan,
            "lit_points": int(lit.sum()), "half_emitted": gt.half_emitted if half is not None else None,
            "emitted": int(gt.n_emitted), "change_last_doubling": change}


# name -> (dtype, trailing shape); the leading dimension of the per-point arrays is Q
_POINT_ARRAYS = {"position": (np.float32, (3,)), "normal": (np.float32, (3,)), "tau": (np.float64, (3,)),
                 "radius": (np.float64, ()), "count": (np.float64, ()), "radius0": (np.float64, ()),
                 "psi": (np.float64, ()), "lap": (np.float64, ())}
_SCALARS = {"alpha": "f", "plane_tolerance": "f", "cell_width": "f", "passes": "i", "n_emitted": "i",
            **{name: "i" for name in SCHEDULE}}


def check_checkpoint(d, source: str = "checkpoint") -> dict:
    """The arrays of a ``GroundTruth.to_dict`` checkpoint (a dict or an ``np.load`` archive), read
    and checked: every array present with its dtype and shape ([Q,3] / [Q] per point, 0-d
    counters, ``grid_box`` [2,3]; ``half_image`` [Q,3] float64 with ``half_emitted`` if there).
    Raises ``ArtifactError`` naming ``source`` and the array."""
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
    if "half_image" in keys:  # optional (``record_half``): older checkpoints resume without it
        img, n = get("half_image"), get("half_emitted")
        if img.shape != (q, 3) or img.dtype != np.float64:
            raise ArtifactError(f"{source}: half_image: expected float64 {[q, 3]} (Q = {q} shading points, from "
                                f"position), got {img.dtype.name} {list(img.shape)}")
        if n.shape != () or n.dtype.kind not in "iu":
            raise ArtifactError(f"{source}: half_emitted: expected an integer scalar, "
                                f"got {n.dtype.name} {list(n.shape)}")
        out.update(half_image=img, half_emitted=n)
    return out


__all__ = ["GroundTruth", "check_checkpoint", "convergence", "initial_radius", "pass_schedule", "pixel_footprint",
           "relative_change"]
