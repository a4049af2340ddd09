"""One training step, validation and the resumable trainer state (no Hydra, no folders: the
stage ``pipeline/train.py`` drives this).

A batch is anything with the ``dpm_core.nn.data.ShardBatch`` fields (features, flux, mask, radius,
n_emitted, n_photons, albedo, gt, weight, k) and ``.to(device)``. The loss is the sample-weighted
L1 or L2 distance of mu-law tone-mapped radiance (``dpm_core.nn.loss``).

Data parallel (DDP): every rank calls ``train_step`` with its own slice of the global batch (equal
sizes); gradients are averaged by DDP, so a step equals the single-process step on the whole
global batch. The two small collectives per step (the bad-batch flag before the forward pass,
the loss after it) make every rank take the same decision, so a bad batch on one rank stops or
skips it on all ranks instead of leaving the others waiting in the gradient all-reduce.
"""

from __future__ import annotations

import contextlib
import math

import torch
import torch.distributed as dist

from dpm_core.errors import InputError
from dpm_core.nn.checkpoint import unwrap
from dpm_core.nn.config import TrainConfig  # noqa: F401  (re-exported)
from dpm_core.nn.loss import inverse_mulaw, mulaw, tonemapped_loss
from dpm_core.nn.models import direct_log_scale, estimate_irradiance

_CHECKED = ("features", "flux", "radius", "n_emitted", "n_photons", "albedo", "gt", "weight")


class BadBatchError(InputError):
    """A batch with NaN/inf in a field, or a non-finite loss; the message names where and which."""


def first_bad_field(batch) -> str | None:
    """The first field of ``_CHECKED`` holding NaN/inf in a real photon or point, or None.
    Padded photon rows are not looked at (the networks ignore whatever is there)."""
    for name in _CHECKED:
        x = getattr(batch, name)
        if name in ("features", "flux"):
            x = torch.where(batch.mask.unsqueeze(-1), x, torch.zeros((), dtype=x.dtype, device=x.device))
        if not bool(torch.isfinite(x).all()):
            return name
    return None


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


def _world() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


class Trainer:
    """Adam on ``model`` (plain, compiled or DDP-wrapped); ``step`` counts optimizer steps."""

    def __init__(self, model: torch.nn.Module, cfg: TrainConfig, device: str | torch.device = "cpu"):
        self.model, self.cfg, self.device = model, cfg, torch.device(device)
        self.opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        self.step = 0
        self.skipped = 0

    def _autocast(self):
        if self.cfg.amp and self.device.type == "cuda":
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _any(self, flag: bool) -> bool:
        if _world() == 1:
            return flag
        t = torch.tensor([float(flag)], device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item())

    def _mean(self, x: torch.Tensor) -> float:
        if _world() > 1:
            x = x.detach().clone()
            dist.all_reduce(x)
            x /= _world()
        return float(x.detach())

    def _bad(self, msg: str) -> None:
        if self.cfg.on_bad_batch == "error":
            raise BadBatchError(msg)
        self.skipped += 1

    def train_step(self, batch, where: str = "") -> float | None:
        """One optimizer step on ``batch`` (this rank's slice). Returns the loss averaged over
        ranks (the global batch's loss), or None when the batch was bad and skipped. ``where``
        (e.g. the loader position) goes into the error message."""
        batch = batch.to(self.device)
        bad = first_bad_field(batch)
        if self._any(bad is not None):
            self._bad(f"{where or 'batch'}: step {self.step + 1}: {bad or 'another rank'}: NaN or inf "
                      f"in the input; not trained on")
            return None
        self.model.train()
        with self._autocast():
            _, t = predict(self.model, batch, self.cfg.mu)
        loss = tonemapped_loss(t, mulaw(batch.gt, self.cfg.mu), batch.weight, self.cfg.loss)
        value = self._mean(loss)
        if not math.isfinite(value):  # finite inputs: the network itself diverged
            raise BadBatchError(f"{where or 'batch'}: step {self.step + 1}: loss: {value} from finite inputs "
                                f"(the network diverged; lower train.lr or set train.grad_clip)")
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.opt.step()
        self.step += 1
        return value

    @torch.no_grad()
    def evaluate(self, batches) -> float:
        """Sample-weighted mean loss over all points of ``batches`` (all ranks' together);
        NaN if there were none. Bad batches are skipped (and counted in ``skipped``)."""
        module = unwrap(self.model).eval()  # no DDP hooks for a forward without backward
        total = torch.zeros(2, dtype=torch.float64, device=self.device)
        for b in batches:
            b = b.to(self.device)
            if first_bad_field(b) is not None:
                self.skipped += 1
                continue
            with self._autocast():
                _, t = predict(module, b, self.cfg.mu)
            n = b.gt.shape[0]
            total[0] += float(tonemapped_loss(t, mulaw(b.gt, self.cfg.mu), b.weight, self.cfg.loss)) * n
            total[1] += n
        if _world() > 1:
            dist.all_reduce(total)
        return float(total[0] / total[1]) if total[1] > 0 else math.nan

    def state_dict(self) -> dict:
        return {"optimizer": self.opt.state_dict(), "step": self.step, "skipped": self.skipped}

    def load_state_dict(self, state: dict) -> None:
        self.opt.load_state_dict(state["optimizer"])
        self.step, self.skipped = int(state["step"]), int(state.get("skipped", 0))
