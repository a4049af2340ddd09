"""Closest-hit ray queries against one triangle mesh: the project's BVH (dpm_core.render.bvh)
against ``wp.Mesh`` (the baseline, same rays, same run). Prints rays/s per BVH and ray set,
and how many rays that start inside the closed mesh escape it (a watertight query: 0).

Mesh: the bumpy glass blob of ``benchmarks/trace.py`` (~150k triangles at the default size).
Columns: rays/s per set (and against the first row), then the rays of the ``inside`` and
``vertex`` sets that found no triangle (they start inside a closed mesh: a watertight query
finds one for every ray).
Ray sets (unit directions):

* ``inside``   origins uniform in the blob's inner ball, directions uniform (refraction rays)
* ``outside``  origins on a sphere of 3 radii, aimed at uniform points of the blob's box
* ``vertex``   origins inside, aimed exactly at vertices and edge midpoints (the hard case for
               watertightness: the box and triangle tests meet at float rounding there)

Example::

    .venv/bin/python benchmarks/bvh.py --device cpu --rays 100000
    .venv/bin/python benchmarks/bvh.py --device cuda --rays 16777216
    .venv/bin/python benchmarks/bvh.py --device cuda --leaf 2 4
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import warp as wp

from dpm_core.device import resolve_device
from dpm_core.render.bvh import Bvh, build_bvh, bvh_closest, upload_bvh
from dpm_core.render.geometry import tessellate_sphere


def blob(n_theta: int = 194, n_phi: int = 388):
    """The benchmark blob (also trace.py's mesh row): a sphere of radius ~1 with an 8% bump,
    ~150k triangles at the defaults; float64 vertices and faces."""
    v, f, n = tessellate_sphere(1.0, n_theta, n_phi)
    th, ph = np.arccos(np.clip(n[:, 1], -1, 1)), np.arctan2(n[:, 2], n[:, 0])
    return v * (1.0 + 0.08 * np.sin(5 * th) * np.cos(7 * ph))[:, None], f


@wp.kernel
def query_own(bvh: Bvh, o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3), face: wp.array(dtype=wp.int32)):
    i = wp.tid()
    face[i] = bvh_closest(bvh, o[i], d[i], 1.0e30).face


@wp.kernel
def query_mesh(mesh: wp.uint64, o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3),
               face: wp.array(dtype=wp.int32)):
    i = wp.tid()
    q = wp.mesh_query_ray(mesh, o[i], d[i], 1.0e30)
    face[i] = -1
    if q.result:
        face[i] = q.face


def ray_sets(V, F, n, rng):
    unit = lambda x: (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)  # noqa: E731
    r_in = 0.9 * np.linalg.norm(V, axis=1).min()
    inner = unit(rng.normal(size=(n, 3))) * (r_in * rng.uniform(0, 1, (n, 1)) ** (1 / 3))
    yield "inside", inner.astype(np.float32), unit(rng.normal(size=(n, 3)))
    lo, hi = V.min(0), V.max(0)
    start = unit(rng.normal(size=(n, 3))) * 3.0
    yield "outside", start.astype(np.float32), unit(rng.uniform(lo, hi, (n, 3)) - start)
    tgt = np.concatenate([V[rng.integers(0, len(V), n // 2)],
                          0.5 * (V[F[:, 0]] + V[F[:, 1]])[rng.integers(0, len(F), n - n // 2)]])
    yield "vertex", inner.astype(np.float32), unit(tgt - inner)


def timed(kernel, target, O, D, face, device, repeat):
    wp.launch(kernel, len(O), inputs=[target, O, D, face], device=device)   # compile + warm up
    wp.synchronize_device(device)
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        wp.launch(kernel, len(O), inputs=[target, O, D, face], device=device)
        wp.synchronize_device(device)
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="auto")
    ap.add_argument("--rays", type=int, default=None, help="rays per set (default 2^17 cpu, 2^24 cuda)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--resolution", type=int, default=194, help="blob rings (194: 149,768 triangles)")
    ap.add_argument("--leaf", type=int, nargs="*", default=[1, 2, 4, 8], help="leaf sizes of the project's BVH")
    ap.add_argument("--wp-mesh", nargs="*", default=["sah:1", "lbvh:4"],
                    help="wp.Mesh baselines, constructor:leaf size")
    args = ap.parse_args()
    wp.config.quiet = True
    device = resolve_device(args.device)
    n = args.rays or (2 ** 24 if device.startswith("cuda") else 2 ** 17)
    V, F = blob(args.resolution, 2 * args.resolution)
    V = V.astype(np.float32)
    rng = np.random.default_rng(0)
    sets = [(name, wp.array(o, dtype=wp.vec3, device=device), wp.array(d, dtype=wp.vec3, device=device))
            for name, o, d in ray_sets(V, F, n, rng)]
    face = wp.empty(n, dtype=wp.int32, device=device)
    candidates = []
    for spec in args.wp_mesh:
        c, _, leaf = spec.partition(":")
        t0 = time.perf_counter()
        mesh = wp.Mesh(points=wp.array(V, dtype=wp.vec3, device=device),
                       indices=wp.array(F.astype(np.int32).ravel(), dtype=wp.int32, device=device),
                       bvh_constructor=c, bvh_leaf_size=int(leaf or 4))
        wp.synchronize_device(device)
        candidates.append((f"wp.Mesh {c}:{leaf or 4}", query_mesh, mesh.id, time.perf_counter() - t0, mesh))
    for leaf in args.leaf:
        t0 = time.perf_counter()
        b = upload_bvh(build_bvh(V, F, leaf), device)
        wp.synchronize_device(device)
        candidates.append((f"dpm bvh leaf {leaf}", query_own, b, time.perf_counter() - t0, b))
    print(f"device {device} ({wp.get_device(device).name}), {len(F)} triangles, {n} rays per set, "
          f"best of {args.repeat}")
    print(f"{'bvh':<20} {'build s':>8} " + " ".join(f"{s + ' rays/s':>16}" for s, _, _ in sets)
          + "  escaped: inside vertex")
    ref = None
    for name, kernel, target, build_s, _ in candidates:
        rates, escaped = [], []
        for sname, O, D in sets:
            rates.append(n / timed(kernel, target, O, D, face, device, args.repeat))
            if sname != "outside":   # origins inside the closed mesh: every ray must hit it
                escaped.append(int((face.numpy() < 0).sum()))
        ref = ref or rates
        cells = " ".join(f"{r:>9.3g} ({r / q:4.2f}x)" for r, q in zip(rates, ref))
        print(f"{name:<20} {build_s:>8.2f} {cells}  {escaped[0]:>14} {escaped[1]:>6}")


if __name__ == "__main__":
    main()
