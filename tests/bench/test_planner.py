"""The simulator-resetting planner of `comic bench planner`."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.planner import PlannerConfig, broadcast_state, plan_clip, plan_offsets
from comic.agents.evaluation import evaluate_actions
from comic.tasks.tracking import TrackingConfig, TrackingTask, whole_clip_task


@pytest.fixture(scope="module")
def strict_task(lib2020):
    """The test clips under a tight termination threshold, so the teacher alone loses track of
    one of them within a few steps."""
    config = TrackingConfig(
        num_envs=8, nthread=1, reference_action=True, termination_threshold=0.05
    )
    return TrackingTask(lib2020, config)


def test_planner_without_search_is_the_teacher_alone(strict_task):
    """With no spread (sigma 0) every sample is the teacher: the tracked fractions are the teacher's
    whole-clip evaluation, clip for clip."""
    teacher = evaluate_actions(
        whole_clip_task(strict_task), lambda obs, first: obs["reference_action"], seed=0
    )
    plain = PlannerConfig(sigma=0.0, iterations=1)
    plans = [plan_offsets(strict_task, c, plain) for c in range(2)]
    tracked = [p.tracked for p in plans]
    assert min(tracked) < 0.5 < max(tracked)  # the threshold makes one clip hard
    assert np.mean(tracked) == pytest.approx(teacher["normalised_episode_length"])
    # the evaluation pools the episodes' steps: its reward per step weights each by its length
    lengths = [p.offsets.shape[0] for p in plans]
    pooled = np.dot(lengths, [p.reward_per_step for p in plans]) / sum(lengths)
    assert pooled == pytest.approx(teacher["reward_per_step"])
    assert plan_clip(strict_task, 0, plain) == tracked[0]
    # with search the fractions are still fractions of the clip
    searched = [plan_clip(strict_task, c, PlannerConfig(iterations=1)) for c in range(2)]
    assert all(0.0 < f <= 1.0 for f in searched)


def test_broadcast_state_copies_one_environment_into_all(strict_task):
    task = strict_task
    task.reset(3)
    task.step(np.zeros((8, task.action_size)))
    snap = task.get_state()
    task.set_state(broadcast_state(snap, 5, 8))
    for group, rows in task.obs.items():
        np.testing.assert_array_equal(rows, np.repeat(snap["obs"][group][5:6], 8, 0), group)
    np.testing.assert_array_equal(task.sim.state, np.repeat(snap["physics"][5:6], 8, 0))
    assert task.get_state()["rng"] == snap["rng"]
    step = task.step(np.zeros((8, task.action_size)))
    np.testing.assert_array_equal(step.reward, step.reward[0])


def test_plan_offsets_are_the_steps_the_planner_took(strict_task):
    bound = strict_task.ref.num_frames[0] - strict_task.max_ref_step - 1
    tracked, _, offsets = plan_offsets(strict_task, 0, PlannerConfig(sigma=0.0, iterations=1))
    assert offsets.shape == (round(tracked * bound), strict_task.action_size)
    np.testing.assert_array_equal(offsets, 0.0)  # no spread: the teacher's own actions
    bound = strict_task.ref.num_frames[1] - strict_task.max_ref_step - 1
    tracked, _, offsets = plan_offsets(strict_task, 1, PlannerConfig(iterations=2))
    assert len(offsets) == round(tracked * bound) and np.abs(offsets).max() > 0.0
