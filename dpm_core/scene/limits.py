"""The error type of scene input and the physical ranges a scene must respect.

Every range here rejects a value that is either unphysical or would leave the
float32 range of the tracer; each is stated in SI units (metres, watts,
degrees). Why these numbers:

* ``MAX_COORD = 1e6`` m bounds every position, edge component and mesh vertex
  after scale and translate (1000 km). Squared distances then stay below ~1e13
  m^2, far inside float32 (3.4e38) even after the products of the intersection
  tests. It is a sanity bound, not a precision promise: float32 resolves about
  1e-7 of a scene's extent.
* ``MIN_SIZE = 1e-6`` m is the smallest radius, box edge, cylinder height,
  quad edge or mesh scale (a micrometre); quads and lights need an area of at
  least ``MIN_SIZE**2``. Smaller values round to zero-area primitives in float32.
* ``FOV_RANGE = [0.01, 179]`` degrees: the pinhole camera's tan(fov/2) must be
  finite and non-zero in float32 (179 deg already gives a 115:1 stretch).
* ``IOR_RANGE = (1, 10]``: the model's ``ior`` is relative to the outside medium
  (air) and the tracer treats the inside as the denser side, so 1 (no
  interface) and below are rejected; no transparent material exceeds ~4
  (germanium in the infrared; diamond 2.42), and ``ior**2`` terms must stay
  finite in float32.
* ``MAX_POWER = 1e12`` W per light and channel (a stadium is ~1e6 W): photon
  flux is ``power / N`` and radiance estimates divide by ``pi r^2`` with ``r``
  down to ~1e-6 m, so the largest estimate stays ~1e33 < 3.4e38. Total power
  over all lights and channels must be at least ``MIN_TOTAL_POWER = 1e-6`` W
  (a black scene traces only zeros, and per-photon flux must stay a normal
  float32 for up to 1e10 photons).
* ``MAX_PIXELS``: width and height are integers in [1, 16384] and
  ``width * height < 2**31``, so a one-thread-per-pixel launch indexes in int32.
* Bump maps: ``amplitude`` (a slope scale) in [0, 10], ``frequency`` in
  (0, 1e4] 1/m (features down to 0.1 mm), ``seed`` in [0, 2**31 - 1] (a Warp int32).
* Rotations are Euler angles in [-360, 360] degrees.
* Names and mesh paths are printable strings of at most ``MAX_NAME`` characters
  (no NUL, no newline: they end up in file names and one-line messages).
"""

from __future__ import annotations

import reprlib

from ..errors import InputError

MAX_COORD = 1e6             # m, |x| of any position
MIN_SIZE = 1e-6             # m, smallest radius / edge / scale
MAX_SIZE = 1e6              # m, largest radius / edge / scale
FOV_RANGE = (0.01, 179.0)   # degrees, inclusive
IOR_MAX = 10.0              # ior in (1, IOR_MAX]
MAX_POWER = 1e12            # W per light and channel
MIN_TOTAL_POWER = 1e-6      # W over all lights and channels
MAX_RESOLUTION = 16384      # pixels per side
MAX_PIXELS = 2**31 - 1      # width * height, int32 launch index
BUMP_AMPLITUDE_MAX = 10.0
BUMP_FREQUENCY_MAX = 1e4    # 1/m
BUMP_SCALE_MAX = 1e6        # |scale| of a bitmap bump map (height per UV unit)
SEED_MAX = 2**31 - 1
ROTATION_MAX = 360.0        # degrees
MAX_NAME = 256              # characters of a scene name or mesh path

EXCERPT = 80                # characters of a value quoted in an error message

_repr = reprlib.Repr()
_repr.maxlevel, _repr.maxlist, _repr.maxtuple, _repr.maxdict = 2, 6, 6, 4
_repr.maxstring, _repr.maxother, _repr.maxlong = EXCERPT, EXCERPT, 40


def excerpt(v: object) -> str:
    """A bounded, one-line rendering of a value for an error message: strings in
    quotes with control characters escaped, containers elided, at most ~80 characters."""
    s = _repr.repr(v) if isinstance(v, (str, list, tuple, dict, int)) else repr(v)
    return clip(s)


def one_line(s: str) -> str:
    """``s`` with control characters escaped (``\\n`` -> ``\\\\n``), so a message stays one line."""
    if s.isprintable():
        return s
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in s)


def clip(s: str, n: int = EXCERPT) -> str:
    """``s`` on one line and cut to ``n`` characters (for messages quoting a library's text)."""
    s = one_line(s)
    return s if len(s) <= n else s[:n - 3] + "..."


class SceneError(InputError):
    """Invalid scene or mesh input; the message is one line naming the file and key path."""

    def __init__(self, message: str):
        # A file name or a value can carry a newline; the contract is one line whatever the input.
        super().__init__(one_line(message))
