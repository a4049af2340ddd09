"""Stage ``train``: fit a DPM network (or the direct baseline) on the training shards.

Reads ``<out>/shards/train/*.parquet`` and ``<out>/shards/val/*.parquet`` (stage ``shard``)
through ``dpm_core.nn.data.ShardDataset``; trains with Adam on the mu-law tone-mapped radiance
loss (``dpm_core.nn.train``), validates on the held-out scenes after every epoch and writes
``<out>/models/<name>/``:

    model.safetensors          final weights + JSON header (arch config, preprocessing, step)
    checkpoint.safetensors     latest checkpoint (every train.checkpoint_every steps) and its
    checkpoint.state.pt        optimizer state, loader position and loss history (resume)
    train_log.csv              step, epoch, train_loss, val_loss, points_per_s, wall_s
    loss_curve.png             train and validation loss against steps
    tensorboard/               with train.tensorboard=true: the same rows as TensorBoard events
    _manifest.json             written last

A killed run restarts from ``checkpoint.state.pt`` and continues the same loss curve (the loader
resumes at the next batch); a checkpoint from another configuration is refused, never replaced
unasked; ``force=true`` starts over. ``train.init=<model.safetensors>`` starts
from trained weights of the same architecture instead of random ones (fine-tuning). Usage::

    python -m pipeline.train model=dpm k=50
    python -m pipeline.train model=dpm k=500 train.init=data/models/dpm_k50_l2/model.safetensors
    python -m pipeline.train -m model=dpm,dpm_l,direct k=50           # a sweep
    torchrun --standalone --nproc_per_node=8 -m pipeline.train model=dpm_l k=500   # DDP

Under torchrun every rank reads its own slice of each global batch (``train.batch_size`` is the
global batch) and rank 0 writes the files.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections import Counter
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from dpm_core.nn.checkpoint import load_checkpoint, load_training_state, save_checkpoint, state_path
from dpm_core.nn.models import ModelConfig, build_model
from dpm_core.nn.train import Trainer, TrainConfig
from .artifacts import file_hash, read_json, write_text_atomic
from .errors import UserError
from .stage import Stage, derive_seed, entry_point, log, stage_device

NAME = "train"
LOG_COLUMNS = ("step", "epoch", "train_loss", "val_loss", "points_per_s", "wall_s")
# Not in the hash: they do not change the loss curve (epochs/max_steps only say where it stops, so a
# run with more epochs resumes the checkpoint of a shorter one).
# cuda_graphs replays the same kernels; resident serves the same batches (dpm_core.nn.resident).
# init is hashed by its file's content instead of its name.
_UNHASHED = ("checkpoint_every", "log_every", "progress", "name", "num_workers", "epochs", "max_steps",
             "time_budget_s", "cuda_graphs", "init", "resident", "tensorboard")


class ModelStage(Stage):
    """A Stage whose manifest lives in the model's folder (a sweep trains several models)."""

    model_dir: Path = None

    @property
    def stage_dir(self) -> Path:
        return self.model_dir


def _k(cfg: DictConfig):
    """The K of training: the model's k_range (any-K networks) or the top-level ``k``."""
    k = cfg.model.get("k_range") or cfg.get("k")
    if k is None:
        raise UserError("k: missing (pass k=50, or a model with k_range)")
    if OmegaConf.is_list(k) or isinstance(k, (list, tuple)):
        return (int(k[0]), int(k[1]))
    return int(k)


def model_config(cfg: DictConfig, preprocessing: str) -> ModelConfig:
    m = OmegaConf.to_container(cfg.model, resolve=True)
    m.pop("k_range", None)  # a training setting kept beside the model it belongs to
    return ModelConfig(**{**m, "preprocessing": preprocessing})  # checked by config.validate


def preprocessing_version(info) -> str:
    """What the network's input depends on: the feature constants the shards were made with
    (``dpm_core.nn.features``: the flux constant a and the channel layout), not how they are
    stored, so a new storage schema keeps its models valid."""
    m = info.metadata
    return f"dpm-features/flux_a={m.get('flux_a')}/{m.get('channels')}"


