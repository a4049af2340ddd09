"""The closed-form planar-mirror caustic shared by the gt-stage and evaluation tests:
a light facing up under a large horizontal mirror, so the floor sees the mirrored light times the
mirror's reflectance; the floor's tiny albedo makes floor -> mirror -> floor light negligible."""

from __future__ import annotations

import math

import numpy as np

H_LIGHT, H_MIRROR, SIDE, POWER, RHO, ALBEDO = 1.0, 2.0, 0.5, 30.0, 0.8, 1e-3


def mirror_scene(size: int) -> dict:
    return {
        "name": "mirror_closed_form",
        "camera": {"eye": [0.0, 1.5, 0.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 0.0, -1.0],
                   "fov": 30.0, "width": size, "height": size},
        "shapes": [
            {"type": "quad", "corner": [-10, 0, 10], "edge_u": [20, 0, 0], "edge_v": [0, 0, -20],
             "material": {"type": "diffuse", "albedo": [ALBEDO] * 3}},
            {"type": "quad", "corner": [-10, H_MIRROR, -10], "edge_u": [20, 0, 0], "edge_v": [0, 0, 20],
             "material": {"type": "mirror", "reflectance": [RHO] * 3}},
        ],
        "lights": [{"corner": [-SIDE / 2, H_LIGHT, -SIDE / 2], "edge_u": [0, 0, SIDE], "edge_v": [SIDE, 0, 0],
                    "power": [POWER] * 3}],
    }


def analytic_floor_radiance(x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """L = albedo/pi * E, E = rho * L_e * integral of c^2/(c^2 + d^2)^2 over the mirrored light."""
    c = 2 * H_MIRROR - H_LIGHT
    Le = POWER / (math.pi * SIDE * SIDE)       # Lambertian emitter: Phi = L * pi * A
    n = 200
    u = (np.arange(n) + 0.5) / n * SIDE - SIDE / 2
    lu, lv = np.meshgrid(u, u)
    d2 = (x[:, None, None] - lu) ** 2 + (z[:, None, None] - lv) ** 2
    E = RHO * Le * (c * c / (c * c + d2) ** 2).sum((1, 2)) * (SIDE / n) ** 2
    return ALBEDO / math.pi * E
