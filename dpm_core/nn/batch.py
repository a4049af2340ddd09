"""The batch types of training: :class:`PackedBatch` (a step's rows as stored, in one uint8
buffer: what the loader's workers fill and hand over) and :class:`ShardBatch` (the
training-ready tensors ``PackedBatch.to(device)`` unpacks on the training device), and the
buffer's layout (:func:`packed_layout`). The streaming that fills them: ``dpm_core.nn.data``."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields

import numpy as np
import torch

from ..io.shards import RECORD_BYTES, block_name, neighbour_blocks
from .features import record_fields, retake_k

# their layout in a PackedBatch (8-byte types first): (name, dtype, values per row)
PACKED_ROWS = (("n_emitted", np.int64, 1), ("n_photons", np.int64, 1), ("valid", np.int32, 1),
               ("radius", np.float32, 1), ("weight", np.float32, 1), ("albedo", np.float32, 3),
               ("gt", np.float32, 3))
_ALIGN = 64
_TORCH_DTYPE = {np.dtype(np.int64): torch.int64, np.dtype(np.int32): torch.int32, np.dtype(np.float32): torch.float32,
                np.dtype(np.uint8): torch.uint8}


@functools.lru_cache(maxsize=4096)
def packed_layout(batch_size: int, k: int, k_max: int) -> tuple[dict[str, tuple[int, np.dtype, tuple]], int]:
    """Sections of a :class:`PackedBatch` buffer: {name: (byte offset, dtype, shape)} and the
    total bytes. The per-row columns of :data:`PACKED_ROWS`, then the neighbour records 0..k-1 as
    one uint8 [B, 28 w] section per stored block (``nbr_<lo>_<hi>`` cut at k, w records each), so
    each is filled by plain row gathers and the device concatenates them. Offsets are 64-byte
    aligned (every dtype view of a section is aligned)."""
    B, off, out = int(batch_size), 0, {}
    sections = [(n, np.dtype(dt), (B,) if w == 1 else (B, w)) for n, dt, w in PACKED_ROWS]
    sections += [(block_name(lo, hi), np.dtype(np.uint8), (B, (min(hi, k) - lo) * RECORD_BYTES))
                 for lo, hi in neighbour_blocks(k_max) if lo < k]
    for name, dt, shape in sections:
        out[name] = (off, dt, shape)
        off += -(-(dt.itemsize * math.prod(shape)) // _ALIGN) * _ALIGN
    return out, off


@functools.lru_cache(maxsize=4096)
def _sections(batch_size: int, k: int, k_max: int) -> dict[str, tuple[int, int, torch.dtype, tuple]]:
    """:func:`packed_layout` as {name: (byte offset, bytes, torch dtype, view shape)}, neighbour
    blocks shaped [B, w, 28]: what ``unpack`` slices, one slice and two views per section."""
    out = {}
    for name, (off, dt, shape) in packed_layout(batch_size, k, k_max)[0].items():
        n = dt.itemsize * math.prod(shape)
        out[name] = (off, n, _TORCH_DTYPE[dt], (shape[0], -1, RECORD_BYTES) if name.startswith("nbr_") else shape)
    return out


@functools.lru_cache(maxsize=4096)
def _block_sections(k: int, k_max: int) -> tuple[str, ...]:
    return tuple(block_name(lo, hi) for lo, hi in neighbour_blocks(k_max) if lo < k)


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


@dataclass
class PackedBatch:
    """One step's rows as stored, in one contiguous uint8 buffer ``data`` (layout:
    :func:`packed_layout` of (``batch_size``, ``k``, ``k_max``)). ``to(device)`` / ``unpack``
    give the training-ready :class:`ShardBatch` on ``device``; ``pin_memory`` (the DataLoader's pin
    thread) pins the buffer so that the copy is asynchronous."""

    data: torch.Tensor
    batch_size: int
    k: int
    k_max: int

    def section(self, name: str) -> torch.Tensor:
        """One section of the buffer as a typed tensor view (on the buffer's device; neighbour blocks
        as records [B, w, 28])."""
        off, n, dt, shape = _sections(self.batch_size, self.k, self.k_max)[name]
        return self.data[off:off + n].view(dt).view(shape)

    @property
    def radius(self) -> torch.Tensor:   # r at K_max, as stored (the loop counts points with it)
        return self.section("radius")

    def __len__(self) -> int:
        return self.batch_size

    def pin_memory(self) -> "PackedBatch":
        return PackedBatch(self.data.pin_memory(), self.batch_size, self.k, self.k_max)

    def unpack(self, device: str | torch.device | None = None, non_blocking: bool | None = None) -> ShardBatch:
        """The :class:`ShardBatch` of these rows, computed on ``device`` (default: where the buffer
        is): one copy of the buffer, then typed views of it and :func:`retake_k`. The copy is
        asynchronous when the buffer is pinned (``non_blocking`` default); the caching allocators
        keep the pinned source alive until it is done."""
        data = self.data
        if device is not None and torch.device(device) != data.device:
            nb = data.is_pinned() if non_blocking is None else non_blocking
            data = data.to(device, non_blocking=nb)
        B, k = self.batch_size, self.k
        v = {name: data[off:off + n].view(dt).view(shape)
             for name, (off, n, dt, shape) in _sections(B, k, self.k_max).items()}
        blocks = [v[name] for name in _block_sections(k, self.k_max)]          # [B, w, 28] uint8 each
        rec = blocks[0] if len(blocks) == 1 else torch.cat(blocks, 1)         # [B, k, 28] uint8
        dist, flux, feats = record_fields(rec)
        n_emitted = v["n_emitted"].double()
        features, flux, mask, radius = retake_k(feats, flux, dist, v["valid"], v["radius"], n_emitted, k)
        return ShardBatch(features=features, flux=flux, mask=mask, radius=radius, n_emitted=n_emitted,
                          n_photons=v["n_photons"].double(), albedo=v["albedo"], gt=v["gt"], weight=v["weight"], k=k)

    def to(self, device, non_blocking: bool | None = None) -> ShardBatch:
        """:meth:`unpack` on ``device`` (what ``dpm_core.nn.train`` calls on every batch)."""
        return self.unpack(device, non_blocking)


__all__ = ["PACKED_ROWS", "PackedBatch", "ShardBatch", "packed_layout"]
