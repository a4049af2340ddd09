"""Training: the loss falls on a physical toy problem, resume continues the same loss curve, bad
batches are reported, and DDP over 2 gloo processes equals one process on the same global batch."""

from __future__ import annotations

import dataclasses
import math
import socket

import numpy as np
import pytest
import torch

from dpm_core.nn.checkpoint import load_training_state, save_checkpoint
from dpm_core.nn.batch import ShardBatch
from dpm_core.nn.models import build_model, preset
from dpm_core.nn.train import BadBatchError, Trainer, TrainConfig


def rows(batch: ShardBatch, sl) -> ShardBatch:
    """The rows ``sl`` of a batch (a DDP rank's slice of the global batch)."""
    return batch._map(lambda t: t[sl])


def flux_map(u, a=0.01):
    """The CONTRACT's flux channel: t(u) = (log(u+a) - log a) / (log(u+a) - log a + 1), to [-1, 1]."""
    t = (np.log(u + a) - np.log(a)) / (np.log(u + a) - np.log(a) + 1)
    return 2 * t - 1


def caustic_batch(rng, B=64, K=16, M=400, n_emitted=1e5):
    """Shading points at the origin of their tangent plane under a Gaussian caustic
    E(p) = E0 (c + exp(-|p - p0|^2 / 2 s^2)) (W/m^2). M photons per point are drawn with density
    proportional to E on the unit disk, each with flux I N / M (I = integral of E over the disk),
    so that 1/(N pi r^2) sum_{|p_i| <= r} Phi_i is the mean of E over the disk of radius r: the
    uniform-kernel PM estimate, biased by the caustic's curvature. Ground truth: E(0)."""
    feats, flux, radius, gt, albedo = [], [], [], [], []
    for _ in range(B):
        E0, c, s = 10 ** rng.uniform(-1, 1), rng.uniform(0.02, 0.5), rng.uniform(0.05, 0.4)
        p0 = rng.uniform(-0.3, 0.3, 2)
        colour = rng.uniform(0.3, 1.0, 3)

        def E(p):
            return E0 * (c + np.exp(-((p - p0) ** 2).sum(-1) / (2 * s * s)))

        q = rng.uniform(-1, 1, (40000, 2))
        q = q[(q**2).sum(1) <= 1]
        I = math.pi * E(q).mean()
        keep = rng.uniform(0, E0 * (c + 1), len(q)) < E(q)  # rejection sampling of the density
        p = q[keep][:M]
        d = np.sqrt((p**2).sum(1))
        near = np.argsort(d)[:K]
        r = d[near[-1]]
        wi = rng.normal(size=(K, 3))
        wi[:, 2] = np.abs(wi[:, 2])
        wi /= np.linalg.norm(wi, axis=1, keepdims=True)
        phi = np.outer(np.full(K, I * n_emitted / len(p)), colour)
        pos = np.concatenate([p[near] / r, np.zeros((K, 1))], 1)
        feats.append(np.concatenate([pos, wi, flux_map(phi)], 1))
        flux.append(phi)
        radius.append(r)
        a = rng.uniform(0.2, 0.9, 3)
        albedo.append(a)
        gt.append(a / math.pi * E(np.zeros(2)) * colour)
    t = lambda x, dt=torch.float32: torch.tensor(np.array(x), dtype=dt)  # noqa: E731
    return ShardBatch(t(feats), t(flux), torch.ones(B, K, dtype=torch.bool), t(radius),
                 torch.full((B,), n_emitted, dtype=torch.float64), torch.full((B,), float(M), dtype=torch.float64),
                 t(albedo), t(gt), torch.ones(B), K)


@pytest.fixture(scope="module")
def batches():
    rng = np.random.default_rng(0)
    return [caustic_batch(rng) for _ in range(6)]


class ListLoader:
    """A loader with a position (what ShardDataset.state_dict() records): batch i of a list."""

    def __init__(self, batches):
        self.batches, self.pos = batches, 0

    def next(self):
        b = self.batches[self.pos % len(self.batches)]
        self.pos += 1
        return b

    def state_dict(self):
        return {"pos": self.pos}

    def load_state_dict(self, s):
        self.pos = int(s["pos"])


