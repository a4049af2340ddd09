"""Shard writing and loading throughput, and the error float16 feature storage adds.

Writing: shading points per second through kNN + preprocessing (dpm_core.nn.features
.neighbourhood_rows) + Parquet (ShardWriter), on a synthetic photon set (photons uniform on a
unit-square floor, lognormal flux spread over ~4 decades). Loading: points per second out of
ShardLoader at K = 50 and K = 500 from K_max = 500 shards, 1 and 4 DataLoader workers (a DPM
training step takes 2000 points). float16: relative error of the uniform-kernel estimate
recomputed from the stored float16 flux channels (sum of t^-1) against the float32 channels.

    python benchmarks/shard.py --device cpu --photons 200000 --queries 4096 --rows 8192
    python benchmarks/shard.py --device cuda --photons 4000000 --queries 262144 --rows 65536
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from dpm_core.io.shards import COLUMNS, ShardWriter  # noqa: E402
from dpm_core.nn.data import ShardDataset, ShardLoader  # noqa: E402
from dpm_core.nn.features import flux_inverse, neighbourhood_rows  # noqa: E402
from dpm_core.photons import PhotonSet  # noqa: E402


def floor_photons(n: int, rng) -> PhotonSet:
    pos = np.stack([rng.random(n), np.zeros(n), rng.random(n)], 1).astype(np.float32)
    up = np.tile(np.float32([0, 1, 0]), (n, 1))
    wi = rng.normal(size=(n, 3)).astype(np.float32)
    wi[:, 1] = np.abs(wi[:, 1])
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    flux = (100.0 * np.exp(rng.normal(0, 2.0, (n, 1))) * rng.uniform(0.2, 1.0, (n, 3))).astype(np.float32)
    return PhotonSet(pos, wi, flux, up, n_emitted=n)


def queries(q: int, rng):
    pos = np.stack([rng.uniform(0.05, 0.95, q), np.zeros(q), rng.uniform(0.05, 0.95, q)], 1).astype(np.float32)
    return pos, np.tile(np.float32([0, 1, 0]), (q, 1)), rng.uniform(0, 2 * math.pi, q).astype(np.float32)


def other_columns(q: int, photons: PhotonSet, pos, nrm, angle) -> dict:
    return {"scene_id": np.full(q, "p0_00000"), "pixel": np.zeros((q, 2), np.int32), "photon_set": np.full(q, "bench"),
            "role": np.full(q, "train"), "n_emitted": np.full(q, photons.n_emitted), "n_photons": np.full(q, len(photons)),
            "albedo": np.full((q, 3), 0.5, np.float32), "normal": nrm, "position": pos,
            "gt": np.ones((q, 3), np.float32), "weight": np.ones(q, np.float32), "angle": angle}


def bench_write(photons, q, k, device, path, rng, row_group_rows):
    pos, nrm, angle = queries(q, rng)
    neighbourhood_rows(pos[:64], nrm[:64], photons, k, angle[:64], device=device)   # compile / warm up
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    rows = neighbourhood_rows(pos, nrm, photons, k, angle, device=device)
    t1 = time.perf_counter()
    rows.update(other_columns(q, photons, pos, nrm, angle))
    with ShardWriter(path, k, row_group_rows) as w:
        w.write({c: rows[c] for c in COLUMNS})
    t2 = time.perf_counter()
    return q / (t2 - t0), t1 - t0, t2 - t1, path.stat().st_size / q, rows


def fp16_error(rows, n_emitted: int) -> tuple[float, float]:
    """(median, p99) over points and RGB of the relative error of E from the float16 flux channels."""
    f16 = torch.from_numpy(rows["features"])
    valid = torch.from_numpy(rows["valid"])
    K = f16.shape[1]
    m = (torch.arange(K)[None] < valid[:, None].long())[..., None]
    flux = torch.from_numpy(rows["flux"]).double()
    r = torch.from_numpy(rows["radius"]).double()
    exact = (flux * m).sum(1) / (n_emitted * math.pi * r * r)[:, None]
    from16 = (flux_inverse(f16[..., 6:].float()) * m).sum(1)
    rel = ((from16 - exact).abs() / exact.clamp_min(1e-300)).flatten().numpy()
    return float(np.median(rel)), float(np.quantile(rel, 0.99))


def bench_load(directory, k, workers, batch):
    ds = ShardDataset(directory, batch, k=k, seed=0, shuffle_rows=4 * batch)
    loader = ShardLoader(ds, num_workers=workers, prefetch_factor=2 if workers else None)
    t0, n = time.perf_counter(), 0
    for b in loader:
        n += len(b)
    return n / (time.perf_counter() - t0), n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--photons", type=int, default=200_000)
    ap.add_argument("--queries", type=int, default=4096)
    ap.add_argument("--rows", type=int, default=8192, help="rows of the K_max=500 shards the loader reads")
    ap.add_argument("--batch", type=int, default=2000)
    ap.add_argument("--row-group-rows", type=int, default=2048)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 4])
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    photons = floor_photons(args.photons, rng)
    tmp = Path(tempfile.mkdtemp(prefix="bench_shard_"))
    print(f"device {args.device}, {args.photons} photons, {args.queries} queries, torch threads {torch.get_num_threads()}")
    print(f"{'K':>5} {'points/s written':>17} {'kNN+features s':>15} {'Parquet s':>10} {'bytes/row':>10} "
          f"{'fp16 E err med':>15} {'p99':>9}")
    for k in (50, 500):
        rate, tk, tw, bpr, rows = bench_write(photons, args.queries, k, args.device, tmp / f"w{k}.parquet", rng,
                                              args.row_group_rows)
        med, p99 = fp16_error(rows, photons.n_emitted)
        print(f"{k:>5} {rate:>17.4g} {tk:>15.3f} {tw:>10.3f} {bpr:>10.0f} {med:>15.2e} {p99:>9.2e}")
    # loader: shards of K_max = 500 (rows copied from one write to reach --rows cheaply)
    load_dir = tmp / "load"
    load_dir.mkdir()
    n_q = min(args.queries, args.rows)
    pos, nrm, angle = queries(n_q, rng)
    rows = neighbourhood_rows(pos, nrm, photons, 500, angle, device=args.device)
    rows.update(other_columns(n_q, photons, pos, nrm, angle))
    reps = math.ceil(args.rows / n_q)
    with ShardWriter(load_dir / "part-0.parquet", 500, args.row_group_rows) as w:
        for _ in range(reps):
            w.write({c: rows[c] for c in COLUMNS})
    print(f"\nloader: {reps * n_q} rows at K_max=500, batch {args.batch} "
          f"({(load_dir / 'part-0.parquet').stat().st_size / 2**20:.0f} MiB on disk)")
    print(f"{'K':>5} {'workers':>8} {'points/s':>10} {'batches/s':>10}")
    for k in (50, 500):
        for wk in args.workers:
            rate, n = bench_load(load_dir, k, wk, args.batch)
            print(f"{k:>5} {wk:>8} {rate:>10.4g} {rate / args.batch:>10.3g}")


if __name__ == "__main__":
    main()
