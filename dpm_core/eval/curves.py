"""Speed-accuracy curves: interpolation on measured (cost, error) points, Pareto fronts, and the
equal-time / equal-photon / equal-quality comparisons built from them.

A method's curve is its measured points ``(cost, error)``, cost being total seconds or stored
photons, all > 0. Between measured points the curve is **piecewise linear in log-log**
(a power law ``error = a cost^-b`` between neighbours, which is what estimators follow), on the
curve's **monotone envelope**: the error reached at a cost is the best error measured at that cost
or less (``running minimum``), so noise never makes "more budget" look worse and the inverse
(cost needed for an error) is well defined: the first cost at which the envelope reaches it.

Outside the measured range nothing is extrapolated: :func:`error_at` and :func:`cost_to_reach`
return NaN, and :func:`cost_to_reach_bound` says which side the answer lies on (``"<"``: already
reached at the cheapest measured point, so the answer is at most its cost; ``">"``: not reached
at the largest measured cost) so a table can print ``<= 0.1 s`` or ``> 10 s``.
"""

from __future__ import annotations

import math
from typing import Iterable

import numpy as np


def _points(cost, error) -> tuple[np.ndarray, np.ndarray]:
    c = np.asarray(cost, np.float64).ravel()
    e = np.asarray(error, np.float64).ravel()
    if c.shape != e.shape:
        raise ValueError(f"cost/error: expected the same number of points, got {c.size} and {e.size}")
    ok = np.isfinite(c) & np.isfinite(e) & (c > 0) & (e > 0)
    c, e = c[ok], e[ok]
    order = np.lexsort((e, c))
    return c[order], e[order]


def envelope(cost, error) -> tuple[np.ndarray, np.ndarray]:
    """The monotone envelope: points sorted by cost (one per distinct cost, its best error),
    errors replaced by their running minimum. Non-finite or non-positive points are dropped."""
    c, e = _points(cost, error)
    if c.size == 0:
        return c, e
    keep = np.r_[True, c[1:] != c[:-1]]   # lexsort put each cost's best error first
    c, e = c[keep], e[keep]
    return c, np.minimum.accumulate(e)


def error_at(cost, error, at: float) -> float:
    """Envelope error at cost ``at`` (log-log linear between measured points); NaN outside
    ``[min cost, max cost]``."""
    c, e = envelope(cost, error)
    if c.size == 0 or not (c[0] <= at <= c[-1]):
        return math.nan
    if c.size == 1:
        return float(e[0])
    return float(np.exp(np.interp(math.log(at), np.log(c), np.log(e))))


def cost_to_reach(cost, error, target: float) -> float:
    """Smallest cost at which the envelope reaches ``error <= target`` (log-log linear inside the
    crossing segment); NaN when the target is not bracketed by the measured errors."""
    c, e = envelope(cost, error)
    if c.size == 0 or not (target > 0) or target < e[-1] or target > e[0]:
        return math.nan
    i = int(np.argmax(e <= target))     # first point at or below the target
    if i == 0 or e[i] == target:
        return float(c[i])
    le0, le1 = math.log(e[i - 1]), math.log(e[i])
    t = (math.log(target) - le0) / (le1 - le0)
    return float(math.exp(math.log(c[i - 1]) + t * (math.log(c[i]) - math.log(c[i - 1]))))


def cost_to_reach_bound(cost, error, target: float) -> tuple[str, float]:
    """``("=", cost)`` when the measured errors bracket ``target``; ``("<", cheapest cost)`` when
    even the cheapest point is below it (the answer is smaller than that cost); ``(">", largest
    cost)`` when no point reaches it; ``("?", nan)`` without points."""
    c, e = envelope(cost, error)
    if c.size == 0 or not (target > 0):
        return "?", math.nan
    if target > e[0]:
        return "<", float(c[0])
    if target < e[-1]:
        return ">", float(c[-1])
    return "=", cost_to_reach(cost, error, target)


def pareto_front(cost, error) -> np.ndarray:
    """Indices (into the inputs) of the non-dominated points, by increasing cost: no other point
    is at most as costly and at most as wrong with one of the two strictly better."""
    c = np.asarray(cost, np.float64).ravel()
    e = np.asarray(error, np.float64).ravel()
    ok = np.flatnonzero(np.isfinite(c) & np.isfinite(e))
    order = ok[np.lexsort((e[ok], c[ok]))]
    front, best = [], math.inf
    for i in order:
        if e[i] < best:
            front.append(int(i))
            best = e[i]
    return np.asarray(front, np.int64)


def power_law_fit(cost, error) -> tuple[float, float]:
    """Least-squares ``error = a cost^slope`` in log-log over the finite positive points:
    ``(a, slope)`` (slope < 0 for a converging method); NaN with fewer than two costs."""
    c, e = _points(cost, error)
    if np.unique(c).size < 2:
        return math.nan, math.nan
    slope, icpt = np.polyfit(np.log(c), np.log(e), 1)
    return float(math.exp(icpt)), float(slope)


def speedups(curves: dict[str, tuple[Iterable, Iterable]], reference: str,
             targets: Iterable[float]) -> dict[str, list[tuple[str, float, float]]]:
    """Equal quality: for each method and each target error, ``(bound, cost, cost / reference
    cost)`` -- the cost it needs to reach the target (see :func:`cost_to_reach_bound`) and how many
    times the reference's cost that is, bounded the same way as the cost (NaN where the reference
    itself does not reach the target within its measured range)."""
    targets = list(targets)
    rc, re_ = curves[reference]
    ref_cost = [cost_to_reach(rc, re_, t) for t in targets]
    out = {}
    for name, (c, e) in curves.items():
        rows = []
        for t, r in zip(targets, ref_cost):
            bound, v = cost_to_reach_bound(c, e, t)
            # A bounded need gives an equally bounded ratio (<= or >); NaN without a reference.
            rows.append((bound, v, v / r if bound in "=<>" and r > 0 else math.nan))
        out[name] = rows
    return out
