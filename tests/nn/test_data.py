"""The streaming dataset: rank x worker split, equal batch counts, resume, errors, K re-taking."""

import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "io"))
from test_shards import random_rows  # noqa: E402  (one row generator for both format and loader tests)

from dpm_core.errors import ArtifactError
from dpm_core.io.shards import ShardWriter, read_shard
from dpm_core.nn.batch import PackedBatch, ShardBatch, packed_layout
from dpm_core.nn.data import ShardDataset, ShardLoader
from dpm_core.nn.features import retake_k

K_MAX = 6


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory):
    """3 files (100, 150, 134 rows) in uneven row groups (13, 29, 40 rows); row id in n_photons."""
    d = tmp_path_factory.mktemp("shards")
    first = 0
    for i, (n, rg) in enumerate(((100, 13), (150, 29), (134, 40))):
        with ShardWriter(d / f"part-{i}.parquet", k_max=K_MAX, row_group_rows=rg) as w:
            w.write(random_rows(n, K_MAX, seed=i, first_id=first))
        first += n
    return d  # 384 rows


def ids(batches):
    return [b.n_photons.long().tolist() for b in batches]


def _epoch(d, rank, world, workers, batch=8, epoch=0, **kw):
    ds = ShardDataset(d, batch, k=(2, K_MAX), seed=3, rank=rank, world_size=world, shuffle_rows=50, **kw)
    loader = ShardLoader(ds, num_workers=workers)
    ds.epoch = epoch
    return [b.to("cpu") for b in loader], ds


def test_every_row_once_per_epoch_over_2_ranks_x_2_workers(shard_dir):
    # 384 rows = 2 ranks x 2 workers x 12 batches x 8: nothing is left out
    per_rank = [_epoch(shard_dir, r, 2, 2)[0] for r in range(2)]
    assert [len(b) for b in per_rank] == [24, 24]
    seen = sorted(i for b in per_rank for row in ids(b) for i in row)
    assert seen == list(range(384))
    # K drawn per step is the same on both ranks, and within a batch for every row
    assert [b.k for b in per_rank[0]] == [b.k for b in per_rank[1]]
    assert len({b.k for b in per_rank[0]}) > 1
    for b in per_rank[0]:
        assert b.features.shape == (8, b.k, 9) and b.mask.shape == (8, b.k) and b.flux.shape == (8, b.k, 3)


def test_uneven_rows_give_equal_counts_and_no_duplicates(shard_dir):
    # batch 10: 384 // (3 ranks x 2 workers x 10) = 6 batches per worker, 24 rows left out
    per_rank = [_epoch(shard_dir, r, 3, 2, batch=10)[0] for r in range(3)]
    assert [len(b) for b in per_rank] == [12, 12, 12]
    seen = [i for b in per_rank for row in ids(b) for i in row]
    assert len(seen) == len(set(seen)) == 360


def test_epochs_reshuffle(shard_dir):
    a = ids(_epoch(shard_dir, 0, 1, 0, epoch=0)[0])
    b = ids(_epoch(shard_dir, 0, 1, 0, epoch=1)[0])
    assert sorted(sum(a, [])) == sorted(sum(b, [])) and a != b


@pytest.mark.parametrize("workers", [0, 2])
def test_save_restore_gives_the_identical_continuation(shard_dir, workers):
    full, _ = _epoch(shard_dir, 1, 2, workers)
    ds = ShardDataset(shard_dir, 8, k=(2, K_MAX), seed=3, rank=1, world_size=2, shuffle_rows=50)
    loader = ShardLoader(ds, num_workers=workers)
    head = []
    for b in loader:
        head.append(b.to("cpu"))
        if len(head) == 7:
            break
    state = loader.state_dict()
    assert state["position"] == 7
    ds2 = ShardDataset(shard_dir, 8, k=(2, K_MAX), seed=3, rank=1, world_size=2, shuffle_rows=50)
    loader2 = ShardLoader(ds2, num_workers=workers)
    loader2.load_state_dict(state)
    rest = [b.to("cpu") for b in loader2]
    assert len(head) + len(rest) == len(full)
    for got, want in zip(head + rest, full):
        assert got.k == want.k
        torch.testing.assert_close(got.features, want.features, atol=0, rtol=0)
        torch.testing.assert_close(got.n_photons, want.n_photons, atol=0, rtol=0)
    assert loader2.state_dict()["epoch"] == 1 and loader2.state_dict()["position"] == 0


