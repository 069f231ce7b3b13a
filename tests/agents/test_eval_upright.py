"""The evaluations' upright figure: the part of each episode before the body fell, by hand-worked
drops, and on real clips from the poses of the same episodes (`rollout_clip` keeps them) against
what `run_episodes` counts from the task's info."""

from __future__ import annotations

import numpy as np
import pytest

from comic.agents.evaluation import run_episodes
from comic.mocap.data import open_library
from comic.tasks.rewards import FALL_HEIGHT, FALL_STEPS, upright_steps
from comic.tasks.tracking import TrackingConfig, TrackingTask, rollout_clip

LOW = FALL_HEIGHT + 0.01


def test_a_fall_is_a_stretch_that_stays_low_or_ends_the_episode():
    assert FALL_STEPS == 10
    assert upright_steps(np.zeros(30)) == 30
    # a runner two steps low in a flight phase has not fallen
    assert upright_steps(np.r_[np.zeros(5), [LOW, LOW], np.zeros(20)]) == 27
    # ten steps low from step 7: down from step 7, whatever follows
    assert upright_steps(np.r_[np.zeros(7), np.full(10, LOW), np.zeros(5)]) == 7
    assert upright_steps(np.r_[np.zeros(7), np.full(9, LOW), np.zeros(5)]) == 21
    # low at the episode's end (the fall ended it): down from the stretch's first step
    assert upright_steps(np.r_[np.zeros(12), np.full(3, LOW)]) == 12
    # above the reference is not down
    assert upright_steps(np.full(20, -1.0)) == 20
    assert upright_steps(np.zeros(0)) == 0


def _limp(obs: dict[str, np.ndarray], first: np.ndarray) -> np.ndarray:
    """Every position target at the middle of its range: the body does not hold itself up."""
    return np.zeros((len(first), 56))


@pytest.fixture(scope="module")
def library():
    return open_library("deepmimic")


def test_upright_counts_the_drops_of_the_root_below_the_reference(library):
    names = library.names
    batch = TrackingTask(
        library, TrackingConfig(num_envs=len(names), nthread=1, start_at_clip_start=True)
    )
    episodes = run_episodes(batch, _limp, 0)
    one = TrackingTask(library, TrackingConfig(num_envs=1, nthread=1))
    fell_while_tracked = 0
    for c, name in enumerate(names):
        r = rollout_clip(one, c, _limp)
        assert len(r.reward) == episodes.length[c], name
        # the pose after each step but the last (the task resets the episode's last)
        by_hand = r.ref_qpos[1:, 2] - r.qpos[1:, 2]
        np.testing.assert_allclose(r.root_drop[:-1], by_hand, atol=1e-9, err_msg=name)
        steps = upright_steps(r.root_drop)
        assert episodes.normalised_upright[c] * r.max_length == pytest.approx(steps), name
        assert r.upright == pytest.approx(episodes.normalised_upright[c]), name
        assert episodes.normalised_upright[c] <= episodes.normalised_length[c]
        fell_while_tracked += steps < len(r.reward) - FALL_STEPS
    # the figure tells apart what the tracking error does not: a body down, its episode going on
    assert fell_while_tracked >= 1
    figures = episodes.figures()
    assert figures["normalised_upright_length"] < figures["normalised_episode_length"]


def test_the_upright_figure_is_nan_for_a_task_that_gives_no_root_height():
    from comic.tasks.toy import ToyTrackingTask

    toy = ToyTrackingTask(4)
    episodes = run_episodes(toy, lambda obs, first: np.zeros((4, toy.action_size)), 0, 50)
    assert np.isnan(episodes.normalised_upright).all()


def test_fall_termination_ends_the_episode_at_the_fall(library):
    """With `fall_termination` an episode ends at the `FALL_STEPS`-th step of its first stretch
    low enough and long enough, the figure `upright_steps` counts from the same drops."""
    names = library.names
    plain, strict = (
        TrackingTask(library, TrackingConfig(num_envs=1, nthread=1, fall_termination=on))
        for on in (False, True)
    )
    ended_earlier = 0
    for c, name in enumerate(names):
        free, ended = rollout_clip(plain, c, _limp), rollout_clip(strict, c, _limp)
        steps = upright_steps(free.root_drop)
        if steps <= len(free.reward) - FALL_STEPS:  # a fall of FALL_STEPS within the episode
            assert len(ended.reward) == min(steps + FALL_STEPS, len(free.reward)), name
            assert ended.terminated, name
            ended_earlier += len(ended.reward) < len(free.reward)
        else:
            assert len(ended.reward) == len(free.reward), name
        np.testing.assert_array_equal(ended.reward, free.reward[: len(ended.reward)])
    assert ended_earlier >= 1
