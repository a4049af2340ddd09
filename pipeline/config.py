"""The typed configuration of every stage: one dataclass per config group, defaults in code.

Hydra composes ``conf/config.yaml`` (the defaults list, run folders), an experiment file and the
command-line overrides; the groups' defaults are the dataclasses below, registered in Hydra's
ConfigStore (there are no per-group YAML copies to drift). Library settings are the library's own
dataclasses (``procedural`` is :class:`dpm_core.scene.ProceduralConfig` plus ``count``).

:func:`validate` runs once at start-up, before any work: it merges the composed config into the
schema (so a misspelt key, ``+gt.alpah=0.5``, a wrong type, ``seed=1.5`` or ``gt.alpha=abc``, is
an error, not silently ignored or truncated) and checks every field's range from its ``range``
metadata. Each failure is one line naming the key, e.g. ``gt.log_every: must be >= 1, got 0``.

Groups: ``paths`` (run folder), ``scenes`` (which scenes every stage works on: one user file,
or a shard of the run folder's scenes), ``procedural`` (the ``scenes`` stage's generator),
``photons`` (light-path settings ``trace`` and ``gt`` share), ``trace``, ``gt``, ``shard``,
``model`` + ``train``, ``evaluate``, ``report``.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from dpm_core.nn.config import ModelConfig, TrainConfig, preset
from dpm_core.scene import ProceduralConfig
from .errors import UserError

# A ground-truth run of more paths than this is almost certainly a typo (1000x the paper's 1e9
# per scene: ~20 minutes of an H100 per scene); raise it here if you mean it.
MAX_GT_PATHS = 10**12
MAX_K = 4096   # nearest photons per shading point: k, model.k_range, shard.k_max


def _range(lo=None, hi=None, *, lo_open=False, hi_open=False) -> dict:
    return {"range": (lo, hi, lo_open, hi_open)}


@dataclass
class PathsConfig:
    root: str = "data/runs"                 # every run lives under here
    out: str = "${paths.root}/${name}"      # this run's folder: a rerun lands here and resumes


@dataclass
class ScenesConfig:
    """Which scenes a stage works on. ``file``: one user scene file instead of the run folder's
    scenes. ``shard``/``num_shards``: this job takes scene i when i % num_shards == shard."""

    file: Optional[str] = None
    shard: Optional[int] = field(default=None, metadata=_range(0))
    num_shards: int = field(default=1, metadata=_range(1))
    params: dict[str, Any] = field(default_factory=dict)  # Mitsuba XML: $name overrides (+scenes.params.x=1)
    lenient: bool = False   # Mitsuba XML: skip unsupported elements with a warning instead of an error


# The ``scenes`` stage's generator: the library's ProceduralConfig fields (same defaults; a
# mutable copy, since OmegaConf makes frozen dataclasses read-only) plus ``count``, the number of
# scenes drawn with the root ``seed``.
ProceduralGroup = dataclasses.make_dataclass("ProceduralGroup", [
    *((f.name, typing.get_type_hints(ProceduralConfig)[f.name], field(default=f.default))
      for f in dataclasses.fields(ProceduralConfig)),
    ("count", int, field(default=4, metadata=_range(1, 10**7))),
])


@dataclass
class PhotonsConfig:
    """Light-path settings shared by ``trace`` (stored photon sets) and ``gt`` (PPM passes)."""

    max_depth: int = field(default=16, metadata=_range(1, 1024))   # bounces before a path is cut
    rr_depth: int = field(default=3, metadata=_range(1, 1024))     # bounce from which roulette acts
    max_stored: int = field(default=5, metadata=_range(1, 64))     # photons stored per path (paper: 5)


@dataclass
class PhotonSetSpec:
    paths: int = field(default=1_000_000, metadata=_range(1, 2**40))   # emitted paths: the estimator's N
    seeds: int = field(default=1, metadata=_range(0, 10**4))           # independent sets of that size


@dataclass
class TraceConfig:
    """Camera G-buffer and light-specular photon sets per scene. The paper traces ~0.8M paths
    (15k-125k light-specular photons) for evaluation and 0.3M-4M photons for training."""

    camera_depth: int = field(default=8, metadata=_range(1, 1024))  # specular bounces of a camera ray
    chunk_paths: int = field(default=1 << 20, metadata=_range(1, 2**31))  # paths per launch, streamed to disk
    sets: dict[str, PhotonSetSpec] = field(default_factory=lambda: {
        "train": PhotonSetSpec(1_000_000, 4), "eval": PhotonSetSpec(800_000, 1)})


@dataclass
class GtConfig:
    """Progressive photon mapping ground truth (Hachisuka et al. 2008), float64 per-point state."""

    paths: int = field(default=100_000_000, metadata=_range(1, MAX_GT_PATHS))  # paper: ~1e9
    paths_per_pass: int = field(default=1 << 20, metadata=_range(1))
    time_budget_s: Optional[float] = field(default=None, metadata=_range(0, lo_open=True))
    # PPM's alpha: 2/3 as the YAML default always spelled it (10 digits), so that ground truths
    # stay byte-identical to those made before the typed configs
    alpha: float = field(default=0.6666666667, metadata=_range(0, 1, lo_open=True))
    # Initial radius, pixel footprints. PPM's uniform kernel has compact support, so no pixel
    # farther than this from a caustic edge is biased by it: 0.5 px keeps the mean |bias| over the
    # 4 px around a sharp edge at 0.2-0.4% against 4-8% at 2 px (benchmarks/gt_bias.py, closed form;
    # docs/benchmarks.md), for ~2.3x the per-pixel noise at the same paths (~5x the paths buy it back).
    # The smoke experiment keeps 2.0: its 32x32, 4e5-path ground truth is noise-limited.
    initial_radius_px: float = field(default=0.5, metadata=_range(0, 1e6, lo_open=True))
    checkpoint_every_s: float = field(default=60.0, metadata=_range(0))
    log_every: int = field(default=1, metadata=_range(1))   # passes between convergence-log rows


@dataclass
class SplitConfig:
    """Fractions of the procedural scenes per split (by a seeded hash of the scene id)."""

    train: float = field(default=0.8, metadata=_range(0, 1))
    val: float = field(default=0.1, metadata=_range(0, 1))
    test: float = field(default=0.1, metadata=_range(0, 1))
    seed: int = field(default=0, metadata=_range(0))


@dataclass
class ShardConfig:
    """K_max nearest photons of sampled shading points -> Parquet training shards (schema:
    dpm_core/io/shards.py). Runs on the run's ``device``."""

    points_per_scene: int = field(default=4096, metadata=_range(1, 10**8))  # per scene AND per photon set
    k_max: int = field(default=500, metadata=_range(1, MAX_K))   # any K <= k_max can be taken at load time
    caustic_fraction: float = field(default=0.5, metadata=_range(0, 1))  # share drawn where gt > 0
    search_radius: Optional[float] = field(default=None, metadata=_range(0, lo_open=True))  # m; null: unbounded
    roles: list[str] = field(default_factory=lambda: ["train", "eval"])  # trace photon-set roles to shard
    split: SplitConfig = field(default_factory=SplitConfig)   # hand-authored scenes are always test
    row_group_rows: int = field(default=2048, metadata=_range(1, 10**7))  # the loader's unit of work
    file_target_mb: float = field(default=256.0, metadata=_range(0, lo_open=True))  # uncompressed file size
    compression: str = "none"    # Parquet codec: none (fastest; page checksums catch damage) | zstd | lz4 | snappy


