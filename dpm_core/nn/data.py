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

What a step gets: the dataset yields :class:`PackedBatch` -- the batch's rows as they are stored
(the k nearest neighbour records, 28 bytes each, and the per-row columns) in ONE contiguous uint8
buffer. ``PackedBatch.to(device)`` copies that buffer (one host-to-device copy, asynchronous when
pinned) and unpacks it there into a :class:`ShardBatch`: float16 -> float32, r_k, rescaled
positions and the float32 flux channels (``dpm_core.nn.features.retake_k``, the one preprocessing
of shards, training and inference) run batched on the training device, not per worker on the host.
A worker's per-batch work is the shuffle gather of stored bytes into the buffer, nothing else.

:class:`ShardLoader` wraps a ``torch.utils.data.DataLoader`` and keeps the (epoch, position)
bookkeeping that :meth:`ShardDataset.state_dict` returns. One DataLoader iterator serves epoch
after epoch (its workers go on into the next epoch: no start-up, file opening and first reads per
epoch, and the next epoch's batches are prefetched during validation). With workers, each worker packs its
batches into a ring of shared-memory slots allocated once by the loader, and only a small slot
reference crosses the process boundary: moving a fresh multi-MB tensor through the DataLoader's
queue costs a new shared-memory segment, a copy and page faults per batch (12-20 ms for 3.6 MB on
the 2-core dev box, more than the whole batch's gather). The slot is copied out (into pinned
memory when ``pin_memory``) by the DataLoader's pin thread or by the loader, then handed back
to its worker through a shared counter.

``ShardLoader(dataset, resident=device)`` serves the same batches from rows held on the training
device (:mod:`dpm_core.nn.resident`): one read of every row group, then one gather per batch
there, for training steps faster than host workers can pack batches.
"""

from __future__ import annotations

import itertools
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from ..errors import ArtifactError
from ..io.shards import ShardInfo, block_columns, open_shard, read_row_group
from .batch import PackedBatch, packed_layout

# per-row columns a batch needs; the neighbourhoods come from the block columns up to the largest K
ROW_COLUMNS = ("valid", "radius", "n_emitted", "n_photons", "albedo", "gt", "weight")
class _SlotRef:
    """What a worker sends instead of a PackedBatch: where in the loader's shared ring the batch
    lies. Materialised in the main process (the DataLoader's pin thread calls ``pin_memory``)."""

    __slots__ = ("ring", "worker", "slot", "batch_size", "k", "k_max", "nbytes")

    def __init__(self, ring, worker, slot, batch_size, k, k_max, nbytes):
        self.ring, self.worker, self.slot = ring, worker, slot
        self.batch_size, self.k, self.k_max, self.nbytes = batch_size, k, k_max, nbytes

    def __reduce__(self):
        return (_SlotRef, (self.ring, self.worker, self.slot, self.batch_size, self.k, self.k_max, self.nbytes))

    def materialize(self, pin: bool = False) -> PackedBatch:
        """Copy the slot out into a fresh (pinned) buffer and hand the slot back to its worker."""
        buf, done = _RINGS[self.ring]
        data = torch.empty(self.nbytes, dtype=torch.uint8, pin_memory=pin)
        data.copy_(buf[self.worker, self.slot, :self.nbytes])
        done[self.worker] += 1                      # only after the copy: the worker may refill it
        return PackedBatch(data, self.batch_size, self.k, self.k_max)

    def pin_memory(self) -> PackedBatch:
        return self.materialize(pin=True)


_RINGS: dict[int, tuple] = {}   # ring id -> (slots uint8 [W,S,bytes] tensor, done int64 [W] numpy), main process
_RING_IDS = itertools.count()


def _shared_uint8(n: int) -> torch.Tensor:
    """A uint8 tensor of n bytes allocated in shared memory (no copy of a private buffer)."""
    try:
        return torch.empty(0, dtype=torch.uint8).set_(torch.UntypedStorage._new_shared(n))
    except (AttributeError, RuntimeError):
        return torch.empty(n, dtype=torch.uint8).share_memory_()


def _rng(*parts: int) -> np.random.Generator:
    return np.random.default_rng([int(p) & 0xFFFFFFFF for p in parts])


def _first_batch(position: int, stream_local: int, W: int) -> int:
    """The first batch i of local stream l whose rank-level step l + W i is >= ``position``."""
    return max(0, -(-(position - stream_local) // W))


def by_part(starts: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Window positions ``idx`` grouped by the part of the window they fall in (stable: the
    shuffled order kept within a part), and each one's part; ``starts`` are the parts' first
    positions. The row order of a batch, for the streaming gather and the resident one alike."""
    part = np.searchsorted(starts, idx, side="right") - 1
    order = np.argsort(part, kind="stable")
    return idx[order], part[order]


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

    def _read_piece(self, f, info: ShardInfo, g: int, use_threads: bool) -> dict:
        """Row group ``g``: the per-row columns and the block columns holding the nearest k_hi
        (largest K drawn) neighbours, as zero-copy views of Arrow's buffers (uint8 [n, 28 w]
        per block; never concatenated: a batch gathers from each block into its own section).
        At K = 50 of K_max = 500 only ``nbr_0_16 .. nbr_32_64`` (64 of 500 records) are read."""
        return read_row_group(f, info, g, ROW_COLUMNS + block_columns(info.k_max, self.k_range[1]),
                              use_threads=use_threads)

    def _plan(self, epoch: int, stream: int, first_batch: int, n_batches: int):
        """Yield (batch index, pieces) for this stream's batches from ``first_batch`` on, where a
        batch's rows are ``pieces``: a list of (window, window positions), usually one, two where
        the batch straddles a window boundary. A window is (its index, its parts, their starts):
        parts are (file, row group, lo, hi) slices of row groups, laid end to end. The order alone,
        no data: :meth:`_windows` reads the parts, a resident store (``dpm_core.nn.resident``)
        indexes its rows, so both serve the same batches."""
        B, M = self.batch_size, (self.shuffle_rows if self.shuffle else self.batch_size)
        R = n_batches * B
        segs = self._segments(epoch, stream, R)
        seg_start = np.concatenate([[0], np.cumsum([hi - lo for _, _, lo, hi in segs])])
        carry: list = []                                  # < B rows left over from the last window
        n_carry = 0
        first_row = first_batch * B
        b = first_batch
        for w in range(first_row // M, math.ceil(R / M)):
            w0, w1 = w * M, min((w + 1) * M, R)
            parts = []
            for si in np.nonzero((seg_start[1:] > w0) & (seg_start[:-1] < w1))[0]:
                fi, g, lo, hi = segs[si]
                parts.append((fi, g, lo + max(w0 - seg_start[si], 0), lo + min(w1, seg_start[si + 1]) - seg_start[si]))
            win = (w, parts, np.cumsum([0] + [e - a for _, _, a, e in parts]))
            order = (_rng(self.seed, epoch, stream, w, 0x57).permutation(w1 - w0) if self.shuffle
                     else np.arange(w1 - w0))
            if w == first_row // M:                         # resuming mid-window: drop rows already served
                order = order[first_row - w0:]
            p = 0
            if carry:
                need = B - n_carry
                carry.append((win, order[:need]))
                n_carry += min(need, len(order))
                p = min(need, len(order))
                if n_carry < B:
                    continue
                yield b, carry
                b += 1
                carry, n_carry = [], 0
            while p + B <= len(order):
                yield b, [(win, order[p:p + B])]
                b += 1
                p += B
            if p < len(order):
                carry, n_carry = [(win, order[p:])], len(order) - p

    def _windows(self, epoch: int, stream: int, first_batch: int, n_batches: int, use_threads: bool = True,
                 files: dict | None = None):
        """:meth:`_plan` with each window's parts read: (batch index, [((parts, starts), positions)])
        with parts as dicts of column views of the row groups read.

        A window is never concatenated: the shuffle permutes row indices and each batch is one
        gather of its rows from the window's parts (views of the row groups read): one copy per
        row served, straight into the batch buffer (:meth:`_pack`). ``files`` caches the opened
        shards {file index: open_shard(...)} (the caller's, to keep them across epochs)."""
        files = {} if files is None else files
        cached: tuple | None = None                       # last row group read (windows share it)
        read: dict[int, tuple] = {}                       # window index -> its parts read (live ones)
        for b, pieces in self._plan(epoch, stream, first_batch, n_batches):
            live = {win[0] for win, _ in pieces}
            read = {w: v for w, v in read.items() if w in live}
            for (w, parts, starts), _ in pieces:
                if w in read:
                    continue
                views = []
                for fi, g, a, e in parts:
                    if cached is None or cached[0] != (fi, g):
                        if fi not in files:
                            files[fi] = open_shard(self.files[fi])
                        cached = ((fi, g), self._read_piece(*files[fi], g, use_threads))
                    views.append({c: v[a:e] for c, v in cached[1].items()})
                read[w] = (views, starts)
            yield b, [(read[win[0]], idx) for win, idx in pieces]

    @staticmethod
    def _gather(win: tuple, idx: np.ndarray, out: dict[str, np.ndarray], row0: int) -> int:
        """Rows ``idx`` (window positions) of a window (parts, part starts) into rows row0.. of the
        ``out`` sections (block sections take the first ``out`` width bytes of each stored block);
        rows are grouped by part (stable), so each part is one np.take per section into a
        contiguous slice (mode 'wrap': 'raise' buffers the output, 2.7x slower). Returns the rows
        written."""
        parts, starts = win
        if len(parts) == 1:
            groups = [(parts[0], idx, 0, len(idx))]
        else:
            idx, part = by_part(starts, idx)
            bounds = np.searchsorted(part, np.arange(len(parts) + 1))
            groups = [(p, idx[bounds[j]:bounds[j + 1]] - starts[j], bounds[j], bounds[j + 1])
                      for j, p in enumerate(parts) if bounds[j + 1] > bounds[j]]
        for src, ix, a, e in groups:
            for c, dst in out.items():
                v = src[c]
                if v.ndim == 2 and v.shape[1] != dst.shape[1]:
                    v = v[:, :dst.shape[1]]             # a block cut at this batch's k
                np.take(v, ix, axis=0, out=dst[row0 + a:row0 + e], mode="wrap")
        return len(idx)

    def _pack(self, pieces: list, k: int, buf: np.ndarray) -> int:
        """Gather a batch's rows into ``buf`` (uint8, at least :func:`packed_layout` bytes) and
        return the bytes used."""
        layout, nbytes = packed_layout(self.batch_size, k, self.k_max)
        out = {name: buf[off:off + dt.itemsize * math.prod(shape)].view(dt).reshape(shape)
               for name, (off, dt, shape) in layout.items()}
        row = 0
        for win, idx in pieces:
            row += self._gather(win, idx, out, row)
        assert row == self.batch_size, (row, self.batch_size)
        return nbytes

    def __iter__(self):
        """One epoch (``self.epoch``) from step ``self.position`` on, for this rank and worker, as
        :class:`PackedBatch` items."""
        return self._stream(None, endless=False)

    def _stream(self, ring, endless: bool):
        """The batches of this rank and worker from (``self.epoch``, ``self.position``) on: one
        epoch, or with ``endless`` every later epoch after it (each from step 0, the worker keeping
        its stream: module doc, point 4, holds across the epoch boundary because each worker yields
        the same number of batches per epoch). With ``ring`` (a :class:`ShardLoader` worker), items
        are references to the slot of the loader's shared ring holding the batch."""
        info = get_worker_info()
        W, w = (1, 0) if info is None else (info.num_workers, info.id)
        if info is not None and info.num_workers != max(self.num_workers, 1):
            raise ValueError(f"ShardDataset: built for num_workers={self.num_workers}, run with {info.num_workers} "
                             f"(pass num_workers to the dataset, or use ShardLoader)")
        ring = ring if info is not None else None
        n_b = self.batches_per_worker()
        epoch, p = self.epoch, self.position
        stream_local = (w + p) % W                       # so the DataLoader's first batch is step p
        first = _first_batch(p, stream_local, W)
        stream = self.rank * W + stream_local
        if ring is not None:
            ring_id, slots, done, S = ring[0], ring[1].numpy(), ring[2].numpy(), ring[3]
        m = 0                                            # batches yielded (slot m % S)
        files: dict[int, tuple] = {}                     # opened once per worker, not per epoch
        while True:
            # a worker's row-group decode runs on its own core; threads help only the single process
            for i, pieces in self._windows(epoch, stream, first, n_b, info is None, files):
                k = self.k_of_step(epoch, stream_local + W * i)
                if ring is None:
                    buf = torch.empty(packed_layout(self.batch_size, k, self.k_max)[1], dtype=torch.uint8)
                    self._pack(pieces, k, buf.numpy())
                    yield PackedBatch(buf, self.batch_size, k, self.k_max)
                else:
                    while m - int(done[w]) >= S:      # slot m % S still unread by the main process
                        time.sleep(2e-4)
                    nbytes = self._pack(pieces, k, slots[w, m % S])
                    yield _SlotRef(ring_id, w, m % S, self.batch_size, k, self.k_max, nbytes)
                m += 1
            if not endless or n_b == 0:
                return
            epoch, first = epoch + 1, 0

    def resident_steps(self, store, endless: bool = False):
        """The rank's batches from (``self.epoch``, ``self.position``) on (one epoch, or every
        later one with ``endless``), gathered from a resident store
        (``dpm_core.nn.resident.ResidentShards``) in this process: step j is batch j // W of local
        stream j % W, as the DataLoader takes W = ``num_workers`` workers in turn (module doc,
        point 4), so the batches are those of streaming with W workers, and a checkpoint of either
        resumes in the other."""
        W, n_b = max(self.num_workers, 1), self.batches_per_worker()
        epoch, position = self.epoch, self.position
        while True:
            plans = [self._plan(epoch, self.rank * W + l, _first_batch(position, l, W), n_b) for l in range(W)]
            for step in range(position, W * n_b):
                i, pieces = next(plans[step % W])
                assert i == step // W, (i, step, W)
                yield store.batch(pieces, self.k_of_step(epoch, step))
            if not endless or n_b == 0:
                return
            epoch, position = epoch + 1, 0


class _Endless(IterableDataset):
    """What a :class:`ShardLoader`'s DataLoader iterates: the dataset's batches from its position
    on, epoch after epoch (``ShardDataset._stream(endless=True)``), so one DataLoader iterator and
    its workers serve every epoch; the loader cuts the stream into epochs."""

    def __init__(self, dataset: "ShardDataset", ring):
        super().__init__()
        self.dataset, self.ring = dataset, ring

    def __iter__(self):
        return self.dataset._stream(self.ring, endless=True)


class ShardLoader:
    """A DataLoader over a :class:`ShardDataset` that tracks (epoch, position) in the main
    process: iterating gives the rest of the current epoch, then moves to the next one;
    :meth:`state_dict` taken after n batches resumes at batch n + 1.

    Yields :class:`PackedBatch` (CPU, pinned when ``pin_memory``; default: when CUDA is
    available); ``batch.to(device)`` is the training-ready :class:`ShardBatch` there. With
    ``device`` set, yields that ShardBatch directly. Workers fill a shared ring of
    ``prefetch_factor + 2`` slots each (allocated on the first epoch, reused after). The workers
    live from the first iteration until :meth:`close`, a moved position or the loader's end,
    like ``persistent_workers``: a training and a validation loader hold theirs at once.

    ``resident=device``: hold every row on that device (:class:`dpm_core.nn.resident.ResidentShards`,
    read on the first iteration) and gather each batch there, in this process: the same batches
    as streaming with ``num_workers`` workers (no worker is started), each a :class:`PackedBatch`
    on the device."""

    def __init__(self, dataset: ShardDataset, num_workers: int | None = None, pin_memory: bool | None = None,
                 prefetch_factor: int | None = None, device: str | torch.device | None = None,
                 resident: str | torch.device | None = None):
        self.dataset = dataset
        self.num_workers = dataset.num_workers if num_workers is None else int(num_workers)
        self.resident, self._store = resident, None
        dataset.num_workers = self.num_workers
        self.pin_memory = torch.cuda.is_available() if pin_memory is None else bool(pin_memory)
        self.prefetch_factor = 2 if prefetch_factor is None else int(prefetch_factor)
        self.device = device
        self._ring = None
        self._live = None    # [DataLoader iterator, the (epoch, position) of its next batch]

    def __len__(self) -> int:
        return len(self.dataset)

    def state_dict(self) -> dict:
        return self.dataset.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.dataset.load_state_dict(state)

    def _ring_for(self, W: int):
        """(ring id, slots uint8 [W, S, bytes], done int64 [W], S): shared-memory tensors (so a
        spawned worker receives handles to them, not copies), big enough for the largest batch;
        kept across epochs."""
        ds = self.dataset
        S = self.prefetch_factor + 2
        nbytes = packed_layout(ds.batch_size, ds.k_range[1], ds.k_max)[1]
        if self._ring is None or self._ring[3] != (W, S, nbytes):
            if self._ring is not None:
                _RINGS.pop(self._ring[0], None)
            slots = _shared_uint8(W * S * nbytes).view(W, S, nbytes)
            done = _shared_uint8(8 * W).view(torch.int64)
            rid = next(_RING_IDS)
            _RINGS[rid] = (slots, done.numpy())
            self._ring = (rid, slots, done, (W, S, nbytes))
        rid, slots, done, (W, S, nbytes) = self._ring
        done.zero_()
        return rid, slots, done, S

    def _start(self):
        """A fresh DataLoader iterator over the batches from the dataset's (epoch, position) on
        (resident: the dataset's own stream over the device store)."""
        ds = self.dataset
        if self.resident is not None:
            if self._store is None:
                from .resident import ResidentShards
                self._store = ResidentShards(ds, self.resident)
            return ds.resident_steps(self._store, endless=True)
        kw, ring = {}, None
        if self.num_workers > 0:
            kw = {"prefetch_factor": self.prefetch_factor, "pin_memory": self.pin_memory}
            ring = self._ring_for(self.num_workers)
        return iter(DataLoader(_Endless(ds, ring), batch_size=None, num_workers=self.num_workers, **kw))

    def close(self) -> None:
        """Stop the workers of the running iterator (a later iteration starts new ones)."""
        live, self._live = self._live, None
        if live is not None and hasattr(live[0], "_shutdown_workers"):
            live[0]._shutdown_workers()

    def __iter__(self):
        """The rest of the current epoch. The DataLoader iterator (and its workers) outlives the
        epoch: the next epoch continues it without a restart (worker start-up, file opening and
        the first reads cost 0.2-0.3 s per epoch on the 2-core dev box, more than 30 batches), as
        long as nobody moved the position in between (``load_state_dict``, or setting
        ``dataset.epoch``/``position``); then a fresh one starts there."""
        ds = self.dataset
        n = len(ds)
        if self._live is None or self._live[1] != (ds.epoch, ds.position):
            self.close()
            self._live = [self._start(), (ds.epoch, ds.position)]
        live = self._live
        while ds.position < n:
            try:
                batch = next(live[0])
            except BaseException:
                self.close()                          # a worker's error: that iterator is done
                raise
            if isinstance(batch, _SlotRef):           # no pin thread (pin_memory off, or no CUDA)
                batch = batch.materialize(pin=False)
            elif self.num_workers == 0 and self.pin_memory and self.resident is None:
                batch = batch.pin_memory()
            ds.position += 1
            live[1] = (ds.epoch, ds.position)
            yield batch if self.device is None else batch.to(self.device)
        ds.epoch, ds.position = ds.epoch + 1, 0
        live[1] = (ds.epoch, ds.position)

    def __del__(self):
        if getattr(self, "_live", None) is not None:
            self.close()                              # its pin thread reads the ring: stop it first
        if getattr(self, "_ring", None) is not None:
            _RINGS.pop(self._ring[0], None)
