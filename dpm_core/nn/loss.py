"""Training loss: L1 or L2 on mu-law tone-mapped radiance (paper Sec. 4.2, mu = 5000 after
Kalantari and Ramamoorthi 2017), with per-point sample weights.

    T(v) = log(1 + mu v) / log(1 + mu),   v = radiance per channel (W m^-2 sr^-1), clamped to >= 0

T maps [0, 1] to [0, 1] and compresses the bright caustic cores (radiance spans many orders of
magnitude) so that dim regions count in the loss.
"""

from __future__ import annotations

import math

import torch

from dpm_core.nn.config import NORMS

MU = 5000.0


def mulaw(v: torch.Tensor, mu: float = MU) -> torch.Tensor:
    """T(v) per element, float32; negative v -> 0. Overflow-free: written as
    (log mu + log(1/mu + v)) / log(1 + mu), so v up to float32's max gives a finite T (~10)."""
    v = v.float().clamp_min(0.0)
    return (math.log(mu) + torch.log(v + 1.0 / mu)) / math.log1p(mu)


def inverse_mulaw(t: torch.Tensor, mu: float = MU) -> torch.Tensor:
    """v with mulaw(v) = t (t >= 0)."""
    return torch.expm1(t.float() * math.log1p(mu)) / mu


def tonemapped_loss(pred_t: torch.Tensor, gt_t: torch.Tensor, weight: torch.Tensor | None = None,
                    norm: str = "l1") -> torch.Tensor:
    """Weighted mean over points of the per-point loss (mean over the 3 channels) between
    tone-mapped prediction and ground truth, both [B,3]. ``weight`` [B] (1/sampling probability,
    mean 1) keeps the loss an unbiased estimate of the image loss."""
    if norm not in NORMS:
        raise ValueError(f"train.loss: expected one of {list(NORMS)}, got {norm!r}")
    d = pred_t.float() - gt_t.float()
    per_point = (d.abs() if norm == "l1" else d * d).mean(-1)
    if weight is None:
        return per_point.mean()
    return (per_point * weight.float()).mean()


def radiance_loss(pred: torch.Tensor, gt: torch.Tensor, weight: torch.Tensor | None = None,
                  norm: str = "l1", mu: float = MU) -> torch.Tensor:
    """``tonemapped_loss(mulaw(pred), mulaw(gt))`` for radiance [B,3]."""
    return tonemapped_loss(mulaw(pred, mu), mulaw(gt, mu), weight, norm)
