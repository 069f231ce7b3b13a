"""`comic bench sb3`: its evaluation against comic's own, and its figures from hand-made curves.

The SB3 worker itself needs stable-baselines3 and torch, which comic does not install; what it
counts (`evaluate`) and what the driver reads and prints (`curves`) run here without them."""

import json
import math

import numpy as np
import pytest

from comic.bench.sb3 import COLUMNS, evaluate, main


class _Fixed:
    """A stand-in for SB3's model and VecNormalize: the same action in every row, obs untouched."""

    def __init__(self, action):
        self.action = action

    def predict(self, obs, deterministic):
        assert deterministic
        return np.repeat(self.action[None], len(obs["proprio"]), axis=0), None

    def normalize_obs(self, obs):
        return obs


def test_evaluation_counts_one_episode_per_row_as_comics_own_evaluation_does():
    import gymnasium

    import comic.tasks.gym  # noqa: F401  (registers the environments)
    from comic.agents.evaluation import run_episodes
    from comic.tasks.gym import build_task

    env = gymnasium.make_vec("comic/GoToTarget-v0", num_envs=4, nthread=1)
    action = np.full(env.single_action_space.shape, 0.2, np.float32)
    ret, length = evaluate(_Fixed(action), _Fixed(action), env, seed=7919)
    # the oracle: comic's evaluation loop on the same task, seed and action
    task = build_task("go_to_target", 4, None, {"nthread": 1})
    episodes = run_episodes(task, lambda obs, first: np.repeat(action[None], 4, axis=0), seed=7919)
    assert length == pytest.approx(float(episodes.length.mean()))
    assert ret == pytest.approx(float(episodes.reward_sum.mean()))
    assert 1 < length < 1000  # the body falls: the loop ended on every row's first episode


def _write(path, rows):
    path.mkdir(parents=True)
    lines = [",".join(COLUMNS)] + [f"{s},{w},{r},{n}," for s, w, r, n in rows]
    (path / "metrics.csv").write_text("\n".join(lines) + "\n")


def test_curves_compare_the_variants_over_the_second_half_of_the_shortest_clock(tmp_path, capsys):
    # sb3_skills reached 200 s, sb3_raw 100 s: both are read over 50-100 s. sb3_skills there:
    # returns 0.1 x 10 = 1 (60 s) and 0.2 x 10 = 2 (90 s), mean 1.5, s.e. std([1, 2]) / sqrt(2)
    # = 0.5; sb3_raw one evaluation, 0.3 x 20 = 6 at 100 s, no spread to give.
    _write(tmp_path / "gaps_sb3_skills", [(8, 5, 0.0, 10), (40000, 60, 0.1, 10),
                                          (80000, 90, 0.2, 10), (120000, 200, 0.9, 10)])  # fmt: skip
    _write(tmp_path / "gaps_sb3_raw", [(8, 5, 0.0, 10), (40000, 100, 0.3, 20)])
    main(["curves", "--variants", "sb3_skills", "sb3_raw", "--out", str(tmp_path)])
    figures = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert figures["wall_s"] == 100
    assert figures["sb3_skills_eval_return"] == pytest.approx(1.5)
    assert figures["sb3_skills_eval_return_se"] == pytest.approx(0.5)
    assert figures["sb3_skills_best"] == pytest.approx(9.0)
    assert figures["sb3_skills_env_steps"] == 120000
    assert figures["sb3_raw_eval_return"] == pytest.approx(6.0)
    assert math.isnan(figures["sb3_raw_eval_return_se"])
    assert (tmp_path / "sb3_gaps.png").stat().st_size > 0
