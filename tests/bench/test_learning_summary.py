"""The learning benchmark's reading of both learners' CSVs and its summary, on hand-made rows."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from comic.bench.learning import OUR_COLUMNS, PEER_COLUMNS, read_rows, summary
from comic.errors import UserError


def test_read_rows_keeps_evaluation_rows_in_figure_order(tmp_path):
    path = tmp_path / "metrics.csv"
    cols = ["env_steps", *OUR_COLUMNS]
    path.write_text(
        ",".join(cols) + "\n"
        "10,5.0,,,,\n"  # a training row without evaluation
        "20,60.0,0.2,0.5,0.1,0.25\n"
        "30,120.0,0.3,0.6,,\n"  # no whole-clip figures: NaN
    )
    rows = read_rows(path, OUR_COLUMNS)
    assert rows[0] == (60.0, 0.2, 0.5, 0.1, 0.25)
    assert rows[1][:3] == (120.0, 0.3, 0.6) and math.isnan(rows[1][3])


def test_summary_last_best_window_mean_and_ratios():
    ours = [(0.0, 0.1, 0.5, 0.1, 0.2), (1000.0, 0.3, 0.7, 0.2, 0.4), (1800.0, 0.2, 0.6, 0.3, 0.6)]
    peer = [(0.0, 0.1, 0.5, 0.1, 0.1), (1800.0, 0.2, 0.8, 0.1, 0.3)]
    s = summary(ours, peer, window_s=900.0)
    assert s["ours_clip_norm_episode_length_final"] == 0.6
    assert s["ours_norm_episode_length_best"] == 0.7
    # last 900 s of ours: the rows at 1000 and 1800 s
    assert s["ours_clip_norm_episode_length_last15min"] == pytest.approx(0.5)
    assert s["peer_clip_norm_episode_length_last15min"] == pytest.approx(0.3)
    assert s["clip_norm_episode_length_ratio_final"] == pytest.approx(2.0)
    assert s["norm_episode_length_ratio_final"] == pytest.approx(0.75)
    assert s["ours_seconds"] == 1800.0


def test_peer_script_writes_the_columns_read():
    import comic.bench

    src = (Path(comic.bench.__file__).parent / "peer" / "sb3_tracking.py").read_text()
    for col in PEER_COLUMNS:
        assert f'"{col}"' in src, col


def test_teacher_sweep_parses_its_option():
    from comic.bench.teacher import GRID, parse_teacher

    assert parse_teacher("2,1,0.5") == {
        "teacher_lookahead": 2,
        "teacher_kp": 1.0,
        "teacher_kd": 0.5,
    }
    assert all(parse_teacher(t) for t in GRID)
    for bad in ("2,1", "2,1,1,1", "x,1,1", "1.5,0,0"):
        with pytest.raises(UserError, match=f"--teachers '{bad}'"):
            parse_teacher(bad)


def test_replot_needs_a_finished_run(tmp_path):
    from comic.bench.learning import main

    (tmp_path / "ours").mkdir()
    with pytest.raises(UserError, match="metrics.csv: is missing"):
        main(["--replot", "--out", str(tmp_path)])


def test_plot_draws_the_planner_on_the_whole_clip_panel(tmp_path):
    from comic.bench.learning import plot

    ours = [(0.0, 0.1, 0.5, 0.1, 0.2), (60.0, 0.3, 0.7, 0.2, 0.4)]
    peer = [(0.0, 0.1, 0.5, 0.1, 0.1), (60.0, 0.2, 0.8, 0.1, 0.3)]
    plot(ours, peer, tmp_path / "a.png", teacher=(0.3, 0.7, 0.4, 0.66), planner=0.71)
    plot(ours, peer, tmp_path / "b.png", teacher=(0.3, 0.7, 0.4, 0.66))
    assert (tmp_path / "a.png").read_bytes() != (tmp_path / "b.png").read_bytes()
