"""Streaming training batches from Parquet shards (:mod:`dpm_core.io.shards`) for DDP training.

Order of the data, epoch by epoch (everything is a function of ``seed``, the epoch, the rank and
the worker count, so a resumed run sees the same batches):

1. *Pieces* are the (file, row group) pairs of all shard files. Each epoch they are permuted
   (seeded by (seed, epoch)) and laid end to end into one virtual row sequence of T rows.
2. The sequence is cut into S = world_size x num_workers equal *streams* of R = n_b x B rows
   (n_b = floor(T / (S B)), B = batch size); the last T - S R rows are left out this epoch (a
   different tail each epoch, since the piece order changes). Stream s = rank x W + l is read by
   worker l of rank ``rank``. Every rank thus yields exactly W n_b batches: equal counts, so DDP
   cannot hang on a rank with one batch more.
3. A stream is shuffled in *windows* of ``shuffle_rows`` consecutive rows (each window permuted
   with a seed of (seed, epoch, stream, window)) and cut into batches of B rows. This is a
   shuffle buffer whose state at any batch is known without replaying the ones before, so
   resuming at batch i reads only the windows from i on; memory is about two windows of rows.
4. Rank-level step j is batch j // W of the worker j % W (the DataLoader takes workers in
   turn); K of step j is drawn from ``k`` (an int, or an inclusive (lo, hi) range) with a seed
   of (seed, epoch, j): the same on every rank. After a resume at step p, DataLoader worker w
   plays stream (w + p) % W, so the first batch out is step p again.

:class:`ShardLoader` wraps a ``torch.utils.data.DataLoader`` and keeps the (epoch, position)
bookkeeping that :meth:`ShardDataset.state_dict` returns.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from ..errors import ArtifactError
from ..io.shards import NEIGHBOUR_RECORD, ShardInfo, block_columns, neighbour_records, open_shard, read_row_group
from .features import retake_k

# per-row columns a batch needs; the neighbourhoods come from the block columns up to the largest K
ROW_COLUMNS = ("valid", "radius", "n_emitted", "n_photons", "albedo", "gt", "weight")
READ_COLUMNS = ROW_COLUMNS + ("neighbours",)   # keys of the row dicts below ("neighbours": uint8 [n, 28 k_hi])


@dataclass
class ShardBatch:
    """One training step's rows (CONTRACT.md): ``features`` [B,K,9] float32, ``flux`` [B,K,3]
    float32 (W per emitted path), ``mask`` [B,K] bool, ``radius`` [B] float32 (m), ``n_emitted``
    and ``n_photons`` [B] float64, ``albedo`` and ``gt`` [B,3] float32 (gt in W m^-2 sr^-1),
    ``weight`` [B] float32 (mean 1 per scene), ``k`` the K of every row."""

    features: torch.Tensor
    flux: torch.Tensor
    mask: torch.Tensor
    radius: torch.Tensor
    n_emitted: torch.Tensor
    n_photons: torch.Tensor
    albedo: torch.Tensor
    gt: torch.Tensor
    weight: torch.Tensor
    k: int

    def _map(self, fn) -> "ShardBatch":
        return ShardBatch(**{f.name: (fn(getattr(self, f.name)) if f.name != "k" else self.k) for f in fields(self)})

    def to(self, device, non_blocking: bool = False) -> "ShardBatch":
        return self._map(lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> "ShardBatch":   # called by DataLoader(pin_memory=True)
        return self._map(lambda t: t.pin_memory())

    def __len__(self) -> int:
        return int(self.radius.shape[0])


def _rng(*parts: int) -> np.random.Generator:
    return np.random.default_rng([int(p) & 0xFFFFFFFF for p in parts])


def shard_files(paths) -> list[Path]:
    """Shard files from files and/or directories (their ``*.parquet``, sorted; hidden temporaries
    of a running writer are skipped)."""
    out: list[Path] = []
    for p in ([paths] if isinstance(paths, (str, os.PathLike)) else paths):
        p = Path(p)
        out += sorted(q for q in p.glob("*.parquet") if not q.name.startswith(".")) if p.is_dir() else [p]
    return out


class ShardDataset(IterableDataset):
    """Batches of :class:`ShardBatch` from shard files (module doc for the order).

    Args: ``paths`` shard files or directories; ``batch_size`` rows per batch; ``k`` int or
    (lo, hi) inclusive, <= K_max; ``seed``; ``shuffle`` (False: pieces in file order, no window
    shuffle, for evaluation); ``shuffle_rows`` window size; ``rank``/``world_size`` default to
    torch.distributed's when initialised, else 0/1. Use with ``DataLoader(batch_size=None)``,
    best through :class:`ShardLoader`, which tracks the position for :meth:`state_dict`.
    """

    def __init__(self, paths, batch_size: int, k: int | tuple[int, int] = 50, *, seed: int = 0,
                 shuffle: bool = True, shuffle_rows: int = 8192, rank: int | None = None,
                 world_size: int | None = None, num_workers: int = 0):
        super().__init__()
        self.files = shard_files(paths)
        if not self.files:
            raise ArtifactError(f"{paths}: no shard files (*.parquet)")
        infos = [open_shard(f)[1] for f in self.files]   # validates every file up front
        self.k_max = infos[0].k_max
        for info in infos:
            if info.k_max != self.k_max:
                raise ArtifactError(f"{info.path}: metadata.k_max: {info.k_max} differs from {self.k_max} of "
                                    f"{infos[0].path} (one dataset, one K_max)")
        self.infos: list[ShardInfo] = infos
        self.pieces = np.array([(fi, g, n) for fi, info in enumerate(infos) for g, n in enumerate(info.row_groups)
                                if n > 0], np.int64).reshape(-1, 3)
        self.k_range = (int(k), int(k)) if np.ndim(k) == 0 else (int(k[0]), int(k[1]))
        if not 1 <= self.k_range[0] <= self.k_range[1] <= self.k_max:
            raise ValueError(f"k: must be an int or (lo, hi) with 1 <= lo <= hi <= K_max={self.k_max}, got {k}")
        if batch_size < 1 or shuffle_rows < 1:
            raise ValueError(f"batch_size, shuffle_rows: must be >= 1, got {batch_size}, {shuffle_rows}")
        if rank is None or world_size is None:
            dist = torch.distributed.is_available() and torch.distributed.is_initialized()
            rank = torch.distributed.get_rank() if dist else 0
            world_size = torch.distributed.get_world_size() if dist else 1
        if not 0 <= rank < world_size:
            raise ValueError(f"rank: must be in [0, world_size={world_size}), got {rank}")
        self.batch_size, self.seed, self.shuffle, self.shuffle_rows = int(batch_size), int(seed), shuffle, int(shuffle_rows)
        self.rank, self.world_size, self.num_workers = int(rank), int(world_size), int(num_workers)
        self.epoch, self.position = 0, 0

    # ------------------------------------------------------------------ state
    @property
    def rows(self) -> int:
        return int(self.pieces[:, 2].sum())

    def batches_per_worker(self) -> int:
        streams = self.world_size * max(self.num_workers, 1)
        return self.rows // (streams * self.batch_size)

    def __len__(self) -> int:
        """Batches per epoch on each rank."""
        return self.batches_per_worker() * max(self.num_workers, 1)

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "position": self.position, "seed": self.seed,
                "num_workers": self.num_workers, "world_size": self.world_size}

    def load_state_dict(self, state: dict) -> None:
        for key in ("seed", "num_workers", "world_size"):
            if key in state and int(state[key]) != getattr(self, key):
                raise ValueError(f"load_state_dict: {key} was {state[key]}, this dataset has {getattr(self, key)} "
                                 f"(the batch sequence depends on it)")
        self.epoch, self.position = int(state["epoch"]), int(state["position"])

    def k_of_step(self, epoch: int, step: int) -> int:
        lo, hi = self.k_range
        return lo if lo == hi else int(_rng(self.seed, epoch, step, 0x4B).integers(lo, hi + 1))

    # --------------------------------------------------------------- reading
    def _segments(self, epoch: int, stream: int, rows: int) -> list[tuple[int, int, int, int]]:
        """(file, row group, lo, hi) slices making up rows [stream R, (stream + 1) R) of the epoch's
        virtual sequence."""
        order = _rng(self.seed, epoch, 0x50).permutation(len(self.pieces)) if self.shuffle else np.arange(len(self.pieces))
        p = self.pieces[order]
        start = np.concatenate([[0], np.cumsum(p[:, 2])])
        lo, hi = stream * rows, (stream + 1) * rows
        out = []
        for i in np.nonzero((start[1:] > lo) & (start[:-1] < hi))[0]:
            out.append((int(p[i, 0]), int(p[i, 1]), int(max(lo, start[i]) - start[i]), int(min(hi, start[i + 1]) - start[i])))
        return out

    def _read_piece(self, f, info: ShardInfo, g: int) -> dict:
        """Row group ``g``: the per-row columns and the nearest k_hi (largest K drawn) neighbour
        records as uint8 [n, 28 k_hi]. Only the block columns holding them are read: at K = 50
        of K_max = 500, 64 of the 500 records per row."""
        k = self.k_range[1]
        cols = read_row_group(f, info, g, ROW_COLUMNS + block_columns(info.k_max, k))
        rec = neighbour_records(cols, info.k_max, k)
        return {**{c: cols[c] for c in ROW_COLUMNS}, "neighbours": rec.view(np.uint8).reshape(len(rec), -1)}

    def _windows(self, epoch: int, stream: int, first_batch: int, n_batches: int):
        """Yield (batch index, rows dict) for this stream's batches from ``first_batch`` on.

        A window is never concatenated: the shuffle permutes row indices and each batch is one
        gather of its rows from the window's parts (views of the row groups read): one copy per
        row served."""
        B, M = self.batch_size, (self.shuffle_rows if self.shuffle else self.batch_size)
        R = n_batches * B
        segs = self._segments(epoch, stream, R)
        seg_start = np.concatenate([[0], np.cumsum([hi - lo for _, _, lo, hi in segs])])
        files: dict[int, tuple] = {}
        cached: tuple | None = None                       # last row group read (windows share it)
        carry: dict | None = None                         # < B rows left over from the last window
        first_row = first_batch * B
        b = first_batch
        for w in range(first_row // M, math.ceil(R / M)):
            w0, w1 = w * M, min((w + 1) * M, R)
            parts = []
            for si in np.nonzero((seg_start[1:] > w0) & (seg_start[:-1] < w1))[0]:
                fi, g, lo, hi = segs[si]
                if cached is None or cached[0] != (fi, g):
                    if fi not in files:
                        files[fi] = open_shard(self.files[fi])
                    cached = ((fi, g), self._read_piece(*files[fi], g))
                a = lo + max(w0 - seg_start[si], 0)
                e = lo + min(w1, seg_start[si + 1]) - seg_start[si]
                parts.append({c: v[a:e] for c, v in cached[1].items()})
            win = (parts, np.cumsum([0] + [len(p["radius"]) for p in parts]))
            order = (_rng(self.seed, epoch, stream, w, 0x57).permutation(w1 - w0) if self.shuffle
                     else np.arange(w1 - w0))
            if w == first_row // M:                         # resuming mid-window: drop rows already served
                order = order[first_row - w0:]
            p = 0
            if carry is not None:
                need = B - len(carry["radius"])
                head = self._take(win, order[:need])
                carry = {c: np.concatenate([carry[c], head[c]]) for c in READ_COLUMNS}
                p = min(need, len(order))
                if len(carry["radius"]) < B:
                    continue
                yield b, carry
                b += 1
                carry = None
            while p + B <= len(order):
                yield b, self._take(win, order[p:p + B])
                b += 1
                p += B
            if p < len(order):
                carry = self._take(win, order[p:])

    @staticmethod
    def _take(win: tuple, idx: np.ndarray) -> dict:
        """Rows ``idx`` (window positions) of a window (parts, part starts), gathered straight into
        new arrays; rows are grouped by part (stable), so each part is one np.take into a slice."""
        parts, starts = win
        if len(parts) == 1:
            return {c: np.take(v, idx, axis=0) for c, v in parts[0].items()}
        part = np.searchsorted(starts, idx, side="right") - 1
        order = np.argsort(part, kind="stable")
        idx, part = idx[order], part[order]
        bounds = np.searchsorted(part, np.arange(len(parts) + 1))
        out = {c: np.empty((len(idx),) + v.shape[1:], v.dtype) for c, v in parts[0].items()}
        for j, p in enumerate(parts):
            a, e = bounds[j], bounds[j + 1]
            if e > a:
                for c, v in p.items():
                    np.take(v, idx[a:e] - starts[j], axis=0, out=out[c][a:e])
        return out

    def _batch(self, rows: dict, k: int) -> ShardBatch:
        rec = rows["neighbours"].view(NEIGHBOUR_RECORD)               # [B, k_hi] records
        t = {c: torch.from_numpy(np.ascontiguousarray(rows[c])) for c in ROW_COLUMNS}
        n_emitted = t["n_emitted"].double()
        # strided field views (28-byte records) straight into torch: retake_k reads only [:, :k]
        feats, flux, mask, radius = retake_k(torch.from_numpy(rec["features"]), torch.from_numpy(rec["flux"]),
                                             torch.from_numpy(rec["distance"]), t["valid"], t["radius"],
                                             n_emitted, k)
        return ShardBatch(features=feats, flux=flux, mask=mask, radius=radius, n_emitted=n_emitted,
                          n_photons=t["n_photons"].double(), albedo=t["albedo"].float(), gt=t["gt"].float(),
                          weight=t["weight"].float(), k=k)

    def __iter__(self):
        """One epoch (``self.epoch``) from step ``self.position`` on, for this rank and worker."""
        info = get_worker_info()
        W, w = (1, 0) if info is None else (info.num_workers, info.id)
        if info is not None and info.num_workers != max(self.num_workers, 1):
            raise ValueError(f"ShardDataset: built for num_workers={self.num_workers}, run with {info.num_workers} "
                             f"(pass num_workers to the dataset, or use ShardLoader)")
        n_b = self.batches_per_worker()
        p = self.position
        stream_local = (w + p) % W                       # so the DataLoader's first batch is step p
        first = max(0, -(-(p - stream_local) // W))      # first batch i with step l + W i >= p
        stream = self.rank * W + stream_local
        for i, rows in self._windows(self.epoch, stream, first, n_b):
            yield self._batch(rows, self.k_of_step(self.epoch, stream_local + W * i))


class ShardLoader:
    """A DataLoader over a :class:`ShardDataset` that tracks (epoch, position) in the main
    process: iterating gives the rest of the current epoch, then moves to the next one;
    :meth:`state_dict` taken after n batches resumes at batch n + 1."""

    def __init__(self, dataset: ShardDataset, num_workers: int | None = None, pin_memory: bool = False,
                 prefetch_factor: int | None = None):
        self.dataset = dataset
        self.num_workers = dataset.num_workers if num_workers is None else int(num_workers)
        dataset.num_workers = self.num_workers
        self.kw = {"pin_memory": pin_memory}
        if self.num_workers > 0 and prefetch_factor is not None:
            self.kw["prefetch_factor"] = prefetch_factor

    def __len__(self) -> int:
        return len(self.dataset)

    def state_dict(self) -> dict:
        return self.dataset.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.dataset.load_state_dict(state)

    def __iter__(self):
        ds = self.dataset
        dl = DataLoader(ds, batch_size=None, num_workers=self.num_workers, **self.kw)
        for batch in dl:
            ds.position += 1
            yield batch
        ds.epoch, ds.position = ds.epoch + 1, 0
