"""`comic report RUN`: the KLs against their bounds and the held fraction, from a run's files,
against numbers worked by hand."""

from __future__ import annotations

import csv
import json

import pytest

from comic.agents import report as rp
from comic.errors import UserError


def _run(tmp_path, rows, architecture="mlp"):
    run = tmp_path / "run"
    run.mkdir()
    config = {
        "version": 6,
        "network": {"architecture": architecture},
        "vmpo": {"epsilon_mean": 0.05, "epsilon_cov": 1e-3, "epsilon_weights": 0.01},
    }
    (run / "config.json").write_text(json.dumps(config))
    keys = sorted({k for r in rows for k in r})
    with open(run / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    return run


ROWS = [
    {"env_steps": 100, "learner/kl_mean": 0.05, "learner/kl_cov": 1e-3, "learner/kl_weights": 0.0,
     "eval/reward_per_step": 0.5},
    {"env_steps": 200, "learner/kl_mean": 0.15, "learner/kl_cov": 2e-3, "learner/kl_weights": 0.0,
     "eval/reward_per_step": ""},
    {"env_steps": 300, "learner/kl_mean": 0.60, "learner/kl_cov": 0.0, "learner/kl_weights": 0.0,
     "eval/reward_per_step": 0.8},
    {"env_steps": 400, "learner/kl_mean": 0.0, "learner/kl_cov": 1e-3, "learner/kl_weights": 0.0,
     "eval/reward_per_step": 0.6},
]  # fmt: skip


def test_kl_summaries_by_hand(tmp_path):
    config, rows = rp.read_run(_run(tmp_path, ROWS))
    mean, cov = rp.kl_summaries(config, rows)  # no weights' KL: not a mixture
    # mean KL: rows 0.05, 0.15, 0.60, 0 -> mean 0.2 = 4x the bound, worst 0.6 = 12x
    assert (mean.name, mean.mean_ratio, mean.max_ratio) == (
        "mean",
        pytest.approx(4.0),
        pytest.approx(12.0),
    )
    assert not mean.held
    # covariance: 1, 2, 0, 1 (x 1e-3) -> 1x, 2x: held
    assert (cov.mean_ratio, cov.max_ratio) == (pytest.approx(1.0), pytest.approx(2.0))
    assert cov.held
    e = rp.eval_summary(rows, "eval/reward_per_step")
    assert (e.best, e.best_steps, e.worst_after_best, e.last) == (0.8, 300, 0.6, 0.6)
    assert e.held_fraction == pytest.approx(0.75)
    assert [s.name for s in rp.kl_summaries({**config, "network": {"architecture": "mixture"}},
                                            rows)] == ["mean", "covariance", "mixture weights"]  # fmt: skip


def test_report_prints_and_plots(tmp_path, capsys):
    run = _run(tmp_path, ROWS)
    rp.report(str(run))
    out = capsys.readouterr().out
    assert "OVER" in out and "kept 0.750 of the best" in out
    assert (run / "report.png").stat().st_size > 10_000


def test_report_names_what_is_missing(tmp_path):
    with pytest.raises(UserError, match="no config.json"):
        rp.report(str(tmp_path))
