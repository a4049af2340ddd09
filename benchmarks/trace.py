"""Photon-tracing throughput: emitted paths/s and stored photons/s.

Rows (all in one run, same device, same paths):

* ``primitives``        a procedural room of analytic shapes, no BVH (``--index``; the default
                        has spheres, boxes, cylinders and quads, no torus)
* ``primitives-torus``  another procedural room (index 0) whose shapes include two tori: the
                        tracer's kernel variant for scenes with tori
* ``primitives-tess``   baseline: the same room with every shape tessellated into the BVH
* ``mesh-150k``         a procedural room plus a ~150k-triangle glass blob loaded from OBJ
* ``mesh-150k-leaf<l>``  the same with at most ``l`` triangles per BVH leaf, for each ``--leaf l``
                        (the default row: 4)
* ``primitives-bumpmap`` the ``primitives`` room with a bitmap bump map (a 256 x 256 EXR height
                        texture) instead of the procedural one on every specular sphere and quad:
                        the tracer's kernel variant for bitmap bump maps (UVs, texture lookups)
* ``primitives-host``   ``trace_photons`` (device trace + copy of the photons to host numpy)
* ``<row>+tk``          with ``--torus-kernel``: a torus-free row traced with the kernel
                        compiled for tori (what every scene used before the two variants)
* ``<row>+bk``          with ``--bump-kernel``: a row without bitmap bump maps traced with the
                        kernel compiled for them (what that scene would pay if there were no variant)

Timings include the prefix-sum compaction of the photons in device memory and
exclude compilation (one warm-up launch per row). Example:

    .venv/bin/python benchmarks/trace.py --device cpu --paths 200000
    .venv/bin/python benchmarks/trace.py --device cuda --paths 16777216
    .venv/bin/python benchmarks/trace.py --device cuda --rows mesh --leaf 1 2 8
    .venv/bin/python benchmarks/trace.py --device cuda --rows mesh --threads 50688 --block-dim 128
    .venv/bin/python benchmarks/trace.py --device cuda --torus-kernel --max-registers 0 --threads 33792
    .venv/bin/python benchmarks/trace.py --device cuda --rows primitives --bump-kernel

Each row's register cap and launch size come from ``photons.launch_config``; ``--max-registers``
replaces the cap in every row, ``--threads`` and ``--block-dim`` add rows at those launch sizes
(all three through the public ``TraceTuning``).
In the last example the ``<row>+tk@T33792`` rows are the configuration before the kernel
variants (torus kernel, no cap, 256 threads per SM): a baseline in the same run.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import warp as wp
from bvh import blob  # benchmarks/bvh.py (this script's directory is on sys.path)

from dpm_core.device import resolve_device
from dpm_core.io.exr import write_exr
from dpm_core.render import (PhotonBuffers, SceneBuildOptions, TraceTuning, build_device_scene, trace_photons,
                             trace_photons_device)
from dpm_core.scene import model as m
from dpm_core.scene import random_scene


def blob_obj(path: Path, n_theta: int = 194, n_phi: int = 388) -> int:
    """bvh.py's blob (~150k triangles at the defaults) written as OBJ; returns the face count."""
    v, f = blob(n_theta, n_phi)
    with open(path, "w") as fh:
        fh.write("".join(f"v {a:.6f} {b:.6f} {c:.6f}\n" for a, b, c in v))
        fh.write("".join(f"f {i + 1} {j + 1} {k + 1}\n" for i, j, k in f))
    return len(f)


def mesh_scene(base: m.Scene, root: Path) -> m.Scene:
    n_faces = blob_obj(root / "blob.obj")
    room = base.shapes[:6]  # the procedural room's walls
    size = abs(room[0].edge_u[0])
    blob = m.Mesh(file="blob.obj", translate=(0.0, 0.3 * size, -0.1 * size), scale=0.18 * size,
                  material=m.Dielectric(1.5))
    mirror = m.Sphere(center=(0.25 * size, 0.1 * size, 0.1 * size), radius=0.1 * size, material=m.Mirror())
    sc = dataclasses.replace(base, shapes=tuple(room) + (blob, mirror), name=f"mesh_{n_faces}", root=str(root))
    return sc


