"""Where the tracer's time goes: the same procedural scenes with bump maps removed and tori
replaced by spheres, at several launch sizes T (T = paths: one path per thread, i.e. without
path regeneration). Prints emitted paths/s per variant and T. Example::

    python benchmarks/trace_breakdown.py cuda 16777216
    python benchmarks/trace_breakdown.py cpu 20000
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time

import warp as wp

wp.config.log_level = wp.LOG_WARNING

from dpm_core.device import resolve_device  # noqa: E402
from dpm_core.render import PhotonBuffers, TraceTuning, build_device_scene, trace_photons_device  # noqa: E402
from dpm_core.scene import Sphere, Torus, random_scene  # noqa: E402


def variants(seed: int, idx: int):
    s = random_scene(seed, idx)
    no_bump = lambda shapes: tuple(dataclasses.replace(x, bump=None) for x in shapes)  # noqa: E731
    yield f"{seed}:{idx}", s
    yield f"{seed}:{idx} no-bump", dataclasses.replace(s, shapes=no_bump(s.shapes))
    spheres = tuple(Sphere(center=x.center, radius=x.major_radius, material=x.material, bump=x.bump)
                    if isinstance(x, Torus) else x for x in s.shapes)
    yield f"{seed}:{idx} tori->spheres no-bump", dataclasses.replace(s, shapes=no_bump(spheres))


def timed(ds, device: str, n: int, threads: int | None) -> tuple[float, int]:
    buf = PhotonBuffers(device)
    tuning = TraceTuning(threads=threads)
    trace_photons_device(ds, n, 1, buffers=buf, tuning=tuning)   # compile + allocate
    wp.synchronize_device(device)
    best = math.inf
    for r in range(3):
        t0 = time.perf_counter()
        dp = trace_photons_device(ds, n, 2, path_offset=r * n, buffers=buf, tuning=tuning)
        wp.synchronize_device(device)
        best = min(best, time.perf_counter() - t0)
    return best, dp.n_photons


def main() -> None:
    device = resolve_device(sys.argv[1] if len(sys.argv) > 1 else "auto")
    n = int(float(sys.argv[2])) if len(sys.argv) > 2 else 1 << 24
    sizes = [None, n] + ([1 << 16] if device != "cpu" else [])
    print(f"device {device}, {n} paths per launch, best of 3")
    print(f"{'scene':<30} {'prims':>5} {'tris':>6} "
          + " ".join(f"{('T=' + str(t)) if t else 'T=default':>12}" for t in sizes) + "  photons/path")
    for seed, idx in ((0, 0), (0, 10)):
        for name, s in variants(seed, idx):
            ds = build_device_scene(s, device)
            res = [timed(ds, device, n, t) for t in sizes]
            print(f"{name:<30} {ds.n_analytic:>5} {ds.n_triangles:>6} "
                  + " ".join(f"{n / r[0]:>12.3g}" for r in res) + f"  {res[0][1] / n:>12.3f}", flush=True)


if __name__ == "__main__":
    main()