def new_trainer(arch="dpm", lr=1e-3, seed=0, **kw):
    torch.manual_seed(seed)
    return Trainer(build_model(preset(arch, preprocessing="test")), TrainConfig(lr=lr, **kw))


@pytest.mark.parametrize("arch,lr", [("dpm", 1e-3), ("direct", 3e-3)])
def test_loss_decreases_on_a_physical_caustic(arch, lr):
    """The untrained DPM is the uniform-kernel PM estimate (w = 1), so ``before`` is PM's loss
    and DPM must learn a kernel that beats it; the direct baseline starts far worse."""
    rng = np.random.default_rng(0)
    small = [caustic_batch(rng, B=32) for _ in range(4)]
    tr = new_trainer(arch, lr=lr)
    before = tr.evaluate(small)
    for epoch in range(40):
        for b in small:
            tr.train_step(b)
    after = tr.evaluate(small)
    assert after < 0.9 * before, (before, after)


def test_resume_continues_the_same_loss_curve(batches, tmp_path):
    full, loader = new_trainer(), ListLoader(batches)
    ref = [full.train_step(loader.next()) for _ in range(8)]

    first, loader = new_trainer(), ListLoader(batches)
    head = [first.train_step(loader.next()) for _ in range(4)]
    path = save_checkpoint(tmp_path / "ckpt.safetensors", first.model, first.model.cfg, first.step,
                           train_state={**first.state_dict(), "loader": loader.state_dict()})
    del first
    resumed, loader = new_trainer(seed=123), ListLoader(batches)  # other init: all must come from the file
    state = load_training_state(path, resumed.model)
    resumed.load_state_dict(state)
    loader.load_state_dict(state["loader"])
    tail = [resumed.train_step(loader.next()) for _ in range(4)]
    assert resumed.step == 8
    assert head + tail == ref  # bitwise on the CPU


def test_nan_in_a_batch_is_reported_not_trained_on(batches):
    tr = new_trainer()
    before = [p.detach().clone() for p in tr.model.parameters()]
    bad = dataclasses.replace(batches[0], flux=batches[0].flux.clone())
    bad.flux[3, 5, 1] = float("nan")
    with pytest.raises(BadBatchError, match=r"shard part-7 row 64: step 1: flux: NaN or inf"):
        tr.train_step(bad, where="shard part-7 row 64")
    bad = dataclasses.replace(batches[0], gt=batches[0].gt.clone())
    bad.gt[0, 0] = float("inf")
    skip = new_trainer(on_bad_batch="skip")
    assert skip.train_step(bad) is None and skip.skipped == 1 and skip.step == 0
    for tr_ in (tr, skip):
        assert all(torch.equal(a, b) for a, b in zip(before, tr_.model.parameters()))
    # NaN in a padded photon row is not an error: it never reaches the network or the sum
    pad = dataclasses.replace(batches[0], mask=batches[0].mask.clone(), features=batches[0].features.clone())
    pad.mask[:, -1] = False
    pad.features[:, -1] = float("nan")
    assert math.isfinite(tr.train_step(pad))


# ------------------------------------------------------------------------------------ DDP


def _ddp_worker(rank, world, port, batches, steps, out):
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        torch.set_num_threads(1)
        tr = new_trainer()
        tr.model = torch.nn.parallel.DistributedDataParallel(tr.model)  # the same parameters: Adam keeps them
        losses = []
        for i in range(steps):
            b = batches[i % len(batches)]
            n = b.gt.shape[0] // world
            losses.append(tr.train_step(rows(b, slice(rank * n, (rank + 1) * n))))
        losses.append(tr.evaluate([rows(b, slice(rank, None, world)) for b in batches]))
        if rank == 0:
            out.put(losses)
        # NaN in rank 1's slice only: every rank stops (error) or skips (skip) on the same step,
        # and none is left waiting in a collective
        b = batches[0]
        n = b.gt.shape[0] // world
        mine = rows(b, slice(rank * n, (rank + 1) * n))
        if rank == 1:
            mine = dataclasses.replace(mine, flux=mine.flux.clone())
            mine.flux[0, 0, 0] = float("nan")
        tr.submit(mine, where=f"rank {rank}")
        tr.submit(rows(batches[1], slice(rank * n, (rank + 1) * n)))
        try:
            tr.flush()
            msg = None
        except BadBatchError as e:
            msg = str(e)
        tr.cfg.on_bad_batch = "skip"
        tr.submit(mine)
        after = tr.flush() + [tr.train_step(rows(batches[2], slice(rank * n, (rank + 1) * n)))]
        out.put((rank, msg, tr.step, tr.skipped, after))
        dist.barrier()  # no rank leaves (or hangs) before the others finish the epoch
    finally:
        dist.destroy_process_group()


