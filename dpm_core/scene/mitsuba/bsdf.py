"""Mitsuba BSDFs -> the project's materials (Diffuse, Mirror, Dielectric).

Mapping (also the README table):

* ``diffuse``: ``reflectance`` (constant rgb / uniform spectrum / float; default 0.5) ->
  ``Diffuse(albedo)``. The project's surfaces are all two-sided, so Mitsuba's black back
  face of a one-sided diffuse is not reproduced; ``twosided`` is unwrapped.
* ``dielectric`` / ``thindielectric``: ``ior = int_ior / ext_ior`` (numbers or Mitsuba's
  named IORs, defaults ``bk7`` / ``air``). A smooth interface depends on that ratio only,
  so the mapping is exact for a single object; when ``ext_ior`` is not air-like a warning
  says the scene's other objects still sit in air. ``specular_transmittance`` ->
  ``transmittance``; ``specular_reflectance`` must be 1. ``thindielectric`` only on a
  rectangle (the project's quads are thin panes with exactly Mitsuba's slab reflectance
  ``2R / (1 + R)``).
* ``bumpmap`` over a ``bitmap`` texture: the nested BSDF plus a :class:`BumpSpec` (``scale``,
  the bitmap's ``filename``, ``filter_type``, ``wrap_mode``, ``raw``); the shape mapping bakes
  the texture (:mod:`.convert`). ``flip_invalid_normals`` and ``use_shadowing_function`` must
  keep their default (true: what the renderer does); a bitmap ``to_uv`` is refused.
* ``conductor``, ``roughconductor`` with ``alpha <= MIRROR_ALPHA_MAX`` -> ``Mirror`` whose
  reflectance is ``specular_reflectance`` times the normal-incidence reflectance
  ``((n-1)^2 + k^2) / ((n+1)^2 + k^2)`` of the given ``eta``/``k``, or of a named material
  from :data:`CONDUCTOR_F0` (approximate linear-RGB values), or 1 for ``material="none"``
  (Mitsuba's default). The project's mirror has no angle-dependent Fresnel term.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from .. import model as m
from ..limits import BUMP_SCALE_MAX
from .values import Props, number, numbers
from .xmltree import Node, fail

# Mitsuba's IOR table (include/mitsuba/render/ior.h; Hecht, Optics; 0-20 C, ~589 nm).
IOR_TABLE = {
    "vacuum": 1.0, "helium": 1.000036, "hydrogen": 1.000132, "air": 1.000277,
    "carbon dioxide": 1.00045, "water": 1.3330, "acetone": 1.36, "ethanol": 1.361,
    "carbon tetrachloride": 1.461, "glycerol": 1.4729, "benzene": 1.501,
    "silicone oil": 1.52045, "bromine": 1.661, "water ice": 1.31, "fused quartz": 1.458,
    "pyrex": 1.470, "acrylic glass": 1.49, "polypropylene": 1.49, "bk7": 1.5046,
    "sodium chloride": 1.544, "amber": 1.55, "pet": 1.5750, "diamond": 2.419,
}
AIR_LIKE = 1.001  # ext_ior at or below this counts as air: the project's outside medium
MIRROR_ALPHA_MAX = 0.01  # roughconductor alpha up to this is treated as a perfect mirror
# Normal-incidence reflectance (linear RGB) of Mitsuba's named conductors that are
# supported; approximate values from measured n, k (Hoffman, "Physics and Math of Shading").
CONDUCTOR_F0 = {
    "none": (1.0, 1.0, 1.0), "Ag": (0.972, 0.960, 0.915), "Al": (0.913, 0.922, 0.924),
    "Au": (1.000, 0.766, 0.336), "Cu": (0.955, 0.638, 0.538), "Cr": (0.549, 0.556, 0.554),
}
SUPPORTED = ("diffuse, twosided, dielectric, thindielectric, conductor, roughconductor (alpha <= 0.01), "
             "bumpmap (bitmap)")


@dataclass(frozen=True)
class BumpSpec:
    """A ``bumpmap``'s bitmap: ``node`` (the ``<texture>``, for messages), ``filename`` as
    written, ``scale``, ``filter`` / ``wrap`` (the model's names) and ``raw`` (false: an
    8/16-bit PNG is sRGB-decoded first, as Mitsuba does)."""

    node: Node
    filename: str
    scale: float
    filter: str
    wrap: str
    raw: bool


@dataclass(frozen=True)
class MatSpec:
    """A mapped material plus what the shape mapping must know: ``thin`` (thindielectric:
    only a rectangle can carry it), ``inside_out`` (int_ior < ext_ior: the mesh's
    winding is reversed and ``ior`` inverted, exact for meshes only) and ``bump`` (a bitmap
    bump map over it, or None)."""

    material: m.Material
    thin: bool = False
    inside_out: bool = False
    bump: Optional[BumpSpec] = None


Unsupported = Callable[[Node, str, str], None]


def color(node: Node, props: Props, name: str, default, unsupported: Unsupported):
    """A constant colour property, or ``None`` after a lenient skip of a texture/spectrum."""
    n = props.node_of(name)
    if n is None:
        return tuple(float(c) for c in np.broadcast_to(default, 3))
    if n.tag in ("float", "integer"):
        return (number(n, n.get("value")),) * 3
    if n.tag == "rgb":
        v = numbers(n, n.get("value"), (1, 3))
        return tuple(v * 3 if len(v) == 1 else v)
    if n.tag == "spectrum":
        if n.get("filename") is None and n.get("value") is not None and ":" not in n.get("value"):
            return (number(n, n.get("value")),) * 3
        unsupported(n, "a wavelength-dependent <spectrum>", "<rgb> or a uniform <spectrum value=\"x\">")
        return None
    if n.tag == "texture":
        unsupported(n, f"a <texture type={n.get('type')!r}> {name}", f"a constant <rgb name=\"{name}\">")
        return None
    fail(n, f"expected <rgb>, <spectrum> or <float>, got <{n.tag}>")


def _unit(node: Node, c, what: str):
    if not all(0.0 <= x <= 1.0 for x in c):
        fail(node, f"{what}: must be in [0, 1] per channel, got {list(c)}")
    return tuple(float(x) for x in c)


def _ior(props: Props, name: str, default: str) -> float:
    n = props.node_of(name)
    if n is None:
        return IOR_TABLE[default]
    if n.tag in ("float", "integer"):
        v = number(n, n.get("value"))
        if v <= 0:
            fail(n, f"must be > 0, got {v}")
        return v
    if n.tag == "string":
        key = (n.get("value") or "").lower()
        if key not in IOR_TABLE:
            fail(n, f"unknown IOR name {n.get('value')!r} (Mitsuba's table: {', '.join(IOR_TABLE)})")
        return IOR_TABLE[key]
    fail(n, f"expected <float> or <string>, got <{n.tag}>")


def map_bsdf(node: Node, unsupported: Unsupported, warn: Callable[[str], None]) -> Optional[MatSpec]:
    """Map one ``<bsdf>`` element; ``None`` after a lenient skip."""
    kind = node.get("type")
    props = Props(node)
    if kind == "twosided":
        inner = [c for c in node.children if c.tag == "bsdf"]
        if len(inner) != 1:
            unsupported(node, "a twosided BSDF with different front and back BSDFs", "one nested <bsdf>")
            return None
        return map_bsdf(inner[0], unsupported, warn)
    if kind == "bumpmap":
        return _bumpmap(node, props, unsupported, warn)
    if kind == "diffuse":
        c = color(node, props, "reflectance", 0.5, unsupported)
        return None if c is None else MatSpec(m.Diffuse(_unit(node, c, "reflectance")))
    if kind in ("dielectric", "thindielectric"):
        return _dielectric(node, props, kind, unsupported, warn)
    if kind in ("conductor", "roughconductor"):
        return _conductor(node, props, kind, unsupported)
    nearest = {"roughdielectric": "dielectric", "plastic": "diffuse", "roughplastic": "diffuse",
               "roughdiffuse": "diffuse", "principled": "diffuse or conductor"}.get(kind, "diffuse")
    unsupported(node, f"BSDF type {kind!r}", f"{nearest} (supported: {SUPPORTED})")
    return None


def _bumpmap(node: Node, props: Props, unsupported: Unsupported, warn) -> Optional[MatSpec]:
    inner = [c for c in node.children if c.tag == "bsdf"]
    textures = [c for c in node.children if c.tag == "texture"]
    if len(inner) != 1 or len(textures) != 1:
        fail(node, f"a bumpmap takes one nested <bsdf> and one <texture>, got {len(inner)} and {len(textures)}")
    spec = map_bsdf(inner[0], unsupported, warn)
    if spec is None:
        return None
    if spec.bump is not None:
        unsupported(inner[0], "a bumpmap inside a bumpmap", "one bumpmap")
        return spec
    for flag in ("flip_invalid_normals", "use_shadowing_function"):
        if not props.bool(flag, True):
            unsupported(props.node_of(flag), f"bumpmap {flag} = false", f"{flag} = true (the default)")
            return spec
    tex = textures[0]
    if tex.get("type") != "bitmap":
        unsupported(tex, f"a <texture type={tex.get('type')!r}> bump map", "a bitmap texture")
        return spec
    tp = Props(tex)
    if tp.has("to_uv"):
        unsupported(tp.node_of("to_uv"), "a bitmap to_uv transform", "the shape's own UVs (no to_uv)")
        return spec
    if tp.has("data") or not tp.has("filename"):
        fail(tex, "a bitmap bump map needs <string name=\"filename\"> (a PNG or EXR file)")
    filt = tp.string("filter_type", "bilinear")
    wrap = tp.string("wrap_mode", "repeat")
    if filt not in m.BUMP_FILTERS:
        fail(tp.node_of("filter_type"), f"expected one of {list(m.BUMP_FILTERS)}, got {filt!r}")
    if wrap not in m.BUMP_WRAPS:
        fail(tp.node_of("wrap_mode"), f"expected one of {list(m.BUMP_WRAPS)}, got {wrap!r}")
    scale = props.float("scale", 1.0)
    if abs(scale) > BUMP_SCALE_MAX:
        fail(props.node_of("scale"), f"must be within +-{BUMP_SCALE_MAX:g}, got {scale}")
    bump = BumpSpec(tex, tp.string("filename"), scale, filt, wrap, tp.bool("raw", False))
    return MatSpec(spec.material, spec.thin, spec.inside_out, bump)


def _dielectric(node, props, kind, unsupported, warn) -> Optional[MatSpec]:
    int_ior, ext_ior = _ior(props, "int_ior", "bk7"), _ior(props, "ext_ior", "air")
    sr = color(node, props, "specular_reflectance", 1.0, unsupported)
    st = color(node, props, "specular_transmittance", 1.0, unsupported)
    if sr is None or st is None:
        return None
    if any(abs(x - 1.0) > 1e-6 for x in sr):
        unsupported(props.node_of("specular_reflectance"), "specular_reflectance != 1 on a dielectric",
                    "specular_reflectance 1 (the model's dielectric reflects by Fresnel alone)")
        return None
    eta = int_ior / ext_ior
    if abs(eta - 1.0) < 1e-6:
        unsupported(node, f"an index-matched dielectric (int_ior == ext_ior == {int_ior}) is invisible",
                    "remove the shape")
        return None
    if ext_ior > AIR_LIKE:
        warn(f"{node.file}: {node.path}: ext_ior {ext_ior} is not air: mapped to the ratio "
             f"ior = int_ior/ext_ior = {eta:.6g}, exact for this surface, but every other object of "
             f"the scene still sits in air")
    inside_out = eta < 1.0
    mat = m.Dielectric(ior=float(max(eta, 1.0 / eta)), transmittance=_unit(node, st, "specular_transmittance"))
    return MatSpec(mat, thin=kind == "thindielectric", inside_out=inside_out)


def _conductor(node, props, kind, unsupported) -> Optional[MatSpec]:
    if kind == "roughconductor":
        for a in ("alpha", "alpha_u", "alpha_v"):
            an = props.node_of(a)
            if an is not None and an.tag == "texture":
                unsupported(an, "a textured roughness", f"a constant <float name=\"{a}\">")
                return None
        alpha = max(props.float(a, 0.1 if a == "alpha" else props.float("alpha", 0.1))
                    for a in ("alpha", "alpha_u", "alpha_v"))
        if alpha > MIRROR_ALPHA_MAX:
            unsupported(node, f"a rough conductor (alpha = {alpha} > {MIRROR_ALPHA_MAX})",
                        f"conductor (a perfect mirror), or alpha <= {MIRROR_ALPHA_MAX}")
            return None
    sr = color(node, props, "specular_reflectance", 1.0, unsupported)
    if sr is None:
        return None
    if props.has("eta") or props.has("k"):
        eta = color(node, props, "eta", 0.0, unsupported)
        k = color(node, props, "k", 1.0, unsupported)
        if eta is None or k is None:
            return None
        f0 = tuple(((n - 1) ** 2 + kk ** 2) / ((n + 1) ** 2 + kk ** 2) for n, kk in zip(eta, k))
    else:
        name = props.string("material", "none")
        if name not in CONDUCTOR_F0:
            unsupported(props.node_of("material") or node, f"conductor material {name!r}",
                        f"one of {sorted(CONDUCTOR_F0)}, or eta/k as <rgb>")
            return None
        f0 = CONDUCTOR_F0[name]
    refl = tuple(a * b for a, b in zip(sr, f0))
    return MatSpec(m.Mirror(_unit(node, refl, "specular_reflectance x conductor reflectance")))
