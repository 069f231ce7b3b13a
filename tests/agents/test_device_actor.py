"""The device actor on the warp tracking task (run on warp's CPU device): its unrolls copy nothing
to the host, record the host actor's trajectories, and `--backend warp` runs resume exactly.

Kernels load from warp's kernel cache (the first run ever compiles them, about 30 s).
"""

from __future__ import annotations

import csv
import dataclasses

import jax
import numpy as np
import pytest

from comic.agents import actor as ac
from comic.agents import checkpoints as ckpt
from comic.agents import train as tr
from comic.agents.config import TrainConfig
from comic.agents.metrics import read_figures
from comic.agents.networks import NetworkConfig, make_networks
from comic.agents.spec import init_obs_stats, spec_from_task
from comic.sim import mjwarp
from comic.tasks.tracking import TrackingConfig, TrackingTaskConfig

pytestmark = pytest.mark.skipif(not mjwarp.available(), reason="mujoco-warp not installed")

B, T = 4, 4
QUICK_ENDS = TrackingConfig(
    num_envs=B, nthread=1, noslip=False, reference_action=True, termination_threshold=0.04
)
"""4 environments whose episodes end within a few steps of an untrained policy (a tight
termination threshold), so that unrolls restart some of them; the teacher observed (a learner
group, which next_obs leaves out)."""


@pytest.fixture(scope="module")
def warp_task(lib2020):
    from comic.tasks.tracking_warp import WarpTrackingTask

    mjwarp.init("cpu")
    return WarpTrackingTask(lib2020, QUICK_ENDS, device="cpu")


@pytest.fixture(scope="module")
def policy(warp_task):
    """Tiny networks for the task, their initial parameters and observation statistics."""
    nets = make_networks(NetworkConfig(width=16, latent_size=4), spec_from_task(warp_task))
    return nets, nets.init(jax.random.key(0)), init_obs_stats(nets.spec)


@pytest.mark.slow  # the default run covers the device task: its snapshot and unroll tests
def test_device_actor_records_the_host_actors_trajectories(warp_task, policy):
    """Same seed, same parameters: the same policy step on the same observations draws the same
    actions, so the two actors' trajectories and episode figures agree (float32)."""
    nets, params, stats0 = policy
    assert type(ac.make_actor(nets, warp_task)) is ac.DeviceActor  # what `comic train` picks
    host, device = ac.Actor(nets, warp_task), ac.DeviceActor(nets, warp_task)
    h_traj, _, h_stats = host.unroll(params, stats0, host.initial_state(5), T)
    d_traj, d_state, d_stats = device.unroll(params, stats0, device.initial_state(5), T)
    done = h_traj.terminated["tracking"] + h_traj.truncated["tracking"]
    assert done.any() and (1 - h_traj.first[1:]).any()  # some episodes end, some go on
    assert "reference_action" not in d_traj.next_obs["tracking"]
    jax.tree_util.tree_map(
        lambda h, d: np.testing.assert_allclose(h, np.asarray(d), rtol=1e-5, atol=1e-5),
        h_traj,
        d_traj,
    )
    (figures,) = read_figures([d_stats])
    count, returns, lengths = figures.episode_totals
    assert count == len(h_stats.episode_lengths) > 0
    np.testing.assert_allclose(returns, sum(h_stats.episode_returns), rtol=1e-5)
    assert lengths == sum(h_stats.episode_lengths)
    np.testing.assert_allclose(figures.reward_sum, h_stats.reward_sum, rtol=1e-5)
    for k, v in h_stats.term_sums.items():
        np.testing.assert_allclose(figures.term_sums[k], v, rtol=1e-5, atol=1e-6)


