"""Ground-truth bias at a sharp caustic edge: PPM (``dpm_core.density.GroundTruth``, the gt stage's
loop on the real tracer) against a closed form, for initial radii x pass counts at a fixed total
photon density.

The case: a small upward-facing light (side ``--light`` m, power 30 W) under a horizontal mirror
(reflectance 0.8) that covers only the half-space x < 0, so the floor (albedo 1e-3) sees the
mirrored light through the mirror's straight edge: a caustic plateau that ends in a step at x = 0
(the penumbra of the light, 5 x its side, is < 0.03 px here). Closed form (point source at the
mirrored height c = 2 h_mirror - h_light, Lambertian emission)::

    E(x, z) = rho Phi c^2 / (pi (c^2 + x^2 + z^2)^2) * V(x),   V = visible fraction of the light

Shading points sit in rows along the edge (``--rows``, 4 px apart: disjoint disks up to R0 = 2 px, |z| <= 0.45 c) at offsets u
from the edge (pixel footprints; the footprint is a length, ``--footprint``, the same scale as
a pixel of the evaluation scenes relative to their caustics). Each configuration traces the same
total paths (``--density``: stored photons per px^2 at the plateau, summed over passes), split
into ``passes`` passes: more passes = fewer photons per pass, as at a fixed 1e9 paths.

Two bias figures per offset u (signed, % of the plateau E(0+, z), averaged over the rows):

* **expected**: E[PPM | the radii this run chose] - truth. Pass j gathers with a radius R_j fixed
  before its photons arrive, so E[Phi_j | R_j] = n_j * integral of E over the disk of R_j, and
  the estimate tau / (N pi R^2) = sum_j Phi_j / (N pi R_j^2) has the expectation
  sum_j (n_j / N) * mean of E over disk(R_j): evaluated by quadrature on the closed form, no
  photon noise.
* **measured**: the PPM image itself minus the truth, +- 2 standard errors over rows.

Columns: u = +0.5 px (dark side, the pixel whose footprint touches the edge), +1 px (the next
pixel: the issue's "edges come out too bright"), -1 px (bright side: too dark), the band mean
|bias| over u in [-2, 2] px, the final radius (median over the lit plateau points, px) and the
per-point noise of the plateau (relative std over rows at u = -2 px). Example::

    python benchmarks/gt_bias.py --device cpu
    python benchmarks/gt_bias.py --device cpu --radii 2 1 --passes 60 240 --density 1000
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import warp as wp

from dpm_core.density import GroundTruth
from dpm_core.device import resolve_device
from dpm_core.render import PhotonBuffers, build_device_scene, trace_photons_device
from dpm_core.scene import parse_scene

H_LIGHT, H_MIRROR, POWER, RHO, ALBEDO = 1.0, 1.25, 30.0, 0.8, 1e-3
C = 2 * H_MIRROR - H_LIGHT                 # height of the mirrored light above the floor, m
T = (C - H_MIRROR) / C                     # where a mirrored ray crosses the mirror plane (fraction from the source)
OFFSETS = np.round(np.arange(-3.0, 3.0001, 0.25), 6)   # u, pixel footprints from the edge (x = u * footprint)


def scene_dict(light: float) -> dict:
    return {
        "name": "mirror_edge",
        "camera": {"eye": [0.0, 1.0, 0.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 0.0, -1.0],
                   "fov": 30.0, "width": 8, "height": 8},
        "shapes": [
            {"type": "quad", "corner": [-10, 0, 10], "edge_u": [20, 0, 0], "edge_v": [0, 0, -20],
             "material": {"type": "diffuse", "albedo": [ALBEDO] * 3}},
            {"type": "quad", "corner": [-10, H_MIRROR, -10], "edge_u": [10, 0, 0], "edge_v": [0, 0, 20],
             "material": {"type": "mirror", "reflectance": [RHO] * 3}},    # faces down, edge at x = 0
        ],
        "lights": [{"corner": [-light / 2, H_LIGHT, -light / 2], "edge_u": [0, 0, light], "edge_v": [light, 0, 0],
                    "power": [POWER] * 3}],
    }


def plateau(x, z):
    """Irradiance (W/m^2) of the unoccluded mirrored point source."""
    return RHO * POWER * C * C / (math.pi * (C * C + x * x + z * z) ** 2)


def truth(x, z):
    """Closed-form irradiance of the point source through the mirror: the plateau for x < 0, 0
    beyond (the light's real penumbra, 5 x its side, is left out: 0.03 px at the defaults; the
    edge pixel u = 0 itself is not reported)."""
    return plateau(x, z) * (np.asarray(x) < 0)


def disk_mean(x, z, radii, n: int = 32):
    """Mean of the closed form (point source: V = [x < 0]) over disks of ``radii`` (m) around
    (x, z): [Q] x [R] -> [Q, R]. Exact up to quadrature on smooth integrands: x' = R sin(phi)
    over the lit part only (phi from -pi/2 to the edge), Gauss-Legendre in phi and in z' over the
    chord (checked against the segment-area formula in the benchmark's self-check)."""
    g, w = np.polynomial.legendre.leggauss(n)
    out = np.empty((len(x), len(radii)))
    for j, R in enumerate(radii):
        ps = np.arcsin(np.clip(-x / R, -1.0, 1.0))          # x + R sin(phi) < 0  <=>  phi < ps
        lo = -math.pi / 2
        phi = lo + (ps[:, None] - lo) * (g[None, :] + 1) / 2   # [Q, n]
        wphi = (ps[:, None] - lo) / 2 * w[None, :]
        h = R * np.cos(phi)                                  # half chord
        zz = h[..., None] * g[None, None, :]                 # [Q, n, n]
        v = plateau(x[:, None, None] + R * np.sin(phi)[..., None], z[:, None, None] + zz)
        inner = (v * w[None, None, :]).sum(2) * h            # integral over z' of the chord
        out[:, j] = (inner * wphi * R * np.cos(phi)).sum(1) / (math.pi * R * R)
    return out


def run_config(dscene, device, pts, footprint, r0_px, passes, total_paths, seed):
    Q = len(pts)
    normal = np.tile(np.float32([0, 1, 0]), (Q, 1))
    buffers = PhotonBuffers(device)
    per_pass = math.ceil(total_paths / passes)
    gt = GroundTruth(pts.astype(np.float32), normal, r0_px * footprint, alpha=2.0 / 3.0, total_paths=per_pass * passes,
                     paths_per_pass=per_pass, max_stored=5, device=device,
                     trace=lambda n, s, p: trace_photons_device(dscene, n, s, buffers=buffers),
                     seed_of_pass=lambda p: seed * 1_000_003 + p)
    radii = np.empty((passes, Q))
    t0 = time.perf_counter()
    while not gt.done:
        radii[gt.passes] = gt.state.radius.numpy()    # the radius pass j gathers with
        gt.step()
    wall = time.perf_counter() - t0
    E = gt.radiance(math.pi)[:, 0]                     # albedo pi: the irradiance, W/m^2
    return radii, gt.state.radius.numpy(), E, wall, per_pass


def expected(pts, radii, n_grid: int = 40):
    """sum_j (1/P) mean_disk(R_j) E, with the disk means interpolated in log R on a grid per point."""
    x, z = pts[:, 0].astype(np.float64), pts[:, 2].astype(np.float64)
    lo, hi = radii.min(), radii.max()
    grid = np.exp(np.linspace(math.log(lo), math.log(hi), n_grid)) if hi > lo * 1.0001 else np.array([lo])
    means = disk_mean(x, z, grid)                      # [Q, G]
    out = np.zeros(len(x))
    for q in range(len(x)):
        out[q] = np.interp(np.log(radii[:, q]), np.log(grid), means[q]).mean() if grid.size > 1 else means[q, 0]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--radii", type=float, nargs="+", default=[2.0, 1.0, 0.5], help="initial radius, px")
    ap.add_argument("--passes", type=int, nargs="+", default=[60, 240, 960])
    ap.add_argument("--density", type=float, default=1000.0,
                    help="stored photons per px^2 at the plateau, all passes (sets the total paths)")
    ap.add_argument("--footprint", type=float, default=C / 80, help="pixel footprint, m")
    ap.add_argument("--rows", type=int, default=12)
    ap.add_argument("--light", type=float, default=1e-4, help="light side, m")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    device = resolve_device(a.device)
    f = a.footprint
    zs = (np.arange(a.rows) - (a.rows - 1) / 2) * 4 * f
    if abs(zs).max() > 0.45 * C:
        raise SystemExit(f"--rows: {a.rows} rows 4 px apart reach |z| = {abs(zs).max():.3g} m > 0.45 c; fewer rows")
    X, Z = np.meshgrid(OFFSETS * f, zs)                 # [rows, offsets]
    pts = np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], 1)
    u = np.tile(OFFSETS, a.rows)
    # self-check of the disk quadrature on the step (segment area: (acos s - s sqrt(1 - s^2)) / pi)
    s = 0.3
    q = disk_mean(np.array([s * f]), np.array([0.0]), [f])[0, 0] / plateau(s * f, 0.0)
    assert abs(q - (math.acos(s) - s * math.sqrt(1 - s * s)) / math.pi) < 1e-3, q   # plateau curvature: ~1e-4
    per_px2_per_path = plateau(0.0, 0.0) / (RHO * POWER) * f * f   # stored photons per px^2 per path (flux rho Phi each)
    total = int(a.density / per_px2_per_path)
    dscene = build_device_scene(parse_scene(scene_dict(a.light)), device)
    trace_photons_device(dscene, 1024, 0)              # compile
    tru = truth(pts[:, 0], pts[:, 2])
    ref = plateau(0.0, pts[:, 2])                       # the plateau at the edge, per row
    print(f"# device {device}; footprint {f:.4g} m; {a.rows} rows; {total:.3g} paths per configuration "
          f"({a.density:g} photons/px^2 at the plateau); light {a.light:g} m; alpha 2/3")
    print("| R0 px | passes | paths/pass | photons/px^2/pass | final R px | bias u=+0.5 exp / meas % "
          "| u=+1 exp / meas % | u=-1 exp / meas % | band |bias| exp % | plateau noise % | wall s |")
    print("|---:|---:|---:|---:|---:|---|---|---|---:|---:|---:|")
    for r0 in a.radii:
        for P in a.passes:
            radii, final, E, wall, per_pass = run_config(dscene, device, pts, f, r0, P, total, a.seed)
            exp_b = (expected(pts, radii) - tru) / ref
            meas_b = (E - tru) / ref

            def at(v, b):
                sel = np.isclose(u, v)
                m = b[sel]
                return m.mean(), 2 * m.std(ddof=1) / math.sqrt(sel.sum())

            cells = []
            for v in (0.5, 1.0, -1.0):
                e_, _ = at(v, exp_b)
                m_, s_ = at(v, meas_b)
                cells.append(f"{100 * e_:+.2f} / {100 * m_:+.2f} +- {100 * s_:.2f}")
            band = np.abs(exp_b[(np.abs(u) <= 2) & (u != 0)]).mean()
            lit = (u <= -2)
            noise = np.std((E[np.isclose(u, -2)] - tru[np.isclose(u, -2)]) / ref[np.isclose(u, -2)], ddof=1)
            print(f"| {r0:g} | {P} | {per_pass} | {a.density / P:.3g} | {np.median(final[lit]) / f:.3f} | "
                  + " | ".join(cells) + f" | {100 * band:.2f} | {100 * noise:.2f} | {wall:.1f} |", flush=True)


if __name__ == "__main__":
    main()
