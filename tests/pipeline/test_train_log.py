"""tools/plot_train_logs.py and the train stage's read_log: the ablation plot from real
train_log.csv files (as the train stage writes them), and their errors."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest

from pipeline.errors import UserError
from pipeline.train import _write_log, read_log

TOOL = Path(__file__).resolve().parents[2] / "tools" / "plot_train_logs.py"
spec = importlib.util.spec_from_file_location("plot_train_logs", TOOL)
plot = importlib.util.module_from_spec(spec)
spec.loader.exec_module(plot)

HEADER = "step,epoch,train_loss,val_loss,points_per_s,wall_s\n"


def _log(path: Path, rows: str) -> Path:
    path.write_text(HEADER + rows)
    return path


def test_read_log_gives_back_what_the_train_stage_wrote(tmp_path):
    nan = math.nan
    history = [[20, 0, 0.5, nan, 100.0, 1.0], [40, 0, nan, 0.25, 120.0, 2.0], [60, 1, 0.125, nan, 110.0, 3.0]]
    _write_log(tmp_path, history)
    back = read_log(tmp_path / "train_log.csv")
    assert [[r[0], r[1], r[2], r[4], r[5]] for r in back] == [[r[0], r[1], r[2], r[4], r[5]] for r in history]
    assert [math.isnan(r[3]) for r in back] == [True, False, True] and back[1][3] == 0.25
    assert (tmp_path / "loss_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_writes_one_png_for_two_runs_cut_at_max_step(tmp_path):
    a = _log(tmp_path / "a.csv", "20,0,0.5,,1,1\n40,0,,0.4,1,2\n80,1,0.3,,1,3\n")
    b = _log(tmp_path / "b.csv", "20,0,0.9,,1,1\n40,0,,0.8,1,2\n")
    out = tmp_path / "ablation.png"
    assert plot.main([str(out), f"DPM={a}", f"direct={b}", "--max-step", "40", "--title", "t"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(f.name for f in tmp_path.iterdir()) == ["a.csv", "ablation.png", "b.csv"]  # no temporary left


def test_a_file_without_the_columns_is_refused_by_name(tmp_path):
    p = tmp_path / "not_a_log.csv"
    p.write_text("a,b\n1,2\n")
    with pytest.raises(UserError, match=r"not_a_log.csv: not a train_log.csv \(missing columns"):
        read_log(p)
    with pytest.raises(SystemExit, match=r"not_a_log.csv: not a train_log.csv"):
        plot.main([str(tmp_path / "o.png"), f"x={p}"])


def test_a_bad_number_names_the_file_and_line(tmp_path):
    p = _log(tmp_path / "bad.csv", "20,0,0.5,,1,1\nx,0,0.5,,1,1\n")
    with pytest.raises(UserError, match=r"bad.csv: line 3"):
        read_log(p)


def test_a_run_without_a_label_or_any_loss_is_refused(tmp_path):
    empty = _log(tmp_path / "empty.csv", "20,0,,,1,1\n")
    with pytest.raises(SystemExit, match="expected LABEL="):
        plot.main([str(tmp_path / "o.png"), str(empty)])
    with pytest.raises(SystemExit, match="empty.csv: no finite losses"):
        plot.main([str(tmp_path / "o.png"), f"x={empty}"])
