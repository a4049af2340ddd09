"""Training shards as Parquet: one row per sampled shading point of one photon set (schema v2).

Each row holds the point's K_max nearest photons, preprocessed by :mod:`dpm_core.nn.features`,
with everything needed to compute both the classical and the learned estimate from the row alone
(and any K <= K_max at load time).

Neighbourhoods are stored as packed 28-byte *neighbour records* (:data:`NEIGHBOUR_RECORD`, little
endian), nearest first, cut by neighbour index into *blocks* [0,16), [16,32), [32,64), [64,128),
... [., K_max), one ``fixed_size_binary`` column per block (``nbr_<lo>_<hi>``). Why not
``FixedSizeList``: Parquet has no fixed-size list, so a FixedSizeList column is written as a
LIST with a repetition and a definition level per float (6500 per row at K_max = 500), which made
encoding and decoding 4-6x slower than the bytes themselves (benchmarks/shard.py). A binary block
is one value per row, written and read as a memcpy, and still becomes a ``[B, K, C]`` array with
one ``np.frombuffer`` + structured view, without per-row Python. Why blocks: Parquet reads whole
columns, so a loader at K = 50 reads only ``nbr_0_16 .. nbr_32_64`` (64 records) of a K_max = 500
row instead of all 500.

==================  =====================  ======================================================
record field        type                   meaning (per neighbour, 28 bytes)
==================  =====================  ======================================================
``distance``        float32                distance to the shading point (m), inf = pad; sorted
``flux``            float32[3]             raw RGB flux (W per emitted path); 0 = pad
``features``        float16[6]             channels 0..5 at r = radius: position in the local
                                           frame / r, then wi in that frame; 0 = pad
==================  =====================  ======================================================

The flux channels 6..8 are not stored (the loader recomputes them in float32 from ``flux`` for the
K it takes); ``distance`` is kept in float32 although ``|position| * r`` gives it, because from
float16 positions it is only good to ~5e-4 relative (|p| r / d - 1 is printed by the benchmark)
and r_k = distance of the k-th photon sets the bandwidth (E ~ 1 / r_k^2) of every K < K_max.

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
``nbr_<lo>_<hi>``         fixed_size_binary[28 (hi - lo)]    neighbour records lo..hi-1 (above)
``albedo``                fixed_size_list<float32>[3]        albedo x camera-path throughput
``normal``                fixed_size_list<float32>[3]        shading normal (world, unit)
``position``              fixed_size_list<float32>[3]        shading point (world, m)
``gt``                    fixed_size_list<float32>[3]        ground-truth caustic radiance (W m^-2 sr^-1)
``weight``                float32                            1 / sampling probability, mean 1 per scene
``angle``                 float32                            frame rotation about the normal (rad)
========================  =================================  ==========================================

File metadata (all strings): ``format`` = ``dpm-shards``, ``schema_version``, ``flux_a`` (the
constant a of t(u)), ``channels`` (comma-separated channel layout of the network input),
``record`` (the neighbour record layout), ``k_max``, ``feature_dtype``, ``search_radius`` (m,
``inf`` = unbounded), plus free provenance keys. A reader refuses a file whose format, version or
constants differ from this code's. Pages carry CRC32 checksums (verified on read), so a flipped
byte in an uncompressed page is an error, not a silently wrong photon.
"""

from __future__ import annotations

import math
import os
import queue
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import ArtifactError
from .atomic import atomic_path

FORMAT = "dpm-shards"
SCHEMA_VERSION = 2
# float16 channels: position/direction within 2.4e-4 (half an ulp below 1). Flux channels are not
# stored (float16 ones would put 0.2% median / 1.2% p99 into E at K = 50): the loader recomputes
# them in float32 from the raw float32 flux.
FEATURE_DTYPE = np.float16
N_CHANNELS = 9
CHANNELS = ("pos_t", "pos_b", "pos_n", "wi_t", "wi_b", "wi_n", "flux_r", "flux_g", "flux_b")
STORED_CHANNELS = 6   # channels 0..5 (position, direction) are stored; 6..8 are derived from flux
FLUX_A = 0.01  # must equal dpm_core.nn.features.FLUX_A (a test checks; io does not import torch)
NEIGHBOUR_RECORD = np.dtype([("distance", "<f4"), ("flux", "<f4", (3,)), ("features", "<f2", (STORED_CHANNELS,))])
RECORD_LAYOUT = "distance:<f4,flux:<f4x3,features:<f2x6"
RECORD_BYTES = NEIGHBOUR_RECORD.itemsize   # 28
BLOCK_EDGES = (16, 32, 64, 128, 256, 512, 1024, 2048)   # then every further 2048

