"""Per-scene comparisons of evaluated methods: the reference method, equal-photon, equal-time
and equal-quality tables, and the sentences a report says about them. Rows are the ``evaluate``
stage's (dicts with ``method``, ``family``, ``budget_kind``, ``budget``, ``photons``, ``t_total``,
the metrics, ...); all arithmetic on curves is :mod:`dpm_core.eval.curves`'."""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

from . import curves
from .metrics import LOWER_IS_BETTER

# Curves need an error that falls towards 0 as a method improves: PSNR and SSIM are turned into
# one (10^(-PSNR/10) is the MSE over range^2; 1 - SSIM).
def error_value(row: dict, metric: str) -> float:
    v = float(row[metric])
    if metric == "psnr":
        return 10.0 ** (-v / 10.0) if math.isfinite(v) else 0.0
    if metric == "ssim":
        return 1.0 - v
    return v


def by_method(rows: list[dict]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        out[r["method"]].append(r)
    return dict(out)


def method_curve(rows: list[dict], metric: str, cost: str) -> tuple[np.ndarray, np.ndarray]:
    """(cost, error) of one method's points: ``cost`` is ``t_total`` (s) or ``photons``."""
    return (np.array([float(r[cost]) for r in rows]), np.array([error_value(r, metric) for r in rows]))


def pick_reference(rows: list[dict], metric: str, requested: str | None = None) -> tuple[str, str]:
    """``(method, why)``: the requested one; else the learned method with the lowest geometric
    mean error over all its points; else the best classical one by the same rule."""
    groups = by_method(rows)
    if requested:
        if requested not in groups:
            raise ValueError(f"reference method {requested!r} was not evaluated (have {sorted(groups)})")
        return requested, "chosen in the config"

    def score(name: str) -> float:
        e = [max(error_value(r, metric), 1e-300) for r in groups[name]]
        return float(np.mean(np.log(e)))

    learned = [m for m, rs in groups.items() if rs[0]["family"] == "learned"]
    pool = learned or list(groups)
    best = min(pool, key=score)
    if learned:
        return best, "the best learned method (lowest geometric-mean error over all budgets)"
    return best, ("no learned method was evaluated: the best classical method (lowest geometric-mean "
                  "error over all budgets) is the reference")


def budget_table(rows: list[dict], kind: str) -> list[dict]:
    """The measured rows of one budget kind (``time``: equal tracing time; ``photons``: equal
    stored-photon target), sorted by budget then method."""
    return sorted((r for r in rows if r["budget_kind"] == kind), key=lambda r: (r["budget"], r["method"]))


def equal_cost(rows: list[dict], reference: str, metric: str, cost: str) -> list[dict]:
    """At each of the reference's measured costs (``t_total`` or ``photons``), every method's
    error interpolated on its own curve at that cost (NaN outside its measured range)."""
    groups = by_method(rows)
    ref_costs = sorted({float(r[cost]) for r in groups[reference]})
    out = []
    for c in ref_costs:
        row = {"cost": c}
        for name, rs in groups.items():
            row[name] = curves.error_at(*method_curve(rs, metric, cost), c)
        out.append(row)
    return out


def equal_quality(rows: list[dict], reference: str, metric: str) -> list[dict]:
    """At each error on the reference's monotone envelope against photons (worst to best): the
    photons and seconds each method needs to reach it, as ``(bound, value, ratio to the
    reference's need)`` (:func:`curves.speedups`)."""
    groups = by_method(rows)
    _, targets = curves.envelope(*method_curve(groups[reference], metric, "photons"))
    targets = [float(t) for i, t in enumerate(targets) if i == 0 or t < targets[i - 1]]
    res = []
    for cost in ("photons", "t_total"):
        cv = {n: method_curve(rs, metric, cost) for n, rs in groups.items()}
        res.append(curves.speedups(cv, reference, targets))
    return [{"target": t, "photons": {n: res[0][n][i] for n in groups}, "seconds": {n: res[1][n][i] for n in groups}}
            for i, t in enumerate(targets)]


def pareto_points(rows: list[dict], metric: str, cost: str) -> list[dict]:
    """The rows on the Pareto front of (cost, error) over all methods and budgets."""
    c = [float(r[cost]) for r in rows]
    e = [error_value(r, metric) for r in rows]
    return [rows[i] for i in curves.pareto_front(c, e)]


def fmt(v: float, unit: str = "") -> str:
    if v is None or not math.isfinite(v):
        return "n/a" if v is None or math.isnan(v) else "inf"
    return f"{v:.3g}{unit}"


def paragraph(scene: str, rows: list[dict], reference: str, metric: str) -> str:
    """What the numbers show for one scene, from the numbers only: who is best at each budget,
    how the reference compares with the best other method at equal photons and equal time, how
    fast each curve falls, and where the reference loses."""
    groups = by_method(rows)
    lower = LOWER_IS_BETTER[metric]
    parts = []
    wins, losses = [], []
    for kind in ("photons", "time"):
        for budget in sorted({r["budget"] for r in rows if r["budget_kind"] == kind}):
            rs = [r for r in rows if r["budget_kind"] == kind and r["budget"] == budget]
            best = min(rs, key=lambda r: error_value(r, metric))
            label = f"{budget:g} {'photons' if kind == 'photons' else 's of tracing'}"
            (wins if best["method"] == reference else losses).append((label, best))
    parts.append(f"On {scene}, {reference} (the reference) has the lowest {metric} at "
                 f"{len(wins)} of {len(wins) + len(losses)} budgets.")
    if losses:
        parts.append("It loses at " + "; ".join(
            f"{lab} to {b['method']} ({metric} {fmt(float(b[metric]))} against "
            f"{fmt(_value(groups[reference], b, metric))})" for lab, b in losses) + ".")
    others = [n for n in groups if n != reference]
    if others:
        big = max(r["budget"] for r in rows if r["budget_kind"] == "photons") if any(
            r["budget_kind"] == "photons" for r in rows) else None
        if big is not None:
            at = [r for r in rows if r["budget_kind"] == "photons" and r["budget"] == big]
            ref = next((r for r in at if r["method"] == reference), None)
            rival = min((r for r in at if r["method"] != reference), key=lambda r: error_value(r, metric), default=None)
            if ref and rival:
                ratio = error_value(rival, metric) / max(error_value(ref, metric), 1e-300)
                parts.append(f"At the largest photon budget ({big:g}) the best other method, {rival['method']}, "
                             f"has {fmt(ratio)}x the reference's {metric} error "
                             f"({'worse' if ratio > 1 else 'better'}), in {fmt(rival['t_total'], ' s')} against "
                             f"{fmt(ref['t_total'], ' s')}.")
    slopes = {n: curves.power_law_fit(*method_curve(rs, metric, "photons"))[1] for n, rs in groups.items()}
    fin = {n: s for n, s in slopes.items() if math.isfinite(s)}
    if fin:
        fast, slow = min(fin, key=fin.get), max(fin, key=fin.get)
        parts.append(f"Fitted log-log slopes of error against photons range from {fin[fast]:.2f} ({fast}) "
                     f"to {fin[slow]:.2f} ({slow}); a slope near 0 or above means more photons did not help "
                     f"within the measured range (bias, fixed-K variance, or timing noise of tiny budgets).")
    if not lower:
        parts.append(f"({metric} is higher-is-better; the curves use its error form.)")
    return " ".join(parts)


def _value(rows: list[dict], like: dict, metric: str) -> float:
    """The metric of the row in ``rows`` at the same budget as ``like`` (NaN if none)."""
    for r in rows:
        if r["budget_kind"] == like["budget_kind"] and r["budget"] == like["budget"]:
            return float(r[metric])
    return math.nan


def gt_convergence(radius_m: np.ndarray, footprint_m: np.ndarray, emitted: np.ndarray,
                   rel_change: np.ndarray) -> dict:
    """How converged a PPM ground truth is: the final radius in pixel footprints (median and 90th
    percentile over the shading points) and the relative L1 change of the image over the last
    doubling of paths, bounded by the sum of the logged pass-to-pass changes after half the final
    path count (triangle inequality; NaN without at least two log rows)."""
    px = np.asarray(radius_m, np.float64) / np.maximum(np.asarray(footprint_m, np.float64), 1e-300)
    emitted = np.asarray(emitted, np.float64)
    change = np.asarray(rel_change, np.float64)
    late = (emitted > emitted.max() / 2) & np.isfinite(change) if emitted.size else np.zeros(0, bool)
    return {"radius_px_median": float(np.median(px)) if px.size else math.nan,
            "radius_px_p90": float(np.percentile(px, 90)) if px.size else math.nan,
            "change_bound_last_doubling": float(change[late].sum()) if emitted.size > 1 and late.any() else math.nan,
            "change_last_pass": float(change[-1]) if change.size and math.isfinite(change[-1]) else math.nan}


def headline(rows: list[dict], metric: str) -> tuple[list[str], list[list]]:
    """``(methods, table)``: per scene, every method's ``metric`` at the scene's largest photon
    budget (the largest time budget when there is none) and the best method there."""
    methods = sorted({r["method"] for r in rows})
    table = []
    for sid in sorted({r["scene"] for r in rows}):
        rs = [r for r in rows if r["scene"] == sid]
        kind = "photons" if any(r["budget_kind"] == "photons" for r in rs) else "time"
        big = max(r["budget"] for r in rs if r["budget_kind"] == kind)
        at = {r["method"]: r for r in rs if r["budget_kind"] == kind and r["budget"] == big}
        best = min(at.values(), key=lambda r: error_value(r, metric))["method"]
        table.append([sid, f"{big:g} {kind}"] + [fmt(float(at[m][metric])) if m in at else "-" for m in methods]
                     + [best])
    return methods, table
