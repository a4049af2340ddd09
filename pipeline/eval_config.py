"""Typed config groups of the ``evaluate`` and ``report`` stages (registered in
:mod:`pipeline.config`'s ``RootConfig`` as ``evaluate`` and ``report``).

Until they are registered there, :func:`group` gives a stage its typed group from whatever the
composed config holds (the defaults below when the group is absent), checked with the same range
rules as every other group.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .errors import UserError


def _range(lo=None, hi=None, *, lo_open=False, hi_open=False) -> dict:
    """Range metadata in :mod:`pipeline.config`'s format (that module imports this one, so the
    helper is repeated here rather than imported)."""
    return {"range": (lo, hi, lo_open, hi_open)}


@dataclass
class EvaluateConfig:
    """Methods x photon budgets per scene with ground truth. A budget is either traced for a time
    (``time_budgets_s``: seconds of this device's photon tracing, converted to emitted paths by a
    calibration trace; the paper's protocol is 0.1 / 1 / 10 s of an H100) or a count of stored
    photons (``photon_budgets``, converted to paths with the calibration's photons per path)."""

    methods: list[str] = field(default_factory=lambda: ["pm_uniform", "pm_cone", "pm_epanechnikov",
                                                        "ppm", "sppm", "appm"])
    k: list[int] = field(default_factory=lambda: [50, 500])        # PM's K (the networks' K)
    time_budgets_s: list[float] = field(default_factory=lambda: [0.1, 1.0, 10.0])
    photon_budgets: list[int] = field(default_factory=lambda: [15_000, 150_000, 1_500_000])
    calibration_paths: int = field(default=1 << 20, metadata=_range(1, 2**31))  # first calibration trace
    calibration_s: float = field(default=0.05, metadata=_range(0))    # x4 paths until a trace lasts this
    # A budget is clipped here (and flagged): our tracer does ~3e9 paths/s on an H100, so the
    # paper's 10 s would be ~3e10 paths, far beyond device memory for the photons.
    max_paths: int = field(default=1 << 30, metadata=_range(1, 2**40))
    chunk_paths: int = field(default=1 << 22, metadata=_range(1, 2**28))  # paths per tracing launch
    pass_paths: int = field(default=1_000_000, metadata=_range(1))  # progressive: paths per pass
    max_passes: int = field(default=256, metadata=_range(1, 10**6))
    radius_px: float = field(default=4.0, metadata=_range(0, 1e6, lo_open=True))  # PPM/SPPM/APPM R0
    alpha: float = field(default=2.0 / 3.0, metadata=_range(0, 1, lo_open=True))
    # flip: ~1.4 s a 512x512 image with 6 exposures on the 2-core dev box (CPU only, no GPU path)
    metrics: list[str] = field(default_factory=lambda: ["relmse", "psnr", "ssim", "flip"])
    images: bool = True            # per-method EXR + PNG + error map for every budget
    plugins: list[str] = field(default_factory=list)  # "module:function" called to register learned methods


@dataclass
class ReportConfig:
    reference: Optional[str] = None   # the method others are compared with; None: best learned,
    #                                   else best classical (said so in the report)
    metric: str = "relmse"            # error of the curves and tables: relmse | flip | psnr | ssim
    inset_px: int = field(default=64, metadata=_range(4, 4096))   # zoomed inset size (clipped to image)
    html: bool = True                 # report.html beside report.md


def group(cfg: DictConfig, name: str, cls: type):
    """The typed group ``name`` of ``cfg`` (defaults where absent), ranges checked; a bad value
    is a :class:`UserError` naming ``<name>.<key>``."""
    from .config import _check_ranges, _integral_floats   # late: pipeline.config imports this module
    raw = cfg.get(name) if isinstance(cfg, DictConfig) else None
    node = OmegaConf.to_container(raw, resolve=True) if raw is not None else {}
    try:
        typed = OmegaConf.merge(OmegaConf.structured(cls), _integral_floats(cls, node))
    except OmegaConfBaseException as e:
        key = getattr(e, "full_key", None) or ""
        raise UserError(f"{name}.{key}: {str(getattr(e, 'msg', None) or e).splitlines()[0]}") from None
    _check_ranges(cls, typed, name + ".")
    return typed
