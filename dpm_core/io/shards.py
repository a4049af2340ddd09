"""Training shards as Parquet: one row per sampled shading point of one photon set.

Each row holds the point's K_max nearest photons, preprocessed by :mod:`dpm_core.nn.features`,
with everything needed to compute both the classical and the learned estimate from the row alone
(and any K <= K_max at load time). Neighbourhoods are ``FixedSizeList`` columns, so a batch of
rows becomes a ``[B, K_max, C]`` array with one reshape, without per-row Python.

========================  =================================  ==========================================
column                    type                               meaning
========================  =================================  ==========================================
``scene_id``              string                             scene folder name
``pixel``                 fixed_size_list<int32>[2]          (row, col) in the scene's image
``photon_set``            string                             photon file, relative to the scene folder
``role``                  string                             trace role of the set (train, eval)
``n_emitted``             int64                              N, emitted light paths of the set
``n_photons``             int64                              stored photons in the set
``radius``                float32                            r at K_max (m): K_max-th distance, or the
                                                             search radius when fewer were found
``valid``                 int32                              photons found (<= K_max); later rows pad
``distance``              fixed_size_list<float32>[K_max]    sorted neighbour distances (m), inf = pad
``features``              fixed_size_list<float16>[9 K_max]  the 9 channels per photon at r = radius,
                                                             photon-major ([K_max, 9]); 0 = pad
``flux``                  fixed_size_list<float32>[3 K_max]  raw RGB flux (W per emitted path); 0 = pad
``albedo``                fixed_size_list<float32>[3]        albedo x camera-path throughput
``normal``                fixed_size_list<float32>[3]        shading normal (world, unit)
``position``              fixed_size_list<float32>[3]        shading point (world, m)
``gt``                    fixed_size_list<float32>[3]        ground-truth caustic radiance (W m^-2 sr^-1)
``weight``                float32                            1 / sampling probability, mean 1 per scene
``angle``                 float32                            frame rotation about the normal (rad)
========================  =================================  ==========================================

File metadata (all strings): ``format`` = ``dpm-shards``, ``schema_version``, ``flux_a`` (the
constant a of t(u)), ``channels`` (comma-separated channel layout), ``k_max``,
``feature_dtype``, ``search_radius`` (m, ``inf`` = unbounded), plus free provenance keys.
A reader refuses a file whose format, version or constants differ from this code's.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import ArtifactError
from .atomic import atomic_path

FORMAT = "dpm-shards"
SCHEMA_VERSION = 1
# float16 channels: position/direction within 2.4e-4 (half an ulp below 1). The flux channels
# re-inverted would put 0.2% (median) / 1.2% (p99) into E at K = 50 (benchmarks/shard.py), so the
# loader never uses them: it recomputes them in float32 from the raw float32 ``flux`` column.
FEATURE_DTYPE = np.float16
N_CHANNELS = 9
CHANNELS = ("pos_t", "pos_b", "pos_n", "wi_t", "wi_b", "wi_n", "flux_r", "flux_g", "flux_b")
FLUX_A = 0.01  # must equal dpm_core.nn.features.FLUX_A (a test checks; io does not import torch)

SCALAR_COLUMNS = {"scene_id": pa.string(), "photon_set": pa.string(), "role": pa.string(),
                  "n_emitted": pa.int64(), "n_photons": pa.int64(), "radius": pa.float32(),
                  "valid": pa.int32(), "weight": pa.float32(), "angle": pa.float32()}
VECTOR_COLUMNS = {"pixel": (pa.int32(), 2), "albedo": (pa.float32(), 3), "normal": (pa.float32(), 3),
                  "position": (pa.float32(), 3), "gt": (pa.float32(), 3)}
# neighbourhood columns: (element type, channels per photon)
NEIGHBOUR_COLUMNS = {"distance": (pa.float32(), 1), "features": (pa.float16(), N_CHANNELS),
                     "flux": (pa.float32(), 3)}
COLUMNS = tuple(SCALAR_COLUMNS) + tuple(VECTOR_COLUMNS) + tuple(NEIGHBOUR_COLUMNS)


def column_type(name: str, k_max: int) -> pa.DataType:
    if name in SCALAR_COLUMNS:
        return SCALAR_COLUMNS[name]
    if name in VECTOR_COLUMNS:
        t, n = VECTOR_COLUMNS[name]
        return pa.list_(t, n)
    t, c = NEIGHBOUR_COLUMNS[name]
    return pa.list_(t, k_max * c)


def shard_metadata(k_max: int, search_radius: float = math.inf, **extra: object) -> dict[str, str]:
    return {"format": FORMAT, "schema_version": str(SCHEMA_VERSION), "flux_a": repr(FLUX_A),
            "channels": ",".join(CHANNELS), "k_max": str(int(k_max)),
            "feature_dtype": np.dtype(FEATURE_DTYPE).name, "search_radius": repr(float(search_radius)),
            **{k: str(v) for k, v in extra.items()}}


def shard_schema(k_max: int, metadata: dict[str, str] | None = None) -> pa.Schema:
    return pa.schema([(c, column_type(c, k_max)) for c in COLUMNS], metadata=metadata)


def _arrow_column(name: str, values: np.ndarray, k_max: int, n: int) -> pa.Array:
    t = column_type(name, k_max)
    if name in SCALAR_COLUMNS:
        return pa.array(values, type=t)
    width = t.list_size
    flat = np.ascontiguousarray(values, dtype=t.value_type.to_pandas_dtype()).reshape(-1)
    if flat.size != n * width:
        raise ValueError(f"shard column {name}: expected {n} rows of {width} values, got {flat.size} values")
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, type=t.value_type), width)


class ShardWriter:
    """Write shard rows to ``path`` in row groups of ``row_group_rows`` (the last may be shorter),
    renamed into place on a clean close (a failed or killed write leaves only a hidden temporary).

    >>> with ShardWriter(path, k_max=500, row_group_rows=4096) as w:
    ...     w.write({"scene_id": ids, "features": f16_array_BxKx9, ...})   # numpy per column
    """

    def __init__(self, path: str | os.PathLike, k_max: int, row_group_rows: int = 4096,
                 search_radius: float = math.inf, compression: str = "zstd", **meta: object):
        if row_group_rows < 1:
            raise ValueError(f"row_group_rows: must be >= 1, got {row_group_rows}")
        self.path, self.k_max, self.row_group_rows = Path(path), int(k_max), int(row_group_rows)
        self.schema = shard_schema(self.k_max, shard_metadata(k_max, search_radius, **meta))
        self.compression = compression
        self.rows = 0
        self._pending: list[pa.Table] = []
        self._pending_rows = 0

    def __enter__(self) -> "ShardWriter":
        self._ctx = atomic_path(self.path)
        tmp = self._ctx.__enter__()
        # dictionaries only for the repeated strings; float lists compress better without
        self._writer = pq.ParquetWriter(tmp, self.schema, compression=self.compression,
                                        use_dictionary=["scene_id", "photon_set", "role"],
                                        write_statistics=["scene_id", "n_emitted", "valid"])
        return self

    def write(self, columns: dict[str, np.ndarray]) -> None:
        """Append rows: ``columns`` maps every column name to a numpy array of n rows."""
        missing = set(COLUMNS) - set(columns)
        if missing:
            raise ValueError(f"shard rows: missing columns {sorted(missing)}")
        n = len(columns["radius"])
        table = pa.Table.from_arrays([_arrow_column(c, np.asarray(columns[c]), self.k_max, n) for c in COLUMNS],
                                     schema=self.schema)
        self._pending.append(table)
        self._pending_rows += n
        self.rows += n
        while self._pending_rows >= self.row_group_rows:
            self._flush(self.row_group_rows)

    def _flush(self, n: int) -> None:
        table = pa.concat_tables(self._pending)
        self._writer.write_table(table.slice(0, n), row_group_size=n)
        rest = table.slice(n)
        self._pending, self._pending_rows = ([rest] if len(rest) else []), len(rest)

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None and self._pending_rows:
                self._flush(self._pending_rows)
        finally:
            self._writer.close()
        self._ctx.__exit__(exc_type, exc, tb)


@dataclass(frozen=True)
class ShardInfo:
    path: Path
    k_max: int
    search_radius: float
    row_groups: tuple[int, ...]   # rows per row group
    metadata: dict

    @property
    def rows(self) -> int:
        return sum(self.row_groups)


def open_shard(path: str | os.PathLike) -> tuple[pq.ParquetFile, ShardInfo]:
    """Open and validate a shard file: format, schema version, preprocessing constants, every
    column's presence and type. Raises ArtifactError naming the file and the field."""
    path = Path(path)
    try:
        f = pq.ParquetFile(path)
    except (OSError, pa.ArrowException) as e:
        raise ArtifactError(f"{path}: not a readable Parquet shard (truncated or corrupt: {e})") from None
    meta = {k.decode(): v.decode() for k, v in (f.schema_arrow.metadata or {}).items()}
    want = shard_metadata(1)
    for key in ("format", "schema_version", "flux_a", "channels", "feature_dtype"):
        if meta.get(key) != want[key]:
            raise ArtifactError(f"{path}: metadata.{key}: expected {want[key]!r}, got {meta.get(key)!r}")
    try:
        k_max, search_radius = int(meta["k_max"]), float(meta["search_radius"])
    except (KeyError, ValueError):
        raise ArtifactError(f"{path}: metadata.k_max/search_radius: missing or not a number") from None
    if k_max < 1:
        raise ArtifactError(f"{path}: metadata.k_max: must be >= 1, got {k_max}")
    schema = f.schema_arrow
    for c in COLUMNS:
        if schema.get_field_index(c) < 0:
            raise ArtifactError(f"{path}: column {c}: missing")
        if schema.field(c).type != column_type(c, k_max):
            raise ArtifactError(f"{path}: column {c}: expected {column_type(c, k_max)}, got {schema.field(c).type}")
    md = f.metadata
    return f, ShardInfo(path, k_max, search_radius, tuple(md.row_group(i).num_rows for i in range(md.num_row_groups)),
                        meta)


