"""OpenEXR images with named layers, written atomically, read with validation.

Layers are given as ``"<layer>.<channels>"`` keys, e.g. ``"position.XYZ"``
(channels position.X, position.Y, position.Z), ``"mask.Y"``, or a bare
``"RGB"`` for the default layer. Values are float32. Header metadata holds
strings, ints and floats; integers that may pass 2^31 (emitted path counts)
are stored as strings by the caller.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import OpenEXR

from .atomic import atomic_path
from ..errors import ArtifactError


def _channels(key: str) -> list[str]:
    layer, _, letters = key.rpartition(".")
    return [f"{layer}.{c}" if layer else c for c in letters]


def write_exr(path: str | os.PathLike, layers: dict[str, np.ndarray], meta: dict | None = None) -> None:
    """Write ``layers`` (each [H, W] or [H, W, C] with C = len(channel letters))."""
    channels = {}
    shape = None
    for key, arr in layers.items():
        names = _channels(key)
        a = np.asarray(arr, np.float32)
        if a.ndim == 2:
            a = a[..., None]
        if a.shape[-1] != len(names):
            raise ValueError(f"{key}: expected {len(names)} channels, got array of shape {a.shape}")
        if shape is not None and a.shape[:2] != shape:
            raise ValueError(f"{key}: shape {a.shape[:2]} differs from {shape}")
        shape = a.shape[:2]
        if not np.isfinite(a).all():
            # never write an image a later stage would have to reject (e.g. infinite photon flux)
            raise ArtifactError(f"{path}: {key}: {int((~np.isfinite(a)).sum())} non-finite values; not written")
        for i, n in enumerate(names):
            # OpenEXR writes strided views wrongly: give it contiguous planes.
            channels[n] = np.ascontiguousarray(a[..., i])
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    header.update(meta or {})
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, channels) as f:
            f.write(str(tmp))


def read_exr(path: str | os.PathLike, keys: list[str], allow_nan: bool = False) -> tuple[dict, dict]:
    """Read the given layer keys; returns ``(layers, header)``.

    A missing file, a missing channel or a non-finite value is a
    :class:`ArtifactError` naming the file and the channel.
    """
    path = Path(path)
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            chans = {k: np.array(v.pixels, np.float32) for k, v in f.channels().items()}
            header = dict(f.header())
    except Exception as e:  # OpenEXR raises plain RuntimeError/OSError for every failure
        raise ArtifactError(f"{path}: cannot read EXR ({e})") from None
    out = {}
    for key in keys:
        planes = []
        for n in _channels(key):
            if n not in chans:
                raise ArtifactError(f"{path}: channel {n}: missing (file has {sorted(chans)})")
            c = chans[n]
            if not allow_nan and not np.isfinite(c).all():
                bad = int((~np.isfinite(c)).sum())
                raise ArtifactError(f"{path}: channel {n}: {bad} non-finite values (NaN or inf)")
            planes.append(c)
        out[key] = planes[0] if len(planes) == 1 else np.stack(planes, -1)
    return out, header
