"""Parallel shard writing: row groups dealt over files, bytes independent of the chunking, errors
leave no file; the streamed neighbourhoods equal the one-shot ones."""

import math

import numpy as np
import pytest

from dpm_core.io.shards import ParallelShardWriter, open_shard, read_shard

from test_shards import random_rows


def _chunks(rows, cuts):
    edges = [0] + list(cuts) + [len(rows["radius"])]
    return [{c: v[a:b] for c, v in rows.items()} for a, b in zip(edges[:-1], edges[1:])]


def test_row_groups_are_dealt_round_robin_and_bytes_do_not_depend_on_chunking(tmp_path):
    rows = random_rows(230, 12, seed=7)
    for name, cuts in (("a", [5, 6, 100, 101, 180]), ("b", [64]), ("c", [])):
        with ParallelShardWriter([tmp_path / f"{name}{i}.parquet" for i in range(3)], 12, row_group_rows=32) as w:
            for c in _chunks(rows, cuts):
                w.write(c)
    for i in range(3):
        data = (tmp_path / f"a{i}.parquet").read_bytes()
        assert data == (tmp_path / f"b{i}.parquet").read_bytes() == (tmp_path / f"c{i}.parquet").read_bytes()
    # 230 rows = 8 row groups (7 x 32 + 6): file i holds groups i, i + 3, ...
    infos = [open_shard(tmp_path / f"a{i}.parquet")[1] for i in range(3)]
    assert [info.row_groups for info in infos] == [(32, 32, 32), (32, 32, 6), (32, 32)]
    back = [read_shard(tmp_path / f"a{i}.parquet") for i in range(3)]
    order = np.concatenate([b["n_photons"] for b in back])
    want = np.concatenate([np.arange(g * 32, min(230, g * 32 + 32)) for i in range(3) for g in range(i, 8, 3)])
    np.testing.assert_array_equal(order, want)
    for b in back:
        i = b["n_photons"]
        for c in ("distance", "flux", "valid", "radius"):
            np.testing.assert_array_equal(b[c], rows[c][i].astype(b[c].dtype))


def test_an_error_in_any_file_leaves_no_file(tmp_path):
    rows = random_rows(100, 5, seed=1)
    bad = dict(rows)
    bad["gt"] = np.zeros((100, 2))                       # wrong width: the writer of its file fails
    with pytest.raises(ValueError, match="shard column gt"):
        with ParallelShardWriter([tmp_path / f"p{i}.parquet" for i in range(2)], 5, row_group_rows=16) as w:
            w.write({c: v[:40] for c, v in rows.items()})
            w.write({c: v[40:] for c, v in bad.items()})
            w.write({c: v[40:] for c, v in rows.items()})
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(KeyError):                        # an error in the caller's loop: nothing either
        with ParallelShardWriter([tmp_path / f"q{i}.parquet" for i in range(2)], 5, row_group_rows=16) as w:
            w.write({c: v[:40] for c, v in rows.items()})
            raise KeyError("stop")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not __import__("torch").cuda.is_available(), reason="no CUDA device"))])
def test_streamed_neighbourhoods_equal_the_one_shot_rows(device):
    """Five chunks (on CUDA: five pinned asynchronous copies, each yielded after its event) give
    the rows of one chunk."""
    from dpm_core.io.shards import block_columns
    from dpm_core.nn.features import neighbourhood_chunks, neighbourhood_rows
    from dpm_core.photons import PhotonSet

    g = np.random.default_rng(0)
    n = 3000
    photons = PhotonSet(np.stack([g.random(n), np.zeros(n), g.random(n)], 1).astype(np.float32),
                        np.tile(np.float32([0, 1, 0]), (n, 1)), g.random((n, 3)).astype(np.float32),
                        np.tile(np.float32([0, 1, 0]), (n, 1)), n_emitted=n)
    q = 300
    pos = np.stack([g.random(q), np.zeros(q), g.random(q)], 1).astype(np.float32)
    nrm = np.tile(np.float32([0, 1, 0]), (q, 1))
    ang = g.uniform(0, 2 * math.pi, q).astype(np.float32)
    whole = neighbourhood_rows(pos, nrm, photons, 40, ang, device=device)
    parts = list(neighbourhood_chunks(pos, nrm, photons, 40, ang, chunk_rows=70, device=device))
    assert [(a, b) for a, b, _ in parts] == [(0, 70), (70, 140), (140, 210), (210, 280), (280, 300)]
    for c in ("valid", "radius") + block_columns(40):
        np.testing.assert_array_equal(np.concatenate([p[c] for _, _, p in parts]), whole[c])
