"""Typed property values of Mitsuba elements (``<float name=... value=...>`` etc.)."""

from __future__ import annotations

import logging
import math
import re

import numpy as np

from . import transform as tf
from .xmltree import Node, fail

log = logging.getLogger("dpm_core.scene.mitsuba")
_SEP = re.compile(r"[,\s]+")


def number(node: Node, text: str | None, what: str = "value") -> float:
    if text is None:
        fail(node, f"missing attribute {what!r}")
    try:
        v = float(text)
    except ValueError:
        fail(node, f"{what}: expected a number, got {text!r}")
    if not math.isfinite(v):
        fail(node, f"{what}: must be finite, got {text!r}")
    return v


def numbers(node: Node, text: str | None, counts: tuple[int, ...], what: str = "value") -> list[float]:
    if text is None:
        fail(node, f"missing attribute {what!r}")
    parts = [p for p in _SEP.split(text.strip()) if p]
    if len(parts) not in counts:
        fail(node, f"{what}: expected {' or '.join(map(str, counts))} numbers, got {text!r}")
    return [number(node, p, what) for p in parts]


class Props:
    """The named properties of one object element, typed on access."""

    def __init__(self, node: Node):
        self.node = node
        self.map = node.props()

    def has(self, name: str) -> bool:
        return name in self.map

    def _get(self, name: str, tags: tuple[str, ...]) -> Node | None:
        n = self.map.get(name)
        if n is not None and n.tag not in tags:
            fail(n, f"expected {' or '.join('<' + t + '>' for t in tags)}, got <{n.tag}>")
        return n

    def float(self, name: str, default: float | None = None) -> float:
        n = self._get(name, ("float", "integer"))
        if n is None:
            if default is None:
                fail(self.node, f"missing property {name!r}")
            return default
        return number(n, n.get("value"))

    def int(self, name: str, default: int, lo: int, hi: int) -> int:
        n = self._get(name, ("integer",))
        if n is None:
            return default
        text = n.get("value") or ""
        if not re.fullmatch(r"[+-]?\d{1,18}", text.strip()):
            fail(n, f"expected an integer in [{lo}, {hi}], got {text[:40]!r}")
        v = int(text)
        if not lo <= v <= hi:
            fail(n, f"expected an integer in [{lo}, {hi}], got {v}")
        return v

    def bool(self, name: str, default: bool) -> bool:
        n = self._get(name, ("boolean",))
        if n is None:
            return default
        text = (n.get("value") or "").strip().lower()
        if text not in ("true", "false"):
            fail(n, f"expected true or false, got {text!r}")
        return text == "true"

    def string(self, name: str, default: str | None = None) -> str | None:
        n = self._get(name, ("string",))
        return default if n is None else (n.get("value") or "")

    def point(self, name: str, default) -> np.ndarray:
        n = self._get(name, ("point", "vector"))
        if n is None:
            return np.asarray(default, np.float64)
        return vector_attrs(n, 0.0)

    def transform(self, name: str) -> np.ndarray:
        n = self._get(name, ("transform",))
        return np.eye(4) if n is None else parse_transform(n)

    def node_of(self, name: str) -> Node | None:
        return self.map.get(name)


def vector_attrs(n: Node, default: float) -> np.ndarray:
    """``value="x y z"`` (or one number for all three) or ``x=, y=, z=`` attributes."""
    if n.get("value") is not None:
        v = numbers(n, n.get("value"), (1, 3))
        return np.array(v * 3 if len(v) == 1 else v, np.float64)
    return np.array([number(n, n.get(a), a) if n.get(a) is not None else default for a in "xyz"])


def parse_transform(node: Node) -> np.ndarray:
    """Compose the operations of a ``<transform>`` (see :mod:`.transform`)."""
    m = np.eye(4)
    for op in node.children:
        if op.tag == "translate":
            t = tf.translate(vector_attrs(op, 0.0))
        elif op.tag == "scale":
            t = tf.scale(vector_attrs(op, 1.0))
        elif op.tag == "rotate":
            axis = vector_attrs(op, 0.0)
            if np.linalg.norm(axis) == 0:
                fail(op, "rotation axis must be non-zero (give x, y, z or value)")
            if abs(np.linalg.norm(axis) - 1) > 1e-6:
                log.warning("%s: %s: rotation axis %s is not unit length: like Mitsuba, it is used as "
                            "given and the transform is not a pure rotation", op.file, op.path, axis.tolist())
            t = tf.rotate(axis, number(op, op.get("angle"), "angle"))
        elif op.tag == "matrix":
            v = numbers(op, op.get("value"), (16, 9))
            if len(v) == 9:
                t = np.eye(4)
                t[:3, :3] = np.reshape(v, (3, 3))
            else:
                t = np.reshape(v, (4, 4))
                if np.abs(t[3] - [0, 0, 0, 1]).max() > 1e-9:
                    fail(op, f"projective matrices are not supported (last row must be 0 0 0 1, got {t[3].tolist()})")
        elif op.tag == "lookat":
            o, tg = (numbers(op, op.get(a), (3,), a) for a in ("origin", "target"))
            if op.get("up") is None:  # Mitsuba then picks an arbitrary roll; the image would differ
                fail(op, "lookat needs an up attribute (without it Mitsuba picks an arbitrary camera roll)")
            up = numbers(op, op.get("up"), (3,), "up")
            try:
                t = tf.look_at(o, tg, up)
            except ValueError as e:
                fail(op, str(e))
        else:
            fail(op, f"unknown transform operation <{op.tag}> (expected translate, rotate, scale, matrix or lookat)")
        m = t @ m
    if abs(np.linalg.det(m[:3, :3])) < 1e-300:
        fail(node, "transform is singular")
    return m