# writer options (benchmarks/shard.py measured each): no compression (random float mantissas
# shrink by ~8% under zstd at half the write speed; lz4 saves nothing), no dictionaries or
# statistics on the neighbour blocks (pure cost), CRC32 page checksums on (they cost ~20% of the
# write but make a flipped byte an error now that no codec would notice it); page size 256 KiB..8
# MiB made no difference beyond noise, so Parquet's default 1 MiB
DEFAULT_COMPRESSION = "none"
DATA_PAGE_BYTES = 1 << 20

SCALAR_COLUMNS = {"scene_id": pa.string(), "photon_set": pa.string(), "role": pa.string(),
                  "n_emitted": pa.int64(), "n_photons": pa.int64(), "radius": pa.float32(),
                  "valid": pa.int32(), "weight": pa.float32(), "angle": pa.float32()}
VECTOR_COLUMNS = {"pixel": (pa.int32(), 2), "albedo": (pa.float32(), 3), "normal": (pa.float32(), 3),
                  "position": (pa.float32(), 3), "gt": (pa.float32(), 3)}
ROW_COLUMNS = tuple(SCALAR_COLUMNS) + tuple(VECTOR_COLUMNS)
# the unpacked neighbourhood arrays a writer also accepts (and read_shard returns)
NEIGHBOUR_FIELDS = ("distance", "flux", "features")


def neighbour_blocks(k_max: int) -> tuple[tuple[int, int], ...]:
    """(lo, hi) neighbour ranges of the block columns of a K_max shard: [0,16), [16,32), [32,64)..."""
    edges = [e for e in BLOCK_EDGES if e < k_max]
    while edges and edges[-1] + 2048 < k_max:
        edges.append(edges[-1] + 2048)
    edges = [0] + edges + [int(k_max)]
    return tuple(zip(edges[:-1], edges[1:]))


def block_name(lo: int, hi: int) -> str:
    return f"nbr_{lo}_{hi}"


def block_columns(k_max: int, k: int | None = None) -> tuple[str, ...]:
    """Names of the block columns holding neighbours 0..k-1 (all K_max by default)."""
    k = k_max if k is None else k
    return tuple(block_name(lo, hi) for lo, hi in neighbour_blocks(k_max) if lo < k)


def columns(k_max: int) -> tuple[str, ...]:
    """Every column of a K_max shard, in file order."""
    return ROW_COLUMNS + block_columns(k_max)


COLUMNS = ROW_COLUMNS   # the per-row (non-neighbour) columns every shard has, whatever its K_max


def column_type(name: str, k_max: int) -> pa.DataType:
    if name in SCALAR_COLUMNS:
        return SCALAR_COLUMNS[name]
    if name in VECTOR_COLUMNS:
        t, n = VECTOR_COLUMNS[name]
        return pa.list_(t, n)
    for lo, hi in neighbour_blocks(k_max):
        if name == block_name(lo, hi):
            return pa.binary((hi - lo) * RECORD_BYTES)
    raise KeyError(f"shard column {name}: not a column of a K_max={k_max} shard")


