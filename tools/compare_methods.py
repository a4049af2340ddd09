"""Pairwise comparisons of an evaluation's methods, as quoted in the README and docs/results:

    python3 tools/compare_methods.py docs/results/h200_512/metrics.csv [--pairs A:B ...]
    python3 tools/compare_methods.py NEW.csv --against docs/results/h200_512/metrics.csv

For each pair (A against B) over the (scene, budget) cases both have: the median and range of
relMSE(A) / relMSE(B), of PSNR(A) - PSNR(B), and the cases where A has the lower relMSE. Then,
per case, which method has the lowest relMSE (and FLIP, SSIM), and the best learned method's
relMSE over the best classical one's. Reads the stage's metrics.csv (``pipeline.evaluate``).

``--against`` instead checks that a rerun reproduces an earlier run: the photon-budget rows (the
same seeds give the same photons on every card, and the kNN is exact, so every metric should
agree to rounding; time budgets store as many photons as the card traces in the time) of the
(scene, method) pairs both files have, listing every row whose metrics differ by more than
``--rtol``. Exits 1 if one does.
"""

from __future__ import annotations

import argparse
import csv
import statistics
from collections import defaultdict

PAIRS = ["dpm_k50_l2:pm_uniform_k50", "dpm_k50_l2:pm_cone_k50", "dpm_k50:pm_uniform_k50",
         "dpm_k500:pm_uniform_k500", "dpm_k500:pm_cone_k500", "dpm_l_k500:pm_uniform_k500",
         "dpm_l_k500:pm_cone_k500", "direct_k50_l2:dpm_k50_l2", "dpm_any_k@k50:dpm_k50_l2",
         "dpm_any_k@k500:dpm_k500", "dpm_k50_l2:appm"]


def load(path: str) -> dict:
    """{(scene, budget): {method: row}} with the metric columns as floats."""
    cases: dict = defaultdict(dict)
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            for k in ("relmse", "psnr", "ssim", "flip"):
                r[k] = float(r[k]) if r.get(k) not in (None, "") else float("nan")
            cases[(r["scene"], f"{r['budget_kind']} {float(r['budget']):g}")][r["method"]] = r
    return cases


def compare(cases: dict, a: str, b: str) -> dict | None:
    """The pair's statistics over the cases that have both methods (None if there is none)."""
    both = [(m[a], m[b]) for m in cases.values() if a in m and b in m]
    if not both:
        return None
    ratio = [x["relmse"] / y["relmse"] for x, y in both]
    dpsnr = [x["psnr"] - y["psnr"] for x, y in both]
    return {"n": len(both), "ratio": (statistics.median(ratio), min(ratio), max(ratio)),
            "dpsnr": (statistics.median(dpsnr), min(dpsnr), max(dpsnr)),
            "wins": sum(r < 1 for r in ratio)}


def best(cases: dict, metric: str = "relmse", higher: bool = False) -> dict:
    """{case: the method with the best ``metric``}."""
    pick = max if higher else min
    return {c: pick(m, key=lambda n: m[n][metric]) for c, m in cases.items()}


def disagreements(new: dict, old: dict, kind: str = "photons", rtol: float = 1e-6,
                  families: set | None = None) -> tuple[int, list]:
    """(rows compared, [(scene, budget, method, metric, new, old)] where |new - old| > rtol |old|)
    over the ``kind`` budgets and methods both runs have (of ``families``, if given); NaN equals
    NaN (a metric not scored)."""
    n, bad = 0, []
    for case in sorted(set(new) & set(old)):
        if not case[1].startswith(kind + " "):
            continue
        for m in sorted(set(new[case]) & set(old[case])):
            if families and new[case][m]["family"] not in families:
                continue
            n += 1
            for k in ("relmse", "psnr", "ssim", "flip"):
                x, y = new[case][m][k], old[case][m][k]
                if not (x == y or (x != x and y != y) or abs(x - y) <= rtol * abs(y)):
                    bad.append((*case, m, k, x, y))
    return n, bad


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("metrics")
    ap.add_argument("--pairs", nargs="+", default=PAIRS, help="A:B, A compared against B")
    ap.add_argument("--against", metavar="OLD.csv", help="check the photon-budget rows against an earlier run")
    ap.add_argument("--rtol", type=float, default=1e-6)
    ap.add_argument("--families", nargs="+", help="with --against: only these (pm, progressive, learned)")
    a = ap.parse_args()
    cases = load(a.metrics)
    if a.against:
        n, bad = disagreements(cases, load(a.against), rtol=a.rtol, families=set(a.families or ()))
        for row in bad:
            print("differs: {} | {} | {} | {}: {:.9g} against {:.9g}".format(*row))
        print(f"{n} photon-budget rows compared, {len({r[:3] for r in bad})} differ (rtol {a.rtol:g})")
        raise SystemExit(1 if bad or not n else 0)
    print(f"{len(cases)} (scene, budget) cases, scenes: {', '.join(sorted({s for s, _ in cases}))}\n")
    print("| comparison | relMSE ratio, median (range) | PSNR difference, median (range) | cases with lower relMSE |")
    print("|---|---|---|---|")
    for p in a.pairs:
        x, y = p.split(":")
        s = compare(cases, x, y)
        if s is None:
            continue
        r, d = s["ratio"], s["dpsnr"]
        print(f"| {x} vs {y} | {r[0]:.2f} ({r[1]:.2f}-{r[2]:.2f}) | {d[0]:+.2f} dB ({d[1]:+.2f}..{d[2]:+.2f}) "
              f"| {s['wins']}/{s['n']} |")
    learned = lambda n, m: m[n]["family"] == "learned"  # noqa: E731
    for metric, higher in (("relmse", False), ("flip", False), ("ssim", True), ("psnr", True)):
        b = best(cases, metric, higher)
        n = sum(learned(b[c], cases[c]) for c in cases)
        print(f"\nbest by {metric}: a learned method in {n} of {len(cases)} cases")
    b = best(cases)
    print("\n| scene | budget | best | best learned / best classical relMSE |\n|---|---|---|---|")
    ratios = []
    for c in sorted(cases):
        m = cases[c]
        bl = min((n for n in m if learned(n, m)), key=lambda n: m[n]["relmse"], default=None)
        bc = min((n for n in m if not learned(n, m)), key=lambda n: m[n]["relmse"], default=None)
        if bl and bc:
            ratios.append(m[bl]["relmse"] / m[bc]["relmse"])
            print(f"| {c[0]} | {c[1]} | {b[c]} | {ratios[-1]:.2f} ({bl} / {bc}) |")
    if ratios:
        print(f"\nbest learned / best classical relMSE: median {statistics.median(ratios):.2f} "
              f"({min(ratios):.2f}-{max(ratios):.2f})")


if __name__ == "__main__":
    main()
