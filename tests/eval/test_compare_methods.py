"""tools/compare_methods.py, the pairwise table the README quotes, on a metrics.csv with known
ratios: two scenes x two budgets, B's relMSE twice A's in three cases and half in one."""

import csv
import importlib.util
import math
import subprocess
import sys
from pathlib import Path

TOOL = Path(__file__).resolve().parents[2] / "tools" / "compare_methods.py"
spec = importlib.util.spec_from_file_location("compare_methods", TOOL)
cm = importlib.util.module_from_spec(spec)
spec.loader.exec_module(cm)

COLS = ["scene", "method", "family", "budget_kind", "budget", "relmse", "psnr", "ssim", "flip"]


def table(tmp_path):
    rows = []
    for i, (scene, kind, budget) in enumerate([("s1", "time", 0.1), ("s1", "photons", 15000),
                                               ("s2", "time", 0.1), ("s2", "photons", 15000)]):
        a, b = 0.01 * (i + 1), 0.02 * (i + 1) if i < 3 else 0.005 * (i + 1)
        for m, fam, e in (("A", "learned", a), ("B", "pm", b)):
            rows.append({"scene": scene, "method": m, "family": fam, "budget_kind": kind, "budget": budget,
                         "relmse": e, "psnr": -10 * math.log10(e), "ssim": 1 - e, "flip": e})
    p = tmp_path / "metrics.csv"
    with p.open("w", newline="") as f:
        w = csv.DictWriter(f, COLS)
        w.writeheader()
        w.writerows(rows)
    return p


def test_pair_statistics_and_best_methods(tmp_path):
    cases = cm.load(str(table(tmp_path)))
    assert len(cases) == 4
    s = cm.compare(cases, "A", "B")
    assert s["n"] == 4 and s["wins"] == 3
    assert s["ratio"] == (0.5, 0.5, 2.0)                              # median of 0.5, 0.5, 0.5, 2
    assert math.isclose(s["dpsnr"][0], 10 * math.log10(2)) and math.isclose(s["dpsnr"][1], -10 * math.log10(2))
    assert cm.compare(cases, "A", "C") is None
    assert sorted(cm.best(cases).values()) == ["A", "A", "A", "B"]
    assert sorted(cm.best(cases, "ssim", higher=True).values()) == ["A", "A", "A", "B"]
    out = subprocess.run([sys.executable, str(TOOL), str(table(tmp_path)), "--pairs", "A:B"],
                         capture_output=True, text=True, check=True).stdout
    assert "| A vs B | 0.50 (0.50-2.00) |" in out and "| 3/4 |" in out
    assert "best by relmse: a learned method in 3 of 4 cases" in out
    assert "median 0.50 (0.50-2.00)" in out


def test_against_flags_only_the_photon_rows_that_changed(tmp_path):
    old = table(tmp_path)
    rows = list(csv.DictReader(old.open()))
    for r in rows:
        if r["scene"] == "s2" and r["method"] == "B":
            r["relmse"] = str(float(r["relmse"]) * 1.01)   # s2's two budgets: one photon row, one time row
    new = tmp_path / "new.csv"
    with new.open("w", newline="") as f:
        w = csv.DictWriter(f, COLS)
        w.writeheader()
        w.writerows(rows)
    n, bad = cm.disagreements(cm.load(str(new)), cm.load(str(old)))
    assert n == 4                                                    # 2 scenes x 2 methods at 15000 photons
    assert [(b[0], b[2], b[3]) for b in bad] == [("s2", "B", "relmse")]   # the time row is not compared
    assert cm.disagreements(cm.load(str(old)), cm.load(str(old))) == (4, [])
    assert cm.disagreements(cm.load(str(new)), cm.load(str(old)), families={"learned"}) == (2, [])  # A only
    run = lambda *a: subprocess.run([sys.executable, str(TOOL), *map(str, a)], capture_output=True, text=True)  # noqa: E731
    r = run(new, "--against", old)
    assert r.returncode == 1 and "1 differ" in r.stdout and "differs: s2 | photons 15000 | B | relmse" in r.stdout
    assert run(old, "--against", old).returncode == 0