def bumpmap_scene(base: m.Scene, root: Path) -> m.Scene:
    """``base`` with a bitmap bump map (a seeded 256 x 256 EXR of smooth random heights) instead
    of the procedural bump on every specular sphere and quad."""
    rng = np.random.default_rng(0)
    h = np.cumsum(np.cumsum(rng.normal(size=(256, 256)), 0), 1)
    write_exr(root / "height.exr", {"Y": ((h - h.mean()) / (np.abs(h).max() + 1e-9)).astype(np.float32)})
    bm = m.BumpMap(file="height.exr", scale=0.02)
    shapes = tuple(dataclasses.replace(s, bump=None, bump_map=bm)
                   if isinstance(s, (m.Sphere, m.Quad)) and not isinstance(s.material, m.Diffuse) else s
                   for s in base.shapes)
    return dataclasses.replace(base, shapes=shapes, name=f"{base.name}_bumpmap", root=str(root))


def time_device(ds, n_paths: int, seed: int, repeat: int, tuning: TraceTuning = TraceTuning()):
    buffers = PhotonBuffers(ds.device)
    kw = dict(tuning=tuning)
    trace_photons_device(ds, min(n_paths, 1024), seed, buffers=buffers, **kw)  # compile
    trace_photons_device(ds, n_paths, seed, buffers=buffers, **kw)
    wp.synchronize_device(ds.device)
    best, n_stored = math.inf, 0
    for r in range(repeat):
        t0 = time.perf_counter()
        dp = trace_photons_device(ds, n_paths, seed, path_offset=(r + 1) * n_paths, buffers=buffers, **kw)
        wp.synchronize_device(ds.device)
        dt = time.perf_counter() - t0
        if dt < best:
            best, n_stored = dt, dp.n_photons
    return best, n_stored


