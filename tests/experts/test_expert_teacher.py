"""`--experts SET` in a tracking run: the imitation teacher becomes the set's expert, the teacher
plus the plan's offset frame by frame, on the clips the set planned (the teacher alone elsewhere)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from comic.errors import OptionError, UserError
from comic.experts.commands import write_plan
from comic.experts.planner import Plan, expert_action_of
from comic.tasks import tracking_entry
from comic.tasks.expert_plans import PLANS
from comic.tasks.tracking import TrackingTaskConfig


def _tasks(clips: str, experts: str):
    options = TrackingTaskConfig(data=clips)
    plain = tracking_entry.build(options, 2, learner_groups=True)
    expert = tracking_entry.build(dataclasses.replace(options, experts=experts), 2, True)
    return plain, expert


def _start_both(tasks, clip_of_env):
    for task in tasks:
        task.reset(0)
        task.reset_to(np.arange(2), np.asarray(clip_of_env), np.zeros(2, np.int64))


def test_the_expert_teacher_adds_the_plan_frame_by_frame(tmp_path, lib2020):
    lib2020.save(tmp_path / "clips")
    planned, other = lib2020.names
    offsets = np.random.default_rng(0).uniform(-0.3, 0.3, (3, 56)).astype(np.float32)
    plan = Plan(1.0, 0.0, offsets, np.zeros(3), 0)
    write_plan(tmp_path / "set" / PLANS / f"{planned}.npz", plan, {"steps": 3})
    plain, expert = _tasks(str(tmp_path / "clips"), str(tmp_path / "set"))
    _start_both((plain, expert), [lib2020.index(planned), lib2020.index(other)])
    rng = np.random.default_rng(1)
    for t in range(5):
        teacher = plain.obs["reference_action"]
        want = teacher.copy()
        if t < len(offsets):  # env 0 tracks the planned clip; past the plan: the teacher alone
            want[0] = expert_action_of({"reference_action": teacher[:1]}, offsets[t][None])[0]
        np.testing.assert_allclose(expert.obs["reference_action"], want, atol=1e-6)
        assert t >= len(offsets) or not np.allclose(want[0], teacher[0])
        action = rng.uniform(-0.2, 0.2, (2, 56))
        plain.step(action)
        expert.step(action)


def test_a_set_without_the_runs_clips_is_refused(tmp_path, lib2020):
    lib2020.save(tmp_path / "clips")
    (tmp_path / "set" / PLANS).mkdir(parents=True)
    with pytest.raises(UserError, match="plans none of the run's clips"):
        _tasks(str(tmp_path / "clips"), str(tmp_path / "set"))
    with pytest.raises(UserError, match="not an expert set"):
        _tasks(str(tmp_path / "clips"), str(tmp_path / "nowhere"))
    with pytest.raises(OptionError, match="cpu backend"):
        TrackingTaskConfig(experts="x", backend="warp")
