"""Probe cases of issue 32 that belong to no one module's tests: an evaluation that counts a
non-finite action as a fault, never as tracking; bounds on the sizes a run asks for."""

from __future__ import annotations

import numpy as np
import pytest

from comic.agents.evaluation import evaluate_actions, run_episodes
from comic.errors import OptionError
from comic.tasks.toy import ToyTrackingTask


def test_a_nan_policy_tracks_nothing():
    """A policy whose parameters are all NaN acts NaN: on the toy task it scored a normalised
    episode length of 1.0 (a NaN point is never farther than the termination distance). Every
    episode now ends at its first step as failed, tracking 0."""
    task = ToyTrackingTask(8)
    figures = evaluate_actions(task, lambda obs, first: np.full((8, 2), np.nan), seed=0)
    assert figures["normalised_episode_length"] == 0.0
    assert figures["episode_length"] == 0.0 and figures["episodes"] == 8.0
    assert np.isfinite(figures["reward_per_step"])


@pytest.mark.slow  # a JIT compile of the policy: about 12 s
def test_a_policy_of_nan_parameters_tracks_nothing():
    import jax

    from comic.agents.actor import agent_functions
    from comic.agents.evaluation import evaluate_policy
    from comic.agents.networks import NetworkConfig
    from comic.agents.spec import init_obs_stats, spec_from_task

    task = ToyTrackingTask(4)
    fns = agent_functions(NetworkConfig(width=16, latent_size=4), spec_from_task(task, "toy"), None)
    params = jax.tree_util.tree_map(
        lambda a: np.full(a.shape, np.nan, a.dtype), fns.networks.init(jax.random.key(0))
    )
    stats = init_obs_stats(fns.networks.spec)
    figures = evaluate_policy(fns.networks, params, stats, task, seed=0)
    assert figures["normalised_episode_length"] == 0.0 and figures["episodes"] == 4.0


def test_a_non_finite_row_ends_its_episode_where_it_is_and_leaves_the_others():
    task = ToyTrackingTask(4)
    zero = run_episodes(task, lambda obs, first: np.zeros((4, 2)), seed=1)

    calls = 0

    def act(obs, first):  # row 2 diverges at its fourth step; the others act as `zero`
        nonlocal calls
        calls += 1
        action = np.zeros((4, 2))
        if calls == 4:
            action[2] = [np.inf, 0.0]
        return action

    ep = run_episodes(task, act, seed=1)
    others = [0, 1, 3]
    np.testing.assert_array_equal(ep.length[others], zero.length[others])
    np.testing.assert_array_equal(ep.reward_sum[others], zero.reward_sum[others])
    assert ep.length[2] == 3 and ep.finished.all()
    assert 0 < ep.normalised_length[2] < zero.normalised_length[2]  # its 3 steps of its bound


def test_environment_counts_are_bounded():
    from comic.agents.config import MAX_ENVS, TrainConfig
    from comic.tasks.toy import ToyTaskConfig

    TrainConfig(task=ToyTaskConfig(), num_envs=MAX_ENVS, eval_envs=MAX_ENVS)
    for field in ("num_envs", "eval_envs"):
        with pytest.raises(OptionError, match=f"{field} must be at most 4096, got 100000"):
            TrainConfig(task=ToyTaskConfig(), **{field: 100_000})


@pytest.mark.slow  # a toy run's compile: about 20 s
@pytest.mark.parametrize("lr", [1e30])
def test_a_diverging_run_is_one_line_naming_the_learning_rate(lr, tmp_path, capsys):
    """A learning rate that sends the parameters to infinity ends in one line, not a traceback
    about the reward's terms."""
    from comic.cli import main

    with pytest.raises(SystemExit) as e:
        main(["train", "--task", "toy", "--learning-rate", str(lr), "--steps", "2048",
              "--num-envs", "8", "--eval-every-steps", "0", "--no-progress",
              "--run-dir", str(tmp_path / "r")])  # fmt: skip
    err = capsys.readouterr().err
    assert e.value.code == 1 and "Traceback" not in err
    assert "diverged): lower --learning-rate" in err.strip().splitlines()[-1]
