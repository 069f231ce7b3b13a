"""The study report: mean ± s.e. against numbers worked by hand, the paper's beside ours."""

from __future__ import annotations

import json
import math

from comic.studies import grid, report
from comic.studies.runner import DONE, STATUS, write_manifest


def test_mean_and_standard_error_by_hand():
    m, se = report.mean_se([1.0, 2.0, 3.0, 4.0])
    assert m == 2.5  # sample variance 5/3; s.e. sqrt(5/3 / 4)
    assert math.isclose(se, math.sqrt(5 / 12))
    assert report.mean_se([7.0]) == (7.0, 0.0)
    # two seeds: the mean of their means, the s.e. over them (std of [1, 3] is sqrt 2)
    assert report.combine([(1.0, 0.1), (3.0, 0.2)]) == (2.0, 1.0)
    assert report.combine([(1.0, 0.1)]) == (1.0, 0.1)
    # the last 20% of 0..1000: rows at 800 and later
    steps = [0.0, 200.0, 400.0, 600.0, 800.0, 1000.0]
    assert report.window_values(steps, [0, 1, 2, 3, 4, 5], 0.2) == [4, 5]


def test_verdict_says_whether_the_lead_exceeds_its_error():
    rows = [report.Row(("a",), 10.0, 1.0, 1), report.Row(("b",), 12.0, 0.5, 1)]
    line = report.verdict(rows, ("x",))
    # lead 2, error of the difference hypot(1, 0.5) = 1.118, twice that 2.236 > 2
    assert (
        line.startswith("Best: x=b at 12.0 ± 0.5, ahead of x=a at 10.0 ± 1.0 by 2.0")
        and "not larger" in line
    )
    rows[0] = report.Row(("a",), 9.0, 0.1, 1)
    assert " larger than" in report.verdict(rows, ("x",))
    assert "not larger" not in report.verdict(rows, ("x",))


def _finish(study, run, rows):
    path = study / run.name
    path.mkdir(parents=True)
    with open(path / "metrics.csv", "w") as f:
        f.write("env_steps,reward_per_step,episode_return\n")
        for s, r, ret in rows:
            f.write(f"{s},{r},{ret}\n")
    (path / "final_eval.json").write_text(json.dumps({"eval/clip/normalised_episode_length": 0.5}))
    (path / DONE).write_text("{}")


def test_report_tables_put_the_papers_numbers_beside_ours(tmp_path):
    options = grid.Options(grid.SCALES["mini"])
    runs = grid.build("latent-kl", options)
    write_manifest(tmp_path, "latent-kl", {"scale": options.scale.__dict__, "seeds": 1}, runs)
    by_name = {r.name: r for r in runs}
    # D=20, beta=1e-5: rows in the last 20% (steps >= 80,000) are 0.3 and 0.5 -> 0.4 ± 0.1
    rows = [(20_000, 0.1, 1), (80_000, 0.3, 1), (100_000, 0.5, 1)]
    _finish(tmp_path, by_name["tracking/D20_beta1e-05_seed0"], rows)
    _finish(tmp_path, by_name["tracking/D60_beta0.0005_seed0"], [(100_000, 0.2, 1)])
    _finish(tmp_path, by_name["gaps/D20_beta1e-05_seed0"], [(60_000, 0.0, 30.0)])
    (tmp_path / STATUS).write_text(json.dumps({"walls/D20_beta1e-05_seed0": {"state": "failed"}}))
    path = report.write_report(tmp_path, html_too=True)
    text = path.read_text()
    assert "**Tiny scale**" in text and "comic study latent-kl --scale mini" in text
    assert "| 20 | 1e-05 | 0.400 ± 0.100 | 1 | 0.500 | 0.69 |" in text  # paper's table 1
    assert "| 60 | 0.0005 | 0.200 ± 0.000 | 1 | 0.500 | 0.62 |" in text
    assert "| 20 | 1e-05 | 30.0 ± 0.0 | 1 | 514 ± 6 |" in text  # paper's table 2 (gaps)
    assert "Best: D=20, beta=1e-05 at 0.400 ± 0.100" in text
    assert "- failed: walls/D20_beta1e-05_seed0" in text
    assert "## Table 3: walls return" in text and "No finished run yet." in text
    assert (tmp_path / "figures" / "table_1__tracking_reward_per_step.png").is_file()
    page = (tmp_path / "report.html").read_text()
    assert "<td>514 ± 6</td>" in page and "data:image/png;base64," in page


def test_a_joint_runs_tracking_reward_is_per_tracking_step(tmp_path):
    """A joint run's reward/tracking/* terms are shares of all its environments' steps: with
    get_up=0.1 of 32 environments (3 rows), tracking has 29, so 0.1 + 0.05 over 29/32."""
    (tmp_path / "config.json").write_text(json.dumps({"num_envs": 32, "joint": ["get_up=0.1"]}))
    with open(tmp_path / "metrics.csv", "w") as f:
        f.write("env_steps,reward_per_step,reward/tracking/a,reward/tracking/b,reward/get_up/c\n")
        f.write("256,0.2,0.1,0.05,0.05\n")
    steps, values = report.run_curve(tmp_path, "tracking")
    assert steps == [256.0] and math.isclose(values[0], 0.15 * 32 / 29)
