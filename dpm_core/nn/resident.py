"""A shard dataset held on the training device: every row read once, each batch one gather there.

The streaming loader (:mod:`dpm_core.nn.data`) reads, shuffles and packs every batch on host cores
and copies it to the device: ~180 batches/s per core at K = 50 (docs/benchmarks.md), while a
CUDA-graphed DPM step takes ~0.9 ms on an H100 (1,101 steps/s at batch 2000, K = 50). When the
rows fit in device memory (K = 50: ~1.5 KB a row, 16M rows in 24 GB), :class:`ResidentShards`
reads every row group once into device tensors (the per-row columns and the neighbour blocks up to
the largest K drawn) and serves each batch as ``index_select`` gathers into one
:class:`PackedBatch` buffer on the device: no workers, no host copy per batch. The batches are the
streaming loader's with the dataset's ``num_workers``, byte for byte and in the same order (the
same :meth:`ShardDataset._plan`, the W worker streams taken in turn), so checkpoints, resumption
and DDP's equal batch counts carry over; every rank holds all rows (each epoch permutes which ones
a rank reads). Use it through ``ShardLoader(dataset, resident=device)``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..io.shards import open_shard
from .batch import _TORCH_DTYPE, PackedBatch, packed_layout
from .data import by_part


class ResidentShards:
    """The rows of a :class:`ShardDataset` (all its pieces, neighbours up to its largest K) on
    ``device``; :meth:`batch` gathers one planned batch. ``nbytes(dataset)`` says what it will take
    before anything is read."""

    def __init__(self, dataset, device):
        self.dataset, self.device = dataset, torch.device(device)
        ds = dataset
        layout, _ = packed_layout(1, ds.k_range[1], ds.k_max)     # the sections of one row, at the largest K
        self.store = {name: torch.empty((ds.rows, *shape[1:]), dtype=_TORCH_DTYPE[dt], device=self.device)
                      for name, (_, dt, shape) in layout.items()}
        self.start: dict[tuple[int, int], int] = {}     # (file, row group) -> its first row in the store
        row = 0
        for fi in range(len(ds.files)):
            pieces = [(int(g), int(n)) for f, g, n in ds.pieces if f == fi]
            if not pieces:
                continue
            f, info = open_shard(ds.files[fi])
            for g, n in pieces:
                cols = ds._read_piece(f, info, g, True)
                for name, t in self.store.items():
                    v = cols[name]
                    if v.ndim == 2 and v.shape[1] != t.shape[1]:
                        v = v[:, :t.shape[1]]            # the last block cut at the largest K
                    t[row:row + n].copy_(torch.from_numpy(np.array(v, order="C")))  # a copy: Arrow's are read-only
                self.start[(fi, g)] = row
                row += n

    @staticmethod
    def nbytes(dataset) -> int:
        """Device bytes the rows of ``dataset`` take resident (neighbours up to its largest K)."""
        layout, _ = packed_layout(1, dataset.k_range[1], dataset.k_max)
        per_row = sum(dt.itemsize * math.prod(shape[1:]) for _, dt, shape in layout.values())
        return dataset.rows * per_row

    def rows_of(self, pieces: list) -> np.ndarray:
        """Store rows of a planned batch (``ShardDataset._plan``'s [(window, positions)]), in the
        streaming loader's order: within a window, grouped by part (``ShardDataset._gather``)."""
        out = []
        for (_, parts, starts), idx in pieces:
            idx, part = by_part(starts, idx)
            base = np.array([self.start[(fi, g)] + a for fi, g, a, _ in parts], np.int64)
            out.append(base[part] + (idx - starts[part]))
        return np.concatenate(out) if len(out) > 1 else out[0]

    def batch(self, pieces: list, k: int) -> PackedBatch:
        """The :class:`PackedBatch` of a planned batch at K = k, on the device."""
        ds = self.dataset
        layout, nbytes = packed_layout(ds.batch_size, k, ds.k_max)
        idx = torch.from_numpy(self.rows_of(pieces)).to(self.device, non_blocking=True)
        data = torch.empty(nbytes, dtype=torch.uint8, device=self.device)
        for name, (off, dt, shape) in layout.items():
            src = self.store[name]
            if src.ndim == 2 and src.shape[1] != shape[1]:
                src = src[:, :shape[1]]                  # a block cut at this batch's k
            n = dt.itemsize * math.prod(shape)
            torch.index_select(src, 0, idx, out=data[off:off + n].view(_TORCH_DTYPE[dt]).view(shape))
        return PackedBatch(data, ds.batch_size, k, ds.k_max)


__all__ = ["ResidentShards"]