def _library_fields(cls: type, skip: tuple = (), types: dict | None = None) -> list:
    """(name, type, field) of a library dataclass, defaults included, for a config group."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        tp = (types or {}).get(f.name, hints[f.name])
        default = list(f.default) if isinstance(f.default, tuple) else f.default
        out.append((f.name, tp, field(default_factory=lambda d=default: d) if isinstance(default, list)
                    else field(default=default)))
    return out


# ``model``: the library's ModelConfig (the preprocessing version comes from the shards) plus
# ``k_range``, the K range of a one-network-for-every-K model (null: the top-level ``k``).
# Options: model=dpm | dpm_l | direct | dpm_any_k (see MODEL_PRESETS).
ModelGroup = dataclasses.make_dataclass("ModelGroup", [
    *_library_fields(ModelConfig, skip=("preprocessing",),
                     types={"extractor": list[int], "predictor": list[int]}),
    ("k_range", Optional[list[int]], field(default=None)),
])
MODEL_PRESETS = {
    "dpm": {},
    "dpm_l": {},
    "direct": {},
    "dpm_any_k": {"any_k": True, "k_range": [8, 500]},
}

# ``train``: the library's TrainConfig plus what only the stage needs. ``amp`` / ``compile`` /
# ``cuda_graphs``: true | false | auto (on for CUDA, off on the CPU).
TrainGroup = dataclasses.make_dataclass("TrainGroup", [
    ("name", Optional[str], field(default=None)),   # folder under <out>/models/; null = <arch>_k<K>
    *_library_fields(TrainConfig, skip=("amp", "compile", "cuda_graphs")),
    ("amp", str, field(default="auto")),     # bfloat16 autocast of the network
    # The whole step (checks, forward, backward, guarded Adam) replayed as one CUDA graph per batch
    # shape: one process on CUDA (ignored under DDP). The same kernels as without, minus the launches.
    # H100, 2026-12-17: DPM K=50 at batch 2000, 124 -> 1100 steps/s, the same losses bit for bit.
    ("cuda_graphs", str, field(default="auto")),
    ("batch_size", int, field(default=2000, metadata=_range(1, 10**7))),  # global, split over DDP ranks
    ("epochs", int, field(default=100, metadata=_range(1))),     # paper: 6000 (500 scenes x 512^2 points)
    ("max_steps", Optional[int], field(default=None, metadata=_range(1))),  # stop earlier (null: all epochs)
    ("time_budget_s", Optional[float], field(default=None, metadata=_range(0, lo_open=True))),  # stop after
    ("compile", str, field(default="false")),   # torch.compile of the forward pass and loss
    ("checkpoint_every", int, field(default=1000, metadata=_range(1))),   # steps (and one every epoch end)
    ("log_every", int, field(default=50, metadata=_range(1))),   # steps per CSV row
    ("num_workers", int, field(default=0, metadata=_range(0, 256))),  # DataLoader workers per rank
    # Hold the shards' rows on the training device and gather each batch there (the same batches as
    # streaming with num_workers workers, none started; dpm_core.nn.resident): auto = on CUDA when
    # train + val take at most half its free memory.
    ("resident", str, field(default="auto")),
    ("progress", bool, field(default=True)),  # tqdm bar on a terminal
    # TensorBoard event files in <model>/tensorboard/ beside train_log.csv, the same rows (the
    # tensorboard package: pip install -e '.[tensorboard]'); `tensorboard --logdir <out>/models`
    ("tensorboard", bool, field(default=False)),
    # Fine-tuning: start from these weights (a model.safetensors or checkpoint of the same
    # architecture and preprocessing; checked) instead of random ones, with a fresh optimizer.
    # E.g. DPM at K = 500 from the K = 50 network: the architecture does not depend on K.
    ("init", Optional[str], field(default=None)),
])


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
    # flip: CPU only, ~1.4 s a 512x512 image with 6 exposures on the 2-core dev box, 10-25 s on one
    # thread with 9 (measured 2026-12-16, loaded box): evaluate.workers runs it beside the device
    metrics: list[str] = field(default_factory=lambda: ["relmse", "psnr", "ssim", "flip"])
    images: bool = True            # per-method EXR + PNG + error map for every budget
    # processes scoring images and writing them while the device runs the next methods (timings
    # unaffected: they hold no GIL of this process); -1 = auto: 0 on the CPU, else cores - 2 up to 16
    workers: int = field(default=-1, metadata=_range(-1, 256))
    plugins: list[str] = field(default_factory=list)  # "module:function" called to register learned methods
    # trained networks (paths or globs, e.g. data/models/*/model.safetensors), each evaluated as a
    # learned method at the K it was trained for (a one-network-for-every-K model: every k above)
    models: list[str] = field(default_factory=list)
    # run the networks through a fused kernel instead of layer by layer (CUDA): experimental,
    # checked per card by tools/gpu/fused_ok.sh (triton) and tools/gpu/mma.sh (mma)
    fused: bool = False
    # which: triton (dpm_core.nn.fused, every network) | mma (dpm_core.nn.fused_mma: tensor cores,
    # one warp a point, for layers of <= 64 channels; wider networks, DPM-L, take triton)
    fused_kernel: str = "triton"


@dataclass
class ReportConfig:
    reference: Optional[str] = None   # the method others are compared with; None: best learned,
    #                                   else best classical (said so in the report)
    metric: str = "relmse"            # error of the curves and tables: relmse | flip | psnr | ssim
    inset_px: int = field(default=64, metadata=_range(4, 4096))   # zoomed inset size (clipped to image)
    html: bool = True                 # report.html beside report.md


@dataclass
class RootConfig:
    name: str = "default"        # experiment name: the run folder is <paths.root>/<name>
    seed: int = field(default=0, metadata=_range(0, 2**63 - 1))  # base seed of every derived seed
    device: str = "auto"         # auto | cpu | cuda[:N]
    force: bool = False          # redo work whose manifest says it is up to date
    stages: list[str] = field(default_factory=lambda: ["scenes", "trace", "gt"])  # for pipeline.run
    paths: PathsConfig = field(default_factory=PathsConfig)
    scenes: ScenesConfig = field(default_factory=ScenesConfig)
    procedural: ProceduralGroup = field(default_factory=ProceduralGroup)
    photons: PhotonsConfig = field(default_factory=PhotonsConfig)
    trace: TraceConfig = field(default_factory=TraceConfig)
    gt: GtConfig = field(default_factory=GtConfig)
    shard: ShardConfig = field(default_factory=ShardConfig)
    k: int = field(default=50, metadata=_range(1, MAX_K))   # K nearest photons per shading point (train)
    model: ModelGroup = field(default_factory=ModelGroup)
    train: TrainGroup = field(default_factory=TrainGroup)
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)
    report: ReportConfig = field(default_factory=ReportConfig)


GROUPS = {f.name: f.default_factory for f in dataclasses.fields(RootConfig) if f.default_factory is not dataclasses.MISSING
          and dataclasses.is_dataclass(f.default_factory)}


def register() -> None:
    """Register each group's defaults as ``<group>/default`` in Hydra's ConfigStore (plain data:
    typing is enforced by :func:`validate`, which gives one-line errors)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    for name, cls in GROUPS.items():
        if name != "model":
            cs.store(group=name, name="default", node=OmegaConf.to_container(OmegaConf.structured(cls)))
    for name, extra in MODEL_PRESETS.items():
        arch = "dpm" if name == "dpm_any_k" else name
        node = {**OmegaConf.to_container(OmegaConf.structured(ModelGroup)),
                **{k: (list(v) if isinstance(v, tuple) else v)
                   for k, v in dataclasses.asdict(preset(arch)).items() if k != "preprocessing"}, **extra}
        cs.store(group="model", name=name, node=node)