def test_batch_is_the_retaken_stored_rows(shard_dir):
    ds = ShardDataset(shard_dir / "part-0.parquet", 10, k=4, shuffle=False)
    packed = next(iter(ds))
    assert isinstance(packed, PackedBatch) and packed.data.dtype == torch.uint8 and packed.data.dim() == 1
    b = packed.to("cpu")
    rows = random_rows(100, K_MAX, seed=0)
    t = {c: torch.from_numpy(np.asarray(rows[c])[:10]) for c in ("features", "flux", "distance", "valid", "radius")}
    feats, flux, mask, r = retake_k(t["features"], t["flux"], t["distance"], t["valid"], t["radius"],
                                    torch.full((10,), 20000.0, dtype=torch.float64), 4)
    assert isinstance(b, ShardBatch) and b.k == 4
    torch.testing.assert_close(b.features, feats)
    torch.testing.assert_close(b.mask, mask)
    torch.testing.assert_close(b.radius, r)
    assert b.n_emitted.dtype == torch.float64 and (b.n_emitted == 20000).all()
    assert (b.features[~b.mask] == 0).all() and (b.flux[~b.mask] == 0).all()
    c = b.to("cpu")
    assert c is not b and c.k == b.k


def test_bad_shards_name_the_file(shard_dir, tmp_path):
    good = shard_dir / "part-0.parquet"
    (tmp_path / "a.parquet").write_bytes(good.read_bytes()[:-100])
    with pytest.raises(ArtifactError, match=r"a\.parquet: not a readable"):
        ShardDataset(tmp_path, 8)
    (tmp_path / "a.parquet").unlink()
    t = pq.read_table(good)
    pq.write_table(t.drop_columns(["nbr_0_6"]), tmp_path / "b.parquet")
    with pytest.raises(ArtifactError, match=r"b\.parquet: "):
        ShardDataset(tmp_path, 8)
    (tmp_path / "b.parquet").unlink()
    m = {k.decode(): v.decode() for k, v in t.schema.metadata.items()}
    pq.write_table(t.replace_schema_metadata({**m, "schema_version": "99"}), tmp_path / "c.parquet")
    with pytest.raises(ArtifactError, match=r"c\.parquet: metadata\.schema_version"):
        ShardDataset([shard_dir / "part-1.parquet", tmp_path / "c.parquet"], 8)
    with pytest.raises(ValueError, match="K_max"):
        ShardDataset(shard_dir, 8, k=K_MAX + 1)


def test_worker_ring_batches_carry_each_rows_own_bytes(shard_dir):
    """Every row of every batch out of the shared slot ring (2 workers, 1 batch prefetched, 3
    slots each, reused ~8 times) is that row's stored data: a slot refilled before it was copied
    out would put another batch's rows under these ids."""
    stored = {c: np.concatenate([read_shard(shard_dir / f"part-{i}.parquet")[c] for i in range(3)])
              for c in ("distance", "flux", "features", "valid", "albedo", "gt")}
    ds = ShardDataset(shard_dir, 8, k=(2, K_MAX), seed=3, shuffle_rows=50)
    seen = []
    for packed in ShardLoader(ds, num_workers=2, prefetch_factor=1, pin_memory=False):
        assert isinstance(packed, PackedBatch)
        b = packed.to("cpu")
        i = b.n_photons.long().numpy()
        seen += i.tolist()
        k = b.k
        np.testing.assert_array_equal(b.flux.numpy(), np.where(b.mask.numpy()[..., None], stored["flux"][i, :k], 0))
        np.testing.assert_array_equal(b.albedo.numpy(), stored["albedo"][i].astype(np.float32))
        np.testing.assert_array_equal(b.gt.numpy(), stored["gt"][i].astype(np.float32))
        np.testing.assert_array_equal(b.mask.numpy(), np.arange(k)[None] < np.minimum(stored["valid"][i], k)[:, None])
        full = stored["valid"][i] >= k
        np.testing.assert_array_equal(b.radius.numpy()[full], stored["distance"][i, k - 1][full])
    assert sorted(seen) == list(range(384))