def test_ddp_two_processes_match_one(batches):
    import torch.multiprocessing as mp

    steps = 6
    torch.set_num_threads(1)
    single = new_trainer()
    ref = [single.train_step(batches[i % len(batches)]) for i in range(steps)] + [single.evaluate(batches)]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.get_context("spawn")
    q = ctx.SimpleQueue()
    mp.start_processes(_ddp_worker, args=(2, port, batches, steps, q), nprocs=2, join=True, start_method="spawn")
    got = q.get()
    np.testing.assert_allclose(got, ref, rtol=2e-5)
    bad = dict((r[0], r[1:]) for r in (q.get(), q.get()))
    assert bad[1][0] == f"rank 1: step {steps + 1}: flux: NaN or inf in the input; not trained on"
    assert bad[0][0] == f"rank 0: step {steps + 1}: another rank: NaN or inf in the input; not trained on"
    assert bad[0][1:] == bad[1][1:] and bad[0][1] == steps + 1 and bad[0][2] == 1  # the same steps and skips
    assert len(bad[0][3]) == 1 and math.isfinite(bad[0][3][0])


# ------------------------------------------------------------------------------- the stage


def _stage_cfg(out, *overrides):
    """The composed, validated config of ``python -m pipeline.train <overrides>``."""
    from hydra import compose, initialize_config_dir

    from pipeline import config
    from pipeline.stage import CONF_DIR, register_configs

    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=[f"paths.out={out}", "device=cpu", *overrides])
    return config.validate(cfg)


def _write_shards(root, K=16):
    shards = pytest.importorskip("dpm_core.io.shards")
    rng = np.random.default_rng(5)
    for split, files in (("train", 2), ("val", 1)):
        for i in range(files):
            b = caustic_batch(rng, B=48, K=K)
            n = len(b.radius)
            dist = np.linalg.norm(b.features[:, :, :3].numpy(), axis=-1) * b.radius.numpy()[:, None]
            with shards.ShardWriter(root / "shards" / split / f"part-{i}.parquet", k_max=K, row_group_rows=16) as w:
                w.write({"scene_id": np.array([f"s{i}"] * n), "pixel": np.zeros((n, 2), np.int32),
                         "photon_set": np.array(["p.parquet"] * n), "role": np.array([split] * n),
                         "n_emitted": b.n_emitted.numpy().astype(np.int64),
                         "n_photons": b.n_photons.numpy().astype(np.int64), "radius": b.radius.numpy(),
                         "valid": np.full(n, K, np.int32), "distance": dist.astype(np.float32),
                         "features": b.features.numpy().astype(np.float16), "flux": b.flux.numpy(),
                         "albedo": b.albedo.numpy(), "normal": np.tile([0, 0, 1.0], (n, 1)),
                         "position": np.zeros((n, 3)), "gt": b.gt.numpy(), "weight": np.ones(n, np.float32),
                         "angle": np.zeros(n, np.float32)})


def _log(d):
    import csv

    with open(d / "train_log.csv") as f:
        return list(csv.DictReader(f))


