"""The evaluations' upright figure: the part of each episode before the root first left the
reference's height by more than `FALL_HEIGHT`, counted by hand from the poses of the same
episodes (`rollout_clip` keeps them) against what `run_episodes` counts from the task's info."""

from __future__ import annotations

import numpy as np
import pytest

from comic.agents.evaluation import run_episodes
from comic.mocap.data import open_library
from comic.tasks.rewards import FALL_HEIGHT
from comic.tasks.tracking import TrackingConfig, TrackingTask, rollout_clip


def _limp(obs: dict[str, np.ndarray], first: np.ndarray) -> np.ndarray:
    """Every position target at the middle of its range: the body does not hold itself up."""
    return np.zeros((len(first), 56))


@pytest.fixture(scope="module")
def library():
    return open_library("deepmimic")


def test_upright_is_the_part_before_the_root_left_the_reference_height(library):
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
        height_error = np.abs(r.qpos[1:, 2] - r.ref_qpos[1:, 2])
        out = np.flatnonzero(height_error > FALL_HEIGHT)
        upright = episodes.normalised_upright[c] * r.max_length
        if out.size:
            assert upright == pytest.approx(out[0]), name
            fell_while_tracked += out[0] < len(r.reward) - 1
        else:  # upright up to the last kept pose; the last step's is the task's to say
            assert upright == pytest.approx(len(r.reward) - 1) or upright == pytest.approx(
                len(r.reward)
            ), name
        assert episodes.normalised_upright[c] <= episodes.normalised_length[c]
        assert r.upright == pytest.approx(episodes.normalised_upright[c]), name
    # the figure tells apart what the tracking error does not: a body down, its episode going on
    assert fell_while_tracked >= 3
    figures = episodes.figures()
    assert figures["normalised_upright_length"] < figures["normalised_episode_length"]


def test_the_upright_figure_is_nan_for_a_task_that_gives_no_root_height(library):
    from comic.tasks.toy import ToyTrackingTask

    toy = ToyTrackingTask(4)
    episodes = run_episodes(toy, lambda obs, first: np.zeros((4, toy.action_size)), 0, 50)
    assert np.isnan(episodes.normalised_upright).all()
