"""Shard writing and loading throughput against training consumption, and the float16 error.

Writing: shading points per second through kNN + preprocessing + Parquet, end to end as the shard
stage runs it: ``dpm_core.nn.features.neighbourhood_chunks`` (kNN once, features and records per
chunk, each chunk copied into pinned host memory asynchronously on CUDA) streamed into
``ParallelShardWriter`` (``--writer-threads`` files, one thread each, row groups dealt round
robin), on a synthetic photon set (photons uniform on a unit-square floor, lognormal flux spread
over ~4 decades). Beside it, each part alone: kNN + features + copy (no writing), the pinned
device-to-host copy of the record bytes (CUDA), and Parquet from host memory (``Parquet MB/s`` =
file bytes / those seconds). Loading: points/s out of ShardLoader at K = 50 and K = 500 from
K_max = 500 shards for each ``--workers`` count, steady state after the first batch (worker
start-up and file opening shown apart), as PackedBatch ('packed') and after ``batch.to(device)``
(the one host-to-device copy and the K retake on the device: what a training step receives),
with the main process's CPU ms per batch (all its threads, not the workers': the budget is ~2 ms
at 500 batches/s). ``--profile``: where a batch's time goes, in one process, ms per batch: the
worker's read (row groups with page CRCs), pack (shuffle gather) and the rest, and ``to(device)``.
``--no-write`` skips the writing rows.
Training: points/s of ``dpm_core.nn.train.Trainer.train_step`` (DPM, batch ``--batch``) on a
synthetic batch already on the device, and fed by ShardLoader with the most workers: the rate
the loader must beat (3x is the issue's target). float16: p99 over neighbours of
| |position| r / distance - 1 |, the error a distance recomputed from the stored float16
positions would have (why distance stays float32).

    python benchmarks/shard.py --device cpu --photons 200000 --queries 4096 --rows 8192
    python benchmarks/shard.py --device cpu --no-write --profile --rows 16384 --workers 1 2 --train-steps 0
    python benchmarks/shard.py --device cuda --photons 4000000 --queries 262144 --rows 65536
    python benchmarks/shard.py --device cuda --photons 4000000 --queries 262144 --rows 262144 \
        --workers 1 4 8 12 --writer-threads 8 --load-batches 400 --train-steps 200 --amp --cuda-graphs --resident
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from dpm_core.io import shards  # noqa: E402
from dpm_core.io.shards import ParallelShardWriter, ShardWriter, columns, neighbour_records  # noqa: E402
from dpm_core.nn.data import ShardDataset, ShardLoader  # noqa: E402
from dpm_core.nn.features import neighbourhood_chunks, neighbourhood_rows  # noqa: E402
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


def write_files(rows: dict, k: int, paths: list[Path], row_group_rows: int, compression: str,
                chunk_rows: int = 8192) -> int:
    """Host rows through ParallelShardWriter (one thread per file, row groups dealt round robin),
    handed over in chunks as the stage does; total file bytes."""
    n = len(rows["radius"])
    with ParallelShardWriter(paths, k, row_group_rows, compression=compression) as w:
        for a in range(0, n, chunk_rows):
            w.write({c: rows[c][a:a + chunk_rows] for c in columns(k)})
    return sum(p.stat().st_size for p in paths)


def d2h_seconds(nbytes: int, device: str, chunk: int = 1 << 27) -> float:
    """Device-to-host copy of nbytes into fresh pinned buffers in chunks (what neighbourhood_chunks
    does), alone; 0 on the CPU."""
    if not device.startswith("cuda"):
        return 0.0
    src = torch.empty(min(nbytes, chunk), dtype=torch.uint8, device=device)
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    left = nbytes
    while left > 0:
        m = min(left, chunk)
        torch.empty(m, dtype=torch.uint8, pin_memory=True).copy_(src[:m], non_blocking=True)
        left -= m
    torch.cuda.synchronize()
    return time.perf_counter() - t0


def bench_write(photons, q, k, device, tmp, rng, row_group_rows, threads, compression, repeat):
    """(points/s end to end, compute + copy s, D2H alone s, Parquet alone s, file bytes, rows):
    end to end = neighbourhood_chunks streamed into ParallelShardWriter, best of ``repeat``."""
    pos, nrm, angle = queries(q, rng)
    neighbourhood_rows(pos[:64], nrm[:64], photons, k, angle[:64], device=device)   # compile / warm up
    _sync(device)
    other = other_columns(q, photons, pos, nrm, angle)
    paths = [tmp / f"w{k}-{i}.parquet" for i in range(threads)]
    tc = te = tw = math.inf
    for _ in range(repeat):    # best of `repeat`: a steady-state writer, not the first file's page faults
        t0 = time.perf_counter()
        parts = [c for _, _, c in neighbourhood_chunks(pos, nrm, photons, k, angle, device=device)]
        tc = min(tc, time.perf_counter() - t0)
        t0 = time.perf_counter()
        with ParallelShardWriter(paths, k, row_group_rows, compression=compression) as w:
            for lo, hi, c in neighbourhood_chunks(pos, nrm, photons, k, angle, device=device):
                w.write({**c, **{n: v[lo:hi] for n, v in other.items()}})
        te = min(te, time.perf_counter() - t0)
    rows = {c: np.concatenate([p[c] for p in parts]) for c in parts[0]}
    del parts
    rows.update(other)
    for _ in range(repeat):
        t0 = time.perf_counter()
        size = write_files(rows, k, paths, row_group_rows, compression)
        tw = min(tw, time.perf_counter() - t0)
    rec_bytes = sum(v.nbytes for c, v in rows.items() if c.startswith("nbr_"))
    return q / te, tc, d2h_seconds(rec_bytes, device), tw, size, rows, plain_write_seconds(paths, size, repeat)


def plain_write_seconds(paths, size: int, repeat: int) -> float:
    """Seconds to write ``size`` bytes as plain files (one thread per path, as the writer), best of
    ``repeat``: the storage's own rate, the floor under the Parquet column."""
    chunk = np.random.default_rng(1).integers(0, 256, 1 << 24, dtype=np.uint8).tobytes()   # 16 MiB
    per = size // len(paths)

    def one(path):
        with open(path, "wb") as f:
            for lo in range(0, per, len(chunk)):
                f.write(chunk[: min(len(chunk), per - lo)])

    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        ts = [threading.Thread(target=one, args=(p.with_suffix(".raw"),)) for p in paths]
        [t.start() for t in ts]
        [t.join() for t in ts]
        best = min(best, time.perf_counter() - t0)
    for p in paths:
        p.with_suffix(".raw").unlink(missing_ok=True)
    return best