def validate(cfg: DictConfig) -> DictConfig:
    """The composed config merged into the typed schema, every range checked; a
    :class:`UserError` naming the key on the first problem."""
    schema = OmegaConf.structured(RootConfig)
    cfg = _integral_floats(RootConfig, OmegaConf.to_container(cfg))
    try:
        typed = OmegaConf.merge(schema, cfg)
        OmegaConf.resolve(typed)
    except OmegaConfBaseException as e:
        key = getattr(e, "full_key", None) or "config"
        msg = str(getattr(e, "msg", None) or e).splitlines()[0]
        if "not in" in msg or "Key '" in msg:
            raise UserError(f"{key}: unknown key") from None
        raise UserError(f"{key}: {_short(msg)}") from None
    _check_ranges(RootConfig, typed, "")
    _check_photon_slots(typed)
    _check_shard(typed)
    _check_networks(typed)
    _check_evaluate(typed)
    return typed


SPLITS = ("train", "val", "test")
COMPRESSIONS = ("zstd", "lz4", "snappy", "none")


def _check_photon_slots(cfg: DictConfig) -> None:
    """Every launch size times ``photons.max_stored`` below 2^31: trace's and evaluate's chunks
    here, gt's pass schedule by the library's own check (``pass_schedule``)."""
    from dpm_core.density.groundtruth import pass_schedule
    from dpm_core.render.photons import PHOTON_SLOTS   # the tracer's int32 limit

    stored = int(cfg.photons.max_stored)
    for key in ("trace.chunk_paths", "evaluate.chunk_paths"):
        group, name = key.split(".")
        if int(cfg[group][name]) * stored >= PHOTON_SLOTS:
            raise UserError(f"{key}: at most {(PHOTON_SLOTS - 1) // stored} paths per chunk (x photons.max_stored"
                            f"={stored} photon slots < 2^31), got {cfg[group][name]}")
    try:
        pass_schedule(int(cfg.gt.paths), int(cfg.gt.paths_per_pass), stored)
    except ValueError as e:
        raise UserError(f"gt.{e} (x photons.max_stored={stored})") from None


