"""Generate the six evaluation scenes and their meshes (deterministic, byte for byte).

    python tools/make_eval_scenes.py            # writes data/scenes/*.yaml and data/scenes/meshes/*.ply
    python tools/make_eval_scenes.py --out DIR  # somewhere else (same bytes)

Scenes (512 x 512, metres, y up; docs/render.md describes the material conventions):

* ``glass_egg``   -- a glass egg (lathe profile) lying on a table, lit from the side;

* ``red_wine``    -- a wine glass (lathe) holding red wine: glass/air, wine/glass (ior 1.33 inside,
  ext_ior 1.5) and wine/air interfaces, the wine's colour from Beer-Lambert absorption;
* ``rings``       -- three mirror-metal rings (lathe bands) on a floor, a low light (~20 degrees
  elevation): cardioid and nephroid caustics inside them;
* ``water_pool``  -- shallow (0.3 m) wavy water (height-field volume) over a tiled pool floor, lit
  from above; ``water_pool_deep`` the same at 1.2 m;
* ``complex_glass`` -- a glass trefoil-knot tube (sweep, >= 100k triangles) on a table.

Lights are small and near: a Lambertian quad sends a fraction ~ (solid angle / pi) of its paths
at the object, so half the distance and half the size keep a caustic's sharpness and store ~4x
the photons per path.

Only numpy arithmetic on fixed parameters: no random state, so the PLY bytes are a function of
this file (and numpy's float64 sin/cos).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from dpm_core.scene import dump_scene  # noqa: E402
from dpm_core.scene import model as m  # noqa: E402
from dpm_core.scene.meshgen import height_field_volume, lathe, quads_mesh, tube, write_ply  # noqa: E402

SIZE = 512
GLASS = m.Dielectric(ior=1.5)


def light_facing(center, target, size: float, power: float) -> m.QuadLight:
    """Square quad light of edge ``size`` centred on ``center``, emitting towards ``target``."""
    c, t = np.asarray(center, np.float64), np.asarray(target, np.float64)
    n = (t - c) / np.linalg.norm(t - c)
    a = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
    eu = a / np.linalg.norm(a) * size
    ev = np.cross(n, eu)      # cross(eu, ev) = size^2 n: emits along n
    ev = ev / np.linalg.norm(ev) * size
    corner = c - eu / 2 - ev / 2
    return m.QuadLight(corner=_t(corner), edge_u=_t(eu), edge_v=_t(ev), power=(power,) * 3)


def _t(v) -> tuple[float, float, float]:
    return tuple(round(float(x), 6) for x in v)  # type: ignore[return-value]


def floor_quad(half: float, albedo=(0.7, 0.7, 0.7), y: float = 0.0) -> m.Quad:
    return m.Quad(corner=(-half, y, half), edge_u=(2 * half, 0.0, 0.0), edge_v=(0.0, 0.0, -2 * half),
                  material=m.Diffuse(albedo))


def back_wall(half: float, z: float, height: float, albedo=(0.6, 0.6, 0.6)) -> m.Quad:
    return m.Quad(corner=(-half, 0.0, z), edge_u=(2 * half, 0.0, 0.0), edge_v=(0.0, height, 0.0),
                  material=m.Diffuse(albedo))


def camera(eye, look_at, fov) -> m.Camera:
    return m.Camera(eye=eye, look_at=look_at, fov=fov, width=SIZE, height=SIZE)


# ----------------------------------------------------------------------------- glass egg
def egg_mesh():
    """Egg profile (blunt end down), 0.3 m long, max radius ~0.1 m: r = b sin t (1 + k cos t),
    y = a (1 - cos t), t in [0, pi]."""
    a, b, k = 0.15, 0.1, 0.12
    t = np.linspace(0.0, np.pi, 81)
    prof = np.stack([b * np.sin(t) * (1 + k * np.cos(t)), a * (1 - np.cos(t))], 1)
    prof[0, 0] = prof[-1, 0] = 0.0
    return lathe([prof], 128)


def glass_egg(meshes: dict) -> m.Scene:
    v, f = meshes["egg"]
    r_max = float(np.max(np.hypot(v[:, 0], v[:, 2])))
    # lying on its side: local y (the axis) -> world -x; the widest circle touches the table
    egg = m.Mesh(file="meshes/egg.ply", translate=(0.15, round(r_max + 1e-3, 6), 0.0), rotation=(0.0, 0.0, 90.0),
                 material=GLASS)
    # light behind-left: the egg focuses it onto the table in front of it, towards the camera
    return m.Scene(name="glass_egg", camera=camera((0.3, 0.5, 0.95), (0.08, 0.04, 0.08), 38.0),
                   shapes=(floor_quad(1.5), back_wall(1.5, -1.0, 1.5), egg),
                   lights=(light_facing((-0.375, 0.45, -0.225), (0.0, 0.1, 0.0), 0.05, 10.0),))


# ----------------------------------------------------------------------------- red wine
WINE_SIGMA = (6.0, 45.0, 60.0)   # 1/m: red passes, green and blue are absorbed within centimetres


def wine_glass_profiles():
    """(glass, wine/glass interface, wine top) profiles, metres: foot r 35 mm, stem r 4.5 mm,
    bowl inner radius 42 mm (half ellipse below its widest point at y = 135 mm, tapering to
    the rim at 200 mm), wall 2 mm, wine up to y = 130 mm."""
    Rf, tf, rs = 0.035, 0.004, 0.0045
    yc, Rin, h, w, yr, yw = 0.135, 0.042, 0.045, 0.002, 0.200, 0.130

    def r_in(y):
        y = np.asarray(y, np.float64)
        low = Rin * np.sqrt(np.clip(1 - ((y - yc) / h) ** 2, 0, 1))
        s = (y - yc) / (yr - yc)
        return np.where(y <= yc, low, Rin * (1 - 0.2 * s ** 2))

    def r_out(y):
        y = np.asarray(y, np.float64)
        low = (Rin + w) * np.sqrt(np.clip(1 - ((y - yc) / (h + w)) ** 2, 0, 1))
        s = (y - yc) / (yr - yc)
        return np.where(y <= yc, low, Rin * (1 - 0.2 * s ** 2) + w)

    y_join = yc - (h + w) * np.sqrt(1 - (rs / (Rin + w)) ** 2)   # the outer ellipse meets the stem
    # ellipse parts sampled by angle (dense where the radius changes fast), the taper by height
    ang_o = np.linspace(np.arcsin((y_join - yc) / (h + w)), 0.0, 48)
    y_taper = np.linspace(yc, yr, 25)
    outer = np.concatenate([np.stack([(Rin + w) * np.cos(ang_o), yc + (h + w) * np.sin(ang_o)], 1),
                            np.stack([r_out(y_taper[1:]), y_taper[1:]], 1)])
    outer[0, 0] = rs
    inner_up = np.stack([r_in(y_taper[::-1]), y_taper[::-1]], 1)
    ang_w = np.arcsin((yw - yc) / h)
    a_mid = np.linspace(0.0, ang_w, 3)
    inner_mid = np.stack([Rin * np.cos(a_mid), yc + h * np.sin(a_mid)], 1)
    glass_inner = np.concatenate([inner_up, inner_mid[1:]])
    a_i = np.linspace(-np.pi / 2, ang_w, 44)
    wine_side = np.stack([Rin * np.cos(a_i), yc + h * np.sin(a_i)], 1)
    wine_side[0, 0] = 0.0
    wine_side[-1] = glass_inner[-1]          # the shared ring: same numbers, so the same vertices
    y_top = float(glass_inner[-1, 1])
    wine_top = np.stack([np.linspace(glass_inner[-1, 0], 0.0, 12), np.full(12, y_top)], 1)
    wine_top[0] = glass_inner[-1]
    glass = [np.array([[0.0, 0.0], [Rf, 0.0]]), np.array([[Rf, 0.0], [Rf, tf]]),
             np.array([[Rf, tf], [rs + 0.004, tf + 0.0015], [rs, tf + 0.004]]),
             np.array([[rs, tf + 0.004], [rs, y_join]]), outer,
             np.array([outer[-1], inner_up[0]]), glass_inner]
    return glass, [wine_side], [wine_top]


def red_wine(meshes: dict) -> m.Scene:
    wine_side = m.Dielectric(ior=1.33, ext_ior=1.5, absorption=WINE_SIGMA)   # wine inside, glass outside
    wine_top = m.Dielectric(ior=1.33, absorption=WINE_SIGMA)                 # wine inside, air above
    lift = (0.0, 5e-4, 0.0)  # the foot off the table (coincident faces); one placement keeps the shared rings equal
    shapes = (floor_quad(0.6, (0.75, 0.75, 0.72)), back_wall(0.6, -0.35, 0.6),
              m.Mesh(file="meshes/wine_glass.ply", translate=lift, material=GLASS),
              m.Mesh(file="meshes/wine_side.ply", translate=lift, material=wine_side),
              m.Mesh(file="meshes/wine_top.ply", translate=lift, material=wine_top))
    return m.Scene(name="red_wine", camera=camera((0.2, 0.24, 0.42), (-0.01, 0.07, -0.04), 36.0), shapes=shapes,
                   lights=(light_facing((-0.19, 0.28, 0.13), (0.0, 0.12, 0.0), 0.027, 2.0),))


# ----------------------------------------------------------------------------- rings
RINGS = ((0.28, 0.12, (0.0, -0.1)), (0.17, 0.09, (0.42, 0.3)), (0.12, 0.07, (-0.38, 0.32)))  # inner r, height, (x, z)
METAL = m.Mirror((0.95, 0.78, 0.45))   # gold-like reflectance


def ring_mesh(r_inner: float, height: float, thick: float = 0.012, corner: float = 0.004, segments: int = 192):
    """Band cross-section: a rounded rectangle, walked counter-clockwise in (r, y) so the
    normal points out of the metal (one closed polyline loop, no creases)."""
    r0, r1, y0, y1 = r_inner, r_inner + thick, 0.0, height
    pts = []
    # corners (centre, start angle) in counter-clockwise order: bottom-right, top-right, top-left, bottom-left
    for cx, cy, a0 in ((r1 - corner, y0 + corner, -np.pi / 2), (r1 - corner, y1 - corner, 0.0),
                       (r0 + corner, y1 - corner, np.pi / 2), (r0 + corner, y0 + corner, np.pi)):
        a = a0 + np.linspace(0.0, np.pi / 2, 5)
        pts.append(np.stack([cx + corner * np.cos(a), cy + corner * np.sin(a)], 1))
        # a straight side, subdivided so the smooth normals stay flat along it
    loop = []
    for i, arc in enumerate(pts):
        loop.append(arc)
        nxt = pts[(i + 1) % 4][0]
        loop.append(np.linspace(arc[-1], nxt, 6)[1:-1])
    return lathe([np.concatenate(loop)], segments, closed_loop=True)


def rings(meshes: dict) -> m.Scene:
    shapes = [floor_quad(1.5, (0.72, 0.72, 0.72))]
    for i, (_, _, (x, z)) in enumerate(RINGS):
        shapes.append(m.Mesh(file=f"meshes/ring_{i}.ply", translate=(x, 5e-4, z), material=METAL))
    return m.Scene(name="rings", camera=camera((0.0, 1.35, 1.25), (0.0, 0.0, 0.05), 42.0), shapes=tuple(shapes),
                   lights=(light_facing((0.0, 0.4, -1.05), (0.0, 0.05, 0.0), 0.04, 35.0),))


# ----------------------------------------------------------------------------- water pools
WATER_SIGMA = (0.45, 0.06, 0.02)   # 1/m, pure water's order of magnitude: deep water turns cyan
TILE = 0.2
TILE_A, TILE_B = (0.82, 0.82, 0.78), (0.18, 0.42, 0.68)


def waves(X, Z, wavelength0: float, steepness: float, n: int = 7):
    """Sum of ``n`` sinusoids, wavelengths wavelength0 * 0.78^i, directions by the golden angle,
    amplitude = steepness * wavelength (every wave equally steep)."""
    h = np.zeros_like(X)
    for i in range(n):
        lam = wavelength0 * 0.78 ** i
        th = 2.39996323 * i + 0.4
        k = 2 * np.pi / lam
        h += steepness * lam * np.sin(k * (np.cos(th) * X + np.sin(th) * Z) + 1.7 * i)
    return h


def pool_tiles(half: float, wall: float):
    """Checkerboard tiles of the pool's floor (y = 0) and four walls (height ``wall``), as
    two quad meshes (albedo A, albedo B); normals face into the pool."""
    n = int(round(2 * half / TILE))
    rows = int(round(wall / TILE))
    a, b = [], []
    for i in range(n):
        for j in range(n):
            (a if (i + j) % 2 == 0 else b).append(((-half + i * TILE, 0.0, -half + j * TILE),
                                                   (0.0, 0.0, TILE), (TILE, 0.0, 0.0)))
        for r in range(rows):
            u = -half + i * TILE
            y = r * TILE
            for k, rect in enumerate((((u, y, -half), (TILE, 0, 0), (0, TILE, 0)),
                                      ((u + TILE, y, half), (-TILE, 0, 0), (0, TILE, 0)),
                                      ((-half, y, u + TILE), (0, 0, -TILE), (0, TILE, 0)),
                                      ((half, y, u), (0, 0, TILE), (0, TILE, 0)))):
                (a if (i + r + k) % 2 == 0 else b).append(rect)
    return quads_mesh(a), quads_mesh(b)


def pool_meshes(depth: float, wall: float, wavelength0: float, steepness: float, n_waves: int, grid: int = 160):
    half, lip = 1.0, 0.01
    # the water's sides and bottom sit 1 cm inside the walls and the floor, so every ray in the
    # water meets a tile first: the volume is closed for the renderer, and only its wavy top is seen
    water = height_field_volume(grid, grid, (-half - lip, half + lip), (-half - lip, half + lip), -lip,
                                lambda X, Z: depth + waves(X, Z, wavelength0, steepness, n_waves))
    return water, *pool_tiles(half, wall)


def water_pool(meshes: dict, name: str, depth: float, wall: float, eye_z: float) -> m.Scene:
    half, deck = 1.0, 1.0
    deck_mat = m.Diffuse((0.62, 0.6, 0.56))
    decks = (m.Quad(corner=(-half - deck, wall, -half - deck), edge_u=(0, 0, 2 * (half + deck)), edge_v=(deck, 0, 0),
                    material=deck_mat),
             m.Quad(corner=(half, wall, -half - deck), edge_u=(0, 0, 2 * (half + deck)), edge_v=(deck, 0, 0),
                    material=deck_mat),
             m.Quad(corner=(-half, wall, -half - deck), edge_u=(0, 0, deck), edge_v=(2 * half, 0, 0), material=deck_mat),
             m.Quad(corner=(-half, wall, half), edge_u=(0, 0, deck), edge_v=(2 * half, 0, 0), material=deck_mat))
    shapes = (m.Mesh(file=f"meshes/{name}_water.ply", material=m.Dielectric(ior=1.33, absorption=WATER_SIGMA)),
              m.Mesh(file=f"meshes/{name}_tiles_a.ply", material=m.Diffuse(TILE_A)),
              m.Mesh(file=f"meshes/{name}_tiles_b.ply", material=m.Diffuse(TILE_B))) + decks
    eye_y = wall + 1.9
    return m.Scene(name=name, camera=camera((0.0, eye_y, eye_z), (0.0, 0.0, -0.15), 48.0), shapes=shapes,
                   lights=(light_facing((0.25, wall + 3.0, 0.15), (0.25, 0.0, 0.15), 0.15, 400.0),))


# ----------------------------------------------------------------------------- complex glass
def knot_mesh(n_along: int = 1536, n_around: int = 40):
    """Trefoil knot (sin t + 2 sin 2t, cos t - 2 cos 2t, -sin 3t) scaled to 0.08 m per unit
    (about 0.44 x 0.4 x 0.16 m), tube radius 0.03 m (its strands are 0.097 m apart, its
    smallest radius of curvature is 0.10 m): 2 * 1536 * 40 = 122,880 triangles."""
    t = 2 * np.pi * np.arange(n_along) / n_along
    c = 0.08 * np.stack([np.sin(t) + 2 * np.sin(2 * t), np.cos(t) - 2 * np.cos(2 * t), -np.sin(3 * t)], 1)
    return tube(c, 0.03, n_around)


def complex_glass(meshes: dict) -> m.Scene:
    v, _ = meshes["knot"]
    # the knot's plane (local xy) laid on the table: local z -> world y
    lift = round(float(-v[:, 2].min()) + 1e-3, 6)  # rounded: the YAML text must not hang on the last bit
    knot = m.Mesh(file="meshes/knot.ply", translate=(0.0, lift, 0.0), rotation=(-90.0, 0.0, 0.0), material=GLASS)
    return m.Scene(name="complex_glass", camera=camera((0.0, 0.75, 0.85), (0.0, 0.02, -0.05), 42.0),
                   shapes=(floor_quad(1.5), back_wall(1.5, -1.0, 1.5), knot),
                   lights=(light_facing((-0.25, 0.6, -0.22), (0.0, 0.1, 0.0), 0.05, 15.0),))


# ----------------------------------------------------------------------------- driver
def build_meshes() -> dict:
    meshes = {"egg": egg_mesh(), "knot": knot_mesh()}
    glass, side, top = wine_glass_profiles()
    meshes["wine_glass"] = lathe(glass, 128)
    meshes["wine_side"] = lathe(side, 128)
    meshes["wine_top"] = lathe(top, 128)
    for i, (r, h, _) in enumerate(RINGS):
        meshes[f"ring_{i}"] = ring_mesh(r, h)
    # wave curvatures sum to ~ n / ((n - 1) depth): the surface focuses near the floor, where
    # the caustic network is sharpest (shallow: 5 waves of 0.30..0.11 m; deep: 6 of 0.9..0.26 m)
    for name, depth, wall, lam, steep, n_waves in (("water_pool", 0.3, 0.6, 0.3, 0.018, 5),
                                                   ("water_pool_deep", 1.2, 1.4, 0.9, 0.011, 6)):
        water, ta, tb = pool_meshes(depth, wall, lam, steep, n_waves)
        meshes[f"{name}_water"], meshes[f"{name}_tiles_a"], meshes[f"{name}_tiles_b"] = water, ta, tb
    return meshes


def build_scenes(meshes: dict) -> list[m.Scene]:
    return [glass_egg(meshes), red_wine(meshes), rings(meshes),
            water_pool(meshes, "water_pool", 0.3, 0.6, 2.0), water_pool(meshes, "water_pool_deep", 1.2, 1.4, 1.5),
            complex_glass(meshes)]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "data" / "scenes", help="scene folder (meshes/ inside)")
    args = ap.parse_args(argv)
    (args.out / "meshes").mkdir(parents=True, exist_ok=True)
    meshes = build_meshes()
    for name, (v, f) in meshes.items():
        write_ply(args.out / "meshes" / f"{name}.ply", v, f)
    for sc in build_scenes(meshes):
        n_tri = sum(len(meshes[Path(s.file).stem][1]) for s in sc.shapes if isinstance(s, m.Mesh))
        head = (f"# Evaluation scene '{sc.name}' ({n_tri} triangles), generated by tools/make_eval_scenes.py:\n"
                "# edit the generator, not this file.\n")
        (args.out / f"{sc.name}.yaml").write_text(head + dump_scene(sc))
        print(f"{sc.name}: {n_tri} triangles")


if __name__ == "__main__":
    main()