def fp16_distance_error(rows, k: int) -> float:
    """p99 of | |position| r / distance - 1 | over the real neighbours (float16 positions)."""
    rec = neighbour_records(rows, k)
    m = np.arange(k)[None] < rows["valid"][:, None]
    d = np.linalg.norm(rec["features"][..., :3].astype(np.float64), axis=-1) * rows["radius"][:, None]
    rel = np.abs(d[m] / rec["distance"][m].astype(np.float64) - 1.0)
    return float(np.quantile(rel, 0.99)) if rel.size else 0.0


def _filesystem(path: Path) -> str:
    """The type of the filesystem holding ``path`` (longest mount point in /proc/mounts)."""
    try:
        mounts = [line.split()[1:3] for line in Path("/proc/mounts").read_text().splitlines()]
    except OSError:
        return "unknown filesystem"
    p = str(path.resolve())
    best = max((m for m in mounts if p == m[0] or p.startswith(m[0].rstrip("/") + "/")), key=lambda m: len(m[0]),
               default=("?", "unknown"))
    return f"{best[1]} at {best[0]}"


def _sync(device) -> None:
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def _loader(directory, k, workers, batch, device):
    """ShardLoader over the shards at K = k: ``workers`` DataLoader workers, or with workers =
    'resident' the rows held on ``device`` (dpm_core.nn.resident)."""
    if workers == "resident":
        return ShardLoader(ShardDataset(directory, batch, k=k, seed=0, shuffle_rows=4 * batch), resident=device)
    ds = ShardDataset(directory, batch, k=k, seed=0, shuffle_rows=4 * batch, num_workers=workers)
    return ShardLoader(ds, num_workers=workers, prefetch_factor=2 if workers else None)


def bench_load(directory, k, workers, batch, device, n_batches, unpack=True):
    """Steady-state points/s out of ShardLoader over ``n_batches`` batches (epochs repeated as
    needed), after the first batch (worker start-up and file opening, returned separately), and
    the main process's CPU ms per batch over the same batches (all its threads: the DataLoader's
    pin thread with the slot copy, and ``to(device)``; not the workers').
    ``unpack``: each batch also goes through ``batch.to(device)`` (the one host-to-device copy and
    the K retake on the device: what a training step receives), synchronised."""
    loader = _loader(directory, k, workers, batch, device)
    t0 = time.perf_counter()
    n, first, t1, c1 = 0, None, None, None
    while n < n_batches + 1:
        for b in loader:
            if unpack:
                b = b.to(device)
                _sync(device)
            n += 1
            if first is None:
                first, t1, c1 = time.perf_counter() - t0, time.perf_counter(), time.process_time()
            if n >= n_batches + 1:
                break
    rate, main_ms = (n - 1) * batch / (time.perf_counter() - t1), (time.process_time() - c1) / (n - 1) * 1e3
    loader.close()
    return rate, first, main_ms


