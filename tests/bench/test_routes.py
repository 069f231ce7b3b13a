"""`comic bench routes`: each route's evaluations placed at the core-hours it has spent, the
two-stage routes after their planning (and distillation)."""

from __future__ import annotations

import json

import pytest

from comic.bench.routes import main, routes
from comic.errors import UserError

COLUMNS = "wall_s,eval/clip/normalised_episode_length,eval/clip/reward_per_step"


def _run(path, rows):
    path.mkdir(parents=True)
    lines = [COLUMNS, "5,,"] + [f"{w},{t},{r}" for w, t, r in rows]  # a row without evaluation
    (path / "metrics.csv").write_text("\n".join(lines) + "\n")


def test_routes_count_each_stage_after_the_ones_before(tmp_path, capsys):
    _run(tmp_path / "rl", [(3600, 0.5, 0.3), (7200, 0.6, 0.35)])
    _run(tmp_path / "distill", [(1800, 0.7, 0.36)])
    _run(tmp_path / "tune", [(3600, 0.72, 0.37)])
    (tmp_path / "set").mkdir()
    clips = {"a": {"core_seconds": 1000.0}, "b": {"core_seconds": 800.0}}
    (tmp_path / "set" / "manifest.json").write_text(json.dumps({"clips": clips}))
    curves = routes(tmp_path / "rl", tmp_path / "set", tmp_path / "distill", tmp_path / "tune")
    assert [r["core_hours"] for r in curves["pure RL"]] == [1.0, 2.0]
    assert curves["expert -> distillation"][0]["core_hours"] == pytest.approx(1.0)  # 1800 + 1800 s
    assert curves["expert -> distillation -> fine-tuning"][0]["core_hours"] == pytest.approx(2.0)
    main(["--rl", str(tmp_path / "rl"), "--plan", str(tmp_path / "set"), "--distill",
          str(tmp_path / "distill"), "--tune", str(tmp_path / "tune"), "--out",
          str(tmp_path / "routes.png")])  # fmt: skip
    figures = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert figures["share/planning"] == pytest.approx(0.25)
    assert figures["share/fine-tuning"] == pytest.approx(0.5)
    assert (tmp_path / "routes.png").stat().st_size > 0
    with pytest.raises(UserError, match="not an expert set"):
        routes(tmp_path / "rl", tmp_path / "nowhere", tmp_path / "distill", None)