def test_device_unroll_copies_nothing_to_the_host(warp_task, policy):
    """With every implicit transfer between host and device disallowed, the device actor unrolls
    (the task's one read per step, its restart count, is explicitly allowed) and returns device
    arrays; the host actor, which sends numpy actions to the task, cannot.

    JAX's CPU backend reads device arrays into numpy without a copy (the buffer protocol), which
    the guard does not see; a host read whose value came back to the device would still be a
    host-to-device transfer, which it does. On a GPU the same guard also stops every
    device-to-host copy."""
    nets, params, stats0 = policy
    device = ac.DeviceActor(nets, warp_task)
    state = device.initial_state(7)
    device.unroll(params, stats0, state, 1)  # compiles outside the guard (either way: no copies)
    with jax.transfer_guard("disallow"):
        traj, state, stats = device.unroll(params, stats0, state, T)
    leaves = jax.tree_util.tree_leaves((traj, vars(state), stats.reward_sum, stats.episode_totals))
    assert leaves and all(isinstance(x, jax.Array) for x in leaves)
    host = ac.Actor(nets, warp_task)
    host_state = host.initial_state(7)
    with jax.transfer_guard("disallow"), pytest.raises(Exception, match="host-to-device"):
        host.unroll(params, stats0, host_state, 1)


def test_warp_task_continues_exactly_from_a_snapshot(warp_task):
    """A snapshot's arrays are numpy (a checkpoint's plain data); set back, the task takes the
    same steps again, restarts included."""
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (4, B, warp_task.action_size)).astype(np.float32)
    warp_task.reset(3)
    warp_task.step(actions[0])
    snapshot = warp_task.get_state()
    assert all(isinstance(x, np.ndarray) for x in jax.tree_util.tree_leaves(snapshot["physics"]))
    first = [warp_task.step(a) for a in actions[1:]]
    warp_task.reset(4)  # elsewhere
    warp_task.set_state(snapshot)
    again = [warp_task.step(a) for a in actions[1:]]
    ends = sum(np.asarray(s.terminated | s.truncated).sum() for s in first)
    assert ends > 0  # restarts drew new starts from the restored key
    for a, b in zip(first, again, strict=True):
        jax.tree_util.tree_map(np.testing.assert_array_equal, a, b)


def _rows(run_dir):
    """metrics.csv's rows without the timing columns (which differ between runs by nature)."""
    rows = list(csv.DictReader(open(run_dir / "metrics.csv")))
    timing = ("wall_s", "steps_per_s", "time/physics_frac", "time/inference_frac")
    return [{k: v for k, v in r.items() if k not in (*timing, "time/learn_frac")} for r in rows]


@pytest.mark.slow
def test_warp_run_resumes_exactly(warp_task, lib2020, tmp_path):
    """A `--backend warp` run stopped after one update (its metrics window half full) and resumed
    equals the uninterrupted run: parameters, and every metrics row."""
    from comic.tasks.tracking import TrackingTask

    eval_task = TrackingTask(lib2020, TrackingConfig(num_envs=2, nthread=1))
    run = dict(task=warp_task, eval_task=eval_task)
    cfg = TrainConfig(
        task=TrackingTaskConfig(backend="warp", tracking=QUICK_ENDS),
        network=NetworkConfig(width=16, latent_size=4),
        num_envs=B,
        unroll_length=4,
        total_steps=4 * 16,
        eval_every_steps=0,
        eval_envs=2,
        log_every_updates=2,
        progress=False,
        run_dir=str(tmp_path / "full"),
    )
    tr.train(cfg, **run)
    part = dataclasses.replace(cfg, run_dir=str(tmp_path / "part"), total_steps=16)
    tr.train(part, **run)
    ck = ckpt.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "part"))
    assert ck["tasks"]["tracking"][0] == "state" and len(ck["window"]["stats"]) == 1
    tr.train(dataclasses.replace(part, total_steps=4 * 16), resume=True, **run)
    full = ckpt.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "full"))["train_state"]
    resumed = ckpt.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "part"))["train_state"]
    jax.tree_util.tree_map(np.testing.assert_array_equal, full, resumed)
    rows = _rows(tmp_path / "full")
    assert len(rows) == 2 and all(float(r["episodes"]) > 0 for r in rows)
    assert rows == _rows(tmp_path / "part")
