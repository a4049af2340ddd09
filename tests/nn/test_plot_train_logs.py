"""tools/plot_train_logs.py: the ablation plot from real train_log.csv files, and its errors."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[2] / "tools" / "plot_train_logs.py"
spec = importlib.util.spec_from_file_location("plot_train_logs", TOOL)
plot = importlib.util.module_from_spec(spec)
spec.loader.exec_module(plot)

HEADER = "step,epoch,train_loss,val_loss,points_per_s,wall_s\n"


def _log(path: Path, rows: str) -> Path:
    path.write_text(HEADER + rows)
    return path


def test_reads_train_and_val_rows_apart_and_skips_empty_and_nan(tmp_path):
    p = _log(tmp_path / "a.csv", "20,0,0.5,,1,1\n40,0,nan,0.25,1,2\n60,1,0.125,,1,3\n")
    train, val = plot.read_log(str(p))
    assert train == [(20, 0.5), (60, 0.125)]
    assert val == [(40, 0.25)]


def test_writes_one_png_for_two_runs_cut_at_max_step(tmp_path):
    a = _log(tmp_path / "a.csv", "20,0,0.5,,1,1\n40,0,,0.4,1,2\n80,1,0.3,,1,3\n")
    b = _log(tmp_path / "b.csv", "20,0,0.9,,1,1\n40,0,,0.8,1,2\n")
    out = tmp_path / "ablation.png"
    assert plot.main([str(out), f"DPM={a}", f"direct={b}", "--max-step", "40", "--title", "t"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob("*.part.png"))


def test_a_file_without_the_columns_is_refused_by_name(tmp_path):
    p = tmp_path / "not_a_log.csv"
    p.write_text("a,b\n1,2\n")
    with pytest.raises(SystemExit, match=r"not_a_log.csv: not a train_log.csv \(missing columns"):
        plot.read_log(str(p))


def test_a_bad_number_names_the_file_and_line(tmp_path):
    p = _log(tmp_path / "bad.csv", "20,0,0.5,,1,1\nx,0,0.5,,1,1\n")
    with pytest.raises(SystemExit, match=r"bad.csv: line 3"):
        plot.read_log(str(p))


def test_a_run_without_a_label_or_any_loss_is_refused(tmp_path):
    empty = _log(tmp_path / "empty.csv", "20,0,,,1,1\n")
    with pytest.raises(SystemExit, match="expected LABEL="):
        plot.main([str(tmp_path / "o.png"), str(empty)])
    with pytest.raises(SystemExit, match="empty.csv: no finite losses"):
        plot.main([str(tmp_path / "o.png"), f"x={empty}"])
