"""Image error metrics for caustic radiance, restricted to shading points.

Every metric compares a test image ``x`` with a reference ``y`` (both linear RGB caustic radiance,
W m^-2 sr^-1, ``[H, W, 3]``) over the pixels where ``mask`` (``[H, W]``, True = shading point) is
set; pixels outside the mask are ignored, whatever they hold.

* **relMSE** = ``mean((x - y)^2 / (y^2 + 0.01))`` over masked pixels and the three channels (the
  0.01, in (W m^-2 sr^-1)^2, keeps dark pixels from dominating: the usual relMSE of the rendering
  literature, e.g. Rousselle et al.; :data:`RELMSE_EPS`).
* **PSNR** and **SSIM** on the *linear* radiance (scikit-image) with ``data_range`` = the
  reference's maximum RGB value over the shading points (:func:`data_range`). Linear, not tone
  mapped, so the number does not depend on a display curve or exposure (FLIP covers perception);
  the price is that both are dominated by the bright caustic cores. PSNR is
  ``10 log10(range^2 / MSE)``; SSIM's map (uniform 7x7 window, per channel) is averaged
  over the shading points only.
* **FLIP** in HDR mode (``flip-evaluator``, NVIDIA's reference implementation, default
  67 pixels per degree, ACES tone mapper, FLIP's exposure-range formula on the reference's lit
  shading points, :func:`flip_exposures`): the mean of the per-pixel FLIP map over the shading
  points. An all-black reference has no exposure range:
  FLIP is 0 if the test is black too, else NaN.
"""

from __future__ import annotations

import math
import os

import numpy as np

RELMSE_EPS = 0.01
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])   # linear sRGB / Rec. 709
METRICS = ("relmse", "psnr", "ssim", "flip")
SSIM_MIN_PX = 3   # the smallest SSIM window: images need at least 3x3 pixels
LOWER_IS_BETTER = {"relmse": True, "psnr": False, "ssim": False, "flip": True}


def _prepare(x, y, mask):
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    if x.shape != y.shape or x.ndim != 3 or x.shape[2] != 3:
        raise ValueError(f"images: expected two [H, W, 3] arrays of the same shape, got {x.shape} and {y.shape}")
    m = np.ones(x.shape[:2], bool) if mask is None else np.asarray(mask) > 0.5
    if m.shape != x.shape[:2]:
        raise ValueError(f"mask: expected shape {x.shape[:2]}, got {m.shape}")
    if not m.any():
        raise ValueError("mask: no shading points")
    if not (np.isfinite(x[m]).all() and np.isfinite(y[m]).all()):
        raise ValueError("images: non-finite values at shading points")
    return x, y, m


def relmse(x, y, mask=None, eps: float = RELMSE_EPS) -> float:
    """``mean((x - y)^2 / (y^2 + eps))`` over masked pixels and channels (dimensionless)."""
    x, y, m = _prepare(x, y, mask)
    return float(np.mean((x[m] - y[m]) ** 2 / (y[m] ** 2 + eps)))


def relmse_map(x, y, mask=None, eps: float = RELMSE_EPS) -> np.ndarray:
    """Per-pixel relMSE ([H, W], channel mean), 0 outside the mask: the error map of the report."""
    x, y, m = _prepare(x, y, mask)
    e = ((x - y) ** 2 / (y ** 2 + eps)).mean(2)
    return np.where(m, e, 0.0)


def data_range(y, mask=None) -> float:
    """The peak of PSNR/SSIM: the reference's largest RGB value over the shading points
    (W m^-2 sr^-1); 1.0 for an all-black reference (no caustic: any positive range gives the same
    ranking, and PSNR stays finite)."""
    y = np.asarray(y, np.float64)
    m = np.ones(y.shape[:2], bool) if mask is None else np.asarray(mask) > 0.5
    peak = float(y[m].max()) if m.any() else 0.0
    return peak if peak > 0 else 1.0


def psnr(x, y, mask=None, range_: float | None = None) -> float:
    """``10 log10(range^2 / MSE)`` over masked pixels and channels (dB); inf for identical images."""
    from skimage.metrics import peak_signal_noise_ratio

    x, y, m = _prepare(x, y, mask)
    r = data_range(y, m) if range_ is None else float(range_)
    if np.array_equal(x[m], y[m]):
        return math.inf   # skimage divides by zero here (and warns)
    return float(peak_signal_noise_ratio(y[m], x[m], data_range=r))


def ssim(x, y, mask=None, range_: float | None = None) -> float:
    """Mean SSIM over the shading points (scikit-image's map, 7x7 uniform window or the largest
    odd window that fits a small image, per channel, then the channel mean); non-shading pixels
    are set to black in both images first."""
    from skimage.metrics import structural_similarity

    x, y, m = _prepare(x, y, mask)
    r = data_range(y, m) if range_ is None else float(range_)
    win = min(7, *(s if s % 2 else s - 1 for s in x.shape[:2]))
    if win < SSIM_MIN_PX:
        raise ValueError(f"images: SSIM needs at least {SSIM_MIN_PX}x{SSIM_MIN_PX} pixels, got {x.shape[:2]}")
    # Non-shading pixels are black in both images (as for FLIP), so whatever the test image holds
    # there cannot reach a shading point's window.
    x, y = np.where(m[..., None], x, 0.0), np.where(m[..., None], y, 0.0)
    _, smap = structural_similarity(y, x, data_range=r, channel_axis=2, win_size=win, full=True)
    return float(smap[m].mean())


