"""Loss against steps of several training runs on one plot (the paper's Fig. 4 ablation: kernel
prediction against radiance regression on the same shards and steps).

    python tools/plot_train_logs.py OUT.png LABEL=models/dpm_k50_l2/train_log.csv \
        LABEL2=models/direct_k50_l2/train_log.csv [--title T] [--max-step N]

Each CSV is a ``train_log.csv`` of ``pipeline.train`` (step, epoch, train_loss, val_loss, ...):
training loss as a line (rows with a train loss), validation loss as dots (rows with one).
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys


def read_log(path: str) -> tuple[list[tuple[int, float]], list[tuple[int, float]]]:
    """(train, val) points of one train_log.csv; a missing column or bad number names the file."""
    train, val = [], []
    with open(path, newline="") as f:
        rows = csv.DictReader(f)
        missing = {"step", "train_loss", "val_loss"} - set(rows.fieldnames or ())
        if missing:
            raise SystemExit(f"{path}: not a train_log.csv (missing columns {sorted(missing)})")
        for n, r in enumerate(rows, start=2):
            try:
                step = int(r["step"])
                for key, out in (("train_loss", train), ("val_loss", val)):
                    if r[key] not in ("", None) and math.isfinite(float(r[key])):
                        out.append((step, float(r[key])))
            except ValueError as e:
                raise SystemExit(f"{path}: line {n}: {e}") from None
    return train, val


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="PNG to write")
    ap.add_argument("runs", nargs="+", help="LABEL=path/to/train_log.csv")
    ap.add_argument("--title", default="")
    ap.add_argument("--ylabel", default="loss on mu-law radiance")
    ap.add_argument("--max-step", type=int, default=None, help="cut every run at this step")
    a = ap.parse_args(argv)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.2, 4.6))
    for i, spec in enumerate(a.runs):
        label, sep, path = spec.partition("=")
        if not sep or not label:
            raise SystemExit(f"{spec!r}: expected LABEL=path/to/train_log.csv")
        train, val = read_log(path)
        if a.max_step is not None:
            train = [p for p in train if p[0] <= a.max_step]
            val = [p for p in val if p[0] <= a.max_step]
        if not train and not val:
            raise SystemExit(f"{path}: no finite losses")
        c = f"C{i}"
        if train:
            ax.plot(*zip(*train), color=c, lw=1.0, alpha=0.6, label=f"{label}, train")
        if val:
            ax.plot(*zip(*val), color=c, lw=2.0, marker="o", ms=3, label=f"{label}, validation")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel(a.ylabel)
    if a.title:
        ax.set_title(a.title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = a.out + ".part.png"
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, a.out)   # a killed run leaves no half-written plot
    return 0


if __name__ == "__main__":
    sys.exit(main())
