"""Preview images (PNG), written atomically. Tone mapping itself lives in dpm_core."""

from __future__ import annotations

import os

import numpy as np
from PIL import Image

from .artifacts import atomic_path


def write_png(path: str | os.PathLike, rgb8: np.ndarray) -> None:
    """Write an [H, W, 3] uint8 image."""
    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(rgb8, np.uint8)).save(tmp, format="PNG")