def test_stage_trains_resumes_and_refuses_another_architecture(tmp_path):
    pytest.importorskip("dpm_core.nn.data")
    from dpm_core.errors import ArtifactError
    from dpm_core.nn.checkpoint import load_model
    from pipeline import train as stage

    _write_shards(tmp_path)
    common = ["k=16", "train.batch_size=32", "train.log_every=1", "train.checkpoint_every=2", "train.lr=1e-3"]
    stage.run(_stage_cfg(tmp_path, *common, "train.epochs=2"))
    d = tmp_path / "models" / "dpm_k16"
    for f in ("model.safetensors", "checkpoint.state.pt", "train_log.csv", "loss_curve.png", "_manifest.json"):
        assert (d / f).is_file(), f
    rows = _log(d)
    assert [r["val_loss"] != "" for r in rows].count(True) == 2  # one validation per epoch
    model, header = load_model(d / "model.safetensors")
    assert header["step"] == int(rows[-1]["step"]) and header["preprocessing"].startswith("dpm-features/flux_a=0.01/")

    # "killed" after 2 epochs, resumed to 3: the same curve as a run of 3 epochs from scratch
    stage.run(_stage_cfg(tmp_path, *common, "train.epochs=3"))
    other = tmp_path / "fresh"
    other.mkdir()
    (other / "shards").symlink_to(tmp_path / "shards")
    stage.run(_stage_cfg(other, *common, "train.epochs=3"))
    a, b = _log(d), _log(other / "models" / "dpm_k16")
    assert [r["train_loss"] for r in a] == [r["train_loss"] for r in b]
    assert [r["val_loss"] for r in a] == [r["val_loss"] for r in b]
    # stopped mid-epoch (step 4 of 3-step epochs), resumed: the same training losses
    mid = tmp_path / "mid"
    mid.mkdir()
    (mid / "shards").symlink_to(tmp_path / "shards")
    stage.run(_stage_cfg(mid, *common, "train.epochs=3", "train.max_steps=4"))
    stage.run(_stage_cfg(mid, *common, "train.epochs=3"))
    c = _log(mid / "models" / "dpm_k16")
    assert [r["train_loss"] for r in c if r["train_loss"]] == [r["train_loss"] for r in b if r["train_loss"]]

    with pytest.raises(ArtifactError, match=r"checkpoint\.state\.pt: model\.arch: checkpoint has 'dpm'"):
        stage.run(_stage_cfg(tmp_path, *common, "model=dpm_l", "train.name=dpm_k16", "train.epochs=4"))

    # another learning rate under the same name: refused, the checkpoint kept byte for byte;
    # force=true starts over
    from pipeline.errors import UserError

    kept = {f: (d / f).read_bytes() for f in ("checkpoint.state.pt", "checkpoint.safetensors", "model.safetensors")}
    other_lr = [c for c in common if not c.startswith("train.lr")] + ["train.lr=2e-3", "train.epochs=4"]
    with pytest.raises(UserError, match=r"checkpoint\.state\.pt: config_hash: .*another configuration.*force=true"):
        stage.run(_stage_cfg(tmp_path, *other_lr))
    assert {f: (d / f).read_bytes() for f in kept} == kept
    stage.run(_stage_cfg(tmp_path, *other_lr, "force=true"))
    redone = _log(d)   # from step 1 again, and another curve after the first update
    assert int(redone[0]["step"]) == 1 and int(redone[-1]["step"]) == 12
    assert redone[0]["train_loss"] == a[0]["train_loss"] and redone[1]["train_loss"] != a[1]["train_loss"]


