"""The photon set: the one record every stage after `trace` reads.

Conventions (world frame, right-handed, y up in the procedural scenes):

* ``position`` [P, 3] float32 -- where the photon landed on a diffuse surface.
* ``wi`` [P, 3] float32 -- unit vector from the hit point *towards where the photon
  came from* (pbrt's ``wi``), so ``dot(wi, normal) > 0`` for a photon arriving on
  the lit side.
* ``flux`` [P, 3] float32 -- RGB flux Phi carried by the photon, in watts, *per
  emitted path*: each path starts with the total light power, so an irradiance
  estimate divides the gathered flux by ``n_emitted`` (see DESIGN.md).
* ``normal`` [P, 3] float32 -- geometric normal of the surface at the hit, facing
  the side the photon arrived from.
* ``n_emitted`` -- number of light paths emitted to produce this set (not the
  number of stored photons). Every estimator divides by it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class PhotonSet:
    position: np.ndarray
    wi: np.ndarray
    flux: np.ndarray
    normal: np.ndarray
    n_emitted: int
    seed: int = 0
    scene_hash: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        p = len(self.position)
        for name in ("position", "wi", "flux", "normal"):
            a = getattr(self, name)
            if a.shape != (p, 3):
                raise ValueError(f"PhotonSet.{name}: expected shape ({p}, 3), got {a.shape}")
        if int(self.n_emitted) < 0:
            raise ValueError(f"PhotonSet.n_emitted: must be >= 0, got {self.n_emitted}")

    def __len__(self) -> int:
        return len(self.position)

    @staticmethod
    def empty(n_emitted: int = 0) -> "PhotonSet":
        z = np.zeros((0, 3), np.float32)
        return PhotonSet(z, z.copy(), z.copy(), z.copy(), n_emitted)

    @staticmethod
    def concatenate(sets: list["PhotonSet"]) -> "PhotonSet":
        """Join photon sets traced independently; their emitted counts add."""
        if not sets:
            return PhotonSet.empty()
        cat = lambda n: np.concatenate([getattr(s, n) for s in sets]).astype(np.float32)  # noqa: E731
        return PhotonSet(cat("position"), cat("wi"), cat("flux"), cat("normal"),
                         sum(int(s.n_emitted) for s in sets), sets[0].seed, sets[0].scene_hash)
