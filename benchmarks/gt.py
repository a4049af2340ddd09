"""Ground-truth throughput: emitted light paths per second of the PPM loop
(``dpm_core.density.GroundTruth``: trace on the device + cell-grid gather + float64 update),
at W x H shading points.

Prints one row per paths-per-pass setting, next to a trace-only baseline (same
passes without the gather) so the gather's share is visible. Example::

    python benchmarks/gt.py --device cuda --paths 1e9 --per-pass 4194304 16777216
    python benchmarks/gt.py --device cpu --paths 2e5 --per-pass 50000 --width 64 --height 64
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import warp as wp

from dpm_core.density import GroundTruth, initial_radius
from dpm_core.device import resolve_device
from dpm_core.render import PhotonBuffers, build_device_scene, render_gbuffer, trace_photons_device
from dpm_core.scene import load_scene, random_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--scene", default="procedural:0:0", help="procedural:<seed>:<index> or a scene file")
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--height", type=int, default=512)
    ap.add_argument("--paths", type=float, default=1e8, help="emitted paths per measurement")
    ap.add_argument("--per-pass", type=int, nargs="+", default=[1 << 22])
    a = ap.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    device = resolve_device(a.device)
    if a.scene.startswith("procedural:"):
        _, seed, index = a.scene.split(":")
        scene = random_scene(int(seed), int(index))
    else:
        scene = load_scene(a.scene)
    scene = dataclasses.replace(scene, camera=dataclasses.replace(scene.camera, width=a.width, height=a.height))
    dscene = build_device_scene(scene, device)
    gb = render_gbuffer(dscene)
    mask = gb.mask > 0.5
    pos, nrm = gb.position[mask], gb.normal[mask]
    name = wp.get_device(device).name if device != "cpu" else "cpu"
    print(f"device: {device} ({name}); scene {a.scene}; {int(mask.sum())} shading points "
          f"({a.width}x{a.height})")
    print(f"{'paths/pass':>11} {'passes':>7} {'paths':>10} {'trace-only s':>13} {'ppm s':>9} "
          f"{'paths/s':>10} {'photons/s':>10} {'s per 1e9':>10}")
    r0 = initial_radius(scene.camera, pos, 2.0)
    for per_pass in a.per_pass:
        passes = max(1, math.ceil(a.paths / per_pass))
        buffers = PhotonBuffers(device)

        def ground_truth(n_passes, seed_of_pass):
            # the trace callable of the gt stage: the renderer, one PhotonBuffers for every pass
            return GroundTruth(pos, nrm, r0, alpha=2 / 3, total_paths=n_passes * per_pass, paths_per_pass=per_pass,
                               max_stored=5, device=device, seed_of_pass=seed_of_pass,
                               trace=lambda n, seed, p: trace_photons_device(dscene, n, seed, buffers=buffers))

        # Warm-up: compile kernels and size buffers outside the timed region.
        ground_truth(1, lambda p: 12345).step()
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        for p in range(passes):
            trace_photons_device(dscene, per_pass, p, buffers=buffers)
        wp.synchronize_device(device)
        t_trace = time.perf_counter() - t0
        gt = ground_truth(passes, lambda p: p)
        photons = 0
        t0 = time.perf_counter()
        while not gt.done:
            photons += gt.step()
        wp.synchronize_device(device)
        t_ppm = time.perf_counter() - t0
        paths = passes * per_pass
        print(f"{per_pass:>11} {passes:>7} {paths:>10.3g} {t_trace:>13.4f} {t_ppm:>9.4f} "
              f"{paths / t_ppm:>10.3g} {photons / t_ppm:>10.3g} {t_ppm / paths * 1e9:>10.3g}")


if __name__ == "__main__":
    main()