def row_bytes(k_max: int) -> int:
    """Uncompressed bytes of one row (strings counted at ~32 bytes)."""
    size = 0
    for c in columns(k_max):
        t = column_type(c, k_max)
        size += (32 if pa.types.is_string(t) else t.byte_width if pa.types.is_fixed_size_binary(t)
                 else t.list_size * t.value_type.bit_width // 8 if pa.types.is_fixed_size_list(t) else t.bit_width // 8)
    return size


def shard_metadata(k_max: int, search_radius: float = math.inf, **extra: object) -> dict[str, str]:
    return {"format": FORMAT, "schema_version": str(SCHEMA_VERSION), "flux_a": repr(FLUX_A),
            "channels": ",".join(CHANNELS), "record": RECORD_LAYOUT, "k_max": str(int(k_max)),
            "feature_dtype": np.dtype(FEATURE_DTYPE).name, "search_radius": repr(float(search_radius)),
            **{k: str(v) for k, v in extra.items()}}


def shard_schema(k_max: int, metadata: dict[str, str] | None = None) -> pa.Schema:
    return pa.schema([(c, column_type(c, k_max)) for c in columns(k_max)], metadata=metadata)


def pack_neighbours(distance: np.ndarray, flux: np.ndarray, features: np.ndarray) -> np.ndarray:
    """Records [n, K] of NEIGHBOUR_RECORD from distance [n,K] (m), flux [n,K,3] and features
    [n,K,>=6] (channels 0..5 kept, cast to float16). Host-side; the shard stage packs on its device."""
    distance = np.asarray(distance)
    rec = np.empty(distance.shape, NEIGHBOUR_RECORD)
    rec["distance"] = distance
    rec["flux"] = np.asarray(flux)
    rec["features"] = np.asarray(features)[..., :STORED_CHANNELS]
    return rec


def split_blocks(records: np.ndarray, k_max: int) -> dict[str, np.ndarray]:
    """Block columns (uint8 [n, 28 (hi - lo)], contiguous) of records [n, K_max]."""
    if records.ndim != 2 or records.shape[1] != k_max:
        raise ValueError(f"shard neighbours: expected records [n, {k_max}], got shape {records.shape}")
    return {block_name(lo, hi): np.ascontiguousarray(records[:, lo:hi]).view(np.uint8).reshape(len(records), -1)
            for lo, hi in neighbour_blocks(k_max)}


def _arrow_column(name: str, values: np.ndarray, k_max: int, n: int) -> pa.Array:
    t = column_type(name, k_max)
    if name in SCALAR_COLUMNS:
        return pa.array(values, type=t)
    if pa.types.is_fixed_size_binary(t):
        flat = np.ascontiguousarray(values).view(np.uint8).reshape(-1)
        if flat.size != n * t.byte_width:
            raise ValueError(f"shard column {name}: expected {n} rows of {t.byte_width} bytes, got {flat.size} bytes")
        return pa.Array.from_buffers(t, n, [None, pa.py_buffer(flat)])   # zero-copy
    width = t.list_size
    flat = np.ascontiguousarray(values, dtype=t.value_type.to_pandas_dtype()).reshape(-1)
    if flat.size != n * width:
        raise ValueError(f"shard column {name}: expected {n} rows of {width} values, got {flat.size} values")
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, type=t.value_type), width)


