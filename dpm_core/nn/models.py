"""DPM networks (Zhu et al. 2020, Sec. 4): a PointNet-style kernel predictor over the K nearest
photons of a shading point, its large variant, the direct-regression baseline, and one network for
every K.

Inputs are plain tensors (the fields of ``dpm_core.nn.batch.ShardBatch``):

* ``features`` [B, K, 9] float32 in [-1, 1]: photon position in the shading point's local frame / r
  (3), incoming direction in that frame (3), mapped RGB flux (3); see ``dpm_core.nn.features``.
* ``mask`` [B, K] bool: True for real photons. Padded rows may hold anything (even NaN): they are
  zeroed on entry and masked out of the pooling and of the estimator sum.
* ``n_photons`` [B]: stored photons of the photon set (the paper's photon-count input).
* ``k``: the K of the batch (an input only for ``any_k`` networks).

Architecture (``DPM``, widths from ``ModelConfig``; the paper gives only the layer count, "six
fully connected layers", and the 32-channel feature):

    extractor   9 -> 64 -> 64 -> 32          Linear+ReLU each (ReLU on the 32-ch feature too)
    context     [masked max, masked mean] over valid photons -> 64
    predictor   [feature 32, context 64, scalars s] -> 64 -> 32 -> 1   Linear+ReLU, Linear
    output      w = softplus(.)  >= 0, unbounded above; the last layer starts near zero with bias
                log(e - 1), so an untrained DPM is the uniform-kernel PM estimate (w = 1).

``s`` = (ln n_photons - ln 1e5) / ln 10, plus (ln K - ln 50) / ln 10 when ``any_k`` is set: both
O(1) over the paper's ranges (0.3M-4M photons, K = 8..500). DPM-L (``dpm_l``) multiplies every
hidden width by 4 (256, 256, 128 | 256, 128). The estimator is paper Eqn. 2::

    E = 1/(N pi r^2) sum_{valid i} w_i Phi_i    (W m^-2),    L = albedo / pi * E   (W m^-2 sr^-1)

``Direct`` (the paper's ablation) shares the extractor and context and regresses the mu-law
tone-mapped radiance itself from [context, s, ln(albedo_c / (pi^2 N r^2))]: the last 3 scalars give
it the scale that the kernel estimator gets from Eqn. 2, so the comparison is about the kernel, not
missing information.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from dpm_core.density.kernels import DEFAULT_MIN_RADIUS
from dpm_core.nn.config import ARCHS, ModelConfig, preset  # noqa: F401  (re-exported)

N_FEATURES = 9
_LOG_N0, _LOG_K0 = math.log(1e5), math.log(50.0)  # centres of the scalar inputs
_SOFTPLUS_INV_1 = math.log(math.e - 1.0)  # softplus(this) = 1: the uniform kernel


def mlp(widths: list[int], last_relu: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        layers.append(nn.Linear(a, b))
        if last_relu or i < len(widths) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def scalar_inputs(n_photons: torch.Tensor, k: int | None, any_k: bool, like: torch.Tensor) -> torch.Tensor:
    """[B, 1 or 2] the log-scaled photon count (and K), on ``like``'s device and dtype."""
    s = [(torch.log(n_photons.double().clamp_min(1.0)) - _LOG_N0) / math.log(10.0)]
    if any_k:
        s.append(torch.full_like(s[0], (math.log(max(int(k), 1)) - _LOG_K0) / math.log(10.0)))
    return torch.stack(s, -1).to(like)


