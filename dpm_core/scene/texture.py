"""Height textures of bitmap bump maps: PNG or EXR files -> float32 [H, W], validated.

Row 0 of the array is the file's first (top) row, i.e. v = 0 of the UV parameterisation
(Mitsuba 3's bitmap convention: texel (x, y) covers u in [x, x + 1] / W, v in [y, y + 1] / H).
Values: PNG 8-bit v / 255, 16-bit v / 65535, read raw (no sRGB decoding: the Mitsuba importer
decodes sRGB itself where Mitsuba would, and bakes the result into an EXR); RGB(A) becomes the
luminance 0.212671 R + 0.715160 G + 0.072169 B (Mitsuba's ``luminance``), alpha is ignored;
EXR channel ``Y``, else the luminance of ``R``, ``G``, ``B``.

Hostile input: at most ``MAX_TEXTURE_BYTES`` on disk and ``MAX_TEXELS`` texels, each side at most
``MAX_TEXTURE_SIDE``, checked from the header before any pixel is decoded (a small PNG or EXR can
declare a huge image); values must be finite. Every problem is one :class:`SceneError` line
naming the file.
"""

from __future__ import annotations

import functools
import os
import warnings
from pathlib import Path

import numpy as np

from .limits import SceneError, clip, one_line

MAX_TEXTURE_BYTES = 1 << 28      # 256 MiB on disk
MAX_TEXTURE_SIDE = 16384         # texels per side
MAX_TEXELS = 1 << 26             # 64M texels: 256 MB of float32 on the device
LUMINANCE = (0.212671, 0.715160, 0.072169)   # Mitsuba 3's luminance() weights (linear sRGB)
SUFFIXES = (".png", ".exr")


class _Bad(Exception):
    """A problem in a texture file; the message is the part after the file name."""


def load_height_map(path: str | os.PathLike, label: str | None = None) -> np.ndarray:
    """The height texture of ``path`` as read-only float32 [H, W] (row 0 = v = 0). Raises
    :class:`SceneError` ``"<label>: <what>"``, ``label`` defaulting to the path."""
    path = Path(path)
    label = one_line(str(path) if label is None else label)
    try:
        st = _check_file(path)
        return _load(str(path.resolve()), st.st_mtime_ns, st.st_size)
    except _Bad as e:
        raise SceneError(f"{label}: {e}") from None


def _check_file(path: Path) -> os.stat_result:
    if path.suffix.lower() not in SUFFIXES:
        raise _Bad(f"expected a .png or .exr file, got suffix {path.suffix.lower()!r}")
    try:
        st = path.stat()
    except (OSError, ValueError) as e:
        raise _Bad(f"cannot read ({getattr(e, 'strerror', None) or e})") from None
    if not path.is_file():
        raise _Bad("not a file")
    if st.st_size > MAX_TEXTURE_BYTES:
        raise _Bad(f"{st.st_size} bytes, at most {MAX_TEXTURE_BYTES} supported")
    return st


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """The sRGB transfer function's inverse (IEC 61966-2-1), on values in [0, 1]."""
    x = np.asarray(x, np.float64)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def read_texels(path: str | os.PathLike, srgb: bool = False) -> np.ndarray:
    """Decode ``path`` to float64 [H, W] luminance (the checks of :func:`load_height_map`, no
    cache); ``srgb=True`` decodes an 8/16-bit PNG's sRGB encoding first (per channel, before the
    luminance), as Mitsuba's bitmap does unless ``raw``. For the importer."""
    path = Path(path)
    try:
        _check_file(path)
        a = _decode(str(path), srgb)
        if not np.isfinite(a.astype(np.float32)).all():
            raise _Bad("values must be finite in float32")
        return a
    except _Bad as e:
        raise SceneError(f"{one_line(str(path))}: {e}") from None


@functools.lru_cache(maxsize=16)
def _load(path: str, mtime_ns: int, size: int) -> np.ndarray:
    """Decode once per (file, modification time, size): a scene's textures are validated by
    ``load_scene`` and uploaded by ``build_device_scene``."""
    a = _decode(path, False).astype(np.float32)
    if not np.isfinite(a).all():
        raise _Bad("values must be finite in float32")
    a.setflags(write=False)
    return a


def _check_size(w: int, h: int) -> None:
    if not (1 <= w <= MAX_TEXTURE_SIDE and 1 <= h <= MAX_TEXTURE_SIDE) or w * h > MAX_TEXELS:
        raise _Bad(f"{w} x {h} texels, at most {MAX_TEXTURE_SIDE} per side and {MAX_TEXELS} in all")


def _decode(path: str, srgb: bool) -> np.ndarray:
    if path.lower().endswith(".exr"):
        return _decode_exr(path)
    return _decode_png(path, srgb)


def _decode_png(path: str, srgb: bool) -> np.ndarray:
    from PIL import Image  # imported here: only scenes with bitmaps need it

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                if im.format != "PNG":
                    raise _Bad(f"not a PNG image (found {im.format or 'no image format'})")
                _check_size(*im.size)  # from the header: nothing decoded yet
                mode = im.mode
                im.load()
                if mode in ("L", "LA", "RGB", "RGBA"):
                    a = np.asarray(im.convert("RGB" if mode.startswith("RGB") else "L"), np.float64) / 255.0
                elif mode in ("I;16", "I;16B", "I;16L", "I"):
                    a = np.asarray(im, np.float64) / 65535.0
                else:
                    raise _Bad(f"PNG mode {mode!r} not supported (expected grey or RGB, 8 or 16 bits)")
    except _Bad:
        raise
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as e:
        raise _Bad(f"image too large ({clip(str(e))})") from None
    except Exception as e:  # PIL raises OSError, SyntaxError, ValueError, zlib.error ... for bad data
        raise _Bad(f"cannot decode PNG ({clip(str(e) or type(e).__name__)})") from None
    if srgb:
        a = srgb_to_linear(a)
    if a.ndim == 3:
        a = a @ np.asarray(LUMINANCE)
    return a


def _decode_exr(path: str) -> np.ndarray:
    import OpenEXR

    try:
        with OpenEXR.File(path, header_only=True) as f:
            (x0, y0), (x1, y1) = (tuple(int(c) for c in p) for p in f.header()["dataWindow"])
    except Exception as e:
        raise _Bad(f"cannot read EXR header ({clip(str(e) or type(e).__name__)})") from None
    _check_size(x1 - x0 + 1, y1 - y0 + 1)
    try:
        with OpenEXR.File(path, separate_channels=True) as f:
            ch = {k: np.asarray(v.pixels, np.float64) for k, v in f.channels().items()}
    except Exception as e:
        raise _Bad(f"cannot decode EXR ({clip(str(e) or type(e).__name__)})") from None
    if "Y" in ch:
        a = ch["Y"]
    elif all(c in ch for c in "RGB"):
        a = sum(w * ch[c] for w, c in zip(LUMINANCE, "RGB"))
    else:
        raise _Bad(f"EXR needs a Y channel or R, G, B (has {sorted(ch)[:8]})")
    if a.ndim != 2:
        raise _Bad(f"EXR channel has shape {a.shape}, expected 2-D")
    if not np.isfinite(a).all():
        raise _Bad(f"{int((~np.isfinite(a)).sum())} non-finite texels (NaN or inf)")
    return a
