"""Benchmark of dpm_core.density: kNN, classical estimate, PPM pass.

    python benchmarks/density.py --device cuda                       # 512x512 queries, 4M photons
    python benchmarks/density.py --device cpu --queries 4096 --photons 100000

Photons are "plane-ish": on the unit square z ~ 0 (1 mm jitter), 60% in a Gaussian caustic
(sigma 0.1) and 40% uniform, normal +z, 10% of them on the back face (normal -z); the shading
points are a regular grid over the square. Times are wall-clock per call after a warm-up
(compile) call, with the device synchronised, inputs already on the device; the cKDTree
baseline (scipy, host, all cores) runs in the same process on the same data.

kNN rows: ``hashgrid`` is the default (cell grid, pilot radius + growing rings, in the device's
default variant: ``warp`` on CUDA, one warp per query with its buffer in shared memory;
``thread`` on CPU, each thread with its row of a candidate buffer); on CUDA the ``thread``
variant and any tuning rows asked for (``dpm_core.density.KnnTuning``) are timed on the same
data, with the fraction of indices identical to the default's (differences are float32 distance
ties). ``--variants`` rows are also timed on the sparse room. The pool deck (``make_pool_deck``)
times the default kNN where half the queries are far from every same-side photon. Baselines of earlier code: run this
script from a checkout of that commit in the same session (docs/benchmarks.md does).
"""

from __future__ import annotations

import argparse
import cProfile
import math
import os
import pstats
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import warp as wp  # noqa: E402

from dpm_core.density import (KnnTuning, default_variant, gather_neighbours, kernel_estimate, knn,  # noqa: E402
                              knn_hashgrid, knn_kdtree, ppm_pass, progressive_init)
from dpm_core.device import resolve_device  # noqa: E402