class ShardWriter:
    """Write shard rows to ``path`` in row groups of ``row_group_rows`` (the last may be shorter),
    renamed into place on a clean close (a failed or killed write leaves only a hidden temporary).

    :meth:`write` takes numpy columns: every per-row column (:data:`COLUMNS`) and the
    neighbourhoods either as block columns ``nbr_<lo>_<hi>`` (uint8 [n, 28 (hi - lo)], what
    :func:`dpm_core.nn.features.neighbourhood_rows` returns: passed to Arrow without a copy) or
    unpacked as ``distance`` [n,K_max], ``flux`` [n,K_max,3], ``features`` [n,K_max,6 or 9]
    (packed here, with a copy).

    >>> with ShardWriter(path, k_max=500, row_group_rows=2048) as w:
    ...     w.write({"scene_id": ids, "nbr_0_16": ..., ...})
    """

    def __init__(self, path: str | os.PathLike, k_max: int, row_group_rows: int = 2048,
                 search_radius: float = math.inf, compression: str = DEFAULT_COMPRESSION, **meta: object):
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
        # dictionaries only for the repeated strings; statistics only where a reader might filter
        self._writer = pq.ParquetWriter(tmp, self.schema, compression=self.compression,
                                        use_dictionary=["scene_id", "photon_set", "role"],
                                        write_statistics=["scene_id", "n_emitted", "valid"],
                                        data_page_size=DATA_PAGE_BYTES, write_page_checksum=True)
        return self

    def write(self, cols: dict[str, np.ndarray]) -> None:
        """Append rows (class doc for what ``cols`` holds)."""
        cols = dict(cols)
        blocks = block_columns(self.k_max)
        if not all(b in cols for b in blocks) and all(f in cols for f in NEIGHBOUR_FIELDS):
            cols.update(split_blocks(pack_neighbours(*(cols[f] for f in NEIGHBOUR_FIELDS)), self.k_max))
        missing = set(columns(self.k_max)) - set(cols)
        if missing:
            raise ValueError(f"shard rows: missing columns {sorted(missing)}")
        n = len(cols["radius"])
        table = pa.Table.from_arrays([_arrow_column(c, np.asarray(cols[c]), self.k_max, n) for c in columns(self.k_max)],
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


class ParallelShardWriter:
    """Rows of one stream written to several shard files at once, one writer thread per file.

    Parquet encoding of the neighbour blocks runs at ~0.6-1 GB/s per core (a memcpy and a CRC32
    per page; pyarrow releases the GIL), so the ~3.7 GB of a 262k-point K = 500 stream needs
    several cores. The stream is cut into row groups of ``row_group_rows`` (global row r belongs
    to piece r // row_group_rows) and piece p goes to file p % len(paths): every file is written
    concurrently and gets whole row groups, and the files' bytes depend only on the rows and
    the file count, not on how :meth:`write` calls chunk them. Each file is a :class:`ShardWriter`
    (temporary name, renamed on a clean close; an error anywhere leaves no file). ``write`` blocks
    while a file's queue holds ``queue_pieces`` pieces (memory stays bounded); the caller may reuse
    nothing it passed in (arrays are handed to Arrow without a copy).

    >>> with ParallelShardWriter([p0, p1, p2], k_max=500, row_group_rows=2048) as w:
    ...     for lo, hi, cols in chunks:
    ...         w.write(cols)
    """

    _STOP, _ABORT = object(), object()

    def __init__(self, paths, k_max: int, row_group_rows: int = 2048, queue_pieces: int = 4, **writer_kw):
        if not paths:
            raise ValueError("ParallelShardWriter: no paths")
        self.paths, self.k_max, self.row_group_rows = [Path(p) for p in paths], int(k_max), int(row_group_rows)
        self.writer_kw = writer_kw
        self.rows = 0
        self._queues = [queue.Queue(maxsize=max(1, int(queue_pieces))) for _ in self.paths]
        self._errors: list[BaseException] = []
        self._threads: list[threading.Thread] = []

    def _run(self, i: int) -> None:
        q = self._queues[i]
        try:
            with ShardWriter(self.paths[i], self.k_max, self.row_group_rows, **self.writer_kw) as w:
                while True:
                    item = q.get()
                    if item is self._STOP:
                        break
                    if item is self._ABORT:
                        raise RuntimeError("aborted")
                    w.write(item)
        except BaseException as e:   # reported by write/__exit__ in the caller's thread
            if not (isinstance(e, RuntimeError) and str(e) == "aborted"):
                self._errors.append(e)
            while True:              # drain, so that a blocked producer wakes up
                try:
                    q.get_nowait()
                except queue.Empty:
                    break

    def __enter__(self) -> "ParallelShardWriter":
        self._threads = [threading.Thread(target=self._run, args=(i,), daemon=True, name=f"shard-writer-{i}")
                         for i in range(len(self.paths))]
        for t in self._threads:
            t.start()
        return self

    def _put(self, i: int, item) -> None:
        while True:
            if self._errors:
                raise self._errors[0]
            try:
                self._queues[i].put(item, timeout=0.1)
                return
            except queue.Full:
                if not self._threads[i].is_alive():
                    raise self._errors[0] if self._errors else RuntimeError(f"{self.paths[i]}: writer thread ended")

    def write(self, cols: dict[str, np.ndarray]) -> None:
        """Append rows (the columns :meth:`ShardWriter.write` takes, all of the same length)."""
        n = len(cols["radius"])
        a = 0
        while a < n:
            piece = self.rows // self.row_group_rows
            m = min(n - a, (piece + 1) * self.row_group_rows - self.rows)
            self._put(piece % len(self.paths), {c: v[a:a + m] for c, v in cols.items()})
            a += m
            self.rows += m

    def __exit__(self, exc_type, exc, tb) -> None:
        for i in range(len(self.paths)):
            try:
                self._put(i, self._STOP if exc_type is None and not self._errors else self._ABORT)
            except BaseException:
                pass
        for t in self._threads:
            t.join()
        if exc_type is None and self._errors:
            raise self._errors[0]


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
        f = pq.ParquetFile(path, page_checksum_verification=True)
    except (OSError, pa.ArrowException) as e:
        raise ArtifactError(f"{path}: not a readable Parquet shard (truncated or corrupt: {e})") from None
    meta = {k.decode(): v.decode() for k, v in (f.schema_arrow.metadata or {}).items()}
    want = shard_metadata(1)
    for key in ("format", "schema_version", "flux_a", "channels", "record", "feature_dtype"):
        if meta.get(key) != want[key]:
            raise ArtifactError(f"{path}: metadata.{key}: expected {want[key]!r}, got {meta.get(key)!r}")
    try:
        k_max, search_radius = int(meta["k_max"]), float(meta["search_radius"])
    except (KeyError, ValueError):
        raise ArtifactError(f"{path}: metadata.k_max/search_radius: missing or not a number") from None
    if k_max < 1:
        raise ArtifactError(f"{path}: metadata.k_max: must be >= 1, got {k_max}")
    schema = f.schema_arrow
    for c in columns(k_max):
        if schema.get_field_index(c) < 0:
            raise ArtifactError(f"{path}: column {c}: missing")
        if schema.field(c).type != column_type(c, k_max):
            raise ArtifactError(f"{path}: column {c}: expected {column_type(c, k_max)}, got {schema.field(c).type}")
    md = f.metadata
    return f, ShardInfo(path, k_max, search_radius, tuple(md.row_group(i).num_rows for i in range(md.num_row_groups)),
                        meta)


def _one_array(col) -> pa.Array:
    if isinstance(col, pa.ChunkedArray):
        return col.chunk(0) if col.num_chunks == 1 else col.combine_chunks()
    return col


def column_numpy(table: pa.Table | pa.RecordBatch, name: str, k_max: int) -> np.ndarray:
    """A column as numpy: scalars [n], vectors [n, w], neighbour blocks uint8 [n, 28 (hi - lo)]
    (zero-copy views of Arrow's buffer where the column is one chunk)."""
    col = _one_array(table.column(name))
    if name in SCALAR_COLUMNS:
        return col.to_numpy(zero_copy_only=False)
    n = len(col)
    if name in VECTOR_COLUMNS:
        return col.flatten().to_numpy(zero_copy_only=False).reshape(n, VECTOR_COLUMNS[name][1])
    w = col.type.byte_width
    buf = np.frombuffer(col.buffers()[1], np.uint8)   # fixed-size binary: [validity, data]
    return buf[col.offset * w:(col.offset + n) * w].reshape(n, w)


def neighbour_records(cols: dict[str, np.ndarray], k_max: int, k: int | None = None) -> np.ndarray:
    """Records [n, k] (NEIGHBOUR_RECORD) of the nearest k (default K_max) neighbours from block
    columns as :func:`column_numpy` returns them; one copy (a view when one block suffices)."""
    k = k_max if k is None else int(k)
    parts = []
    for lo, hi in neighbour_blocks(k_max):
        if lo >= k:
            break
        b = cols[block_name(lo, hi)]
        parts.append(b[:, :(min(hi, k) - lo) * RECORD_BYTES])
    flat = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)
    if not flat.flags.c_contiguous:
        flat = np.ascontiguousarray(flat)
    return flat.view(NEIGHBOUR_RECORD).reshape(len(flat), k)