def _check_evaluate(cfg: DictConfig) -> None:
    """``evaluate``'s lists (config ranges cover scalars only) and the metric names of ``evaluate``
    and ``report``. The methods and models are checked by the stage, which knows the registry."""
    from dpm_core.eval.learned import FUSED_KERNELS
    from dpm_core.eval.metrics import METRICS

    e = cfg.evaluate
    for key in ("k", "time_budgets_s", "photon_budgets"):
        for v in e[key]:
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise UserError(f"evaluate.{key}: every entry must be a finite number > 0, got {v}")
    if not (len(e.time_budgets_s) or len(e.photon_budgets)):
        raise UserError("evaluate.time_budgets_s/photon_budgets: no budget to evaluate")
    bad = sorted(set(map(str, e.metrics)) - set(METRICS))
    if bad:
        raise UserError(f"evaluate.metrics: unknown {bad} (known: {list(METRICS)})")
    if str(cfg.report.metric) not in METRICS:
        raise UserError(f"report.metric: expected one of {list(METRICS)}, got {cfg.report.metric!r}")
    if str(e.fused_kernel) not in FUSED_KERNELS:
        raise UserError(f"evaluate.fused_kernel: expected one of {list(FUSED_KERNELS)}, got {e.fused_kernel!r}")


def _check_shard(cfg: DictConfig) -> None:
    """``shard``'s cross-field checks (each field's own range is in its metadata)."""
    s = cfg.shard
    fr = [float(s.split[k]) for k in SPLITS]
    if not math.isclose(sum(fr), 1.0, abs_tol=1e-9):
        raise UserError(f"shard.split: train + val + test must sum to 1, got {fr}")
    if str(s.compression) not in COMPRESSIONS:
        raise UserError(f"shard.compression: expected one of {list(COMPRESSIONS)}, got {s.compression!r}")
    known = ", ".join(map(str, cfg.trace.sets))
    unknown = [str(r) for r in s.roles if str(r) not in cfg.trace.sets]
    if unknown:   # no photon set of that role: every scene's shard files would be replaced by none
        raise UserError(f"shard.roles: {unknown} not among the photon-set roles of trace.sets ({known})")
    if not s.roles:
        raise UserError(f"shard.roles: empty (choose among the photon-set roles of trace.sets: {known})")


