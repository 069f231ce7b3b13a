"""`comic bench transfer curves`: the learning comparison's figures from run directories as they are."""

import json
import math

import pytest

from comic.bench.transfer import main


def _run(path, evals):
    path.mkdir(parents=True)
    lines = ["env_steps,wall_s,reward_per_step,eval/reward_per_step,eval/episode_length"]
    lines.append("1000,50,0.1,,")  # a training row: no evaluation in it
    lines += [f"{1000 * (k + 2)},{wall},0.1,{r},{n}" for k, (wall, r, n) in enumerate(evals)]
    (path / "metrics.csv").write_text("\n".join(lines) + "\n")


def test_curves_compare_the_variants_at_the_shortest_seeds_wall_clock(tmp_path, capsys):
    # skills: seed 0 evaluated at 50 s (return 0.1 x 10 = 1), 90 s (4), 100 s (0.5 x 10 = 5) and
    # 200 s (6), seed 1 at 150 s (2). Both are read over the second half of 150 s, 75-150 s: seed 0
    # (4 + 5) / 2 = 4.5 and seed 1 2, mean 3.25, standard error std([4.5, 2]) / sqrt(2) = 1.25.
    _run(
        tmp_path / "gaps_skills_seed0",
        [(50, 0.1, 10), (90, 0.4, 10), (100, 0.5, 10), (200, 0.3, 20)],
    )
    _run(tmp_path / "gaps_skills_seed1", [(150, 0.2, 10)])
    _run(tmp_path / "gaps_scratch_seed0", [(120, 0.1, 10)])
    _run(tmp_path / "gaps_scratch_seed1", [(130, 0.25, 12)])
    main(["curves", "--task", "gaps", "--variants", "skills", "scratch", "--seeds", "0", "1",
          "--out", str(tmp_path)])  # fmt: skip
    figures = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert figures["skills_wall_s"] == 150
    assert figures["skills_eval_return"] == pytest.approx(3.25)
    assert figures["skills_eval_return_se"] == pytest.approx(1.25)
    # scratch: read over 60-120 s, where seed 1 has no evaluation yet: the seeds that have one.
    assert figures["scratch_eval_return"] == pytest.approx(1.0)
    assert math.isnan(figures["scratch_eval_return_se"])  # one seed: no spread to give
    assert (tmp_path / "transfer_learning_gaps.png").stat().st_size > 0
    assert not (tmp_path / "gaps_skills_seed0.log").exists()  # nothing was trained
