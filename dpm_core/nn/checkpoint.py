"""Checkpoints: network weights in safetensors with a JSON header, training state beside them.

``<stem>.safetensors``: the model's state dict (float32 tensors) and, in the safetensors
metadata, ``dpm`` = JSON ``{"format": 1, "model": ModelConfig.to_dict(), "preprocessing": ...,
"step": int, ...extra}``. It alone is enough to run inference (``load_model``).

``<stem>.state.pt`` (optional, for resuming): ``torch.save`` of plain data only -- the same
header (as a JSON string), the model weights again, the optimizer state dict, the loader position
(``ShardDataset.state_dict()``), the loss history -- read back with
``torch.load(weights_only=True)`` (no pickle of arbitrary objects). Holding the weights too makes
it self-consistent on its own: a run killed between the two renames resumes from whichever
state file is in place.

Both files are written to a temporary name and renamed into place.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from dpm_core.errors import ArtifactError
from dpm_core.io.atomic import atomic_path
from dpm_core.nn.models import ModelConfig, build_model

FORMAT = 1
_KEY = "dpm"


def state_path(weights: str | os.PathLike) -> Path:
    p = Path(weights)
    return p.with_name(p.name.removesuffix(".safetensors") + ".state.pt")


def save_checkpoint(path: str | os.PathLike, model: torch.nn.Module, cfg: ModelConfig, step: int,
                    train_state: dict | None = None, **extra) -> Path:
    """Write ``path`` (.safetensors) and, if ``train_state`` is given, ``<stem>.state.pt``.

    ``model`` may be wrapped (DDP, torch.compile): its underlying module's weights are saved.
    ``extra`` (JSON-serialisable) goes into the header, e.g. the validation loss.
    """
    from safetensors.torch import save_file

    path = Path(path)
    module = unwrap(model)
    tensors = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in module.state_dict().items()}
    header = {"format": FORMAT, "model": cfg.to_dict(), "preprocessing": cfg.preprocessing,
              "step": int(step), **extra}
    meta = json.dumps(header, sort_keys=True, default=str)
    if train_state is not None:
        with atomic_path(state_path(path)) as tmp:
            torch.save({**train_state, "header": meta, "model": tensors}, tmp)
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={_KEY: meta})
    return path


def read_header(path: str | os.PathLike) -> dict:
    """The JSON header of a checkpoint; ArtifactError if the file is missing or not one."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception as e:  # OSError, or safetensors' own SafetensorError for a damaged file
        raise ArtifactError(f"{path}: not a readable safetensors checkpoint ({e})") from None
    return _parse_header(path, meta.get(_KEY))


def _parse_header(path, text) -> dict:
    if text is None:
        raise ArtifactError(f"{path}: metadata.{_KEY}: missing (not a DPM checkpoint)")
    try:
        header = json.loads(text)
    except (TypeError, ValueError):
        raise ArtifactError(f"{path}: metadata.{_KEY}: not valid JSON") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ArtifactError(f"{path}: metadata.{_KEY}.format: expected {FORMAT}, got {header.get('format')!r}")
    return header


def check_compatible(path, header: dict, expected: ModelConfig) -> None:
    """ArtifactError naming the first field where the checkpoint's config differs from ``expected``."""
    got = header.get("model", {})
    for field, want in expected.to_dict().items():
        if got.get(field) != want:
            name = "preprocessing" if field == "preprocessing" else f"model.{field}"
            raise ArtifactError(f"{path}: {name}: checkpoint has {got.get(field)!r}, this run expects {want!r}")


def load_checkpoint(path: str | os.PathLike, model: torch.nn.Module, expected: ModelConfig | None = None,
                    map_location: str | torch.device = "cpu") -> dict:
    """Load a .safetensors checkpoint's weights into ``model`` after ``check_compatible`` against
    ``expected`` (default: the model's own config). Returns the header."""
    from safetensors.torch import load_file

    path = Path(path)
    header = read_header(path)
    module = unwrap(model)
    check_compatible(path, header, expected if expected is not None else module.cfg)
    _load_weights(path, module, load_file(str(path), device=str(map_location)))
    return header


def load_training_state(path: str | os.PathLike, model: torch.nn.Module, expected: ModelConfig | None = None,
                        map_location: str | torch.device = "cpu") -> dict:
    """Resume from ``<stem>.state.pt`` (``path`` may name it or its .safetensors): checks the
    header, loads the weights into ``model`` and returns the state dict (``header`` parsed,
    ``optimizer``, ``loader``, ... as saved)."""
    sp = Path(path) if str(path).endswith(".state.pt") else state_path(path)
    try:
        state = torch.load(sp, map_location=map_location, weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError) as e:
        raise ArtifactError(f"{sp}: training state unreadable ({str(e).splitlines()[0]})") from None
    if not isinstance(state, dict) or "model" not in state:
        raise ArtifactError(f"{sp}: model: missing (not a DPM training state)")
    header = _parse_header(sp, state.get("header"))
    module = unwrap(model)
    check_compatible(sp, header, expected if expected is not None else module.cfg)
    _load_weights(sp, module, state["model"])
    return {**state, "header": header}


def _load_weights(path, module: torch.nn.Module, tensors: dict) -> None:
    try:
        module.load_state_dict(tensors, strict=True)
    except RuntimeError as e:  # same config but other tensor names/shapes: a damaged file
        raise ArtifactError(f"{path}: tensors: do not match the network ({str(e).splitlines()[0]})") from None


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[torch.nn.Module, dict]:
    """Build the network a checkpoint describes and load it (eval mode). Returns (model, header)."""
    header = read_header(path)
    try:
        cfg = ModelConfig.from_dict(header["model"])
    except (KeyError, TypeError, ValueError) as e:
        raise ArtifactError(f"{path}: metadata.{_KEY}.model: not a valid model config ({e})") from None
    model = build_model(cfg)
    load_checkpoint(path, model, cfg, map_location=device)
    return model.to(device).eval(), header


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The plain module under DDP (``.module``) and torch.compile (``._orig_mod``) wrappers."""
    while True:
        if hasattr(model, "_orig_mod"):
            model = model._orig_mod
        elif isinstance(model, torch.nn.parallel.DistributedDataParallel):
            model = model.module
        else:
            return model
