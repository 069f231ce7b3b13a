"""metrics.csv across versions: a resumed run written before a column existed keeps its rows, each
figure under its own column, and its checkpoint's metrics window loads."""

from __future__ import annotations

import csv

from comic.agents.metrics import truncate_csv, window_from
from comic.agents.vmpo import Diagnostics


def test_truncate_keeps_rows_by_column_name(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text("env_steps,learner/loss,eval/x\n1,0.5,\n2,0.25,0.9\n3,0.1,\n")
    truncate_csv(path, 2, ["env_steps", "learner/loss", "learner/step_scale", "eval/x"])
    rows = list(csv.DictReader(open(path, newline="")))
    assert rows == [
        {"env_steps": "1", "learner/loss": "0.5", "learner/step_scale": "", "eval/x": ""},
        {"env_steps": "2", "learner/loss": "0.25", "learner/step_scale": "", "eval/x": "0.9"},
    ]
    fresh = tmp_path / "new.csv"
    truncate_csv(fresh, 0, ["a", "b"])
    assert fresh.read_text().splitlines() == ["a,b"]


def test_a_window_saved_before_step_scale_loads():
    old = {f: 0.0 for f in Diagnostics._fields if f != "step_scale"}
    window = window_from({"stats": [], "diag": [old], "learn_s": 1.0})
    assert window is not None and window["diag"][0].step_scale == 1.0