class PhotonContext(nn.Module):
    """Per-photon features [B,K,C] and the pooled context [B,2C] (masked max and mean)."""

    def __init__(self, widths: tuple[int, ...]):
        super().__init__()
        self.extractor = mlp([N_FEATURES, *widths], last_relu=True)

    def forward(self, features: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        m = mask.unsqueeze(-1)
        # torch.where, not a product: a NaN in a padded row times 0 is still NaN.
        f = self.extractor(torch.where(m, features, torch.zeros((), dtype=features.dtype, device=features.device)))
        # features are >= 0 after the ReLU, so 0 is a neutral fill for the max (and the result
        # of a point with no photons at all) as well as for the sum.
        valid = torch.where(m, f, torch.zeros((), dtype=f.dtype, device=f.device))
        count = mask.sum(1, keepdim=True).clamp_min(1).to(f.dtype)
        return f, torch.cat([valid.amax(1), valid.sum(1) / count], -1)


class DPM(nn.Module):
    """Kernel-predicting network: ``forward(features, mask, n_photons, k) -> w [B,K]`` (0 on padding)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.context = PhotonContext(cfg.extractor)
        c = cfg.extractor[-1]
        self.predictor = mlp([c + 2 * c + cfg.n_scalars, *cfg.predictor, 1], last_relu=False)
        last = self.predictor[-1]
        with torch.no_grad():  # start as the uniform kernel (w = softplus(bias) = 1)
            last.weight.mul_(0.01)
            last.bias.fill_(_SOFTPLUS_INV_1)

    def forward(self, features, mask, n_photons, k: int | None = None) -> torch.Tensor:
        f, ctx = self.context(features, mask)
        c = f.shape[-1]
        s = scalar_inputs(n_photons, f.shape[1] if k is None else k, self.cfg.any_k, f)
        # The predictor's first layer on [f, ctx, s] without building that [B, K, 3C+S] tensor:
        # ctx and s are the same for every photon of a point, so their part of the product (and
        # the bias) is taken once per point and broadcast. The same weights as one Linear.
        first = self.predictor[0]
        h = F.linear(f, first.weight[:, :c]) + F.linear(torch.cat([ctx, s], -1), first.weight[:, c:],
                                                         first.bias).unsqueeze(1)
        w = F.softplus(self.predictor[1:](h).squeeze(-1))
        return torch.where(mask, w, torch.zeros((), dtype=w.dtype, device=w.device))


class Direct(nn.Module):
    """Baseline: ``forward(features, mask, n_photons, log_scale [B,3], k) -> tone-mapped radiance [B,3]``."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.context = PhotonContext(cfg.extractor)
        c = cfg.extractor[-1]
        self.head = mlp([2 * c + cfg.n_scalars + 3, *cfg.predictor, 3], last_relu=False)

    def forward(self, features, mask, n_photons, log_scale, k: int | None = None) -> torch.Tensor:
        _, ctx = self.context(features, mask)
        return self.from_context(ctx, n_photons, log_scale, features.shape[1] if k is None else k)

    def from_context(self, ctx, n_photons, log_scale, k: int) -> torch.Tensor:
        """The head on the pooled context [B, 2C] (shared with ``dpm_core.nn.fused``)."""
        s = scalar_inputs(n_photons, k, self.cfg.any_k, ctx)
        # log_scale spans ~+-50 (ln of 1/(N pi^2 r^2)): /10 keeps the input O(1).
        return F.softplus(self.head(torch.cat([ctx, s, log_scale.to(ctx) / 10.0], -1)))


def build_model(cfg: ModelConfig | dict) -> nn.Module:
    """The network ``cfg`` describes (a ``ModelConfig`` or its dict form)."""
    cfg = cfg if isinstance(cfg, ModelConfig) else ModelConfig.from_dict(dict(cfg))
    return Direct(cfg) if cfg.arch == "direct" else DPM(cfg)


# ------------------------------------------------------------------------- the estimator


def pm_scale(radius: torch.Tensor, n_emitted: torch.Tensor, min_radius: float = DEFAULT_MIN_RADIUS) -> torch.Tensor:
    """1/(N pi r^2) [B] float64 (1/m^2), r clamped up to ``min_radius`` as in
    ``dpm_core.density.learned_estimate`` (a finite estimate where all photons sit at x)."""
    r2 = radius.double().clamp_min(min_radius) ** 2
    return 1.0 / (n_emitted.double() * math.pi * r2)


def estimate_irradiance(w, flux, mask, radius, n_emitted, min_radius: float = DEFAULT_MIN_RADIUS):
    """Paper Eqn. 2, E = 1/(N pi r^2) sum_valid w_i Phi_i: [B,3] float32 W/m^2, differentiable in w.

    Float32 (it runs every training step) but overflow-safe: each photon's flux is scaled by
    1/(N pi r^2) in float64 first and the product cast to float32, so flux up to 1e20 W and
    r down to ``min_radius`` stay finite (1e20 * 1e12 * K << 3e38). Under autocast the weights
    are cast up: the sum never runs in half precision.
    """
    scale = pm_scale(radius, n_emitted, min_radius)
    phi = (flux.double() * scale[:, None, None]).float()
    phi = torch.where(mask.unsqueeze(-1), phi, torch.zeros((), dtype=phi.dtype, device=phi.device))
    w = torch.where(mask, w.float(), torch.zeros((), dtype=torch.float32, device=phi.device))
    return torch.einsum("bk,bkc->bc", w, phi)


def direct_log_scale(albedo, radius, n_emitted, min_radius: float = DEFAULT_MIN_RADIUS):
    """ln(albedo_c / (pi^2 N r^2)) [B,3] float32: the direct head's scale input (albedo 0 -> ln 1e-30)."""
    s = torch.log(pm_scale(radius, n_emitted, min_radius) / math.pi)
    return (torch.log(albedo.double().clamp_min(1e-30)) + s[:, None]).float()
