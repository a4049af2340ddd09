"""One training step, validation and the resumable trainer state (no Hydra, no folders: the
stage ``pipeline/train.py`` drives this).

A batch is anything with the ``dpm_core.nn.batch.ShardBatch`` fields (features, flux, mask, radius,
n_emitted, n_photons, albedo, gt, weight, k) and ``.to(device)``. The loss is the sample-weighted
L1 or L2 distance of mu-law tone-mapped radiance (``dpm_core.nn.loss``).

A step never waits for the device. ``submit`` queues one: the finiteness of every input field and
of the loss are device flags, and the Adam update (fused, ``torch.optim.Adam(fused=True)``) is
skipped on the device when they say so (the optimizer's ``found_inf``, as under a GradScaler), so
a bad batch is never trained on. ``flush`` reads the queued steps' losses and flags back in one
host sync and reports: a bad input batch raises ``BadBatchError`` (``on_bad_batch: error``) or is
counted in ``skipped`` (``skip``); a non-finite loss from finite inputs always raises. Either
error also stops every later queued step on the device (a sticky flag), so when it is raised the
weights and optimizer state are those after the last good step, exactly as if it had been raised
at once. ``train_step`` is ``submit`` + ``flush`` of that one step (one sync per step).

Speed (TrainConfig): ``compile`` runs the forward pass and the loss through ``torch.compile``
(its backward too); ``cuda_graphs`` captures the whole step (input checks, forward, backward, the
guarded Adam update) in one CUDA graph per batch shape and K (at most ``MAX_GRAPHS``; further
shapes run without), replayed from static input buffers: one process on CUDA only (ignored under
DDP and on the CPU). All variants compute the same step: ``benchmarks/train.py`` compares their
loss sequences.

Data parallel (DDP): every rank calls ``submit``/``train_step`` with its own slice of the global
batch (equal sizes); gradients are averaged by DDP, so a step equals the single-process step on
the whole global batch. One small all-reduce (MAX) of [input bad, loss not finite] per step, on
the device and before the backward pass, makes every rank skip or stop on the same step; the
losses are averaged over ranks at ``flush`` (one all-reduce per flush), so every rank takes the
same decision and none is left waiting in the gradient all-reduce.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import warnings
from typing import NamedTuple

import torch
import torch.distributed as dist

from dpm_core.errors import InputError
from dpm_core.nn.checkpoint import unwrap
from dpm_core.nn.config import TrainConfig  # noqa: F401  (re-exported)
from dpm_core.nn.batch import ShardBatch
from dpm_core.nn.loss import inverse_mulaw, mulaw, tonemapped_loss
from dpm_core.nn.models import direct_log_scale, estimate_irradiance

_CHECKED = ("features", "flux", "radius", "n_emitted", "n_photons", "albedo", "gt", "weight")
_FIELDS = tuple(f.name for f in dataclasses.fields(ShardBatch) if f.name != "k")   # the batch's tensors
MAX_PENDING = 256   # queued steps before ``submit`` syncs by itself (bounds memory and error latency)
MAX_GRAPHS = 4      # CUDA graphs kept per trainer (one per batch shape and K)
_WARMUP = 3         # uncaptured steps before a capture (lazy state, cuBLAS handles); never applied


class BadBatchError(InputError):
    """A batch with NaN/inf in a field, or a non-finite loss; the message names where and which."""


class Tensors(NamedTuple("_Tensors", [(name, torch.Tensor) for name in _FIELDS] + [("k", int)])):
    """A batch's tensors (the ShardBatch fields, declared there once) and its K: what one step
    reads, as a NamedTuple (hashable shapes for the CUDA-graph key, a pytree for torch.compile)."""

    __slots__ = ()

    @classmethod
    def of(cls, batch) -> "Tensors":
        return cls(*(getattr(batch, f) for f in _FIELDS), int(batch.k))


def _probes(batch) -> list[torch.Tensor]:
    """Per field of ``_CHECKED`` a 0-dim tensor: 0 if the field is finite in every real photon
    and point, NaN if not (||x * 0||: finite -> 0, inf or NaN -> NaN; it cannot overflow). Padded
    photon rows are not looked at (the networks ignore them). Two multi-tensor ops, no host sync."""
    m = batch.mask.unsqueeze(-1)
    xs = [torch.where(m, x, torch.zeros((), dtype=x.dtype, device=x.device)) if name in ("features", "flux")
          else x for name in _CHECKED for x in (getattr(batch, name),)]
    return list(torch._foreach_norm(torch._foreach_mul(xs, 0.0)))


def bad_flags(batch) -> torch.Tensor:
    """[len(_CHECKED)] bool on the batch's device, True where that field holds NaN/inf in a real
    photon or point. No host sync."""
    return torch.stack(_probes(batch)).isnan()


def _first_bad(flags) -> str | None:
    return next((name for name, f in zip(_CHECKED, flags) if f), None)


def predict(model: torch.nn.Module, batch, mu: float = 5000.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(radiance L [B,3] W m^-2 sr^-1, its mu-law tone map [B,3]) for a batch, float32."""
    cfg = unwrap(model).cfg
    if cfg.arch == "direct":
        t = model(batch.features, batch.mask, batch.n_photons,
                  direct_log_scale(batch.albedo, batch.radius, batch.n_emitted), batch.k).float()
        return inverse_mulaw(t, mu), t
    w = model(batch.features, batch.mask, batch.n_photons, batch.k)
    E = estimate_irradiance(w, batch.flux, batch.mask, batch.radius, batch.n_emitted)
    L = batch.albedo.float() / math.pi * E
    return L, mulaw(L, mu)