def profile_load(directory, k, batch, device, n_batches) -> dict:
    """Where a batch's time goes, in one process (no workers, one torch thread), ms per batch:
    the worker's part (row-group reads incl. page CRCs; the shuffle gather and pack into the
    PackedBatch buffer; the rest: windows, K draw, Python) and the main process's ``to(device)``
    (copy, views, retake_k; synchronised)."""
    ds = ShardDataset(directory, batch, k=k, seed=0, shuffle_rows=4 * batch)
    spent = {"read": 0.0, "pack": 0.0, "to": 0.0}

    def timed(name, fn):
        def wrapper(*a, **kw):
            t = time.perf_counter()
            out = fn(*a, **kw)
            spent[name] += time.perf_counter() - t
            return out
        return wrapper

    ds._read_piece, ds._pack = timed("read", ds._read_piece), timed("pack", ds._pack)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        loader = ShardLoader(ds, num_workers=0, pin_memory=False)
        n, t0 = -1, 0.0
        while n < n_batches:
            for b in loader:
                if n < 0:                                    # the first batch (file opening) apart
                    spent.update(read=0.0, pack=0.0, to=0.0)
                    t0 = time.perf_counter()
                else:
                    t = time.perf_counter()
                    b.to(device)
                    _sync(device)
                    spent["to"] += time.perf_counter() - t
                n += 1
                if n >= n_batches:
                    break
        total = time.perf_counter() - t0
    finally:
        torch.set_num_threads(threads)
    out = {key: v / n * 1e3 for key, v in spent.items()}
    out["other"] = total / n * 1e3 - sum(out.values())
    return out


def bench_train_rate(device, k, batch, steps, amp, graphs=False):
    """DPM training consumption: points/s of dpm_core.nn.train.Trainer.train_step on one synthetic
    batch already on the device (what the loader has to keep up with)."""
    from dpm_core.nn.models import build_model, preset
    from dpm_core.nn.train import Trainer, TrainConfig

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from train import Batch   # benchmarks/train.py's synthetic ShardBatch

    torch.manual_seed(0)
    tr = Trainer(build_model(preset("dpm")).to(device), TrainConfig(amp=amp, cuda_graphs=graphs), device)
    b = Batch(batch, k, device)
    tr.train_step(b)
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        tr.train_step(b)
    _sync(device)
    return steps * batch / (time.perf_counter() - t0)


def bench_train_from_shards(directory, device, k, batch, workers, steps, amp, graphs=False):
    """The same training step fed by ShardLoader (PackedBatch.to(device) inside train_step)."""
    from dpm_core.nn.models import build_model, preset
    from dpm_core.nn.train import Trainer, TrainConfig

    torch.manual_seed(0)
    tr = Trainer(build_model(preset("dpm")).to(device), TrainConfig(amp=amp, cuda_graphs=graphs), device)
    loader = _loader(directory, k, workers, batch, device)
    n, t1 = 0, None
    while n < steps + 1:
        for b in loader:
            tr.train_step(b)
            n += 1
            if t1 is None:
                _sync(device)
                t1 = time.perf_counter()
            if n >= steps + 1:
                break
    _sync(device)
    return (n - 1) * batch / (time.perf_counter() - t1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--photons", type=int, default=200_000)
    ap.add_argument("--queries", type=int, default=4096)
    ap.add_argument("--rows", type=int, default=8192, help="rows of the K_max=500 shards the loader reads")
    ap.add_argument("--batch", type=int, default=2000)
    ap.add_argument("--row-group-rows", type=int, default=2048)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 4])
    ap.add_argument("--writer-threads", type=int, default=4, help="files written in parallel (one thread each)")
    ap.add_argument("--repeat", type=int, default=3, help="Parquet writes per K (the best is reported)")
    ap.add_argument("--compression", default=shards.DEFAULT_COMPRESSION, help="none | lz4 | zstd | snappy")
    ap.add_argument("--load-batches", type=int, default=40, help="batches timed per loader row (after the first)")
    ap.add_argument("--train-steps", type=int, default=20, help="steps timed for the training rates (0: skip)")
    ap.add_argument("--amp", action="store_true", help="bfloat16 autocast in the training rates (CUDA)")
    ap.add_argument("--cuda-graphs", action="store_true", help="the training rates with the step as a CUDA graph "
                    "(train.cuda_graphs, the default on CUDA)")
    ap.add_argument("--dir", default=None, help="where the shards are written (default: the temp directory; "
                    "/dev/shm separates the storage's rate from the writer's)")
    ap.add_argument("--no-write", action="store_true", help="skip the writing rows (loader and training only)")
    ap.add_argument("--profile", action="store_true", help="also: ms per batch of read / pack / to(device), "
                    "in one process")
    ap.add_argument("--resident", action="store_true", help="also: the loader and training rows with the rows "
                    "held on the device (ShardLoader(resident=device); 'first batch s' includes reading them all)")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    photons = floor_photons(args.photons, rng)
    tmp = Path(tempfile.mkdtemp(prefix="bench_shard_", dir=args.dir))
    print(f"shards written under {tmp} ({_filesystem(tmp)})")
    try:
        run(args, photons, tmp, rng)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)   # GBs of shards at GPU sizes