def read_row_group(f: pq.ParquetFile, info: ShardInfo, index: int, cols: tuple[str, ...] | None = None,
                   batch_rows: int = 1 << 20, use_threads: bool = True) -> dict[str, np.ndarray]:
    """One row group's columns (default all) as numpy (see :func:`column_numpy`), read with
    ``iter_batches``; a corrupt page is an ArtifactError naming the file and the row group."""
    cols = columns(info.k_max) if cols is None else tuple(cols)
    try:
        batches = list(f.iter_batches(batch_size=batch_rows, row_groups=[index], columns=list(cols),
                                      use_threads=use_threads))
        arrow = f.schema_arrow                      # a property that rebuilds the schema per call
        table = pa.Table.from_batches(batches, schema=pa.schema([arrow.field(c) for c in cols]))
    except (OSError, pa.ArrowException, ValueError) as e:
        raise ArtifactError(f"{info.path}: row group {index}: corrupt shard data ({e})") from None
    if len(table) != info.row_groups[index]:
        raise ArtifactError(f"{info.path}: row group {index}: expected {info.row_groups[index]} rows, got {len(table)}")
    return {c: column_numpy(table, c, info.k_max) for c in cols}


def read_shard(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """A whole (small) shard file as numpy, for tests and notebooks: the per-row columns and the
    neighbourhoods unpacked as ``distance`` [n,K_max] float32, ``flux`` [n,K_max,3] float32 and
    ``features`` [n,K_max,6] float16 (channels 0..5)."""
    f, info = open_shard(path)
    parts = []
    for i in range(len(info.row_groups)):
        g = read_row_group(f, info, i)
        rec = neighbour_records(g, info.k_max)
        parts.append({**{c: g[c] for c in COLUMNS}, **{fl: rec[fl] for fl in NEIGHBOUR_FIELDS}})
    if not parts:
        return {}
    return {c: np.concatenate([p[c] for p in parts]) for c in parts[0]}