def test_packed_batch_holds_only_the_k_records_of_its_step(shard_dir):
    ds = ShardDataset(shard_dir, 8, k=(2, K_MAX), seed=3, shuffle_rows=50)
    sizes = {b.k: b.data.numel() for b in ds}
    assert len(sizes) > 2
    for k, n in sizes.items():
        layout, total = packed_layout(8, k, K_MAX)
        assert n == total
        rec = sum(shape[1] for name, (_, _, shape) in layout.items() if name.startswith("nbr_"))
        assert rec == 28 * k                                # 28 bytes per neighbour taken, no more


def test_loader_with_a_device_yields_unpacked_batches(shard_dir):
    ds = ShardDataset(shard_dir, 8, k=3, seed=3, shuffle_rows=50)
    a = [b.to("cpu") for b in ShardLoader(ds)]
    ds2 = ShardDataset(shard_dir, 8, k=3, seed=3, shuffle_rows=50)
    b = list(ShardLoader(ds2, device="cpu"))
    assert all(isinstance(x, ShardBatch) for x in b) and len(a) == len(b) == 48
    for x, y in zip(a, b):
        torch.testing.assert_close(x.features, y.features, atol=0, rtol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_pinned_batches_unpack_on_cuda_as_on_the_cpu(shard_dir):
    ds = ShardDataset(shard_dir, 8, k=(2, K_MAX), seed=3, shuffle_rows=50, num_workers=2)
    for packed in ShardLoader(ds, pin_memory=True):
        assert packed.data.is_pinned()
        want, got = packed.to("cpu"), packed.to("cuda")
        assert got.features.is_cuda and got.k == want.k
        for f in ("features", "flux", "mask", "radius", "n_emitted", "n_photons", "albedo", "gt", "weight"):
            torch.testing.assert_close(getattr(got, f).cpu(), getattr(want, f), atol=0, rtol=0)


@pytest.mark.parametrize("workers", [0, 2])
def test_the_next_epoch_continues_the_same_workers_with_the_same_batches(shard_dir, workers):
    """One DataLoader iterator serves every epoch (no worker restart): epoch 1 after epoch 0, and
    epoch 1 after a resume at an odd step of epoch 0 (the workers then play shifted streams), are
    the batches a fresh loader gives for epoch 1; breaking out of an epoch and iterating again
    carries on at the next step."""
    want = [b for b in _epoch(shard_dir, 1, 2, workers, epoch=1)[0]]
    ds = ShardDataset(shard_dir, 8, k=(2, K_MAX), seed=3, rank=1, world_size=2, shuffle_rows=50)
    loader = ShardLoader(ds, num_workers=workers)
    loader.load_state_dict({"epoch": 0, "position": 7})
    first = []
    for b in loader:
        first.append(b)
        if len(first) == 3:
            break
    assert loader.state_dict()["position"] == 10
    first += list(loader)
    assert len(first) == len(loader) - 7
    assert (loader.state_dict()["epoch"], loader.state_dict()["position"]) == (1, 0)
    it = loader._live[0] if workers else None
    got = [b.to("cpu") for b in loader]
    assert workers == 0 or loader._live[0] is it                 # the same workers went on
    assert [b.k for b in got] == [b.k for b in want] and len(got) == len(want)
    for x, y in zip(got, want):
        torch.testing.assert_close(x.n_photons, y.n_photons, atol=0, rtol=0)
        torch.testing.assert_close(x.features, y.features, atol=0, rtol=0)
    loader.load_state_dict({"epoch": 1, "position": 5})           # a moved position: a fresh iterator
    again = [b.to("cpu") for b in loader]
    assert [b.n_photons.tolist() for b in again] == [b.n_photons.tolist() for b in want[5:]]
    loader.close()


def _packed(loader, n=None):
    """(k, the stored bytes of each section) of the loader's next batches (alignment padding
    between the sections is left as allocated, so it is not compared)."""
    out = []
    for b in loader:
        out.append((b.k, torch.cat([b.section(name).reshape(-1).view(torch.uint8)
                                    for name in packed_layout(b.batch_size, b.k, b.k_max)[0]])))
        if n is not None and len(out) == n:
            break
    return out


@pytest.fixture(scope="module")
def wide_shard_dir(tmp_path_factory):
    """K_max = 40 (neighbour blocks [0,16), [16,32), [32,40)): 2 files of 70 and 57 rows."""
    d = tmp_path_factory.mktemp("wide")
    for i, (n, rg) in enumerate(((70, 16), (57, 25))):
        with ShardWriter(d / f"part-{i}.parquet", k_max=40, row_group_rows=rg) as w:
            w.write(random_rows(n, 40, seed=10 + i, first_id=100 * i))
    return d


@pytest.mark.parametrize("wide,k,workers", [(False, (2, K_MAX), 0), (True, (5, 35), 0), (True, 20, 0),
                                            (False, (2, K_MAX), 2)])
def test_resident_batches_are_the_streamed_ones_byte_for_byte(shard_dir, wide_shard_dir, wide, k, workers):
    """ResidentShards serves the batches of the streaming loader with the same num_workers (none
    started): the same PackedBatch bytes, K and order on every rank, over two epochs (blocks cut
    at the largest K and at each batch's K)."""
    d = wide_shard_dir if wide else shard_dir
    for rank in range(2):
        kw = dict(k=k, seed=5, rank=rank, world_size=2, shuffle_rows=24, num_workers=workers)
        streamed = ShardLoader(ShardDataset(d, 7, **kw), pin_memory=False)
        resident = ShardLoader(ShardDataset(d, 7, **kw), resident="cpu")
        for _ in range(2):
            a, b = _packed(streamed), _packed(resident)
            assert len(a) == len(b) == len(streamed) > 0
            assert all(ka == kb and torch.equal(da, db) for (ka, da), (kb, db) in zip(a, b))
        one = next(iter(resident))
        assert one.data.device.type == "cpu" and isinstance(one.to("cpu"), ShardBatch)


@pytest.mark.parametrize("workers", [0, 2])
def test_resident_resumes_where_a_streamed_run_stopped(shard_dir, workers):
    """A resident loader resumes the position of a streaming one (and the other way round) with
    the batches an uninterrupted run would have given."""
    kw = dict(k=(2, K_MAX), seed=3, rank=1, world_size=2, shuffle_rows=50, num_workers=workers)
    full = _packed(ShardLoader(ShardDataset(shard_dir, 8, **kw), resident="cpu"))
    for first, then in (({"pin_memory": False}, {"resident": "cpu"}), ({"resident": "cpu"}, {"pin_memory": False})):
        loader = ShardLoader(ShardDataset(shard_dir, 8, **kw), **first)
        head = _packed(loader, 5)
        loader.close()
        loader2 = ShardLoader(ShardDataset(shard_dir, 8, **kw), **then)
        loader2.load_state_dict(loader.state_dict())
        rest = _packed(loader2)
        assert len(head) + len(rest) == len(full)
        assert all(ka == kb and torch.equal(da, db) for (ka, da), (kb, db) in zip(head + rest, full))


def test_resident_store_size(wide_shard_dir):
    from dpm_core.nn.resident import ResidentShards

    ds = ShardDataset(wide_shard_dir, 8, k=(5, 35))
    store = ResidentShards(ds, "cpu")
    # 127 rows x (52 bytes of per-row columns + 35 neighbour records of 28 bytes): the last block
    # [32, 40) is held cut at the largest K drawn
    assert store.store["nbr_32_40"].shape == (127, 3 * 28) and "nbr_0_16" in store.store
    assert ResidentShards.nbytes(ds) == 127 * (52 + 35 * 28)
    assert ResidentShards.nbytes(ds) == sum(t.numel() * t.element_size() for t in store.store.values())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_resident_on_cuda_gathers_the_same_batches(wide_shard_dir):
    kw = dict(k=(5, 35), seed=2, shuffle_rows=24)
    on_cpu = _packed(ShardLoader(ShardDataset(wide_shard_dir, 7, **kw), resident="cpu"))
    on_gpu = ShardLoader(ShardDataset(wide_shard_dir, 7, **kw), resident="cuda")
    got = _packed(on_gpu)
    assert next(iter(on_gpu)).data.is_cuda
    assert all(ka == kb and torch.equal(da.cpu(), db) for (ka, da), (kb, db) in zip(got, on_cpu))