# FLIP's HDR exposure range (Andersson et al. 2021, Sec. 4; flip-evaluator's own formula, checked
# against its automatic values): x_max solves ACES(x) = 0.85, start = log2(x_max / Y_max),
# stop = log2(x_max / Y_median), ceil(stop - start) exposures (at least 2).
_ACES = (0.6 * 0.6 * 2.51, 0.6 * 0.03, 0.6 * 0.6 * 2.43, 0.6 * 0.59, 0.14)
_A, _B, _C = _ACES[0] - 0.85 * _ACES[2], _ACES[1] - 0.85 * _ACES[3], -0.85 * _ACES[4]
_X_MAX = (-_B + math.sqrt(_B * _B - 4 * _A * _C)) / (2 * _A)


def flip_exposures(y, mask) -> dict:
    """FLIP's exposure parameters with ``Y_median`` taken over the *lit* shading points (reference
    luminance > 0) instead of every pixel: a caustic image is mostly black, and with the median
    of all pixels the range would span ~25 stops of exposures of near-black noise (and cost ~10x
    the time). ``Y_max`` is the reference's maximum luminance, as in FLIP."""
    lum = np.asarray(y, np.float64) @ LUMINANCE
    lit = lum[(np.asarray(mask) > 0.5) & (lum > 0)]
    start = math.log2(_X_MAX / lit.max())
    stop = max(start, math.log2(_X_MAX / np.median(lit)))
    return {"startExposure": start, "stopExposure": stop, "numExposures": max(2, math.ceil(stop - start))}


def flip_hdr(x, y, mask=None) -> float:
    """Mean HDR-FLIP error over the shading points (0 = identical; in [0, 1]); exposure range
    from :func:`flip_exposures`."""
    # flip-evaluator ships its own libgomp; next to torch's (loaded by then) the two runtimes'
    # threads spin against each other and a call took 200x longer (0.6 s instead of 3 ms at
    # 24x24, measured). Passive waiting, read when flip's runtime loads on first import, fixes it.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import flip_evaluator

    x, y, m = _prepare(x, y, mask)
    # Outside the mask both images are black (a viewer sees black there too).
    xm = np.where(m[..., None], np.maximum(x, 0.0), 0.0).astype(np.float32)
    ym = np.where(m[..., None], np.maximum(y, 0.0), 0.0).astype(np.float32)
    if not (ym.astype(np.float64) @ LUMINANCE > 0).any():
        return 0.0 if not xm.any() else math.nan
    fmap, _, _ = flip_evaluator.evaluate(ym, xm, "HDR", applyMagma=False, computeMeanError=False,
                                         parameters=flip_exposures(ym, m))
    return float(np.asarray(fmap).reshape(m.shape)[m].mean())


def compute_metrics(x, y, mask=None, metrics=METRICS) -> dict[str, float]:
    """The ``metrics`` (default all of :data:`METRICS`) of one test image against its reference;
    a metric not asked for is NaN (FLIP costs ~1.4 s per 512x512 image on the 2-core dev box)."""
    r = data_range(y, mask)
    fns = {"relmse": lambda: relmse(x, y, mask), "psnr": lambda: psnr(x, y, mask, r),
           "ssim": lambda: ssim(x, y, mask, r), "flip": lambda: flip_hdr(x, y, mask)}
    unknown = set(metrics) - set(fns)
    if unknown:
        raise ValueError(f"metrics: unknown {sorted(unknown)} (known: {list(METRICS)})")
    return {k: (fns[k]() if k in metrics else math.nan) for k in METRICS}


def exposure(y, mask=None, percentile: float = 99.0) -> float:
    """Display scale: the reference's ``percentile`` of non-zero luminance maps to 0.8. Used for
    every image of a scene (same scale for ground truth and methods); never for metrics."""
    lum = np.asarray(y, np.float64) @ LUMINANCE
    ok = lum > 0 if mask is None else (np.asarray(mask) > 0.5) & (lum > 0)
    return 0.8 / float(np.percentile(lum[ok], percentile)) if ok.any() else 1.0


def tonemap(rgb, scale: float, mask=None) -> np.ndarray:
    """Linear RGB -> uint8 sRGB-ish (scale, clip, gamma 1/2.2); masked-out pixels black."""
    v = np.clip(np.nan_to_num(np.asarray(rgb, np.float64)) * scale, 0.0, 1.0) ** (1 / 2.2)
    if mask is not None:
        v = np.where(np.asarray(mask)[..., None] > 0.5, v, 0.0)
    return (v * 255 + 0.5).astype(np.uint8)


def brightest_window(y, mask=None, size: int = 32) -> tuple[int, int, int]:
    """``(row, col, size)`` of the ``size`` x ``size`` window (clipped to the image) holding the most
    reference luminance: where the zoomed inset of the report looks."""
    from scipy.ndimage import uniform_filter

    lum = np.asarray(y, np.float64) @ LUMINANCE
    if mask is not None:
        lum = np.where(np.asarray(mask) > 0.5, lum, 0.0)
    H, W = lum.shape
    s = max(1, min(size, H, W))
    box = uniform_filter(lum, size=s, mode="constant")
    r, c = np.unravel_index(int(np.argmax(box)), box.shape)
    r0 = int(min(max(r - s // 2, 0), H - s))
    c0 = int(min(max(c - s // 2, 0), W - s))
    return r0, c0, s
