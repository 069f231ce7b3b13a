"""The toy task obeys the BatchedTask contract: seeded resets, named terms, termination vs truncation."""

from __future__ import annotations

import numpy as np
import pytest

from comic.tasks.toy import REWARD_WEIGHTS, ToyTaskConfig, ToyTrackingTask, position_reward


def _perfect_action(task: ToyTrackingTask) -> np.ndarray:
    """The action that lands exactly on the next reference frame."""
    c = task.config
    nxt = task._ref_pos[task._clip, task._frame + 1]
    return (nxt - task._pos) / (c.dt * c.max_speed)


def test_reset_is_seeded_and_starts_on_reference():
    a, b = ToyTrackingTask(5), ToyTrackingTask(5)
    ta, tb = a.reset(7), b.reset(7)
    for g in ta.obs:
        np.testing.assert_array_equal(ta.obs[g], tb.obs[g])
    assert set(ta.obs) == set(a.obs_shapes) and all(
        ta.obs[g].shape[1:] == a.obs_shapes[g] for g in ta.obs
    )
    assert np.all(a._frame <= a.config.clip_length - a.config.min_frames_left - 1)
    np.testing.assert_allclose(a._pos, a._ref_pos[a._clip, a._frame])


def test_tracking_perfectly_truncates_at_clip_end_with_full_reward():
    task = ToyTrackingTask(3, ToyTaskConfig(clip_length=30))
    task.reset(0)
    left = task.config.clip_length - 1 - task._frame  # steps until each episode's clip ends
    ended_total = 0
    for _ in range(2 * task.config.clip_length):
        ts = task.step(_perfect_action(task))
        # terms are weighted contributions: the position kernel is 1 on the reference
        np.testing.assert_allclose(
            ts.reward_terms["position"], REWARD_WEIGHTS["position"], atol=1e-6
        )
        np.testing.assert_allclose(
            ts.reward, ts.reward_terms["position"] + ts.reward_terms["velocity"], rtol=1e-6
        )
        assert not ts.terminated.any()
        left = left - 1
        ended = left == 0
        np.testing.assert_array_equal(ts.truncated, ended)
        if ended.any():  # final_obs holds the ended episode (at the clip's end), obs the new one
            np.testing.assert_allclose(ts.final_obs["time_in_clip"][ended], 1.0)
            assert np.all(ts.obs["time_in_clip"][ended] < 1.0)
            ended_total += int(ended.sum())
        left = np.where(ended, task.config.clip_length - 1 - task._frame, left)
    assert ended_total >= 3


def test_large_error_terminates_without_truncation():
    task = ToyTrackingTask(2, ToyTaskConfig(termination_error=0.05))
    task.reset(1)
    a = _perfect_action(task)
    a[0] = np.clip(a[0] + 1.0, -1, 1)  # env 0 runs off by ~0.1
    ts = task.step(a)
    assert ts.terminated[0] and not ts.truncated[0]
    assert not ts.terminated[1]
    assert ts.info["termination_error"][0] > 0.05
    assert position_reward(np.array([0.1]))[0] == np.exp(-1.0)


def test_get_state_set_state_continues_exactly():
    """A task given another's snapshot steps exactly as that one does (episodes restart included)."""
    a, b = ToyTrackingTask(6), ToyTrackingTask(6)
    a.reset(3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        a.step(rng.uniform(-1, 1, (6, 2)))
    b.set_state(a.get_state())
    for _ in range(40):  # long enough for episodes to end and restart from the generator
        action = rng.uniform(-1, 1, (6, 2))
        ta, tb = a.step(action), b.step(action)
        for g in ta.obs:
            np.testing.assert_array_equal(ta.obs[g], tb.obs[g])
        np.testing.assert_array_equal(ta.reward, tb.reward)
    with pytest.raises(ValueError, match="snapshot's _pos"):
        ToyTrackingTask(3).set_state(a.get_state())
