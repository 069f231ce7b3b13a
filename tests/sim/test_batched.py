"""Batched physics: chunked stepping is one long mj_step loop; faults are caught per environment."""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest

from comic.body import load_body
from comic.sim.batched import BatchedSim
from comic.sim.model import build_model

STAGES = [int(mujoco.mjtStage.mjSTAGE_VEL), int(mujoco.mjtStage.mjSTAGE_ACC)]


@pytest.fixture(scope="module")
def tm():
    return build_model("2020")


def _start(model, rng, n):
    """n standing-ish states: default pose lifted to 0.95 m, random joint velocities."""
    qpos = np.tile(model.qpos0, (n, 1))
    qpos[:, 2] = 0.95
    qvel = rng.normal(0.0, 0.5, (n, model.nv))
    return qpos, qvel


@pytest.mark.parametrize("warmstart", [True, False], ids=["warmstart", "no_warmstart"])
@pytest.mark.parametrize("stage", STAGES, ids=["vel", "acc"])
def test_chunked_steps_equal_one_long_mj_step_loop(tm, stage, warmstart):
    model, rng = copy.copy(tm.model), np.random.default_rng(0)
    if not warmstart:
        model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_WARMSTART)
    n, k, nsub = 3, 6, 6
    qpos, qvel = _start(model, rng, n)
    ctrl = rng.uniform(-1, 1, (k, n, model.nu))
    sim = BatchedSim(model, n, nthread=2)
    sim.reset_to(np.arange(n), qpos, qvel)
    for t in range(k):
        assert not sim.step(ctrl[t], nsub, stage).any()
    for i in range(n):
        d = mujoco.MjData(model)
        d.qpos[:], d.qvel[:] = qpos[i], qvel[i]
        for t in range(k):
            d.ctrl[:] = ctrl[t, i]
            for _ in range(nsub):
                mujoco.mj_step(model, d)
        np.testing.assert_array_equal(sim.qpos[i], d.qpos)
        np.testing.assert_array_equal(sim.qvel[i], d.qvel)
        np.testing.assert_array_equal(sim.act[i], d.act)
        np.testing.assert_array_equal(sim.qacc_warmstart[i], d.qacc_warmstart)
        assert sim.time[i] == d.time
        # position/velocity sensors describe the new state
        mujoco.mj_forward(model, d)
        pos = tm.sensors["body_pos_world"].take(sim.sensordata[i : i + 1])[0]
        np.testing.assert_allclose(pos, d.xpos[tm.body.body_ids], atol=1e-12)
        if stage == STAGES[1]:
            np.testing.assert_array_equal(sim.sensordata[i], d.sensordata)


def test_dropping_the_warmstart_between_chunks_changes_the_trajectory(tm):
    """Why the state rows carry qacc_warmstart: zeroing it (as a rollout without
    initial_warmstart does) gives a different trajectory once contacts are active."""
    model, rng = tm.model, np.random.default_rng(1)
    qpos, qvel = _start(model, rng, 1)
    sims = [BatchedSim(model, 1, nthread=1) for _ in range(2)]
    for s in sims:
        s.reset_to(np.arange(1), qpos, qvel)
    ctrl = rng.uniform(-1, 1, (1, model.nu))
    for _ in range(40):
        for s in sims:
            s.step(ctrl, 6)
        sims[1].qacc_warmstart[:] = 0.0
    assert np.abs(sims[0].qpos - sims[1].qpos).max() > 1e-12


def test_features_are_sensors_at_the_new_state(tm):
    model, rng = tm.model, np.random.default_rng(2)
    qpos, qvel = _start(model, rng, 2)
    sim = BatchedSim(model, 2, nthread=2)
    sim.reset_to(np.arange(2), qpos, qvel)
    sim.step(rng.uniform(-1, 1, (2, model.nu)), 6)
    body = tm.body
    d = mujoco.MjData(model)
    for i in range(2):
        d.qpos[:], d.qvel[:] = sim.qpos[i], sim.qvel[i]
        mujoco.mj_forward(model, d)
        row = sim.sensordata[i : i + 1]
        s = tm.sensors
        np.testing.assert_allclose(
            s["body_quat_world"].take(row)[0], d.xquat[body.body_ids], atol=1e-12
        )
        np.testing.assert_allclose(
            s["com_world"].take(row)[0], d.subtree_com[body.free_body_id], atol=1e-12
        )
        root_mat = d.xmat[body.root_id].reshape(3, 3)
        np.testing.assert_allclose(s["root_axes"].take(row)[0].T, root_mat, atol=1e-12)
        app = (d.xpos[body.appendage_ids] - d.xpos[body.root_id]) @ root_mat
        np.testing.assert_allclose(s["appendages_ego"].take(row)[0], app, atol=1e-12)


def test_unstable_simulations_are_reported_and_others_untouched(tm):
    model, rng = tm.model, np.random.default_rng(3)
    qpos, qvel = _start(model, rng, 3)
    ctrl = rng.uniform(-1, 1, (3, model.nu))
    twin, sim = BatchedSim(model, 3, nthread=2), BatchedSim(model, 3, nthread=2)
    for s in (twin, sim):
        s.reset_to(np.arange(3), qpos, qvel)
    sim.qpos[1, 10] = np.nan  # MuJoCo's own check warns (and resets that row)
    sim.qvel[2, 20] = 1e6  # finite but absurd: over max_abs_qvel
    faults = sim.step(ctrl, 6)
    twin.step(ctrl, 6)
    assert faults.tolist() == [False, True, True]
    assert sim.faults_total == 2
    np.testing.assert_array_equal(sim.state[0], twin.state[0])


def test_memory_per_env_is_small(tm):
    sim = BatchedSim(tm.model, 8, nthread=2)
    assert sim.memory_bytes() < 16_000
    assert load_body("2020").nq == sim.qpos.shape[1]
