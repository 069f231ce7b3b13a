"""Oracle: our batched gaps and walls corridors equal dm_control's `RunThroughCorridor` over
`GapsCorridor` / `WallsCorridor` (CMU humanoid 2020, the settings of dm_control's examples) on the
same states.

dm_control's episode is reset with its own random state (a fresh corridor); ours gets the same
boxes and starts at its walker state, then both take the same actions until dm_control's episode
ends. After reset and every step we compare every non-image observation, the reward, how the
episode ended and the physics state. Constructed starts: above a gap (falls in: the end effectors
drop below -0.5 m), running into a wall, and just before the 30 s limit.
"""

from __future__ import annotations

import numpy as np
import pytest

from comic.tasks.corridors import (
    CorridorConfig,
    CorridorTask,
    gaps_layout,
    velocity_reward,
    walls_layout,
)
from tests.tasks.walker_oracle import (
    assert_close,
    compare_walker_obs,
    oracle_actions,
    proprio_layout,
    record,
)

IMAGE = ("walker/egocentric_camera",)
"""dm_control's image observation (ours has none yet)."""


def dm_env(kind: str, seed: int):
    from dm_control import composer
    from dm_control.composer.variation import distributions as d
    from dm_control.locomotion.arenas import corridors as arenas
    from dm_control.locomotion.tasks import corridors as tasks
    from dm_control.locomotion.walkers import cmu_humanoid

    if kind == "gaps":
        arena = arenas.GapsCorridor(
            platform_length=d.Uniform(0.3, 2.5), gap_length=d.Uniform(0.5, 1.25),
            corridor_width=10, corridor_length=100,
        )  # fmt: skip
    else:
        arena = arenas.WallsCorridor(
            wall_gap=4.0, wall_width=d.Uniform(1, 7), wall_height=3.0, corridor_width=10,
            corridor_length=100, include_initial_padding=False,
        )  # fmt: skip
    task = tasks.RunThroughCorridor(
        walker=cmu_humanoid.CMUHumanoidPositionControlledV2020(), arena=arena,
        walker_spawn_position=(0.5, 0, 0), target_velocity=3.0, physics_timestep=0.005,
        control_timestep=0.03,
    )  # fmt: skip
    env = composer.Environment(
        time_limit=30, task=task, random_state=seed, strip_singleton_obs_buffer_dim=True
    )
    return env, task


def dm_boxes(env, kind: str) -> np.ndarray:
    """[n, 6] the boxes of dm_control's current corridor (centre, half sizes), in its order."""
    m = env.physics.model
    body = m.name2id("ground" if kind == "gaps" else "walls", "body")
    ids = np.flatnonzero(m.geom_bodyid == body)
    return np.concatenate([m.geom_pos[ids], m.geom_size[ids]], axis=1)


def _observe_dm(env):
    import dm_env

    env._observation_updater.reset(env._physics_proxy, env._random_state)
    return dm_env.restart(env._observation_updater.get_observation())


def _restart(physics, qpos, qvel):
    with physics.reset_context():
        physics.data.qpos[:] = qpos
        physics.data.qvel[:] = qvel


def over_gap(env, kind):
    boxes = dm_boxes(env, kind)
    gap_x = boxes[0, 0] + boxes[0, 3] + 0.25  # just past the start platform
    qpos = env.physics.data.qpos.copy()
    qpos[0] = gap_x
    _restart(env.physics, qpos, env.physics.data.qvel)


def into_wall(env, kind):
    boxes = dm_boxes(env, kind)
    wall = boxes[1]  # 6 m along, on the -y side
    qpos, qvel = env.physics.data.qpos.copy(), env.physics.data.qvel.copy()
    qpos[0], qpos[1] = wall[0] - 0.6, wall[1]
    qvel[0] = 3.0
    _restart(env.physics, qpos, qvel)


def near_time_limit(env, kind):
    env.physics.data.time = 30.0 - 3 * 0.03


def _wall_contacts(physics) -> int:
    """dm_control's contacts with a geom of its 'walls' body (none in a gaps corridor)."""
    m, d = physics.model, physics.data
    body = m.name2id("walls", "body")
    return int(sum(body in (m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]) for c in d.contact))


