"""Shard writing and loading throughput, and the error float16 position storage adds.

Writing: shading points per second through kNN + preprocessing (dpm_core.nn.features
.neighbourhood_rows) + Parquet (ShardWriter, schema v2), on a synthetic photon set (photons
uniform on a unit-square floor, lognormal flux spread over ~4 decades). ``Parquet MB/s`` is file
bytes over the Parquet seconds (one writer thread per file: ``--writer-threads`` files are
written in parallel, pyarrow releases the GIL). Loading: points per second out of ShardLoader at
K = 50 and K = 500 from K_max = 500 shards, 1 and 4 DataLoader workers (a DPM training step takes
2000 points). float16: p99 over neighbours of | |position| r / distance - 1 |, the error a
distance recomputed from the stored float16 positions would have (why distance stays float32).

    python benchmarks/shard.py --device cpu --photons 200000 --queries 4096 --rows 8192
    python benchmarks/shard.py --device cuda --photons 4000000 --queries 262144 --rows 65536
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from dpm_core.io import shards  # noqa: E402
from dpm_core.io.shards import ShardWriter, columns, neighbour_records  # noqa: E402
from dpm_core.nn.data import ShardDataset, ShardLoader  # noqa: E402
from dpm_core.nn.features import neighbourhood_rows  # noqa: E402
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


def write_files(rows: dict, k: int, paths: list[Path], row_group_rows: int, compression: str) -> int:
    """Rows split into len(paths) contiguous files written by parallel threads; total file bytes."""
    n = len(rows["radius"])
    cuts = np.linspace(0, n, len(paths) + 1).astype(int)

    def one(i):
        with ShardWriter(paths[i], k, row_group_rows, compression=compression) as w:
            w.write({c: rows[c][cuts[i]:cuts[i + 1]] for c in columns(k)})
        return paths[i].stat().st_size

    with ThreadPoolExecutor(len(paths)) as ex:
        return sum(ex.map(one, range(len(paths))))


def bench_write(photons, q, k, device, tmp, rng, row_group_rows, threads, compression, repeat):
    pos, nrm, angle = queries(q, rng)
    neighbourhood_rows(pos[:64], nrm[:64], photons, k, angle[:64], device=device)   # compile / warm up
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    rows = neighbourhood_rows(pos, nrm, photons, k, angle, device=device)
    t1 = time.perf_counter()
    rows.update(other_columns(q, photons, pos, nrm, angle))
    tw = math.inf
    for _ in range(repeat):    # best of `repeat`: a steady-state writer, not the first file's page faults
        t2 = time.perf_counter()
        size = write_files(rows, k, [tmp / f"w{k}-{i}.parquet" for i in range(threads)], row_group_rows, compression)
        tw = min(tw, time.perf_counter() - t2)
    return q / (t1 - t0 + tw), t1 - t0, tw, size, rows


def fp16_distance_error(rows, k: int) -> float:
    """p99 of | |position| r / distance - 1 | over the real neighbours (float16 positions)."""
    rec = neighbour_records(rows, k)
    m = np.arange(k)[None] < rows["valid"][:, None]
    d = np.linalg.norm(rec["features"][..., :3].astype(np.float64), axis=-1) * rows["radius"][:, None]
    rel = np.abs(d[m] / rec["distance"][m].astype(np.float64) - 1.0)
    return float(np.quantile(rel, 0.99)) if rel.size else 0.0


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
    ap.add_argument("--writer-threads", type=int, default=1, help="files written in parallel (one thread each)")
    ap.add_argument("--repeat", type=int, default=3, help="Parquet writes per K (the best is reported)")
    ap.add_argument("--compression", default=shards.DEFAULT_COMPRESSION, help="none | lz4 | zstd | snappy")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    photons = floor_photons(args.photons, rng)
    tmp = Path(tempfile.mkdtemp(prefix="bench_shard_"))
    print(f"device {args.device}, {args.photons} photons, {args.queries} queries, torch threads {torch.get_num_threads()}")
    print(f"Parquet: schema v{shards.SCHEMA_VERSION}, compression {args.compression}, no dictionaries/statistics on "
          f"neighbour blocks, {shards.DATA_PAGE_BYTES >> 20} MiB pages with CRC32, row groups {args.row_group_rows}, "
          f"{args.writer_threads} writer thread(s), best of {args.repeat}")
    print(f"{'K':>5} {'points/s written':>17} {'kNN+features s':>15} {'Parquet s':>10} {'Parquet MB/s':>13} "
          f"{'bytes/row':>10} {'fp16 |p|r/d-1 p99':>18}")
    for k in (50, 500):
        rate, tk, tw, size, rows = bench_write(photons, args.queries, k, args.device, tmp, rng, args.row_group_rows,
                                               args.writer_threads, args.compression, args.repeat)
        err = fp16_distance_error(rows, k)
        print(f"{k:>5} {rate:>17.4g} {tk:>15.3f} {tw:>10.3f} {size / tw / 1e6:>13.0f} {size / args.queries:>10.0f} "
              f"{err:>18.2e}")
    # loader: shards of K_max = 500 (rows copied from one write to reach --rows cheaply)
    load_dir = tmp / "load"
    load_dir.mkdir()
    n_q = min(args.queries, args.rows)
    pos, nrm, angle = queries(n_q, rng)
    rows = neighbourhood_rows(pos, nrm, photons, 500, angle, device=args.device)
    rows.update(other_columns(n_q, photons, pos, nrm, angle))
    reps = math.ceil(args.rows / n_q)
    with ShardWriter(load_dir / "part-0.parquet", 500, args.row_group_rows, compression=args.compression) as w:
        for _ in range(reps):
            w.write({c: rows[c] for c in columns(500)})
    print(f"\nloader: {reps * n_q} rows at K_max=500, batch {args.batch} "
          f"({(load_dir / 'part-0.parquet').stat().st_size / 2**20:.0f} MiB on disk)")
    print(f"{'K':>5} {'workers':>8} {'points/s':>10} {'batches/s':>10}")
    for k in (50, 500):
        for wk in args.workers:
            rate, n = bench_load(load_dir, k, wk, args.batch)
            print(f"{k:>5} {wk:>8} {rate:>10.4g} {rate / args.batch:>10.3g}")


if __name__ == "__main__":
    main()
