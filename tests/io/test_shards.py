"""The shard format: round trip, row groups, atomic writes, and errors that name the file and field."""

import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dpm_core.errors import ArtifactError
from dpm_core.io import shards
from dpm_core.io.shards import (COLUMNS, NEIGHBOUR_FIELDS, RECORD_BYTES, ShardWriter, block_columns,
                                 neighbour_blocks, neighbour_records, open_shard, read_row_group, read_shard)


def random_rows(n, k_max, seed=0, first_id=0):
    """Rows with the right shapes and a row id in n_photons (not physical: format tests only)."""
    g = np.random.default_rng(seed)
    valid = g.integers(0, k_max + 1, n)
    dist = np.sort(g.random((n, k_max)).astype(np.float32), 1)
    pad = np.arange(k_max)[None] >= valid[:, None]
    dist[pad] = np.inf
    feats = g.uniform(-1, 1, (n, k_max, 9)).astype(np.float16)
    feats[pad] = 0
    flux = g.random((n, k_max, 3)).astype(np.float32)
    flux[pad] = 0
    return {"scene_id": np.array([f"p0_{i % 3:05d}" for i in range(n)]), "pixel": g.integers(0, 64, (n, 2)),
            "photon_set": np.array(["photons/20000_1.parquet"] * n), "role": np.array(["train"] * n),
            "n_emitted": np.full(n, 20000), "n_photons": np.arange(first_id, first_id + n),
            "radius": np.where(valid == k_max, dist[:, -1], 1.0).astype(np.float32), "valid": valid,
            "distance": dist, "features": feats, "flux": flux, "albedo": g.random((n, 3)), "normal": g.random((n, 3)),
            "position": g.random((n, 3)), "gt": g.random((n, 3)), "weight": np.ones(n), "angle": g.random(n)}


def test_round_trip_row_groups_and_metadata(tmp_path):
    rows = random_rows(250, 7)
    p = tmp_path / "part-0.parquet"
    with ShardWriter(p, k_max=7, row_group_rows=64, scene_hash="abc") as w:
        w.write({c: v[:100] for c, v in rows.items()})
        w.write({c: v[100:] for c, v in rows.items()})
    f, info = open_shard(p)
    assert info.row_groups == (64, 64, 64, 58) and info.k_max == 7 and info.metadata["scene_hash"] == "abc"
    assert math.isinf(info.search_radius) and info.metadata["flux_a"] == "0.01"
    back = read_shard(p)
    # schema v2 stores channels 0..5 (the flux channels are recomputed from the raw flux)
    assert back["features"].dtype == np.float16 and back["features"].shape == (250, 7, 6)
    assert back["distance"].shape == (250, 7) and back["pixel"].shape == (250, 2)
    rows["features"] = rows["features"][..., :6]
    for c in COLUMNS + NEIGHBOUR_FIELDS:
        want = rows[c]
        if back[c].dtype.kind == "f":
            np.testing.assert_array_equal(back[c], want.astype(back[c].dtype))
        else:
            np.testing.assert_array_equal(back[c], want)


def test_neighbour_blocks_tile_k_max_and_a_prefix_reads_only_its_blocks(tmp_path):
    for k_max in (1, 7, 16, 17, 50, 500, 5000):
        b = neighbour_blocks(k_max)
        assert b[0][0] == 0 and b[-1][1] == k_max and all(x[1] == y[0] for x, y in zip(b, b[1:]))
    assert block_columns(500, 50) == ("nbr_0_16", "nbr_16_32", "nbr_32_64")
    rows = random_rows(40, 70, seed=4)
    p = tmp_path / "part-0.parquet"
    with ShardWriter(p, k_max=70, row_group_rows=16) as w:
        w.write(rows)
    f, info = open_shard(p)
    g = read_row_group(f, info, 1, block_columns(70, 20))           # rows 16..31, neighbours 0..19
    assert set(g) == {"nbr_0_16", "nbr_16_32"} and g["nbr_16_32"].shape == (16, 16 * RECORD_BYTES)
    rec = neighbour_records(g, 70, 20)
    np.testing.assert_array_equal(rec["distance"], rows["distance"][16:32, :20])
    np.testing.assert_array_equal(rec["flux"], rows["flux"][16:32, :20])
    np.testing.assert_array_equal(rec["features"], rows["features"][16:32, :20, :6])