def _distributed(device: str) -> tuple[int, int, str]:
    """(rank, world size, device) under torchrun (WORLD_SIZE > 1), else (0, 1, device)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1, device
    import torch.distributed as dist

    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device.startswith("cuda"):
        torch.cuda.set_device(local)
        device = f"cuda:{local}"
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return dist.get_rank(), world, device


def _datasets(cfg, shards: Path, k, world: int, rank: int):
    from dpm_core.nn.data import ShardDataset

    t = cfg.train
    if int(t.batch_size) % world:
        raise UserError(f"train.batch_size: {t.batch_size} must be divisible by the {world} DDP ranks")
    per_rank = int(t.batch_size) // world
    out = []
    for split, shuffle in (("train", True), ("val", False)):
        d = shards / split
        if not d.is_dir() or not any(d.glob("*.parquet")):
            raise UserError(_no_shards(shards, split))
        try:   # a K beyond the shards' k_max: the dataset says so
            ds = ShardDataset(d, per_rank, k, seed=derive_seed(cfg.seed, NAME, split), shuffle=shuffle,
                              rank=rank, world_size=world, num_workers=int(t.num_workers))
        except ValueError as e:
            raise UserError(f"{d}: {e}") from None
        if len(ds) == 0 and split == "val":  # few held-out rows: smaller batches, all of them used
            ds = ShardDataset(d, max(1, ds.rows // world), k, seed=ds.seed, shuffle=False, rank=rank,
                              world_size=world, num_workers=0)
        if len(ds) == 0:
            raise UserError(f"train.batch_size: {t.batch_size} is more than the {ds.rows} rows of {d}")
        out.append(ds)
    return out


def _no_shards(shards: Path, split: str) -> str:
    """Why ``shards/<split>`` is empty: the shard stage has not run, or put no scene there."""
    man = read_json(shards.parent / "stages" / "shard" / "_manifest.json")
    if not man:
        return f"{shards / split}: no shard files (run the shard stage first)"
    n = Counter(rec.get("split") for rec in (man.get("scenes") or {}).values())
    return (f"{shards / split}: no shard files: the shard stage put {n['train']} scenes in train, {n['val']} in val "
            f"and {n['test']} in test (shard.split, by a hash of the scene id; hand-authored scenes are test "
            "only): use more scenes (procedural.count) or other shard.split fractions")


def run(cfg: DictConfig) -> None:
    from dpm_core.nn.data import ShardLoader

    device = stage_device(cfg)
    rank, world, device = _distributed(device)
    t, k = cfg.train, _k(cfg)
    arch = cfg.model.arch
    name = t.name or (f"{arch}_k{k}" if isinstance(k, int) else f"{arch}_k{k[0]}-{k[1]}")
    out = Path(str(cfg.paths.out)).expanduser().resolve()
    train_ds, val_ds = _datasets(cfg, out / "shards", k, world, rank)
    mcfg = model_config(cfg, preprocessing_version(train_ds.infos[0]))
    tcfg = TrainConfig(lr=float(t.lr), loss=str(t.loss), mu=float(t.mu), grad_clip=t.grad_clip,
                       amp=_auto(t.amp, device), on_bad_batch=str(t.on_bad_batch),
                       compile=_auto(t.compile, device), cuda_graphs=_auto(t.cuda_graphs, device) and world == 1)
    hashed = {"model": mcfg.to_dict(), "k": k, "seed": int(cfg.seed), "world_size": world,
              "train": {key: v for key, v in OmegaConf.to_container(t, resolve=True).items() if key not in _UNHASHED},
              "shards": [[str(f.relative_to(out)), f.stat().st_size] for f in train_ds.files + val_ds.files]}
    init = None if t.init is None else Path(str(t.init)).expanduser()
    if init is not None:  # only when set: runs without it keep their hash (and their checkpoints)
        hashed["init"] = file_hash(init)   # the file's content, not its name
    stage = ModelStage(NAME, cfg, hashed, device=device)
    stage.model_dir = out / "models" / name
    final = stage.model_dir / "model.safetensors"
    done = read_json(stage.model_dir / "_manifest.json") or {}
    target = {"epochs": int(t.epochs), "max_steps": t.max_steps, "time_budget_s": t.time_budget_s}
    if not stage.force and done.get("config_hash") == stage.config_hash and done.get("target") == target \
            and final.is_file():
        log(NAME, f"{name}: up to date -> {final}")
        return

    torch.manual_seed(derive_seed(cfg.seed, NAME, name))  # the same initial weights on every rank
    model = build_model(mcfg)
    if init is not None:  # fine-tuning: refuses another architecture or preprocessing
        load_checkpoint(init, model, mcfg)
    trainer = Trainer(model.to(device), tcfg, device)
    resident = _resident(t, device, train_ds, val_ds)
    loader = ShardLoader(train_ds, pin_memory=device.startswith("cuda"), resident=resident)  # no host wait
    val_loader = ShardLoader(val_ds, resident=resident)
    history: list[list[float]] = []
    ckpt = stage.model_dir / "checkpoint.safetensors"
    if state_path(ckpt).is_file() and not stage.force:
        state = load_training_state(ckpt, model, mcfg, map_location=device)  # refuses another arch
        got = state["header"].get("config_hash")
        if got != stage.config_hash:  # hours of training: never replaced without being asked
            raise UserError(f"{state_path(ckpt)}: config_hash: the checkpoint is from another configuration "
                            f"({got}, this run {stage.config_hash}); force=true starts over and replaces it, "
                            f"train.name=<other> trains beside it")
        trainer.load_state_dict(state)
        loader.load_state_dict(state["loader"])
        history = [list(r) for r in state["history"]]
        log(NAME, f"{name}: resuming at step {trainer.step} (epoch {loader.state_dict()['epoch']})")
    if world > 1:
        trainer.model = torch.nn.parallel.DistributedDataParallel(trainer.model)  # Adam keeps the same tensors

    board = _Board(stage.model_dir / "tensorboard", history) if t.tensorboard and rank == 0 else None

    def record(row: list) -> None:   # a history row (LOG_COLUMNS), mirrored to TensorBoard
        history.append(row)
        if board:
            board.add(row)

    def checkpoint(path: Path, with_state: bool = True, **extra) -> None:
        if rank == 0:
            state = {**trainer.state_dict(), "loader": loader.state_dict(), "history": history} if with_state else None
            save_checkpoint(path, trainer.model, mcfg, trainer.step, config_hash=stage.config_hash,
                            train_state=state, **extra)

    try:
        _train_loop(cfg, stage, trainer, loader, val_loader, history, record, checkpoint, rank, name)
    finally:
        if board:
            board.close()
    val = next((r[3] for r in reversed(history) if not math.isnan(r[3])), math.nan)
    checkpoint(final, with_state=False, val_loss=val, k=list(k) if isinstance(k, tuple) else k)  # weights only: small, for inference and data/models/
    if rank == 0:
        _write_log(stage.model_dir, history)
        stage.finish(name=name, target=target, steps=trainer.step, val_loss=val, skipped_batches=trainer.skipped,
                     model=mcfg.to_dict(), world_size=world)
        log(NAME, f"{name}: {trainer.step} steps, val loss {val:.5g} -> {final}")
    if world > 1:
        torch.distributed.destroy_process_group()


def _train_loop(cfg, stage, trainer, loader, val_loader, history, record, checkpoint, rank, name) -> None:
    """Epochs until train.epochs (or train.max_steps): a CSV row (``record``) every train.log_every steps,
    validation and a checkpoint at each epoch end, a checkpoint every train.checkpoint_every.
    Steps are queued without waiting for the device (``Trainer.submit``) and read back
    (``Trainer.flush``, which raises for a bad batch) only where the loop needs the exact step
    count: at a log row, a checkpoint, the step limit, the time budget and the epoch end."""
    t = cfg.train
    max_steps = int(t.max_steps) if t.max_steps else None
    budget = float(t.time_budget_s) if t.time_budget_s else None   # wall seconds of this run
    log_every, ckpt_every = int(t.log_every), int(t.checkpoint_every)
    tty = sys.stderr.isatty() and bool(t.progress) and rank == 0
    wall0 = history[-1][5] if history else 0.0
    t0, points, losses = time.time(), 0, []
    bar = tqdm(total=max_steps or int(t.epochs) * len(loader), initial=trainer.step, desc=f"train {name}",
               unit="step", file=sys.stderr, disable=not tty, dynamic_ncols=True)
    over = lambda: budget is not None and time.time() - t0 >= budget  # noqa: E731
    stop = lambda: (max_steps and trainer.step >= max_steps) or over()  # noqa: E731
    device = trainer.device
    while loader.state_dict()["epoch"] < int(t.epochs) and not (max_steps and trainer.step >= max_steps) \
            and not over():
        epoch = loader.state_dict()["epoch"]
        for batch in loader:
            where = f"{stage.out / 'shards/train'}: epoch {epoch} batch {loader.state_dict()['position']}"
            trainer.submit(batch.to(device, non_blocking=True), where=where)
            points += len(batch.radius) * int(os.environ.get("WORLD_SIZE", "1"))
            s = trainer.step  # queued steps counted: a skipped one is taken back by flush
            if not (s % log_every == 0 or (ckpt_every and s % ckpt_every == 0) or stop()):
                continue
            done = trainer.flush()
            losses += done
            bar.update(len(done))
            if trainer.step % log_every == 0 and losses:
                el = time.time() - t0
                record([trainer.step, epoch, sum(losses) / len(losses), math.nan, points / el, wall0 + el])
                bar.set_postfix_str(f"loss {history[-1][2]:.4g}, {points / el:.3g} points/s")
                losses = []
            if ckpt_every and trainer.step % ckpt_every == 0:
                checkpoint(stage.model_dir / "checkpoint.safetensors")
            if stop():
                break
        done = trainer.flush()
        losses += done
        bar.update(len(done))
        val = trainer.evaluate(val_loader)
        el = time.time() - t0
        record([trainer.step, epoch, math.nan, val, points / max(el, 1e-9), wall0 + el])
        if not tty and rank == 0:
            log(NAME, f"{name}: epoch {epoch} step {trainer.step} val loss {val:.5g}")
        checkpoint(stage.model_dir / "checkpoint.safetensors")
    bar.close()


class _Board:
    """train.tensorboard: the history rows as TensorBoard scalars (``loss/train``, ``loss/val``,
    ``points_per_s`` of the training rows) in ``log_dir``. Each run of the stage opens a new event
    file that hides what earlier ones logged (``purge_step=0``) and writes the rows it starts
    from (a resumed run's history) first: TensorBoard shows exactly train_log.csv's curve,
    whatever a killed run had logged after its last checkpoint."""

    TAGS = ((2, "loss/train"), (3, "loss/val"))

    def __init__(self, log_dir: Path, history: list):
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(log_dir), purge_step=0)
        for row in history:
            self.add(row)

    def add(self, row: list) -> None:
        step = int(row[0])
        for col, tag in self.TAGS:
            if math.isfinite(row[col]):
                self.writer.add_scalar(tag, row[col], step)
        if math.isfinite(row[2]):   # training rows: points per second of this run of the stage so far
            self.writer.add_scalar("points_per_s", row[4], step)

    def close(self) -> None:
        self.writer.close()


def _resident(t, device: str, *datasets) -> str | None:
    """train.resident: the device to hold the shards on (logged with their size), or None to
    stream them."""
    from dpm_core.nn.resident import ResidentShards

    need = sum(ResidentShards.nbytes(ds) for ds in datasets)
    on = _auto(t.resident, device) and (str(t.resident).lower() == "true"   # auto: only if it fits
                                        or need <= torch.cuda.mem_get_info(torch.device(device))[0] // 2)
    if on:
        log(NAME, f"shards resident on {device}: {need / 2**20:.1f} MiB (no loader workers)")
    return device if on else None


def _auto(flag, device: str) -> bool:
    """train.amp / compile / cuda_graphs / resident: true, false, or auto (on for CUDA, off on the
    CPU; resident's auto also needs the rows to fit, ``_resident``)."""
    flag = str(flag).lower()   # one of the three: config.validate checked it
    return device.startswith("cuda") if flag == "auto" else flag == "true"


def _write_log(d: Path, history: list) -> None:
    fmt = lambda v: "" if isinstance(v, float) and math.isnan(v) else f"{v:.8g}"  # noqa: E731
    write_text_atomic(d / "train_log.csv", ",".join(LOG_COLUMNS) + "\n" + "".join(
        f"{int(r[0])},{int(r[1])},{fmt(r[2])},{fmt(r[3])},{r[4]:.6g},{r[5]:.3f}\n" for r in history))
    plot_losses(d / "loss_curve.png", [("", history)])


def read_log(path: str | os.PathLike) -> list[list[float]]:
    """A ``train_log.csv`` back as history rows (step, epoch, train loss, val loss, points/s,
    wall s; NaN where a row has no such loss). A missing column or a bad number names the file
    (and the line)."""
    import csv

    with open(path, newline="") as f:
        rows = csv.DictReader(f)
        missing = set(LOG_COLUMNS) - set(rows.fieldnames or ())
        if missing:
            raise UserError(f"{path}: not a train_log.csv (missing columns {sorted(missing)})")
        try:
            return [[float(r[c]) if r[c] not in ("", None) else math.nan for c in LOG_COLUMNS] for r in rows]
        except ValueError as e:
            raise UserError(f"{path}: line {rows.line_num}: {e}") from None


def plot_losses(path: Path, runs: list[tuple[str, list]], title: str | None = None,
                ylabel: str = "loss (mu-law radiance)") -> None:
    """Training loss (line) and validation loss (dots) against steps of one or more runs,
    ``runs`` = [(label, history rows)], on one log-scale plot written atomically to ``path``.
    The train stage draws its own run; ``tools/plot_train_logs.py`` draws several side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .artifacts import atomic_path

    fig, ax = plt.subplots(figsize=(6, 4) if len(runs) == 1 else (7.2, 4.6), dpi=100)
    for i, (label, history) in enumerate(runs):
        for col, kind in ((2, "train"), (3, "validation")):
            pts = [(r[0], r[col]) for r in history if math.isfinite(r[col])]
            if pts:
                ax.plot(*zip(*pts), label=f"{label}, {kind}" if label else kind, color=f"C{i}" if len(runs) > 1 else None,
                        marker="o" if col == 3 else None, markersize=3, lw=1.8 if col == 3 else 1.0)
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.set_yscale("log")
    if title:
        ax.set_title(title)
    ax.legend(fontsize=8 if len(runs) > 1 else None)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)


main = entry_point(run)

if __name__ == "__main__":
    main()
