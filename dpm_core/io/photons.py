"""Photon sets as Parquet: one row per stored photon, streamed in chunks.

Columns (fixed-size lists of 3 float32): ``position``, ``wi``, ``flux``,
``normal`` (see :mod:`dpm_core.photons` for frames and units). File metadata:
``n_emitted`` (emitted light paths: the estimator's N), ``seed``,
``scene_hash``, ``format``.
"""

from __future__ import annotations

import os
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..photons import PhotonSet
from .atomic import atomic_path
from ..errors import ArtifactError

FORMAT = "dpm-photons/1"
COLUMNS = ("position", "wi", "flux", "normal")
_VEC3 = pa.list_(pa.float32(), 3)


def _schema(meta: dict[str, str]) -> pa.Schema:
    return pa.schema([(c, _VEC3) for c in COLUMNS], metadata={k: str(v) for k, v in meta.items()})


class PhotonWriter:
    """Stream photon chunks into one Parquet file, renamed into place on close.

    Encoding and disk writes run on one background thread behind a queue of
    two chunks, so the tracer producing the next chunk does not wait for the
    disk (pyarrow releases the GIL while it compresses and writes).

    >>> with PhotonWriter(path, n_emitted=N, seed=s, scene_hash=h) as w:
    ...     for chunk in chunks: w.write(chunk)
    """

    def __init__(self, path: str | os.PathLike, n_emitted: int, seed: int, scene_hash: str,
                 row_group_size: int = 1 << 20):
        self.path = Path(path)
        self.meta = {"n_emitted": int(n_emitted), "seed": int(seed), "scene_hash": scene_hash, "format": FORMAT}
        self.row_group_size = row_group_size
        self.rows = 0

    def __enter__(self) -> "PhotonWriter":
        self._ctx = atomic_path(self.path)
        tmp = self._ctx.__enter__()
        self._writer = pq.ParquetWriter(tmp, _schema(self.meta), compression="zstd")
        self._pool = ThreadPoolExecutor(max_workers=1)
        self._pending: deque[Future] = deque()
        return self

    def _write_now(self, photons: PhotonSet) -> None:
        cols = []
        for c in COLUMNS:
            a = np.ascontiguousarray(getattr(photons, c), np.float32).reshape(-1)
            cols.append(pa.FixedSizeListArray.from_arrays(pa.array(a), 3))
        self._writer.write_table(pa.Table.from_arrays(cols, schema=_schema(self.meta)),
                                 row_group_size=self.row_group_size)

    def write(self, photons: PhotonSet) -> None:
        for c in COLUMNS:
            if not np.isfinite(getattr(photons, c)).all():
                raise ArtifactError(f"{self.path}: column {c}: non-finite values; the photon set is not written")
        while len(self._pending) >= 2:
            self._pending.popleft().result()   # re-raises a failed write here
        self._pending.append(self._pool.submit(self._write_now, photons))
        self.rows += len(photons)

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            while self._pending:
                self._pending.popleft().result()
        finally:
            self._pool.shutdown()
            self._writer.close()
        self._ctx.__exit__(exc_type, exc, tb)


def write_photons(path: str | os.PathLike, photons: PhotonSet) -> None:
    with PhotonWriter(path, photons.n_emitted, photons.seed, photons.scene_hash) as w:
        w.write(photons)


def _open(path: Path) -> tuple[pq.ParquetFile, dict]:
    try:
        f = pq.ParquetFile(path)
    except (OSError, pa.ArrowException) as e:
        raise ArtifactError(f"{path}: not a readable Parquet photon file ({e})") from None
    meta = {k.decode(): v.decode() for k, v in (f.schema_arrow.metadata or {}).items()}
    if meta.get("format") != FORMAT:
        raise ArtifactError(f"{path}: metadata.format: expected {FORMAT!r}, got {meta.get('format')!r}")
    for c in COLUMNS:
        if f.schema_arrow.get_field_index(c) < 0 or f.schema_arrow.field(c).type != _VEC3:
            raise ArtifactError(f"{path}: column {c}: missing or not a list of 3 float32")
    try:
        meta["n_emitted"] = int(meta["n_emitted"])
        meta["seed"] = int(meta["seed"])
    except (KeyError, ValueError):
        raise ArtifactError(f"{path}: metadata.n_emitted/seed: missing or not an integer") from None
    return f, meta


def _to_set(table: pa.Table, meta: dict, path: Path) -> PhotonSet:
    arrays = {}
    for c in COLUMNS:
        a = table.column(c).combine_chunks().flatten().to_numpy(zero_copy_only=False).reshape(-1, 3)
        if not np.isfinite(a).all():
            raise ArtifactError(f"{path}: column {c}: non-finite values (NaN or inf)")
        arrays[c] = a.astype(np.float32, copy=False)
    return PhotonSet(n_emitted=meta["n_emitted"], seed=meta["seed"], scene_hash=meta.get("scene_hash", ""),
                     **arrays)


def read_photons(path: str | os.PathLike) -> PhotonSet:
    """The whole photon set in a file (validated: schema, metadata, finite values)."""
    path = Path(path)
    f, meta = _open(path)
    try:
        table = f.read()
    except (OSError, pa.ArrowException) as e:
        raise ArtifactError(f"{path}: corrupt photon data ({e})") from None
    return _to_set(table, meta, path)


def iter_photons(path: str | os.PathLike, batch_rows: int = 1 << 20) -> Iterator[PhotonSet]:
    """Stream a photon file in batches; each batch carries the file's n_emitted."""
    path = Path(path)
    f, meta = _open(path)
    try:
        for batch in f.iter_batches(batch_size=batch_rows):
            yield _to_set(pa.Table.from_batches([batch]), meta, path)
    except (OSError, pa.ArrowException) as e:
        raise ArtifactError(f"{path}: corrupt photon data ({e})") from None
