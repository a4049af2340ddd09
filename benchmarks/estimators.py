"""Error against time and photon count, every estimator side by side on the same scene.

Users trade speed for accuracy; this table measures the trade. For each photon budget (emitted
light paths) it runs, on the same shading points and against the same PPM reference:

* PM: K nearest photons of one photon map, uniform / cone / Epanechnikov kernel, several K
  (paper Sec. 3; the learned kernel of DPM replaces exactly this one);
* PPM, SPPM, APPM: the same number of emitted paths split into passes.

Time = estimate time including photon tracing and kNN, all on the device (photons of the PM rows are
traced once and timed once; only the image comes back to the host). Error over the shading points where the reference is non-zero: relative mean
absolute error, and PSNR with the reference's maximum as peak. Example::

    python benchmarks/estimators.py --device cpu --scene data/scenes/glass_ball.yaml data/scenes/rings.yaml --size 48
    python benchmarks/estimators.py --device cuda --size 512 --budgets 1e5 1e6 1e7 --reference 1e9
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING

from dpm_core.density import (GroundTruth, appm_pass, gather_neighbours, initial_radius,  # noqa: E402
                              kernel_estimate, knn, ppm_pass, progressive_init, radiance, sppm_pass)
from dpm_core.device import resolve_device  # noqa: E402
from dpm_core.render import PhotonBuffers, build_device_scene, render_gbuffer, trace_photons_device  # noqa: E402
from dpm_core.scene import load_scene  # noqa: E402


def errors(L: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    lit = ref.sum(1) > 0
    rel_mae = float(np.abs(L[lit] - ref[lit]).sum() / ref[lit].sum())
    mse = float(((L[lit] - ref[lit]) ** 2).mean())
    psnr = 10 * math.log10(float(ref[lit].max()) ** 2 / mse) if mse > 0 else math.inf
    return rel_mae, psnr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--scene", nargs="+", default=["data/scenes/glass_ball.yaml"],
                    help="one table per scene, all with the same budgets, K and passes")
    ap.add_argument("--size", type=int, default=64, help="image width = height (shading points)")
    ap.add_argument("--budgets", type=float, nargs="+", default=[2e4, 1e5, 5e5], help="emitted paths")
    ap.add_argument("--reference", type=float, default=2e7, help="emitted paths of the PPM reference")
    ap.add_argument("--k", type=int, nargs="+", default=[10, 50, 200])
    ap.add_argument("--passes", type=int, default=16, help="passes of the progressive estimators")
    ap.add_argument("--radius-px", type=float, default=4.0,
                    help="initial radius of PPM/SPPM/APPM, in pixel footprints (the reference uses 2)")
    a = ap.parse_args()
    device = resolve_device(a.device)
    for path in a.scene:
        run_scene(path, a, device)


def run_scene(path: str, a, device: str) -> None:
    """Print the error/time table of every estimator on the scene file ``path``."""
    scene = load_scene(path)
    scene = dataclasses.replace(scene, camera=dataclasses.replace(scene.camera, width=a.size, height=a.size))
    ds = build_device_scene(scene, device)
    gb = render_gbuffer(ds)
    m = gb.mask > 0.5
    x, n, albedo = gb.position[m], gb.normal[m], gb.albedo[m]
    wx, wn = (wp.array(v.astype(np.float32), dtype=wp.vec3, device=device) for v in (x, n))

    def init_state(radius_px):
        return progressive_init(x, n, initial_radius(scene.camera, x, radius_px), alpha=2 / 3, device=device)

    # Reference: PPM with many more paths than any budget, passes of 1/64 of it.
    t0 = time.perf_counter()
    per = max(1, int(a.reference) // 64)
    buffers = PhotonBuffers(device)
    reference = GroundTruth(x, n, initial_radius(scene.camera, x, 2.0), alpha=2 / 3, total_paths=64 * per,
                            paths_per_pass=per, max_stored=5, device=device, seed_of_pass=lambda p: 10_000 + p,
                            trace=lambda m, seed, p: trace_photons_device(ds, m, seed, buffers=buffers))
    while not reference.done:
        reference.step()
    ref = reference.radiance(albedo)
    print(f"device {device}; scene {path} at {a.size}x{a.size}, {len(x)} shading points; reference "
          f"PPM {64 * per:.3g} paths in {time.perf_counter() - t0:.1f} s")
    print(f"{'estimator':<22} {'paths':>9} {'photons':>9} {'time s':>8} {'rel MAE':>8} {'PSNR dB':>8}")

    # Warm-up: compile every kernel outside the timed region.
    pm_buffers = PhotonBuffers(device)
    ps = trace_photons_device(ds, 1000, 0, buffers=pm_buffers)
    for k in a.k:
        nb = knn(wx, wn, ps.position, ps.normal, k)
        kernel_estimate(gather_neighbours(nb.index, ps.flux), nb.dist2, 1000)
    for fn in (ppm_pass, appm_pass):
        fn(init_state(2.0), ps.position, ps.flux, ps.normal, n_emitted=1000)
    for budget in (int(b) for b in a.budgets):
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        ps = trace_photons_device(ds, budget, 1, buffers=pm_buffers)
        t_trace = time.perf_counter() - t0
        for k in a.k:
            t0 = time.perf_counter()
            nb = knn(wx, wn, ps.position, ps.normal, k)
            flux = gather_neighbours(nb.index, ps.flux)
            wp.synchronize_device(device)
            t_knn = time.perf_counter() - t0
            for kernel in ("uniform", "cone", "epanechnikov"):
                t0 = time.perf_counter()
                E = kernel_estimate(flux, nb.dist2, budget, kernel=kernel).numpy()
                dt = t_trace + t_knn + time.perf_counter() - t0
                rel, psnr = errors(albedo / math.pi * E, ref)
                print(f"{'PM ' + kernel[:5] + f' K={k}':<22} {budget:>9} {ps.n_photons:>9} {dt:>8.3f} {rel:>8.4f} "
                      f"{psnr:>8.2f}")
        per_pass = max(1, budget // a.passes)
        for name in ("PPM", "SPPM", "APPM"):
            wp.synchronize_device(device)
            t0 = time.perf_counter()
            state = init_state(a.radius_px)
            photons = 0
            for p in range(a.passes):
                dp = trace_photons_device(ds, per_pass, 100 + p, buffers=buffers)
                photons += dp.n_photons
                if name == "PPM":
                    ppm_pass(state, dp.position, dp.flux, dp.normal, n_emitted=per_pass)
                elif name == "SPPM":
                    sppm_pass(state, x, n, dp.position, dp.flux, dp.normal, n_emitted=per_pass)
                else:
                    appm_pass(state, dp.position, dp.flux, dp.normal, n_emitted=per_pass)
            L = radiance(state, albedo)
            dt = time.perf_counter() - t0
            rel, psnr = errors(L, ref)
            print(f"{name + f' {a.passes} passes':<22} {per_pass * a.passes:>9} {photons:>9} {dt:>8.3f} "
                  f"{rel:>8.4f} {psnr:>8.2f}")


if __name__ == "__main__":
    main()
