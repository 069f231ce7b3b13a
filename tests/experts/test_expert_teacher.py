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


def _planned_set(tmp_path, lib, steps=12):
    """A set whose one plan, on the first clip, is the beam search's (so it replays exactly)."""
    from comic.experts.planner import PlannerConfig, plan_clip_beam
    from comic.tasks.tracking import TrackingConfig, TrackingTask

    lib.save(tmp_path / "clips")
    task = TrackingTask(lib, TrackingConfig(num_envs=4, nthread=1, reference_action=True))
    search = PlannerConfig(method="beam", beams=2, window=2, lookahead=2, sigma=0.1)
    plan = plan_clip_beam(task, 0, search, 0, steps=steps)
    write_plan(tmp_path / "set" / PLANS / f"{lib.names[0]}.npz", plan, {"steps": steps})
    return str(tmp_path / "clips"), str(tmp_path / "set"), plan


def test_a_residual_policy_corrects_the_expert_and_starts_on_its_path(tmp_path, lib2020):
    """`--residual`: action 0 is the expert (the plan replays its rewards from the first frame,
    in training tasks and in the whole-clip evaluation alike), other actions are scaled
    corrections to it; `--expert-starts 1`: every episode starts at a state of the expert's own
    episode, its activations included."""
    clips, experts, plan = _planned_set(tmp_path, lib2020)
    options = TrackingTaskConfig(data=clips, experts=experts, residual=0.5, expert_starts=1.0)
    task = tracking_entry.build(options, 3)
    task.reset(0)
    path = task.expert_path
    assert set(path.clip) == {0} and list(path.frame) == list(range(len(plan.offsets)))
    assert set(task.clip_index) == {0} and np.isin(task.time_step, path.frame).all()
    assert len(set(task.time_step)) > 1  # drawn along the path, not all at its first frame
    for env, frame in enumerate(task.time_step):
        np.testing.assert_array_equal(task.sim.act[env], path.act[frame])
        np.testing.assert_array_equal(task.sim.qvel[env], path.qvel[frame])
    evaluation = tracking_entry.whole_clip_task(task)
    evaluation.reset(0)
    assert evaluation.residual == 0.5 and evaluation.expert_path is None
    rewards = [evaluation.step(np.zeros((2, 56))).reward[0] for _ in range(len(plan.offsets))]
    np.testing.assert_allclose(rewards, plan.rewards, rtol=1e-6)
    # a correction: the action applied is clip(expert + 0.5 * action)
    evaluation.reset(0)
    state = evaluation.get_state()
    expert = evaluation._teacher(None, exact=True)
    correction = np.random.default_rng(0).uniform(-1, 1, (2, 56))
    after_residual = evaluation.step(correction).reward
    plain = tracking_entry.build(dataclasses.replace(options, residual=0.0, expert_starts=0.0), 2)
    plain = tracking_entry.whole_clip_task(plain)
    plain.reset(0)
    plain.set_state(state)
    np.testing.assert_allclose(
        plain.step(np.clip(expert + 0.5 * correction, -1, 1)).reward, after_residual, rtol=1e-9
    )
    with pytest.raises(OptionError, match="need --experts"):
        TrackingTaskConfig(data=clips, residual=0.5)
    with pytest.raises(OptionError, match="expert_starts"):
        TrackingTaskConfig(data=clips, experts=experts, expert_starts=2.0)
