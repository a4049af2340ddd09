"""Loss against steps of several training runs on one plot (the paper's Fig. 4 ablation: kernel
prediction against radiance regression on the same shards and steps).

    python tools/plot_train_logs.py OUT.png LABEL=models/dpm_k50_l2/train_log.csv \
        LABEL2=models/direct_k50_l2/train_log.csv [--title T] [--max-step N]

Each CSV is a ``train_log.csv`` of ``pipeline.train``, read and drawn by the train stage's own
``read_log`` and ``plot_losses`` (training loss as a line, validation loss as dots).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.errors import UserError  # noqa: E402
from pipeline.train import plot_losses, read_log  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="PNG to write")
    ap.add_argument("runs", nargs="+", help="LABEL=path/to/train_log.csv")
    ap.add_argument("--title", default=None)
    ap.add_argument("--ylabel", default="loss on mu-law radiance")
    ap.add_argument("--max-step", type=int, default=None, help="cut every run at this step")
    a = ap.parse_args(argv)
    runs = []
    try:
        for spec in a.runs:
            label, sep, path = spec.partition("=")
            if not sep or not label:
                raise UserError(f"{spec!r}: expected LABEL=path/to/train_log.csv")
            history = [r for r in read_log(path) if a.max_step is None or r[0] <= a.max_step]
            if not any(math.isfinite(r[2]) or math.isfinite(r[3]) for r in history):
                raise UserError(f"{path}: no finite losses")
            runs.append((label, history))
    except (UserError, OSError) as e:
        raise SystemExit(f"plot_train_logs: {e}") from None
    plot_losses(Path(a.out), runs, title=a.title, ylabel=a.ylabel)
    return 0


if __name__ == "__main__":
    sys.exit(main())
