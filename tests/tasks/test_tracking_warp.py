"""The warp backend against the CPU task with noslip off: same states and actions, float32 tolerances.

Runs on warp's CPU device (no GPU needed). Kernels compile once (about 30 s) into warp's kernel
cache and load from it afterwards. Most environments match to float32 precision over a few
control steps; one whose start pose has a contact exactly at zero distance (clip poses put feet on
the floor) can take the other side of the contact test in float32 and drift by ~1e-2, so bounds are
per-environment quantiles: tight for most environments, loose for every one.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from comic.sim import mjwarp

pytestmark = pytest.mark.skipif(not mjwarp.available(), reason="mujoco-warp not installed")

B = 8


def world_errors(a, b) -> np.ndarray:
    """[B] the largest absolute difference of each environment's row."""
    d = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
    return d.reshape(d.shape[0], -1).max(axis=1)


def assert_close(a, b, most: float, every: float, what: str) -> None:
    """Three quarters of the environments within `most`, every one within `every`."""
    e = world_errors(a, b)
    assert np.quantile(e, 0.75) <= most, f"{what}: per-env errors {e}"
    assert e.max() <= every, f"{what}: per-env errors {e}"


@pytest.fixture(scope="module")
def pair(lib2020):
    from comic.tasks.tracking import TrackingConfig, TrackingTask
    from comic.tasks.tracking_warp import WarpTrackingTask

    mjwarp.init("cpu")
    config = TrackingConfig(num_envs=B, nthread=1, noslip=False, reference_action=True)
    return TrackingTask(lib2020, config), WarpTrackingTask(lib2020, config, device="cpu")


def start_both(pair, seed: int) -> None:
    cpu, gpu = pair
    cpu.reset(seed)
    gpu.reset(seed)
    rng, n = np.random.default_rng(seed), cpu.num_envs
    clip = rng.choice(cpu.usable_clips, n)
    frame = rng.integers(0, cpu._last_step[clip] - 6)
    cpu.reset_to(np.arange(n), clip, frame)
    gpu.reset_to(np.arange(n), clip, frame)


def test_warp_matches_the_cpu_task_with_noslip_off(pair):
    cpu, gpu = pair
    start_both(pair, seed=0)
    # at a reset: kinematics only (reference, teacher, clock) and the sensors of the start state
    for g in ("reference", "reference_action", "time_in_clip", "clip_id"):
        assert_close(cpu.obs[g], gpu.obs[g], 1e-5, 1e-5, f"reset {g}")
    assert_close(cpu.obs["proprio"], gpu.obs["proprio"], 1e-2, 10.0, "reset proprio")
    for step in range(4):
        action = np.asarray(cpu.obs["reference_action"])
        c, w = cpu.step(action), gpu.step(action)
        for k in cpu.reward_terms:
            assert_close(c.reward_terms[k], w.reward_terms[k], 1e-5, 0.02, f"step {step} {k}")
        assert_close(c.reward, w.reward, 1e-5, 0.05, f"step {step} reward")
        assert_close(c.info["termination_error"], w.info["termination_error"], 1e-5, 0.01, "error")
        assert_close(c.obs["reference"], w.obs["reference"], 1e-4, 0.05, f"step {step} reference")
        assert_close(c.obs["proprio"], w.obs["proprio"], 1e-2, 10.0, f"step {step} proprio")
        np.testing.assert_array_equal(c.terminated, np.asarray(w.terminated))
        np.testing.assert_array_equal(c.truncated, np.asarray(w.truncated))
        np.testing.assert_array_equal(c.info["time_step"], np.asarray(w.info["time_step"]))
        np.testing.assert_array_equal(c.info["clip_index"], np.asarray(w.info["clip_index"]))


def test_warp_reset_of_some_worlds_leaves_the_others(pair):
    cpu, gpu = pair
    start_both(pair, seed=3)
    gpu.step(np.asarray(gpu.obs["reference_action"]))
    before, warm = gpu.sim.state(), gpu.sim.warmstart()
    obs = {g: np.asarray(v) for g, v in gpu.obs.items()}
    rows, rest = np.arange(3), np.arange(3, B)
    gpu.reset_to(rows, np.full(3, cpu.usable_clips[0]), np.zeros(3, np.int64))
    after = gpu.sim.state()
    # the others' state is untouched (their sensors were recomputed with actuation off: the task
    # read them before)
    for a, b in ((before.qpos, after.qpos), (before.qvel, after.qvel), (before.act, after.act),
                 (before.time, after.time), (warm, gpu.sim.warmstart())):  # fmt: skip
        np.testing.assert_array_equal(np.asarray(a)[rest], np.asarray(b)[rest])
    for g, v in gpu.obs.items():
        np.testing.assert_array_equal(obs[g][rest], np.asarray(v)[rest])
    np.testing.assert_array_equal(np.asarray(after.time)[rows], 0.0)
    np.testing.assert_array_equal(np.asarray(gpu.obs["time_in_clip"])[rows], 0.0)
    g0 = cpu.ref.offset[cpu.usable_clips[0]]
    np.testing.assert_allclose(np.asarray(after.qpos)[rows], cpu.ref.qpos[[g0] * 3], atol=1e-6)


def test_backend_option_is_checked():
    from comic.errors import OptionError
    from comic.tasks.tracking import TrackingTaskConfig

    with pytest.raises(OptionError, match="cpu, warp"):
        TrackingTaskConfig(backend="mjx")