def time_host(ds, n_paths: int, seed: int, repeat: int, chunk: int):
    trace_photons(ds, min(n_paths, 1024), seed)
    best, n_stored = math.inf, 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        ps = trace_photons(ds, n_paths, seed, chunk_paths=chunk)
        dt = time.perf_counter() - t0
        if dt < best:
            best, n_stored = dt, len(ps)
    return best, n_stored


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="auto", help="cpu | cuda[:N] | auto")
    ap.add_argument("--paths", type=int, default=None, help="emitted paths per launch (default 2^18 cpu, 2^24 cuda)")
    ap.add_argument("--repeat", type=int, default=3, help="timed launches per row (best is reported)")
    ap.add_argument("--seed", type=int, default=0, help="procedural scene seed")
    ap.add_argument("--index", type=int, default=10, help="procedural scene index (10: 9 shapes, no torus)")
    ap.add_argument("--chunk", type=int, default=2 ** 20, help="chunk size of the host row")
    ap.add_argument("--leaf", type=int, nargs="*", default=[],
                    help="extra mesh-150k rows, one per BVH leaf size (most triangles per leaf)")
    ap.add_argument("--threads", type=int, nargs="*", default=[],
                    help="also time every row at these launch sizes (row name@T<n>)")
    ap.add_argument("--block-dim", type=int, nargs="*", default=[],
                    help="also time every megakernel row with these CUDA block sizes (row name@B<n>)")
    ap.add_argument("--max-registers", type=int, default=None,
                    help="CUDA: the megakernel's register cap for every row (0: none; default: "
                         "launch_config's per scene; spills to local memory beyond it)")
    ap.add_argument("--torus-kernel", action="store_true",
                    help="also time every torus-free row with the tracer compiled for tori (row name+tk)")
    ap.add_argument("--bump-kernel", action="store_true",
                    help="also time every row without bitmap bump maps with the tracer compiled for them "
                         "(row name+bk)")
    ap.add_argument("--profile", action="store_true",
                    help="CUDA: device time per kernel of one launch of each row (wp.timing_begin)")
    ap.add_argument("--rows", nargs="*", default=None,
                    help="only rows whose name starts with one of these (the first row is the ratio's base)")
    args = ap.parse_args()
    wp.config.quiet = True
    device = resolve_device(args.device)
    n_paths = args.paths or (2 ** 24 if device.startswith("cuda") else 2 ** 18)
    base = random_scene(args.seed, args.index)
    rows, profiles = [], []
    with tempfile.TemporaryDirectory() as tmp:
        mesh = mesh_scene(base, Path(tmp))
        bumped = bumpmap_scene(base, Path(tmp))
        builders = [("primitives", lambda: build_device_scene(base, device)),
                    ("primitives-bumpmap", lambda: build_device_scene(bumped, device)),
                    ("primitives-torus", lambda: build_device_scene(random_scene(args.seed, 0), device)),
                    ("primitives-tess",
                     lambda: build_device_scene(base, device, options=SceneBuildOptions(analytic=False))),
                    ("mesh-150k", lambda: build_device_scene(mesh, device))]
        for leaf in args.leaf:
            builders.append((f"mesh-150k-leaf{leaf}",
                             lambda leaf=leaf: build_device_scene(mesh, device,
                                                                  options=SceneBuildOptions(bvh_leaf_size=leaf))))
        wanted = lambda name: args.rows is None or any(name.startswith(r) for r in args.rows)  # noqa: E731
        for name, build in builders:
            if not wanted(name):
                continue
            ds = build()
            variants = [("", ds)]
            if args.torus_kernel and not ds.has_torus:
                variants.append(("+tk", dataclasses.replace(ds, has_torus=True)))
            if args.bump_kernel and not ds.has_bump_map:
                variants.append(("+bk", dataclasses.replace(ds, has_bump_map=True)))
            for tag, dsv in variants:
                for threads in [None, *args.threads]:
                    for bd in [None, *args.block_dim]:
                        tuning = TraceTuning(threads=threads, block_dim=bd or 256, max_registers=args.max_registers)
                        dt, n = time_device(dsv, n_paths, 1, args.repeat, tuning)
                        rows.append((name + tag + (f"@T{threads}" if threads else "") + (f"@B{bd}" if bd else ""),
                                     dsv, dt, n))
            if args.profile and wp.get_device(device).is_cuda:
                buffers = PhotonBuffers(ds.device)
                trace_photons_device(ds, n_paths, 1, buffers=buffers)
                wp.synchronize_device(device)
                wp.timing_begin(cuda_filter=wp.TIMING_ALL)
                trace_photons_device(ds, n_paths, 1, path_offset=n_paths, buffers=buffers)
                profiles.append((name, wp.timing_end()))
        if wanted("primitives-host"):
            ds = build_device_scene(base, device)
            dt, n = time_host(ds, n_paths, 1, args.repeat, args.chunk)
            rows.append(("primitives-host", ds, dt, n))
    print(f"device {device}  ({wp.get_device(device).name}), {n_paths} paths per launch, best of {args.repeat}, "
          f"scene {base.name}")
    print(f"{'scene':<28} {'analytic':>8} {'triangles':>9} {'stored':>9} {'seconds':>8} {'paths/s':>10} "
          f"{'photons/s':>10} {'vs first':>9}")
    ref = rows[0][2] if rows else 0.0
    for name, ds, dt, n in rows:
        print(f"{name:<28} {ds.n_analytic:>8} {ds.n_triangles:>9} {n:>9} {dt:>8.3f} {n_paths / dt:>10.3g} "
              f"{n / dt:>10.3g} {ref / dt:>8.2f}x")
    for name, results in profiles:
        print(f"\nprofile of one launch, {name} (device activities, summed per name):")
        total: dict[str, list] = {}
        for r in results:
            total.setdefault(r.name[:64], [0.0, 0])
            total[r.name[:64]][0] += r.elapsed
            total[r.name[:64]][1] += 1
        for activity, (ms, calls) in sorted(total.items(), key=lambda kv: -kv[1][0]):
            print(f"  {activity:<64} {calls:>5}x {ms:9.3f} ms")


if __name__ == "__main__":
    main()