def run_episode(env, dtask, ours, row, rng, errs, endings, kind, start=None, noise=None):
    ts = env.reset()
    p = env.physics
    if start is not None:
        start(env, kind)
        ts = _observe_dm(env)
    ours.set_layout(np.array([row]), [dm_boxes(env, kind)])
    ours.start_at(np.array([row]), p.data.qpos[None].copy(), p.data.qvel[None].copy())
    ours.sim.time[row] = p.data.time
    layout = proprio_layout(ours)
    compare_walker_obs(ours.obs["proprio"][row], ts.observation, layout, errs, IMAGE)
    hold = dtask._walker.cmu_pose_to_actuation(np.zeros(ours.action_size))
    t = 0
    while True:
        action, batch = oracle_actions(rng, hold, noise, ours.num_envs, row)
        ts = env.step(action)
        ots = ours.step(batch)
        t += 1
        endings["wall_contacts"] = endings.get("wall_contacts", 0) + _wall_contacts(p)
        assert not ots.info["faults"][row], f"step {t}"
        compare_walker_obs(ots.final_obs["proprio"][row], ts.observation, layout, errs, IMAGE)
        record(errs, "reward", abs(ots.reward[row] - ts.reward))
        endings["reward"] = endings.get("reward", 0.0) + float(ts.reward)
        if ts.last():
            assert ots.terminated[row] == (ts.discount == 0.0), f"step {t}"
            assert ots.truncated[row] == (ts.discount == 1.0), f"step {t}"
            endings["terminated" if ts.discount == 0.0 else "truncated"] += 1
            return t, p.data.qpos.copy()
        assert not (ots.terminated[row] or ots.truncated[row]), f"step {t}"
        record(errs, "qpos", np.abs(ours.sim.qpos[row] - p.data.qpos).max())
        record(errs, "qvel", np.abs(ours.sim.qvel[row] - p.data.qvel).max())


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["gaps", "walls"])
def test_corridor_equals_dm_control(kind):
    rng = np.random.default_rng(2)
    env, dtask = dm_env(kind, seed=4)
    ours = CorridorTask(kind, CorridorConfig(num_envs=3, obs_dtype="float64", nthread=2))
    ours.reset(0)
    errs: dict[str, float] = {}
    endings = {"terminated": 0, "truncated": 0}
    for episode in range(3):
        run_episode(env, dtask, ours, episode % 3, rng, errs, endings, kind)
    run_episode(env, dtask, ours, 0, rng, errs, endings, kind, near_time_limit, noise=0.05)
    if kind == "gaps":
        steps, qpos = run_episode(env, dtask, ours, 1, rng, errs, endings, kind, over_gap, 0.05)
        assert qpos[2] < 0.5, "the walker should have fallen into the gap"
    else:
        run_episode(env, dtask, ours, 1, rng, errs, endings, kind, into_wall, noise=0.05)
        assert endings["wall_contacts"] > 0, "the walker should have run into the wall"
    print(endings)
    assert_close(errs)
    assert endings["terminated"] > 0 and endings["truncated"] > 0 and endings["reward"] > 0


def test_layouts_are_dm_controls_distribution():
    rng = np.random.default_rng(0)
    gaps = gaps_layout(rng, 10.0, 100.0)
    start, platforms = gaps[0], gaps[1:]
    np.testing.assert_allclose(start, [3.0, 0.0, -0.16, 3.0, 5.0, 0.16])
    lengths = 2 * platforms[:, 3]
    gaps_between = (gaps[1:, 0] - gaps[1:, 3]) - (gaps[:-1, 0] + gaps[:-1, 3])
    assert lengths.min() >= 0.3 and lengths.max() <= 2.5
    # as in dm_control, the first platform abuts the start platform; gaps follow each platform
    assert abs(gaps_between[0]) < 1e-12
    assert gaps_between[1:].min() >= 0.5 and gaps_between[1:].max() <= 1.25
    assert platforms[-1, 0] - platforms[-1, 3] < 100.0 <= platforms[-1, 0] + 1.25 + 2.5
    walls = walls_layout(rng, 10.0, 100.0)
    np.testing.assert_allclose(walls[:, 0], np.arange(2.0, 100.0, 4.0))
    widths = 2 * walls[:, 4]
    assert widths.min() >= 1 and widths.max() <= 7
    np.testing.assert_allclose(np.abs(walls[:, 1]) + walls[:, 4], 5.0)  # against a side
    assert (np.sign(walls[:, 1]) == np.tile([1, -1], 13)[: len(walls)]).all()
    np.testing.assert_allclose(walls[:, [2, 5]], 1.5)


def test_velocity_reward_is_dm_controls_tolerance():
    from dm_control.utils import rewards

    v = np.linspace(-2.0, 8.0, 41)
    theirs = [rewards.tolerance(x, (3.0, 3.0), margin=3.0, sigmoid="linear", value_at_margin=0.0)
              for x in v]  # fmt: skip
    np.testing.assert_allclose(velocity_reward(v, 3.0), theirs, atol=1e-12)