def _autocast(amp: bool, device: torch.device):
    # cache_enabled=False: the cast weights are used once per forward anyway, and a CUDA graph
    # capture must not keep autocast's cache across replays.
    if amp and device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16, cache_enabled=False)
    return contextlib.nullcontext()


def forward_loss(model: torch.nn.Module, t: Tensors, mu: float, norm: str, amp: bool):
    """(loss, flags): the batch's loss (float32 scalar) and [len(_CHECKED) + 2] float32 flags (1 =
    true) on the device: each checked field bad, any field bad, loss not finite. What ``compile``
    compiles."""
    probes = _probes(t)
    with _autocast(amp, t.gt.device):
        _, pred = predict(model, t, mu)
    loss = tonemapped_loss(pred, mulaw(t.gt, mu), t.weight, norm)
    bad = torch.stack([*probes, loss.detach() * 0]).isnan().float()  # fields..., loss
    n = len(_CHECKED)
    return loss, torch.cat([bad[:n], bad[:n].amax().view(1), bad[n:]])


def _world() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def make_adam(params, lr: float, device: torch.device, capturable: bool = False) -> torch.optim.Adam:
    """Adam, fused (one kernel per dtype for all parameters, and an update that a device flag can
    skip) wherever torch has it for the parameters; the plain implementation otherwise."""
    params = list(params)
    fused = all(p.dtype.is_floating_point and p.device.type in ("cpu", "cuda") for p in params)
    opt = torch.optim.Adam(params, lr=lr, fused=fused or None, capturable=bool(capturable and fused))
    opt._warned_capturable_if_run_uncaptured = True  # steps of shapes without a graph run uncaptured
    return opt


def _is_fused(opt) -> bool:
    return isinstance(opt, torch.optim.Adam) and all(g.get("fused") for g in opt.param_groups)