def make_data(n_queries: int, n_photons: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    n_caustic = int(0.6 * n_photons)
    xy = np.concatenate([np.clip(rng.normal(0.5, 0.1, (n_caustic, 2)), 0, 1),
                         rng.random((n_photons - n_caustic, 2))])
    pos = np.c_[xy, rng.normal(0, 1e-3, n_photons)].astype(np.float32)
    nrm = np.zeros((n_photons, 3), np.float32)
    nrm[:, 2] = np.where(rng.random(n_photons) < 0.1, -1.0, 1.0)
    flux = rng.uniform(0.5, 1.5, (n_photons, 3)).astype(np.float32)
    side = int(round(math.sqrt(n_queries)))
    g = (np.arange(side) + 0.5) / side
    qx, qy = np.meshgrid(g, g)
    qp = np.c_[qx.ravel(), qy.ravel(), np.zeros(side * side)].astype(np.float32)
    qn = np.tile(np.float32([0, 0, 1]), (len(qp), 1))
    return qp, qn, pos, nrm, flux


def make_sparse_room(seed: int = 0, n_photons: int = 5000, side: int = 64):
    """Few, clustered photons: a caustic on the floor of a 5 m room (4% spread over the floor,
    4% up a column), queries on a side x side grid over the whole floor. Most queries must grow
    their ring far, across many empty cells (the case the cell budget of ~2 per photon bounds)."""
    rng = np.random.default_rng(seed)
    pp = np.c_[rng.normal(2.5, 0.05, n_photons), np.zeros(n_photons), rng.normal(2.5, 0.05, n_photons)]
    pp[:200] = rng.uniform(0, 5, (200, 3)) * [1, 0, 1]
    pp[200:400, 1] = rng.uniform(0, 5, 200)
    pn = np.tile([0.0, 1.0, 0.0], (n_photons, 1))
    g = np.linspace(0.05, 4.95, side)
    qx, qz = np.meshgrid(g, g)
    qp = np.c_[qx.ravel(), np.zeros(qx.size), qz.ravel()]
    qn = np.tile([0.0, 1.0, 0.0], (len(qp), 1))
    return [a.astype(np.float32) for a in (qp, qn, pp, pn)]


def make_pool_deck(n_queries: int, n_photons: int, seed: int = 0):
    """Half the queries far from every same-side photon, in a grid deep in every axis (the
    evaluation's water_pool): a lit pool floor (2 x 2 m at y = 0, normal +y, 90% of the photons,
    60% of those in a caustic) and its walls (x = +-1, 0 <= y <= 0.6, facing in); queries on a
    regular grid over 3.2 x 3.2 m, on the floor inside the pool and on the deck (y = 0.6, facing
    up) outside it, whose nearest same-side photons lie on the floor >= 0.6 m away."""
    rng = np.random.default_rng(seed)
    nf = int(0.9 * n_photons)
    nc = int(0.6 * nf)
    floor = np.concatenate([np.clip(rng.normal(0.0, 0.2, (nc, 2)), -1, 1), rng.uniform(-1, 1, (nf - nc, 2))])
    nw = n_photons - nf
    side_x = np.where(rng.random(nw) < 0.5, -1.0, 1.0)
    pp = np.concatenate([np.c_[floor[:, 0], np.zeros(nf), floor[:, 1]],
                         np.c_[side_x, rng.uniform(0, 0.6, nw), rng.uniform(-1, 1, nw)]])
    pn = np.concatenate([np.tile([0.0, 1.0, 0.0], (nf, 1)), np.c_[-side_x, np.zeros(nw), np.zeros(nw)]])
    side = int(round(math.sqrt(n_queries)))
    g = np.linspace(-1.6, 1.6, side)
    qx, qz = np.meshgrid(g, g)
    deck = (np.abs(qx) > 1) | (np.abs(qz) > 1)
    qp = np.c_[qx.ravel(), np.where(deck, 0.6, 0.0).ravel(), qz.ravel()]
    qn = np.tile([0.0, 1.0, 0.0], (len(qp), 1))
    return [a.astype(np.float32) for a in (qp, qn, pp, pn)]


def timed(fn, device, repeat):
    fn()  # warm-up: compile, allocations
    wp.synchronize_device(device)
    best = math.inf
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        wp.synchronize_device(device)
        best = min(best, time.perf_counter() - t)
    return best, out


def profile_knn(wqp, wqn, wpp, wpn, ks, device) -> None:
    """CUDA: per-kernel and per-copy times (wp.timing_begin) and the host profile of one
    default kNN call per K."""
    for k in ks:
        knn(wqp, wqn, wpp, wpn, k, method="hashgrid")   # warm
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        wp.timing_begin(cuda_filter=wp.TIMING_ALL)
        knn(wqp, wqn, wpp, wpn, k, method="hashgrid")
        results = wp.timing_end()
        wall = time.perf_counter() - t0
        print(f"\nprofile of one kNN call, K={k}: wall {wall * 1e3:.2f} ms "
              f"(device activities below; the rest is host work and synchronisation)")
        for r in results:
            print(f"  {r.name[:70]:<70} {r.elapsed:9.3f} ms")
        # host side of the same call: where the wall time outside the kernels goes
        pr = cProfile.Profile()
        pr.enable()
        knn(wqp, wqn, wpp, wpn, k, method="hashgrid")
        wp.synchronize_device(device)
        pr.disable()
        print(f"host profile (cProfile, cumulative), K={k}:")
        pstats.Stats(pr).sort_stats("cumulative").print_stats(18)
    print(f"mempool release threshold: {wp.get_mempool_release_threshold(device)} bytes")


def ppm_row(wqp, wqn, wpp, wflux, wpn, r_ppm, passes, device):
    """Mean time of a PPM pass (grid build + gather + update) over the same photons."""
    P = wpp.shape[0]
    state = progressive_init(wqp, wqn, r_ppm, device=device)
    ppm_pass(state, wpp, wflux, wpn, n_emitted=P)  # warm-up (compile)
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    for _ in range(passes):
        ppm_pass(state, wpp, wflux, wpn, n_emitted=P)
    wp.synchronize_device(device)
    tp = (time.perf_counter() - t0) / passes
    mean_m = float(np.mean(state.count.numpy())) / (1 + passes) / state.alpha
    return (f"PPM pass (build + gather + update), R0={r_ppm:.3g} m", tp,
            f"{P / tp / 1e6:.3g} M stored photons/s (~{mean_m:.0f} photons/point/pass)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="auto", help="cpu | cuda | auto")
    ap.add_argument("--queries", type=int, default=512 * 512)
    ap.add_argument("--photons", type=int, default=4_000_000)
    ap.add_argument("--k", type=int, nargs="+", default=[50, 500])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--ppm-passes", type=int, default=5)
    ap.add_argument("--no-kdtree", action="store_true", help="skip the cKDTree baseline")
    ap.add_argument("--profile", action="store_true",
                    help="CUDA only: per-kernel and per-copy times of one default kNN call per K "
                         "(wp.timing_begin), to see which phase dominates")
    ap.add_argument("--no-variants", action="store_true",
                    help="skip the row of the non-default variant (thread on CUDA)")
    ap.add_argument("--cell-scales", type=float, nargs="*", default=[],
                    help=f"extra kNN rows: KnnTuning.cell_scale, grid cell width / the estimated K-th radius "
                         f"(default {KnnTuning().cell_scale})")
    ap.add_argument("--margins", type=float, nargs="*", default=[],
                    help=f"extra kNN rows: KnnTuning.margin, the pilot radius factor (default {KnnTuning().margin})")
    ap.add_argument("--variants", nargs="*", default=[], choices=["thread", "warp"],
                    help="extra kNN rows: KnnTuning.variant, warp (CUDA) | thread")
    args = ap.parse_args(argv)

    wp.config.quiet = True
    device = resolve_device(args.device)
    qp, qn, pp, pn, flux = make_data(args.queries, args.photons)
    Q, P = len(qp), len(pp)
    d = lambda a: wp.array(a, dtype=wp.vec3, device=device)  # noqa: E731
    wqp, wqn, wpp, wpn, wflux = d(qp), d(qn), d(pp), d(pn), d(flux)
    print(f"device {device} ({wp.get_device(device).name}), {Q} queries, {P} photons, repeat {args.repeat}")
    rows = []
    r_ppm = None
    for k in args.k:
        t, res = timed(lambda: knn(wqp, wqn, wpp, wpn, k, method="hashgrid"), device, args.repeat)
        rows.append((f"kNN hashgrid K={k}", t, f"{Q / t / 1e6:.3g} Mquery/s"))
        idx, d2, cnt = res
        tuning = [(f"cell_scale={c:g}", KnnTuning(cell_scale=c)) for c in args.cell_scales]
        tuning += [(f"margin={c:g}", KnnTuning(margin=c)) for c in args.margins]
        tuning += [(f"variant={c}", KnnTuning(variant=c)) for c in args.variants]
        # the other variant (thread per query) beside the CUDA default; the CPU has only thread
        if not args.no_variants and default_variant(device, k) != "thread" and "thread" not in args.variants:
            tuning += [("variant=thread", KnnTuning(variant="thread"))]
        for name, tn in tuning:
            tv, rv = timed(lambda: knn_hashgrid(wqp, wqn, wpp, wpn, k, tuning=tn), device, args.repeat)
            same = float((rv.index.numpy() == idx.numpy()).mean())
            rows.append((f"kNN hashgrid K={k} {name}", tv, f"same indices as default {same:.4%}"))
            del rv
        if not args.no_kdtree:
            tk, ref = timed(lambda: knn_kdtree(qp, qn, pp, pn, k), "cpu", 1)
            same = float((ref[0] == idx.numpy()).mean())
            rows.append((f"kNN cKDTree K={k} (host, build+query)", tk, f"same indices {same:.4%}"))
        Phi = gather_neighbours(idx, wflux)
        for kernel in ("uniform", "epanechnikov"):
            te, _ = timed(lambda: kernel_estimate(Phi, d2, P, kernel=kernel), device, args.repeat)
            rows.append((f"{kernel} estimate K={k}", te, f"{Q * k / te / 1e9:.3g} Gphoton/s"))
        if r_ppm is None:
            r_ppm = float(np.median(np.sqrt(d2.numpy()[:, -1])))  # ~K-th neighbour radius
        del Phi, res, idx, d2, cnt

    sq = [d(a) for a in make_sparse_room()]
    for k in args.k:
        t, _ = timed(lambda: knn(*sq, k, method="hashgrid"), device, args.repeat)
        rows.append((f"kNN hashgrid K={k}, sparse room (4096 queries, 5000 clustered photons)", t, ""))
        for c in args.variants:
            t, _ = timed(lambda: knn_hashgrid(*sq, k, tuning=KnnTuning(variant=c)), device, args.repeat)
            rows.append((f"kNN hashgrid K={k}, sparse room variant={c}", t, ""))

    dk = [d(a) for a in make_pool_deck(Q, P)]
    for k in args.k:
        t, _ = timed(lambda: knn(*dk, k, method="hashgrid"), device, args.repeat)
        rows.append((f"kNN hashgrid K={k}, pool deck ({Q} queries, 61% on the dark deck)", t, f"{Q / t / 1e6:.3g} Mquery/s"))
    del dk

    # PPM: radius ~ the K-th neighbour radius of the first K, one fresh photon map per pass
    rows.append(ppm_row(wqp, wqn, wpp, wflux, wpn, r_ppm, args.ppm_passes, device))

    w = max(len(r[0]) for r in rows)
    print(f"{'operation':<{w}}  {'ms':>10}  note")
    for name, t, note in rows:
        print(f"{name:<{w}}  {t * 1e3:10.2f}  {note}")
    print("ground truth: paths/s = stored photons/s / (stored photons per emitted path of the scene)")

    if args.profile and wp.get_device(device).is_cuda:
        profile_knn(wqp, wqn, wpp, wpn, args.k, device)


if __name__ == "__main__":
    main()
