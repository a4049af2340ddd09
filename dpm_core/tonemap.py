"""Tone mapping for previews and for the training loss."""

from __future__ import annotations

import numpy as np


def preview_srgb8(rgb: np.ndarray, mask: np.ndarray | None = None, percentile: float = 99.0) -> np.ndarray:
    """HDR linear RGB [H, W, 3] -> uint8 sRGB preview.

    Exposure is set so the ``percentile`` of the non-zero luminance maps to 0.8,
    then values are clipped and gamma-encoded (2.2). Masked-out pixels are black.
    Only for looking at images: never for metrics.
    """
    rgb = np.nan_to_num(np.asarray(rgb, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    lum = rgb @ np.array([0.2126, 0.7152, 0.0722])
    valid = lum > 0 if mask is None else (mask > 0) & (lum > 0)
    scale = 0.8 / np.percentile(lum[valid], percentile) if valid.any() else 1.0
    out = np.clip(rgb * scale, 0.0, 1.0) ** (1 / 2.2)
    if mask is not None:
        out = np.where(mask[..., None] > 0, out, 0.0)
    return (out * 255 + 0.5).astype(np.uint8)