def _board(d):
    """The scalars TensorBoard shows for an event directory: {tag: [(step, value)]}, read with
    TensorBoard's own loader (which applies the purge of a restarted run)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(d), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _csv_curve(rows, col):
    return [(int(r["step"]), float(r[col])) for r in rows if r[col]]


def test_stage_mirrors_its_log_to_tensorboard_across_a_resume_and_a_restart(tmp_path, monkeypatch):
    """train.tensorboard=true: TensorBoard shows train_log.csv's curve (train and validation loss
    at the same steps, float32), after a resume (the killed run's events past its checkpoint are
    hidden, so a step is never shown twice) and after force=true (the old run's are hidden);
    without the package, the config is refused naming the key."""
    pytest.importorskip("dpm_core.nn.data")
    import sys

    from pipeline import train as stage
    from pipeline.errors import UserError

    _write_shards(tmp_path)
    common = ["k=16", "train.batch_size=32", "train.log_every=1", "train.checkpoint_every=2", "train.lr=1e-3",
              "train.tensorboard=true"]
    d = tmp_path / "models" / "dpm_k16"

    def same(rows):
        board = _board(d / "tensorboard")
        assert set(board) == {"loss/train", "loss/val", "points_per_s"}
        for tag, col in (("loss/train", "train_loss"), ("loss/val", "val_loss")):
            want = _csv_curve(rows, col)
            assert [s for s, _ in board[tag]] == [s for s, _ in want], tag
            np.testing.assert_allclose([v for _, v in board[tag]], [v for _, v in want], rtol=1e-6)
        assert [s for s, _ in board["points_per_s"]] == [s for s, _ in _csv_curve(rows, "train_loss")]

    stage.run(_stage_cfg(tmp_path, *common, "train.epochs=1", "train.max_steps=4"))   # stops mid-epoch 2
    # the "killed" run had logged steps past its last checkpoint (step 4): add two such events by
    # hand, with values no run produced, as a kill between a log row and the next checkpoint leaves
    from torch.utils.tensorboard import SummaryWriter

    with SummaryWriter(str(d / "tensorboard")) as w:
        w.add_scalar("loss/train", 123.0, 5)
        w.add_scalar("loss/train", 456.0, 6)
    stage.run(_stage_cfg(tmp_path, *common, "train.epochs=3"))
    rows = _log(d)
    assert int(rows[-1]["step"]) == 9 and [int(r["step"]) for r in rows if r["train_loss"]] == list(range(1, 10))
    same(rows)

    stage.run(_stage_cfg(tmp_path, *[c for c in common if "lr" not in c], "train.lr=2e-3", "train.epochs=1",
                         "force=true"))
    same(_log(d))   # 3 steps of another run: nothing of the first one shows
    assert len(_board(d / "tensorboard")["loss/train"]) == 3

    monkeypatch.setitem(sys.modules, "tensorboard", None)   # the package missing: `import tensorboard` fails
    with pytest.raises(UserError, match=r"^train\.tensorboard: needs the tensorboard package"):
        _stage_cfg(tmp_path, *common)


def test_stage_fine_tunes_from_weights_of_the_same_architecture_only(tmp_path):
    """train.init: the run starts from the file's weights (with lr ~ 0 they come out unchanged,
    while a run from random weights does not), at another K than they were trained at; weights
    of another architecture are refused naming the file and the field, a missing file at start-up."""
    pytest.importorskip("dpm_core.nn.data")
    from dpm_core.errors import ArtifactError
    from pipeline import train as stage
    from pipeline.errors import UserError
    from safetensors.torch import load_file

    _write_shards(tmp_path)
    common = ["train.batch_size=32", "train.log_every=1", "train.epochs=1"]
    stage.run(_stage_cfg(tmp_path, *common, "k=16", "train.lr=1e-2"))
    src = tmp_path / "models" / "dpm_k16" / "model.safetensors"
    trained = load_file(src)
    for name, init in (("tuned", [f"train.init={src}"]), ("scratch", [])):
        stage.run(_stage_cfg(tmp_path, *common, "k=8", "train.lr=1e-12", f"train.name={name}", *init))
    tuned = load_file(tmp_path / "models" / "tuned" / "model.safetensors")
    scratch = load_file(tmp_path / "models" / "scratch" / "model.safetensors")
    assert tuned.keys() == trained.keys()
    for key in trained:
        assert torch.allclose(tuned[key], trained[key], atol=1e-8, rtol=0), key
    assert any(not torch.allclose(scratch[key], trained[key], atol=1e-4) for key in trained)
    rows = _log(tmp_path / "models" / "tuned")
    assert float(rows[-1]["val_loss"]) < float(_log(tmp_path / "models" / "scratch")[-1]["val_loss"])

    with pytest.raises(ArtifactError, match=rf"{src.name}: model\.arch: checkpoint has 'dpm'"):
        stage.run(_stage_cfg(tmp_path, *common, "k=16", "model=direct", f"train.init={src}"))
    with pytest.raises(UserError, match=r"train\.init: .*nope\.safetensors: no such file"):
        _stage_cfg(tmp_path, *common, "k=16", f"train.init={tmp_path / 'nope.safetensors'}")


def test_stage_queues_steps_between_log_rows_and_stops_at_a_bad_batch(tmp_path):
    """train.log_every=3: the steps between rows are read back once, and each row is the mean of
    the same per-step losses as a run that reads every step; a NaN in a shard row stops the run
    naming the epoch and batch (or, with on_bad_batch=skip, is counted and left out)."""
    pytest.importorskip("dpm_core.nn.data")
    import json

    from pipeline import train as stage

    _write_shards(tmp_path)
    common = ["k=16", "train.batch_size=16", "train.lr=1e-3", "train.epochs=2", "train.checkpoint_every=4"]
    every = tmp_path / "every"
    every.mkdir()
    (every / "shards").symlink_to(tmp_path / "shards")
    stage.run(_stage_cfg(every, *common, "train.log_every=1"))
    stage.run(_stage_cfg(tmp_path, *common, "train.log_every=3"))
    per_step = [float(r["train_loss"]) for r in _log(every / "models" / "dpm_k16") if r["train_loss"]]
    rows = _log(tmp_path / "models" / "dpm_k16")
    trained = [(int(r["step"]), float(r["train_loss"])) for r in rows if r["train_loss"]]
    assert len(per_step) == 12 and [s for s, _ in trained] == [3, 6, 9, 12]
    for s, v in trained:
        assert v == pytest.approx(sum(per_step[s - 3:s]) / 3, rel=1e-6)

    # NaN in the ground truth of one training row (the second file's rows come in some batch)
    bad = tmp_path / "bad"
    (bad / "shards").mkdir(parents=True)
    for split in ("train", "val"):
        (bad / "shards" / split).mkdir()
        for f in (tmp_path / "shards" / split).glob("*.parquet"):
            (bad / "shards" / split / f.name).symlink_to(f)
    import pyarrow.parquet as pq

    f = bad / "shards" / "train" / "part-1.parquet"
    table = pq.read_table(f.resolve())
    gt = table.column("gt").to_pylist()
    gt[5] = [float("nan")] * 3
    f.unlink()
    idx = table.schema.get_field_index("gt")
    pq.write_table(table.set_column(idx, table.schema.field(idx), pa_array(gt, table.schema.field(idx).type)), f)
    with pytest.raises(BadBatchError, match=r"shards/train: epoch 0 batch \d+: step \d+: gt: NaN or inf"):
        stage.run(_stage_cfg(bad, *common, "train.log_every=3"))
    stage.run(_stage_cfg(bad, *common, "train.log_every=3", "train.on_bad_batch=skip", "force=true"))
    manifest = json.loads((bad / "models" / "dpm_k16" / "_manifest.json").read_text())
    assert manifest["skipped_batches"] == 2 and manifest["steps"] == 10  # one bad batch per epoch


def pa_array(values, type_):
    import pyarrow as pa

    return pa.array(values, type=type_)


def test_stage_with_resident_shards_trains_the_same_model(tmp_path):
    """train.resident=true (rows held on the device, here the CPU) trains through the same batches
    as streaming: the same loss curve and weights bit for bit, with loader workers too."""
    pytest.importorskip("dpm_core.nn.data")
    from pipeline import train as stage
    from safetensors.torch import load_file

    _write_shards(tmp_path)
    common = ["model=dpm_any_k", "model.k_range=[4,16]", "train.batch_size=32", "train.log_every=1", "train.epochs=2",
              "train.num_workers=1"]
    for name, flag in (("streamed", "false"), ("resident", "true")):   # the same model name: the same init
        (tmp_path / name).mkdir()
        (tmp_path / name / "shards").symlink_to(tmp_path / "shards")
        stage.run(_stage_cfg(tmp_path / name, *common, f"train.resident={flag}"))
    a, b = (tmp_path / n / "models" / "dpm_k4-16" for n in ("streamed", "resident"))
    assert [r["train_loss"] for r in _log(a)] == [r["train_loss"] for r in _log(b)]
    assert [r["val_loss"] for r in _log(a)] == [r["val_loss"] for r in _log(b)]
    wa, wb = load_file(a / "model.safetensors"), load_file(b / "model.safetensors")
    assert wa.keys() == wb.keys() and all(torch.equal(wa[n], wb[n]) for n in wa)
