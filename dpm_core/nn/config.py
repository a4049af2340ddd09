"""The settings of the networks and of training, as plain dataclasses (no torch import), so that
configs (``pipeline/config.py``) and checkpoint headers can use them without loading torch."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

ARCHS = ("dpm", "dpm_l", "direct")
NORMS = ("l1", "l2")  # the loss's distance on tone-mapped radiance
BAD_BATCH = ("error", "skip")


def _positive(key: str, v) -> None:
    """A finite number > 0, else a ValueError naming the config key (the mu-law's mu, a rate)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ValueError(f"{key}: must be a finite number > 0, got {v!r}")


@dataclass(frozen=True)
class ModelConfig:
    """Everything that fixes a network's parameter shapes and meaning (stored in checkpoints)."""

    arch: str = "dpm"  # dpm | dpm_l | direct
    extractor: tuple[int, ...] = (64, 64, 32)  # per-photon widths; the last is the feature size
    predictor: tuple[int, ...] = (64, 32)  # hidden widths of the head (its output layer adds 1)
    any_k: bool = False  # log K is an input (one network for every K)
    preprocessing: str = "unknown"  # dpm_core.nn.features version the inputs were made with
    mu: float = 5000.0  # mu-law constant (the direct head predicts tone-mapped radiance)

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise ValueError(f"model.arch: expected one of {list(ARCHS)}, got {self.arch!r}")
        object.__setattr__(self, "extractor", tuple(int(w) for w in self.extractor))
        object.__setattr__(self, "predictor", tuple(int(w) for w in self.predictor))
        if len(self.extractor) != 3 or len(self.predictor) != 2 or min(self.extractor + self.predictor) < 1:
            raise ValueError(f"model: extractor needs 3 and predictor 2 positive widths (six layers), "
                             f"got {self.extractor}, {self.predictor}")
        _positive("model.mu", self.mu)

    @property
    def n_scalars(self) -> int:
        return 2 if self.any_k else 1

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        return cls(**{f.name: d[f.name] for f in dataclasses.fields(cls) if f.name in d})


def preset(arch: str, **kw) -> ModelConfig:
    """The default widths of ``dpm``, ``dpm_l`` (4x every hidden width) and ``direct``."""
    scale = 4 if arch == "dpm_l" else 1
    base = ModelConfig()
    return ModelConfig(arch=arch, extractor=tuple(scale * w for w in base.extractor),
                       predictor=tuple(scale * w for w in base.predictor), **kw)


@dataclass
class TrainConfig:
    lr: float = 1e-4
    # l1 | l2 on mu-law tone-mapped radiance. The paper's text loses which; trained once each on the same
    # shards (data/models/dpm_k50, dpm_k50_l2), L2 gave the lower held-out error (docs/results)
    loss: str = "l2"
    mu: float = 5000.0
    amp: bool = False  # bfloat16 autocast of the network (CUDA); the estimator stays float32
    grad_clip: float | None = None  # max gradient norm, None = off
    on_bad_batch: str = "error"  # error: raise BadBatchError | skip: count it and go on
    # How a step runs (the same step either way; benchmarks/train.py times and compares them):
    compile: bool = False  # torch.compile the forward pass and the loss (and so their backward)
    # The whole step as one CUDA graph per batch shape: CUDA and one process only (ignored on the
    # CPU and under DDP); the same kernels as without, minus the launch overhead.
    cuda_graphs: bool = False  # opt-in: never yet run on a GPU (docs/benchmarks.md, owed)

    def __post_init__(self) -> None:
        """Every field checked, each error naming its ``train.`` key: a negative rate or gradient
        clip would train uphill (``clip_grad_norm_`` flips the gradient for a negative max norm)."""
        _positive("train.lr", self.lr)
        _positive("train.mu", self.mu)
        if self.grad_clip is not None:
            _positive("train.grad_clip", self.grad_clip)
        if self.loss not in NORMS:
            raise ValueError(f"train.loss: expected one of {list(NORMS)}, got {self.loss!r}")
        if self.on_bad_batch not in BAD_BATCH:
            raise ValueError(f"train.on_bad_batch: expected one of {list(BAD_BATCH)}, got {self.on_bad_batch!r}")