AUTO_FLAGS = ("amp", "compile", "cuda_graphs", "resident")   # train: true | false | auto


def _check_networks(cfg: DictConfig) -> None:
    """``model`` and ``train`` through the library's own checks (``dpm_core.nn.config``) at
    start-up, so that a bad learning rate fails before the first stage runs, not after ``shard``."""
    for key in AUTO_FLAGS:
        if str(cfg.train[key]).lower() not in ("auto", "true", "false"):
            raise UserError(f"train.{key}: expected true, false or auto, got {cfg.train[key]!r}")
    if cfg.train.tensorboard:
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            raise UserError("train.tensorboard: needs the tensorboard package (pip install tensorboard, "
                            "or pip install -e '.[tensorboard]')") from None
    if cfg.train.init is not None and not Path(str(cfg.train.init)).expanduser().is_file():
        raise UserError(f"train.init: {cfg.train.init}: no such file (weights to start from)")
    kr = cfg.model.k_range
    if kr is not None and (len(kr) != 2 or not 1 <= kr[0] <= kr[1] <= MAX_K):
        raise UserError(f"model.k_range: expected [lo, hi] with 1 <= lo <= hi <= {MAX_K}, got {list(kr)}")
    model = {f.name: cfg.model[f.name] for f in dataclasses.fields(ModelConfig) if f.name != "preprocessing"}
    train = {f.name: cfg.train[f.name] for f in dataclasses.fields(TrainConfig) if f.name not in AUTO_FLAGS}
    try:
        ModelConfig(**model)
        TrainConfig(**train)
    except ValueError as e:
        raise UserError(str(e)) from None


