"""Each low-level architecture takes V-MPO updates on the humanoid tracking task without NaN."""

from __future__ import annotations

import csv
import dataclasses

import jax
import numpy as np
import pytest

from comic.agents import actor as ac
from comic.agents import checkpoints as ckpt
from comic.agents import evaluation as ev
from comic.agents import runs
from comic.agents import train as tr
from comic.agents.config import TrainConfig
from comic.agents.networks import ARCHITECTURES, NetworkConfig, make_networks
from comic.agents.spec import init_obs_stats, spec_from_task
from comic.agents.vmpo import VMPOConfig
from comic.tasks import registry
from comic.tasks.tracking import TrackingTaskConfig
from comic.tasks.tracking_entry import whole_clip_task
from comic.viz.rollouts import rollout_clips


@pytest.fixture(scope="module")
def tracking_tasks(lib2020):
    from comic.tasks.tracking import TrackingConfig, TrackingTask

    return (
        TrackingTask(lib2020, TrackingConfig(num_envs=4, nthread=1, reference_action=True)),
        TrackingTask(lib2020, TrackingConfig(num_envs=2, nthread=1)),
    )


def _config(run_dir, arch="mlp", width=16, **kw) -> TrainConfig:
    """A tiny humanoid run: 4 environments, unrolls of 8, no evaluation, no progress bar."""
    base = dict(num_envs=4, unroll_length=8, eval_every_steps=0, eval_envs=2, progress=False)
    return TrainConfig(
        task=TrackingTaskConfig(),
        network=NetworkConfig(architecture=arch, width=width, latent_size=8),
        run_dir=str(run_dir),
        **(base | kw),
    )


def test_spec_of_tracking_task(tracking_tasks):
    spec = spec_from_task(tracking_tasks[0])
    assert spec.action_size == 56
    (task,) = spec.tasks
    groups = dict(task.groups)
    assert groups["clip_id"].onehot == 2 and groups["clip_id"].shape == (1,)  # an index
    assert task.of_role("value") == ("proprio", "reference", "clip_id", "time_in_clip")
    assert task.of_role("high") == ("proprio", "reference") and task.of_role("low") == ("proprio",)
    assert task.of_role("learner") == ("reference_action",)
    assert task.reward_terms == tracking_tasks[0].reward_terms


def test_whole_clip_task_has_one_env_per_clip_from_frame_zero(tracking_tasks):
    from comic.tasks.toy import ToyTrackingTask

    clip_task = whole_clip_task(tracking_tasks[1])
    assert clip_task is not None and clip_task.num_envs == 2
    clip_task.reset(seed=0)
    np.testing.assert_array_equal(clip_task.clip_index, [0, 1])
    np.testing.assert_array_equal(clip_task.start_step, 0)
    (fixed,) = registry.get("tracking").evaluations(tracking_tasks[1])
    assert fixed.prefix == "clip/" and fixed.task.num_envs == 2
    assert registry.get("toy").evaluations(ToyTrackingTask(4)) == []


@pytest.mark.slow
@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_updates_on_humanoid_without_nan(arch, tracking_tasks, tmp_path):
    task, eval_task = tracking_tasks
    cfg = _config(
        tmp_path / arch, arch, total_steps=3 * 32, eval_every_steps=64, log_every_updates=1
    )
    out = tr.train(cfg, task=task, eval_task=eval_task)
    assert out["updates"] == 3
    # The body position error needs info['body_pos_error'] from the task; NaN marks its absence.
    has_err = "body_pos_error" in eval_task.step(np.zeros((2, 56))).info
    for k, v in out.items():
        if k != "eval/body_pos_error_cm" or has_err:
            assert np.isfinite(v), (k, v)
    assert 0.0 < out["eval/normalised_episode_length"] <= 1.0
    # the whole-clip evaluation: each of the 2 clips once from its first frame
    assert 0.0 < out["eval/clip/normalised_episode_length"] <= 1.0
    assert 1.0 <= out["eval/clip/episode_length"] <= 37 - 6
    ck = ckpt.load_checkpoint(ckpt.latest_checkpoint(tmp_path / arch))
    for leaf in jax.tree_util.tree_leaves(ck["train_state"]):
        assert np.all(np.isfinite(leaf))
    rows = (tmp_path / arch / "metrics.csv").read_text().splitlines()
    assert len(rows) == 4 and "nan" not in rows[-1].split(",")[8:30]


@pytest.mark.slow
def test_resume_on_humanoid_is_exact(tracking_tasks, tmp_path):
    """The tracking task's get_state/set_state make a resumed run equal an uninterrupted one."""
    task, eval_task = tracking_tasks
    cfg = _config(tmp_path / "full", "lstm", total_steps=4 * 32)
    tr.train(cfg, task=task, eval_task=eval_task)
    part = dataclasses.replace(cfg, run_dir=str(tmp_path / "part"), total_steps=2 * 32)
    tr.train(part, task=task, eval_task=eval_task)
    ck = ckpt.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "part"))
    assert ck["tasks"]["tracking"][0] == "state"
    tr.train(
        dataclasses.replace(part, total_steps=4 * 32), resume=True, task=task, eval_task=eval_task
    )
    full = ckpt.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "full"))["train_state"]
    resumed = ckpt.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "part"))["train_state"]
    jax.tree_util.tree_map(np.testing.assert_array_equal, full, resumed)