def test_rewriting_the_same_rows_gives_the_same_bytes(tmp_path):
    rows = random_rows(100, 9, seed=5)
    for name in ("a.parquet", "b.parquet"):
        with ShardWriter(tmp_path / name, k_max=9, row_group_rows=32) as w:
            w.write(rows)
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()


def test_io_constants_match_the_preprocessing():
    from dpm_core.nn import features
    assert shards.FLUX_A == features.FLUX_A and shards.CHANNELS == features.CHANNELS


def test_failed_write_leaves_nothing(tmp_path):
    p = tmp_path / "part-0.parquet"
    with pytest.raises(ValueError, match="missing columns"):
        with ShardWriter(p, k_max=4) as w:
            w.write({"radius": np.zeros(3)})
    assert list(tmp_path.iterdir()) == []


def _rewrite(src, dst, table=None, meta=None):
    t = table if table is not None else pq.read_table(src)
    m = {k.decode(): v.decode() for k, v in t.schema.metadata.items()}
    m.update(meta or {})
    pq.write_table(t.replace_schema_metadata(m), dst)


@pytest.fixture
def good(tmp_path):
    p = tmp_path / "good.parquet"
    with ShardWriter(p, k_max=5, row_group_rows=32) as w:
        w.write(random_rows(100, 5))
    return p


@pytest.mark.parametrize("key,value", [("schema_version", "1"), ("record", "distance:<f4"), ("flux_a", "0.02"), ("format", "other"),
                                       ("channels", "x,y"), ("feature_dtype", "float32"), ("k_max", "five")])
def test_mismatched_metadata_is_refused_naming_file_and_field(good, tmp_path, key, value):
    bad = tmp_path / "bad.parquet"
    _rewrite(good, bad, meta={key: value})
    with pytest.raises(ArtifactError, match=rf"bad\.parquet: metadata\.{key}"):
        open_shard(bad)


def test_missing_or_mistyped_column(good, tmp_path):
    t = pq.read_table(good)
    bad = tmp_path / "bad.parquet"
    _rewrite(good, bad, table=t.drop_columns(["gt"]))
    with pytest.raises(ArtifactError, match=r"bad\.parquet: column gt: missing"):
        open_shard(bad)
    _rewrite(good, bad, table=t.drop_columns(["nbr_0_5"]))
    with pytest.raises(ArtifactError, match=r"bad\.parquet: column nbr_0_5: missing"):
        open_shard(bad)
    i = t.schema.get_field_index("weight")
    _rewrite(good, bad, table=t.set_column(i, "weight", t.column("weight").cast(pa.float64())))
    with pytest.raises(ArtifactError, match=r"bad\.parquet: column weight: expected float"):
        open_shard(bad)


def test_truncated_and_corrupt_files(good, tmp_path):
    data = good.read_bytes()
    cut = tmp_path / "cut.parquet"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ArtifactError, match=r"cut\.parquet: not a readable Parquet shard"):
        open_shard(cut)
    # flip bytes inside the first row group's data pages (footer intact): the read fails, naming the file
    bad = tmp_path / "flipped.parquet"
    b = bytearray(data)
    for i in range(200, len(b) // 2, 7):
        b[i] ^= 0xFF
    bad.write_bytes(bytes(b))
    with pytest.raises(ArtifactError, match=r"flipped\.parquet"):
        read_shard(bad)


def test_one_flipped_byte_in_an_uncompressed_page_is_caught_by_its_checksum(good, tmp_path):
    md = pq.ParquetFile(good).metadata
    names = [md.schema.column(i).path for i in range(md.num_columns)]
    col = md.row_group(0).column(names.index("nbr_0_5"))
    assert col.compression == "UNCOMPRESSED"
    b = bytearray(good.read_bytes())
    b[col.data_page_offset + col.total_compressed_size - 10] ^= 0x01   # inside the page's values
    bad = tmp_path / "onebit.parquet"
    bad.write_bytes(bytes(b))
    with pytest.raises(ArtifactError, match=r"onebit\.parquet: row group 0"):
        read_shard(bad)
