"""Procedural training scenes, after the paper (Sec. 5): a box room, 1-16 random
primitives with random bump maps placed roughly on a grid over the floor,
several quad area lights at random positions and rotations, random mirror,
dielectric or diffuse materials with at least one specular shape, and a camera
that sees the floor.

Every random draw comes from ``numpy.random.default_rng(SeedSequence([seed,
index]))``, and every number is rounded to 6 digits before it enters the scene,
so the same ``(seed, index)`` gives byte-identical scene files on any machine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import model as m
from .limits import MAX_RESOLUTION, excerpt

_PRIMITIVES = ("sphere", "box", "cylinder", "torus", "quad")


# Bounds that keep every drawn scene inside the scene-file ranges (dpm_core.scene.limits): a
# room of at least 1 m split into at most 32 x 32 grid cells still gives shapes of >= 5 mm (bump
# frequency <= 12 / 5e-3 < 1e4 1/m); a light's channel gets at most 1.67x its drawn power.
ROOM_RANGE = (1.0, 1000.0)        # m
LIGHT_POWER_RANGE = (1e-3, 1e11)  # W per light
MAX_SHAPES = 1024
MAX_LIGHTS = 256


@dataclass(frozen=True)
class ProceduralConfig:
    """Settings of the procedural scene distribution. Invalid settings (a value of the
    wrong type, a probability outside [0, 1], an empty or inverted range) raise
    ``ValueError("procedural.<field>: ...")`` here, before any scene is drawn."""

    width: int = 64                # image width in pixels
    height: int = 64               # image height in pixels
    min_shapes: int = 1
    max_shapes: int = 16
    min_lights: int = 1
    max_lights: int = 4
    p_specular: float = 0.6        # probability that a shape is mirror or dielectric
    p_dielectric: float = 0.6      # among specular shapes
    p_bump: float = 0.5
    room_size: tuple[float, float] = (4.0, 8.0)   # floor edge length range, metres
    light_power: tuple[float, float] = (20.0, 200.0)  # total W per light
    max_attempts: int = 64         # redraws allowed to get a scene with a specular shape

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            _int(name, getattr(self, name), 1, MAX_RESOLUTION)
        _int("min_shapes", self.min_shapes, 1, MAX_SHAPES)
        _int("min_lights", self.min_lights, 1, MAX_LIGHTS)
        _int("max_attempts", self.max_attempts, 1, 1_000_000)
        _int("max_shapes", self.max_shapes, -2**63, MAX_SHAPES)
        _int("max_lights", self.max_lights, -2**63, MAX_LIGHTS)
        if self.min_shapes > self.max_shapes:
            raise ValueError(f"procedural.max_shapes: must be >= min_shapes (min_shapes/max_shapes), "
                             f"got {self.min_shapes}, {self.max_shapes}")
        if self.min_lights > self.max_lights:
            raise ValueError(f"procedural.max_lights: must be >= min_lights (min_lights/max_lights), "
                             f"got {self.min_lights}, {self.max_lights}")
        p = _float("p_specular", self.p_specular, 0.0, 1.0)
        if p == 0.0:  # every scene needs a specular shape: p = 0 would redraw forever
            raise ValueError("procedural.p_specular: must be in (0, 1], got 0")
        _float("p_dielectric", self.p_dielectric, 0.0, 1.0)
        _float("p_bump", self.p_bump, 0.0, 1.0)
        _range("room_size", self.room_size, *ROOM_RANGE, " m")
        _range("light_power", self.light_power, *LIGHT_POWER_RANGE, " W")


def _int(name: str, v, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise ValueError(f"procedural.{name}: expected an integer, got {excerpt(v)}")
    if not lo <= v <= hi:
        raise ValueError(f"procedural.{name}: must be in [{lo}, {hi}], got {v}")
    return int(v)


def _float(name: str, v, lo: float, hi: float, unit: str = "") -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"procedural.{name}: expected a number, got {excerpt(v)}")
    if not (math.isfinite(v) and lo <= v <= hi):  # NaN fails both comparisons
        raise ValueError(f"procedural.{name}: must be in [{lo:g}, {hi:g}]{unit}, got {excerpt(v)}")
    return float(v)


def _range(name: str, v, lo: float, hi: float, unit: str) -> None:
    if not isinstance(v, (tuple, list)) or len(v) != 2:
        raise ValueError(f"procedural.{name}: expected [min, max], got {excerpt(v)}")
    a = _float(f"{name}[0]", v[0], lo, hi, unit)
    b = _float(f"{name}[1]", v[1], lo, hi, unit)
    if a > b:
        raise ValueError(f"procedural.{name}: min must be <= max, got {excerpt(list(v))}")


def _r(x) -> float:
    return round(float(x), 6)


def _v(x) -> tuple[float, float, float]:
    return (_r(x[0]), _r(x[1]), _r(x[2]))


def _rotate(v: np.ndarray, yaw: float, tilt: float) -> np.ndarray:
    """Tilt about x, then yaw about y (radians)."""
    c, s = math.cos(tilt), math.sin(tilt)
    v = np.array([v[0], c * v[1] - s * v[2], s * v[1] + c * v[2]])
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * v[0] + s * v[2], v[1], -s * v[0] + c * v[2]])


def _material(rng: np.random.Generator, cfg: ProceduralConfig, specular: bool) -> m.Material:
    if specular:
        tint = 1.0 - rng.uniform(0.0, 0.3, 3) * (rng.random() < 0.5)
        if rng.random() < cfg.p_dielectric:
            return m.Dielectric(ior=_r(rng.uniform(1.3, 1.8)), transmittance=_v(tint))
        return m.Mirror(reflectance=_v(tint))
    return m.Diffuse(albedo=_v(rng.uniform(0.2, 0.9, 3)))


def _bump(rng: np.random.Generator, cfg: ProceduralConfig, size: float) -> m.Bump | None:
    if rng.random() >= cfg.p_bump:
        return None
    return m.Bump(amplitude=_r(rng.uniform(0.02, 0.3)), frequency=_r(rng.uniform(2.0, 12.0) / size),
                  seed=int(rng.integers(0, 2**31 - 1)))


def _shape(rng, cfg, kind: str, cx: float, cz: float, cell: float, specular: bool) -> m.Shape:
    s = cell * rng.uniform(0.25, 0.45)          # characteristic half-size
    mat = _material(rng, cfg, specular)
    bump = _bump(rng, cfg, s)
    lift = rng.uniform(0.0, 0.5) * s if rng.random() < 0.3 else 0.0   # some shapes float
    rot = (_r(rng.uniform(-20, 20)), _r(rng.uniform(0, 360)), _r(rng.uniform(-20, 20)))
    if kind == "sphere":
        return m.Sphere(center=_v((cx, s + lift, cz)), radius=_r(s), material=mat, bump=bump)
    if kind == "box":
        size = rng.uniform(0.8, 2.0, 3) * s
        return m.Box(center=_v((cx, size[1] / 2 * 1.3 + lift, cz)), size=_v(size), rotation=rot,
                     material=mat, bump=bump)
    if kind == "cylinder":
        h = rng.uniform(0.8, 2.5) * s
        return m.Cylinder(center=_v((cx, h / 2 * 1.2 + lift, cz)), radius=_r(s * 0.7), height=_r(h),
                          rotation=rot, material=mat, bump=bump)
    if kind == "torus":
        minor = s * rng.uniform(0.15, 0.4)
        return m.Torus(center=_v((cx, s + lift, cz)), major_radius=_r(s), minor_radius=_r(minor),
                       rotation=(_r(rng.uniform(0, 90)), rot[1], 0.0), material=mat, bump=bump)
    # quad: a standing, tilted panel (a mirror panel throws a sharp caustic)
    yaw, tilt = math.radians(rot[1]), math.radians(rng.uniform(-30, 30))
    w, h = 2 * s * rng.uniform(0.8, 1.5), 2 * s * rng.uniform(0.8, 1.5)
    eu = _rotate(np.array([w, 0.0, 0.0]), yaw, 0.0)
    ev = _rotate(np.array([0.0, h, 0.0]), yaw, tilt)
    corner = np.array([cx, 0.05 * s + lift, cz]) - 0.5 * eu
    return m.Quad(corner=_v(corner), edge_u=_v(eu), edge_v=_v(ev), material=mat, bump=bump)


def _room(rng, size: float, height: float) -> list[m.Shape]:
    """Six inward-facing diffuse walls of a closed box room, floor at y = 0."""
    a, h = size / 2, height
    alb = lambda: m.Diffuse(albedo=_v(rng.uniform(0.3, 0.85, 3)))  # noqa: E731
    return [
        m.Quad(corner=_v((-a, 0, a)), edge_u=_v((2 * a, 0, 0)), edge_v=_v((0, 0, -2 * a)), material=alb()),  # floor
        m.Quad(corner=_v((-a, h, -a)), edge_u=_v((2 * a, 0, 0)), edge_v=_v((0, 0, 2 * a)), material=alb()),  # ceiling
        m.Quad(corner=_v((-a, 0, -a)), edge_u=_v((2 * a, 0, 0)), edge_v=_v((0, h, 0)), material=alb()),     # back
        m.Quad(corner=_v((a, 0, a)), edge_u=_v((-2 * a, 0, 0)), edge_v=_v((0, h, 0)), material=alb()),      # front
        m.Quad(corner=_v((-a, 0, a)), edge_u=_v((0, 0, -2 * a)), edge_v=_v((0, h, 0)), material=alb()),     # left
        m.Quad(corner=_v((a, 0, -a)), edge_u=_v((0, 0, 2 * a)), edge_v=_v((0, h, 0)), material=alb()),      # right
    ]


def _lights(rng, cfg: ProceduralConfig, size: float, height: float) -> list[m.QuadLight]:
    out = []
    for _ in range(int(rng.integers(cfg.min_lights, cfg.max_lights + 1))):
        w, d = size * rng.uniform(0.04, 0.15, 2)
        yaw, tilt = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(0, 50))
        # edge_u x edge_v = x cross z = -y before the tilt: the light faces the floor.
        eu = _rotate(np.array([w, 0.0, 0.0]), yaw, tilt)
        ev = _rotate(np.array([0.0, 0.0, d]), yaw, tilt)
        c = np.array([rng.uniform(-0.35, 0.35) * size, rng.uniform(0.6, 0.92) * height,
                      rng.uniform(-0.35, 0.35) * size])
        color = rng.uniform(0.6, 1.0, 3)
        power = rng.uniform(*cfg.light_power) * color / color.sum() * 3
        out.append(m.QuadLight(corner=_v(c - 0.5 * (eu + ev)), edge_u=_v(eu), edge_v=_v(ev), power=_v(power)))
    return out


def random_scene(seed: int, index: int, cfg: ProceduralConfig = ProceduralConfig()) -> m.Scene:
    """The ``index``-th procedural scene of the set drawn with ``seed``."""
    for attempt in range(cfg.max_attempts):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(index), attempt]))
        size = rng.uniform(*cfg.room_size)
        height = size * rng.uniform(0.6, 0.9)
        n = int(rng.integers(cfg.min_shapes, cfg.max_shapes + 1))
        g = math.ceil(math.sqrt(n))
        cell = 0.7 * size / g                       # the grid covers the middle 70% of the floor
        cells = rng.permutation(g * g)[:n]
        shapes = []
        for c in cells:
            i, j = divmod(int(c), g)
            cx = (-0.35 * size + (j + 0.5) * cell) + rng.uniform(-0.15, 0.15) * cell
            cz = (-0.35 * size + (i + 0.5) * cell) + rng.uniform(-0.15, 0.15) * cell
            kind = _PRIMITIVES[int(rng.integers(len(_PRIMITIVES)))]
            shapes.append(_shape(rng, cfg, kind, cx, cz, cell, rng.random() < cfg.p_specular))
        if not any(isinstance(s.material, (m.Mirror, m.Dielectric)) for s in shapes):
            continue  # no specular shape, no caustic: not worth a photon
        eye = np.array([rng.uniform(-0.1, 0.1) * size, rng.uniform(0.45, 0.7) * height, 0.45 * size])
        look = np.array([rng.uniform(-0.05, 0.05) * size, 0.0, rng.uniform(-0.2, 0.05) * size])
        camera = m.Camera(eye=_v(eye), look_at=_v(look), up=(0.0, 1.0, 0.0),
                          fov=_r(rng.uniform(50, 70)), width=cfg.width, height=cfg.height)
        return m.Scene(camera=camera, shapes=tuple(_room(rng, size, height) + shapes),
                       lights=tuple(_lights(rng, cfg, size, height)), name=f"procedural_{seed}_{index}")
    raise RuntimeError(f"no scene with a specular shape in {cfg.max_attempts} draws "
                       f"(procedural.p_specular={cfg.p_specular})")