def column_numpy(table: pa.Table | pa.RecordBatch, name: str, k_max: int) -> np.ndarray:
    """A column as numpy: scalars [n], vectors [n, w], neighbourhoods [n, K_max, C] (C = 1 squeezed)."""
    col = table.column(name)
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    if name in SCALAR_COLUMNS:
        return col.to_numpy(zero_copy_only=False)
    flat = col.flatten().to_numpy(zero_copy_only=False)   # flatten() honours slice offsets
    n = len(col)
    if name in VECTOR_COLUMNS:
        return flat.reshape(n, VECTOR_COLUMNS[name][1])
    c = NEIGHBOUR_COLUMNS[name][1]
    return flat.reshape(n, k_max) if c == 1 else flat.reshape(n, k_max, c)


def read_row_group(f: pq.ParquetFile, info: ShardInfo, index: int, columns: tuple[str, ...] = COLUMNS,
                   batch_rows: int = 1 << 16) -> dict[str, np.ndarray]:
    """One row group's columns as numpy (see :func:`column_numpy`), read with ``iter_batches``;
    a corrupt page is an ArtifactError naming the file and the row group."""
    try:
        batches = list(f.iter_batches(batch_size=batch_rows, row_groups=[index], columns=list(columns),
                                      use_threads=False))
        table = pa.Table.from_batches(batches, schema=pa.schema([f.schema_arrow.field(c) for c in columns]))
    except (OSError, pa.ArrowException, ValueError) as e:
        raise ArtifactError(f"{info.path}: row group {index}: corrupt shard data ({e})") from None
    if len(table) != info.row_groups[index]:
        raise ArtifactError(f"{info.path}: row group {index}: expected {info.row_groups[index]} rows, got {len(table)}")
    return {c: column_numpy(table, c, info.k_max) for c in columns}


def read_shard(path: str | os.PathLike, columns: tuple[str, ...] = COLUMNS) -> dict[str, np.ndarray]:
    """A whole (small) shard file as numpy columns; for tests and notebooks."""
    f, info = open_shard(path)
    parts = [read_row_group(f, info, i, columns) for i in range(len(info.row_groups))]
    if not parts:
        return {}
    return {c: np.concatenate([p[c] for p in parts]) for c in columns}