def _integral_floats(cls: type, node: Any) -> Any:
    """Hydra reads ``gt.paths=1e9`` as a float: give integer fields integral floats as ints."""
    if not isinstance(node, dict):
        return node
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name not in node:
            continue
        tp, v = hints[f.name], node[f.name]
        if tp is int and isinstance(v, float) and v.is_integer():
            node[f.name] = int(v)
        elif dataclasses.is_dataclass(tp):
            node[f.name] = _integral_floats(tp, v)
        elif typing.get_origin(tp) is dict and isinstance(v, dict):
            inner = typing.get_args(tp)[1]
            node[f.name] = {k: _integral_floats(inner, x) for k, x in v.items()}
    return node


def _short(msg: str, n: int = 160) -> str:
    return msg if len(msg) <= n else msg[: n - 3] + "..."


def _check_ranges(cls: type, node: Any, prefix: str) -> None:
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        value = node[f.name]
        if isinstance(value, DictConfig) and dataclasses.is_dataclass(f.default_factory):
            _check_ranges(f.default_factory, value, key + ".")
            continue
        if isinstance(value, DictConfig) and f.name == "params":
            continue
        if isinstance(value, DictConfig):   # dict[str, dataclass] (trace.sets)
            for k, v in value.items():
                _check_ranges(PhotonSetSpec, v, f"{key}.{k}.")
            continue
        if isinstance(value, ListConfig) or value is None or isinstance(value, (str, bool)):
            continue
        if isinstance(value, float) and not math.isfinite(value):
            raise UserError(f"{key}: must be finite, got {value}")
        rng = f.metadata.get("range")
        if rng is None:
            continue
        lo, hi, lo_open, hi_open = rng
        below = lo is not None and (value <= lo if lo_open else value < lo)
        above = hi is not None and (value >= hi if hi_open else value > hi)
        if below or above:
            if lo is not None and hi is not None:
                want = f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
            elif lo is not None:
                want = f"{'>' if lo_open else '>='} {lo:g}"
            else:
                want = f"{'<' if hi_open else '<='} {hi:g}"
            raise UserError(f"{key}: must be {want}, got {value}")


def procedural_config(cfg: DictConfig) -> ProceduralConfig:
    """The library's :class:`ProceduralConfig` from the ``procedural`` group."""
    p = {f.name: cfg.procedural[f.name] for f in dataclasses.fields(ProceduralConfig)}
    p = {k: tuple(v) if isinstance(v, ListConfig) else v for k, v in p.items()}
    try:
        return ProceduralConfig(**p)
    except (ValueError, TypeError) as e:
        raise UserError(str(e)) from None


def path_settings(cfg: DictConfig) -> dict[str, int]:
    """The ``photons`` group as keyword arguments of the tracer."""
    return {k: int(cfg.photons[k]) for k in ("max_depth", "max_stored", "rr_depth")}
