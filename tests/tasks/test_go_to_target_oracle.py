"""Oracle: our batched go-to-target equals dm_control's `GoToTarget` (CMU humanoid 2020, the
settings of dm_control's examples) on the same states.

dm_control's episode is reset with its own random state; ours is started at its walker state and
target, then both take the same random actions until dm_control's episode ends. Where dm_control
moves the target we move ours to the same place (the draws come from different generators). After
reset and every step we compare every observation, the reward, how the episode ended and the physics
state. Constructed starts: the walker within 1 m of the target (rewarded, the target moves after 10
rewarded steps), and a start just before the 30 s limit (truncation).
"""

from __future__ import annotations

import numpy as np
import pytest

from comic.tasks.go_to_target import GoToTargetConfig, GoToTargetTask, upright_qpos
from tests.tasks.walker_oracle import (
    assert_close,
    compare_walker_obs,
    oracle_actions,
    proprio_layout,
    record,
)


def dm_env(moving_target: bool, seed: int):
    from dm_control import composer
    from dm_control.locomotion import arenas
    from dm_control.locomotion.tasks import go_to_target
    from dm_control.locomotion.walkers import cmu_humanoid

    task = go_to_target.GoToTarget(
        walker=cmu_humanoid.CMUHumanoidPositionControlledV2020(),
        arena=arenas.Floor(),
        moving_target=moving_target,
        physics_timestep=0.005,
        control_timestep=0.03,
    )
    env = composer.Environment(
        time_limit=30, task=task, random_state=seed, strip_singleton_obs_buffer_dim=True
    )
    return env, task


def _compare(obs, row, dm_ts, layout, errs):
    compare_walker_obs(obs["proprio"][row], dm_ts.observation, layout, errs, ("walker/target",))
    record(errs, "target", np.abs(obs["target"][row] - dm_ts.observation["walker/target"]).max())


def run_episode(env, dtask, ours, row, rng, errs, endings, start=None, noise=None):
    """One dm_control episode replayed on row `row` of `ours`; `start(physics)` may change dm's
    start state (then ours starts from it). Actions: uniform in [-1, 1], or with `noise` the
    action holding the start pose plus Gaussian noise of that scale (the walker stays up longer)."""
    hold = dtask._walker.cmu_pose_to_actuation(np.zeros(ours.action_size))
    ts = env.reset()
    p = env.physics
    if start is not None:
        start(p, dtask)
        ts = _observe_dm(env)
    target = np.array(dtask.target_position(p))
    ours.start_at(np.array([row]), p.data.qpos[None].copy(), p.data.qvel[None].copy(), target[None])
    ours.sim.time[row] = p.data.time
    layout = proprio_layout(ours)
    _compare(ours.obs, row, ts, layout, errs)
    t = 0
    while True:
        action, batch = oracle_actions(rng, hold, noise, ours.num_envs, row)
        ts = env.step(action)
        new_target = np.array(dtask.target_position(p))
        ours._next_target_xy = lambda n, xy=new_target[:2]: np.repeat(xy[None], n, axis=0)
        ots = ours.step(batch)
        t += 1
        where = f"step {t}"
        assert not ots.info["faults"][row], where
        _compare(ots.final_obs, row, ts, layout, errs)
        record(errs, "reward", abs(ots.reward[row] - ts.reward))
        endings["rewarded"] += int(ts.reward > 0)
        if ts.last():
            assert ots.terminated[row] == (ts.discount == 0.0), where
            assert ots.truncated[row] == (ts.discount == 1.0), where
            endings["terminated" if ts.discount == 0.0 else "truncated"] += 1
            return t
        assert not (ots.terminated[row] or ots.truncated[row]), where
        record(errs, "qpos", np.abs(ours.sim.qpos[row] - p.data.qpos).max())
        record(errs, "qvel", np.abs(ours.sim.qvel[row] - p.data.qvel).max())


def _observe_dm(env):
    """dm_control's observation of its current physics (after a change to its start state)."""
    import dm_env

    env._observation_updater.reset(env._physics_proxy, env._random_state)
    return dm_env.restart(env._observation_updater.get_observation())


def at_target(physics, task):
    """Move dm_control's walker to within 0.5 m of its target (kinematics recomputed)."""
    target = np.array(task.target_position(physics))
    qpos = physics.data.qpos.copy()
    qpos[0:2] = target[:2] + np.array([0.3, -0.4])
    with physics.reset_context():  # recomputed as after a reset: actuation off
        physics.data.qpos[:] = qpos


def near_time_limit(physics, task):
    physics.data.time = 30.0 - 3 * 0.03


@pytest.mark.parametrize("moving_target", [True, False], ids=["moving", "fixed"])
def test_go_to_target_equals_dm_control(moving_target):
    rng = np.random.default_rng(1)
    env, dtask = dm_env(moving_target, seed=3)
    config = GoToTargetConfig(
        num_envs=3, moving_target=moving_target, obs_dtype="float64", nthread=2
    )
    ours = GoToTargetTask(config)
    ours.reset(0)
    errs: dict[str, float] = {}
    endings = {"terminated": 0, "truncated": 0, "rewarded": 0}
    for episode in range(4):
        run_episode(env, dtask, ours, episode % 3, rng, errs, endings)
    # constructed: at the target (rewarded; with a moving target it moves after 10 steps), with
    # gentle actions so the walker stays up a while
    for episode in range(2):
        run_episode(env, dtask, ours, episode, rng, errs, endings, at_target, noise=0.05)
    run_episode(env, dtask, ours, 2, rng, errs, endings, near_time_limit, noise=0.05)
    print(endings)
    assert_close(errs)
    assert endings["terminated"] > 0 and endings["truncated"] > 0
    assert endings["rewarded"] >= (20 if moving_target else 10)


def test_start_pose_is_dm_controls():
    """Our start pose construction gives dm_control's reset state for its walker position, and our
    starts lie on the floor like its: walker and target uniform within +-4 m."""
    env, dtask = dm_env(True, seed=5)
    ours = GoToTargetTask(GoToTargetConfig(num_envs=64, nthread=1))
    for _ in range(3):
        env.reset()
        qpos = env.physics.data.qpos.copy()
        mine = upright_qpos(ours.tm.model.qpos0[: ours.body.nq], qpos[None, :2])[0]
        np.testing.assert_allclose(mine, qpos, atol=1e-12)
        assert not env.physics.data.qvel.any()
    ours.reset(0)
    assert np.abs(ours.target[:, :2]).max() <= 4 and np.abs(ours.sim.qpos[:, :2]).max() <= 4
    assert (
        ours.target[:, :2].std(axis=0).min() > 1.5 and ours.sim.qpos[:, :2].std(axis=0).min() > 1.5
    )
    assert not ours.target[:, 2].any() and not ours.sim.qvel.any()