class Trainer:
    """Adam on ``model`` (plain or DDP-wrapped); ``step`` counts optimizer steps, queued ones
    included (``flush`` takes back those that turned out to be skipped)."""

    def __init__(self, model: torch.nn.Module, cfg: TrainConfig, device: str | torch.device = "cpu"):
        self.model, self.cfg, self.device = model, cfg, torch.device(device)
        self.opt = make_adam(model.parameters(), cfg.lr, self.device, capturable=self._graphs_wanted())
        self._impl = {k: self.opt.param_groups[0][k] for k in ("fused", "capturable", "foreach")}
        self.step = 0
        self.skipped = 0
        self._pending: list[tuple[str, torch.Tensor]] = []  # (where, record) of queued steps
        self._done: list[float] = []                          # losses synced, not yet flushed
        self._last: float | None = None                       # the outcome of the last synced step
        self._halted = torch.zeros((), dtype=torch.float32, device=self.device)  # 1: skip every later step
        self._skip = torch.zeros((), dtype=torch.float32, device=self.device)  # 1: skip this step
        self._forward = torch.compile(forward_loss) if cfg.compile else forward_loss
        self._graphs: dict = {}

    # ----------------------------------------------------------------------------- the step

    def _graphs_wanted(self) -> bool:
        return bool(self.cfg.cuda_graphs) and self.device.type == "cuda" and _world() == 1

    def _device_step(self, t: Tensors, warm: bool = False) -> torch.Tensor:
        """Queue one guarded step on the device; returns its record [1 + len(_CHECKED) + 2] float32:
        loss, this rank's bad fields, any rank's input bad, any rank's loss not finite.
        ``warm``: run everything but never apply the update (graph warm-up)."""
        loss, flags = self._forward(self.model, t, self.cfg.mu, self.cfg.loss, self.cfg.amp)
        n = len(_CHECKED)
        g = flags[n:]
        if _world() > 1:
            g = g.clone()
            dist.all_reduce(g, op=dist.ReduceOp.MAX)
        if warm:
            skip = self._skip.fill_(1.0)
        elif self.cfg.on_bad_batch == "error":
            # Any bad step stops training: it and every later queued one are skipped (until flush).
            skip = torch.maximum(self._halted, g.amax(), out=self._halted)
        else:  # bad inputs: skip this step; a non-finite loss from finite inputs: stop as above
            torch.maximum(self._halted, (g[1] - g[0]).clamp_min(0.0), out=self._halted)
            skip = torch.maximum(self._halted, g.amax(), out=self._skip)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        if _is_fused(self.opt):
            self.opt.found_inf = skip
            self.opt.step()
        elif not bool(skip):  # an optimizer without a device-side skip: one host sync
            self.opt.step()
        return torch.cat([loss.detach().view(1), flags[:n], g])

    def _graph_for(self, t: Tensors):
        if not self._graphs_wanted() or isinstance(self.model, torch.nn.parallel.DistributedDataParallel):
            return None
        key = (id(self.model), id(self.opt), t.k, self.cfg.amp,
               tuple((x.shape, x.dtype, x.device) for x in t[:-1]))
        if key not in self._graphs and len(self._graphs) < MAX_GRAPHS:
            try:
                self._graphs[key] = _StepGraph(self, t)
            except Exception as e:  # noqa: BLE001  (nothing was applied: run this shape uncaptured)
                warnings.warn(f"train.cuda_graphs: capture failed for batch shape {tuple(t.features.shape)}, "
                              f"it runs without: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
                self.opt.zero_grad(set_to_none=True)
                self._graphs[key] = None
        return self._graphs.get(key)

    @property
    def graphs(self) -> int:
        """CUDA graphs captured and in use (one per batch shape)."""
        return sum(g is not None for g in self._graphs.values())

    def submit(self, batch, where: str = "") -> None:
        """Queue one optimizer step on ``batch`` (this rank's slice) without waiting for the device.
        ``where`` (e.g. the loader position) goes into the error message if it turns out bad."""
        t = Tensors.of(batch.to(self.device))
        if not self.model.training:
            self.model.train()
        graph = self._graph_for(t)
        rec = graph.run(t) if graph is not None else self._device_step(t)
        self._pending.append((where, rec))
        self.step += 1
        if len(self._pending) >= MAX_PENDING:
            self._sync()

    def _sync(self) -> list[float | None]:
        """Read the queued steps back (one host sync, one all-reduce under DDP): the loss
        (averaged over ranks) of each, None for a skipped one; raises at the first that must
        stop training. The good ones' losses are kept for ``flush``."""
        if not self._pending:
            return []
        pending, self._pending = self._pending, []
        recs = torch.stack([r for _, r in pending])
        if _world() > 1:
            loss = recs[:, 0].clone()
            dist.all_reduce(loss)
            loss /= _world()
            recs = torch.cat([loss[:, None], recs[:, 1:]], 1)
        rows = recs.tolist()
        values = [r[0] for r in rows]
        step = self.step - len(pending)  # steps applied before the first queued one
        n = len(_CHECKED)
        out: list[float | None] = []
        for (where, _), row, value in zip(pending, rows, values):
            input_bad, loss_bad = row[1 + n] > 0, row[2 + n] > 0
            if input_bad:
                msg = (f"{where or 'batch'}: step {step + 1}: {_first_bad(row[1:1 + n]) or 'another rank'}: "
                       f"NaN or inf in the input; not trained on")
                if self.cfg.on_bad_batch == "error":
                    self._stopped(step, out)
                    raise BadBatchError(msg)
                self.skipped += 1
                out.append(None)
            elif loss_bad:  # finite inputs: the network itself diverged
                self._stopped(step, out)
                raise BadBatchError(f"{where or 'batch'}: step {step + 1}: loss: {value} from finite inputs "
                                    f"(the network diverged; lower train.lr or set train.grad_clip)")
            else:
                step += 1
                out.append(value)
        self.step = step
        self._done += [v for v in out if v is not None]
        self._last = out[-1]
        return out

    def _stopped(self, step: int, out: list) -> None:
        """After a step that stopped training: the device skipped it and every later queued one.
        The losses of the steps before it stay for ``flush``."""
        self.step = step
        self._done += [v for v in out if v is not None]
        self._halted.zero_()

    def flush(self) -> list[float]:
        """The losses of the steps taken since the last flush, in order (skipped batches left out).
        The one host sync of a run of ``submit`` calls; raises ``BadBatchError`` as ``train_step``."""
        self._sync()
        done, self._done = self._done, []
        return done

    def train_step(self, batch, where: str = "") -> float | None:
        """One optimizer step on ``batch`` (this rank's slice), synced: returns the loss averaged
        over ranks (the global batch's loss), or None when the batch was bad and skipped. Steps
        queued by ``submit`` before it are synced too (their losses stay for ``flush``)."""
        self.submit(batch, where)
        self._sync()
        value = self._last  # (submit may have synced it already, at MAX_PENDING)
        if value is not None:
            self._done.pop()
        return value

    # --------------------------------------------------------------------------- validation

    @torch.no_grad()
    def evaluate(self, batches) -> float:
        """Sample-weighted mean loss over all points of ``batches`` (all ranks' together);
        NaN if there were none. Bad batches are skipped (and counted in ``skipped``). One host
        sync at the end."""
        module = unwrap(self.model).eval()  # no DDP hooks for a forward without backward
        total = torch.zeros(3, dtype=torch.float64, device=self.device)  # loss * n, n, bad batches
        bad_row = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64, device=self.device)
        for b in batches:
            t = Tensors.of(b.to(self.device))
            bad = bad_flags(t).any()
            with _autocast(self.cfg.amp, self.device):
                _, pred = predict(module, t, self.cfg.mu)
            n = t.gt.shape[0]
            loss = tonemapped_loss(pred, mulaw(t.gt, self.cfg.mu), t.weight, self.cfg.loss).double() * n
            total += torch.where(bad, bad_row, torch.stack([loss, torch.full_like(loss, n), torch.zeros_like(loss)]))
        self.skipped += int(total[2])  # this rank's
        total = total[:2].clone()
        if _world() > 1:
            dist.all_reduce(total)
        return float(total[0] / total[1]) if total[1] > 0 else math.nan

    # ------------------------------------------------------------------------------- state

    def state_dict(self) -> dict:
        if self._pending and _world() > 1:  # syncing is a collective: one rank alone would hang
            raise RuntimeError("Trainer.state_dict: queued steps; call flush() on every rank first")
        self._sync()  # the exact step count (and any bad batch raised before it is saved)
        return {"optimizer": self.opt.state_dict(), "step": self.step, "skipped": self.skipped}

    def load_state_dict(self, state: dict) -> None:
        self._sync()
        self.opt.load_state_dict(state["optimizer"])
        # The saved param groups carry the saver's implementation flags (fused, capturable):
        # keep this trainer's, and its step counters where that implementation wants them.
        for group in self.opt.param_groups:
            group.update(self._impl)
            for p in group["params"]:
                st = self.opt.state.get(p)
                if st and "step" in st and (self._impl["fused"] or self._impl["capturable"]):
                    st["step"] = st["step"].to(dtype=torch.float32, device=p.device)
        self.step, self.skipped = int(state["step"]), int(state.get("skipped", 0))
        self._graphs.clear()  # they captured the old optimizer state tensors


class _StepGraph:
    """The whole step captured once for a batch shape, replayed from static input buffers."""

    def __init__(self, trainer: Trainer, t: Tensors):
        self.static = Tensors(*(x.clone() for x in t[:-1]), t.k)
        side = torch.cuda.Stream(trainer.device)
        side.wait_stream(torch.cuda.current_stream(trainer.device))
        with torch.cuda.stream(side):
            for _ in range(_WARMUP):
                trainer._device_step(self.static, warm=True)  # found_inf = 1: nothing applied
        torch.cuda.current_stream(trainer.device).wait_stream(side)
        trainer.opt.zero_grad(set_to_none=True)  # the capture allocates the gradients it writes
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph):
            self.rec = trainer._device_step(self.static)

    def run(self, t: Tensors) -> torch.Tensor:
        for dst, src in zip(self.static[:-1], t[:-1]):
            dst.copy_(src, non_blocking=True)
        self.graph.replay()
        return self.rec.clone()
