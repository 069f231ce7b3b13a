"""Episode starts where the policy fails: segments, decayed counts and prioritised starts, worked
by hand; and in the tracking task, that they follow the terminations and survive a snapshot."""

from __future__ import annotations

import numpy as np
import pytest

from comic.errors import OptionError
from comic.tasks.starts import FailureStarts
from comic.tasks.tracking import TrackingConfig, TrackingTask, sample_starts


def test_segments_cover_each_clips_start_frames():
    fs = FailureStarts(np.array([65, 0, 30]), segment=30)
    np.testing.assert_array_equal(fs.clip, [0, 0, 0, 2])
    np.testing.assert_array_equal(fs.first, [0, 30, 60, 0])
    np.testing.assert_array_equal(fs.size, [30, 30, 5, 30])
    np.testing.assert_array_equal(fs.segment_of(np.array([0, 0, 0, 2]), np.array([29, 30, 99, 3])),
                                  [0, 1, 2, 3])  # fmt: skip


def test_failure_rates_decay_and_weight_the_segments():
    fs = FailureStarts(np.array([65, 30]), segment=30, decay=0.5)
    assert not fs.weights().any()
    clip, frame = np.array([0, 0, 0, 1]), np.array([10, 12, 40, 5])
    fs.record(clip, frame, np.array([True, False, False, False]))
    np.testing.assert_allclose(fs.visits, [2, 1, 0, 1])
    np.testing.assert_allclose(fs.failures, [1, 0, 0, 0])
    np.testing.assert_allclose(fs.weights(), [1, 0, 0, 0])
    fs.record(np.array([1, 0]), np.array([0, 64]), np.array([True, True]))
    # visits [1, 0.5, 1, 1.5], failures [0.5, 0, 1, 1]: rates 0.5, 0, 1, 2/3 times sizes 30, 30, 5, 30
    w = np.array([0.5 * 30, 0, 1 * 5, 2 / 3 * 30])
    np.testing.assert_allclose(fs.weights(), w / w.sum())
    clip, frame = fs.sample(np.random.default_rng(0), 2000)
    seg = fs.segment_of(clip, frame)
    assert set(seg.tolist()) == {0, 2, 3}
    np.testing.assert_allclose(np.bincount(seg, minlength=4) / 2000, w / w.sum(), atol=0.03)
    assert (frame[seg == 2] >= 60).all() and (frame[seg == 2] < 65).all()


def test_no_priority_keeps_dm_controls_starts(lib2020):
    """At start_priority 0 the starts are dm_control's rule, draw for draw."""
    task = TrackingTask(lib2020, TrackingConfig(num_envs=4, nthread=1))
    task.reset(5)
    rng = np.random.default_rng(5)
    clip, frame = sample_starts(rng, task._start_counts, 4)
    np.testing.assert_array_equal(task.clip_index, clip)
    np.testing.assert_array_equal(task.start_step, frame)
    assert "start_failures" not in task.get_state()


def test_prioritised_starts_follow_the_terminations_and_snapshots(lib2020):
    """With start_priority 1, once episodes have failed in one segment every new start is there;
    a snapshot carries the counts, so a copy continues with the same starts."""
    config = TrackingConfig(num_envs=4, nthread=1, start_priority=1.0)
    task = TrackingTask(lib2020, config)
    task.reset(0)
    fs = task.failure_starts
    fs.record(np.array([1]), np.array([3]), np.array([True]))
    (hard,) = np.flatnonzero(fs.weights())
    copy = TrackingTask(lib2020, config)
    copy.reset(1)
    copy.set_state(task.get_state())
    for t in (task, copy):
        clip, frame = t._sample_starts(64)
        assert (clip == fs.clip[hard]).all() and (
            t.failure_starts.segment_of(clip, frame) == hard
        ).all()
    np.testing.assert_array_equal(copy.failure_starts.failures, fs.failures)
    with pytest.raises(OptionError, match="start_priority must be in"):
        TrackingConfig(start_priority=1.5)