@pytest.mark.slow
def test_warp_restarts_finished_episodes_on_the_device(pair):
    cpu, gpu = pair  # the CPU task gives the clips' bookkeeping
    start_both(pair, seed=1)
    # an action far from the teacher's makes every environment fail within a few steps (a
    # falling body is chaotic: the two backends may end an episode a step apart)
    action = -np.ones((B, cpu.action_size))
    ended = np.zeros(B, bool)
    for _ in range(12):
        w = gpu.step(action)
        done = np.asarray(w.terminated) | np.asarray(w.truncated)
        ended |= done
        if done.any():  # the restarted rows observe a fresh start of a usable clip
            clip, t = np.asarray(w.info["clip_index"])[done], np.asarray(w.info["time_step"])[done]
            assert np.isin(clip, cpu.usable_clips).all()
            assert (t >= 0).all() and (t < cpu._last_step[clip]).all()
            assert np.allclose(np.asarray(w.obs["time_in_clip"])[done, 0],
                               t * cpu.control_timestep / cpu.ref.duration[clip], atol=1e-6)  # fmt: skip
            # the final observation is the episode's last, not the new start
            assert not np.allclose(np.asarray(w.final_obs["reference"])[done],
                                   np.asarray(w.obs["reference"])[done])  # fmt: skip
    assert ended.all()
    assert gpu.faults_total == 0


@pytest.mark.slow
def test_warp_starts_are_drawn_like_the_cpu_task(pair):
    _, gpu = pair
    import jax

    clip, frame = gpu._draw(jax.random.key(0), 4000)
    clip, frame = np.asarray(clip), np.asarray(frame)
    counts = gpu.twin._start_counts
    share = np.bincount(clip, minlength=counts.size) / clip.size
    np.testing.assert_allclose(share, counts / counts.sum(), atol=0.03)
    assert (frame >= 0).all() and (frame < counts[clip]).all()


@pytest.mark.slow
def test_warp_with_noslip_runs_the_exact_tasks_physics(lib2020):
    """MuJoCo Warp 4 runs the noslip solver too: the exact task's options (noslip 5) match."""
    from comic.tasks.tracking import TrackingConfig, TrackingTask
    from comic.tasks.tracking_warp import WarpTrackingTask

    config = TrackingConfig(num_envs=4, nthread=1, reference_action=True)
    cpu, gpu = TrackingTask(lib2020, config), WarpTrackingTask(lib2020, config, device="cpu")
    start_both((cpu, gpu), seed=2)
    for _ in range(3):
        action = np.asarray(cpu.obs["reference_action"])
        c, w = cpu.step(action), gpu.step(action)
    assert_close(c.reward, w.reward, 1e-4, 0.05, "reward with noslip")


def test_warp_backend_needs_its_packages(monkeypatch):
    from comic.errors import UserError

    monkeypatch.setattr(mjwarp, "available", lambda: False)
    with pytest.raises(UserError, match="--backend warp"):
        mjwarp.require()


def test_noslip_option_sets_the_model(lib2020):
    from comic.tasks.tracking import TrackingConfig, TrackingTask

    on = TrackingTask(lib2020, TrackingConfig(num_envs=1, nthread=1))
    off = TrackingTask(lib2020, dataclasses.replace(on.config, noslip=False))
    assert on.tm.model.opt.noslip_iterations == 5
    assert off.tm.model.opt.noslip_iterations == 0


@pytest.mark.slow
def test_a_tracking_policy_follows_as_many_clips_on_both_backends():
    """The PD teacher (a policy that tracks most bundled clips) on every clip from its first frame:
    the fraction of each clip it follows on the exact CPU task and on the warp backend (same
    options, noslip included) agree within the evaluation's noise."""
    from comic.agents.evaluation import run_episodes
    from comic.mocap.data import open_library
    from comic.tasks.tracking import TrackingConfig, TrackingTask
    from comic.tasks.tracking_entry import whole_clip_task
    from comic.tasks.tracking_warp import WarpTrackingTask

    lib = open_library("deepmimic")
    config = TrackingConfig(num_envs=1, nthread=1, reference_action=True)
    tracked = []
    for task in (TrackingTask(lib, config), WarpTrackingTask(lib, config, device="cpu")):
        clips = whole_clip_task(task)
        episodes = run_episodes(clips, lambda obs, first: np.asarray(obs["reference_action"]), 0)
        tracked.append(episodes.normalised_length)
    cpu, warp = tracked
    assert cpu.mean() > 0.4  # the teacher does track
    assert abs(cpu.mean() - warp.mean()) <= 0.1, (cpu, warp)
    assert np.mean(np.abs(cpu - warp) <= 0.25) >= 0.75, (cpu, warp)


def test_held_start_pose_on_both_backends(lib2020):
    """`hold_start_pose` sets the same start activations on the warp backend as on the CPU task,
    and the first steps from them agree."""
    from comic.tasks.tracking import TrackingConfig, TrackingTask
    from comic.tasks.tracking_warp import WarpTrackingTask

    mjwarp.init("cpu")
    config = TrackingConfig(num_envs=4, nthread=1, noslip=False, hold_start_pose=True)
    cpu, gpu = TrackingTask(lib2020, config), WarpTrackingTask(lib2020, config, device="cpu")
    start_both((cpu, gpu), seed=4)
    act = np.asarray(gpu.get_state()["physics"]["act"])
    assert not (cpu.sim.act == 0).all()
    np.testing.assert_allclose(act, cpu.sim.act, atol=1e-6)
    hold = cpu.sim.act.copy()  # keep holding the start pose
    for _ in range(3):
        c, w = cpu.step(hold), gpu.step(hold)
    assert_close(c.reward, w.reward, 1e-3, 0.05, "reward from held starts")