@pytest.mark.slow  # the default run covers imitation: tests/agents/test_vmpo_losses.py's hand-worked loss
def test_imitation_pulls_the_policy_to_the_reference_pose_teacher(tracking_tasks, tmp_path):
    """Same seed, same first batch: with the imitation loss the policy's mode nears the teacher's
    action; without it (weight 0) the loss is still logged and stays put. The learner is the one
    of before 2026-12-22 here (steps of 1e-3, target period 3, no guard): the defaults' trust
    region bounds how fast any loss moves the policy, and this test is about the imitation
    loss's pull alone."""
    task, eval_task = tracking_tasks
    losses = {}
    for weight in (0.0, 20.0):
        cfg = _config(
            tmp_path / f"w{weight}",
            total_steps=30 * 32,
            log_every_updates=1,
            vmpo=VMPOConfig(
                imitation_weight=weight,
                imitation_updates=0,
                learning_rate=1e-3,
                target_period=3,
                kl_guard=0.0,
            ),  # fmt: skip
        )
        tr.train(cfg, task=task, eval_task=eval_task)
        with open(tmp_path / f"w{weight}" / "metrics.csv") as f:
            losses[weight] = [float(r["learner/imitation_loss"]) for r in csv.DictReader(f)]
        assert len(losses[weight]) == 30 and np.isfinite(losses[weight]).all()
    assert losses[0.0][0] == losses[20.0][0]
    assert np.mean(losses[20.0][-5:]) < 0.7 * np.mean(losses[0.0][-5:]), losses


def test_actor_keeps_the_teacher_out_of_next_obs(tracking_tasks):
    """The imitation loss reads the teacher at each step's own state; the value's bootstrap
    (next_obs) has every other group."""
    task = tracking_tasks[0]
    nets = make_networks(NetworkConfig(width=16, latent_size=8), spec_from_task(task))
    actor = ac.Actor(nets, task)
    traj, _, _ = actor.unroll(
        nets.init(jax.random.key(0)), init_obs_stats(nets.spec), actor.initial_state(0), 3
    )
    obs, next_obs = traj.obs["tracking"], traj.next_obs["tracking"]
    assert obs["reference_action"].shape == (3, 4, 56)
    assert set(next_obs) == set(obs) - {"reference_action"}


@pytest.mark.slow  # the default run covers evaluation: test_whole_clip_task_has_one_env_per_clip_from_frame_zero
def test_rollout_clips_are_the_whole_clip_evaluation_clip_by_clip(
    tracking_tasks, lib2020, tmp_path
):
    """The video's rollout runs the mean policy from the clip's first frame: its lengths are those
    of the whole-clip evaluation, and its reference is the clip's own frames."""
    task, eval_task = tracking_tasks
    run = tmp_path / "run"
    tr.train(_config(run, total_steps=32), task=task, eval_task=eval_task)
    ck = ckpt.load_checkpoint(ckpt.latest_checkpoint(run))
    nets = make_networks(NetworkConfig(width=16, latent_size=8), spec_from_task(eval_task))
    ts = ck["train_state"]
    whole = ev.evaluate_policy(nets, ts.params, ts.obs_stats, whole_clip_task(eval_task), 0)
    rollouts = rollout_clips(run, task=eval_task)
    assert [r.clip for r in rollouts] == list(lib2020.names)
    again = rollout_clips(run, (lib2020.names[1],), task=eval_task)[0]
    np.testing.assert_array_equal(again.qpos, rollouts[1].qpos)  # alone as in the batch
    assert np.mean([len(r.reward) for r in rollouts]) == whole["episode_length"]
    assert np.mean([r.tracked for r in rollouts]) == pytest.approx(
        whole["normalised_episode_length"]
    )
    for r, clip in zip(rollouts, lib2020.clips, strict=True):
        n = len(r.reward)
        assert r.qpos.shape == r.ref_qpos.shape == (n, 63)
        np.testing.assert_allclose(r.ref_qpos, clip.qpos[:n])
        np.testing.assert_allclose(r.qpos[0], clip.qpos[0])
        assert r.max_length == clip.num_frames - 5 - 1  # the last 5 frames are only references
        assert 0.0 < r.tracked <= 1.0
        assert r.terminated == (n < r.max_length)
    per_clip = runs.evaluate(run, task=eval_task, per_clip=True)
    for r in rollouts:
        assert per_clip[f"clip/{r.clip}/tracked"] == r.tracked
        assert per_clip[f"clip/{r.clip}/reward_per_step"] == pytest.approx(r.reward.mean())
    with pytest.raises(ValueError, match=r"\['nope'\] are not in the run's data"):
        rollout_clips(run, ("nope",), task=eval_task)