def run(args, photons, tmp: Path, rng) -> None:
    print(f"device {args.device}, {args.photons} photons, {args.queries} queries, torch threads {torch.get_num_threads()}")
    print(f"Parquet: schema v{shards.SCHEMA_VERSION}, compression {args.compression}, no dictionaries/statistics on "
          f"neighbour blocks, {shards.DATA_PAGE_BYTES >> 20} MiB pages with CRC32, row groups {args.row_group_rows}, "
          f"{args.writer_threads} writer thread(s), best of {args.repeat}")
    print("end to end = neighbourhood_chunks (kNN + features + pinned copy per chunk) streamed into "
          "ParallelShardWriter; the other columns are each part alone")
    print(f"{'K':>5} {'points/s written':>17} {'kNN+feat+copy s':>16} {'D2H alone s':>12} {'Parquet s':>10} "
          f"{'Parquet MB/s':>13} {'plain write MB/s':>17} {'bytes/row':>10} {'fp16 |p|r/d-1 p99':>18}")
    for k in (() if args.no_write else (50, 500)):
        rate, tc, td, tw, size, rows, tp = bench_write(photons, args.queries, k, args.device, tmp, rng,
                                                   args.row_group_rows, args.writer_threads, args.compression,
                                                   args.repeat)
        err = fp16_distance_error(rows, k)
        print(f"{k:>5} {rate:>17.4g} {tc:>16.3f} {td:>12.3f} {tw:>10.3f} {size / tw / 1e6:>13.0f} {size / tp / 1e6:>17.0f} "
              f"{size / args.queries:>10.0f} {err:>18.2e}")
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
    print(f"loader points/s, steady state after the first batch; 'packed' = PackedBatch out of ShardLoader, "
          f"'+ to({args.device})' = with the copy and the K retake on the device (what a step gets)")
    print(f"{'K':>5} {'workers':>8} {'packed':>10} {'+ to(dev)':>10} {'batches/s':>10} {'first batch s':>14} "
          f"{'main ms/batch':>14}")
    for k in (50, 500):
        for wk in args.workers + (["resident"] if args.resident else []):
            raw, _, _ = bench_load(load_dir, k, wk, args.batch, args.device, args.load_batches, unpack=False)
            rate, first, main_ms = bench_load(load_dir, k, wk, args.batch, args.device, args.load_batches)
            print(f"{k:>5} {wk:>8} {raw:>10.4g} {rate:>10.4g} {rate / args.batch:>10.3g} {first:>14.2f} "
                  f"{main_ms:>14.2f}")
    if args.profile:
        print(f"\nper batch in one process (no workers, 1 torch thread), ms: read = row groups with page CRCs, "
              f"pack = shuffle gather into the buffer, other = windows/K/Python, to = to({args.device}) synchronised")
        print(f"{'K':>5} {'read':>7} {'pack':>7} {'other':>7} {'to':>7}")
        for k in (50, 500):
            pr = profile_load(load_dir, k, args.batch, args.device, args.load_batches)
            print(f"{k:>5} {pr['read']:>7.2f} {pr['pack']:>7.2f} {pr['other']:>7.2f} {pr['to']:>7.2f}")
    if args.train_steps:
        print(f"\ntraining consumption (DPM, batch {args.batch}, {'bf16' if args.amp else 'fp32'}"
              f"{', CUDA graph' if args.cuda_graphs else ''}, {args.device}), "
              f"points/s: synthetic batch on the device / fed by ShardLoader with {max(args.workers)} workers"
              + (" / fed by resident shards" if args.resident else ""))
        for k in (50, 500):
            syn = bench_train_rate(args.device, k, args.batch, args.train_steps, args.amp, args.cuda_graphs)
            fed = [bench_train_from_shards(load_dir, args.device, k, args.batch, wk, args.train_steps, args.amp,
                                           args.cuda_graphs)
                   for wk in [max(args.workers)] + (["resident"] if args.resident else [])]
            print(f"{k:>5} {syn:>12.4g} " + " ".join(f"{r:>12.4g}" for r in fed)
                  + f"   ({' / '.join(f'{r / args.batch:.3g}' for r in [syn, *fed])} steps/s)")


if __name__ == "__main__":
    main()
