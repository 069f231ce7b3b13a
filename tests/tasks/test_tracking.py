"""Tracking task semantics: starts, termination vs truncation, auto-reset, faults, config, rewards."""

from __future__ import annotations

import numpy as np
import pytest

from comic.errors import OptionError
from comic.mocap.library import END_MARGIN
from comic.tasks import rewards
from comic.tasks.tracking import TrackingConfig, TrackingTask, sample_starts, start_counts


@pytest.fixture(scope="module")
def task(lib2020):
    return TrackingTask(lib2020, TrackingConfig(num_envs=8, nthread=2))


def pd_actions(
    task: TrackingTask, lookahead: int = 1, kp: float = 0.0, kd: float = 0.0
) -> np.ndarray:
    """[B, nu] position targets at the reference frame `lookahead` ahead, plus kp times the joint
    error and kd * dt times the joint speed error; the actuators' [-1, 1] spans each joint's range
    (lookahead 1 without feedback tracks well for a few steps)."""
    body, ref = task.body, task.ref
    g = ref.offset[task.clip_index] + np.minimum(
        task.time_step + lookahead, ref.num_frames[task.clip_index] - 1
    )
    ids = body.actuator_joint_ids
    target = ref.qpos[g, 7:][:, ids]
    target = target + kp * (target - task.sim.qpos[:, 7:][:, ids])
    target = target + kd * 0.03 * (ref.qvel[g, 6:][:, ids] - task.sim.qvel[:, 6:][:, ids])
    lo, hi = task.tm.model.actuator_ctrlrange.T
    jr = task.tm.model.jnt_range[task.tm.model.actuator_trnid[:, 0]]
    return np.clip((2 * target - (jr[:, 1] + jr[:, 0])) / (jr[:, 1] - jr[:, 0]), lo, hi)


@pytest.mark.parametrize("lookahead, kp, kd", [(1, 0.0, 0.0), (2, 1.0, 1.0), (3, 0.5, 2.0)])
def test_reference_action_is_the_pd_teacher(lib2020, lookahead, kp, kd):
    config = TrackingConfig(
        num_envs=4, nthread=1, reference_action=True,
        teacher_lookahead=lookahead, teacher_kp=kp, teacher_kd=kd,
    )  # fmt: skip
    task = TrackingTask(lib2020, config)
    assert task.obs_shapes["reference_action"] == (task.action_size,)
    assert task.control_timestep == pytest.approx(0.03)
    ts = task.reset(seed=3)
    rng = np.random.default_rng(0)
    for i in range(6):  # the reset rows, then whole-batch steps
        expected = pd_actions(task, lookahead, kp, kd)
        np.testing.assert_allclose(ts.obs["reference_action"], expected, atol=1e-6)
        if i > 0 and kp + kd > 0:  # after a step the state is off the reference: feedback acts
            assert np.abs(expected - pd_actions(task, lookahead)).max() > 1e-3
        noise = rng.normal(0, 0.05, expected.shape) if i == 2 else 0.0
        ts = task.step(np.clip(ts.obs["reference_action"] + noise, -1, 1))
    assert not ts.terminated.any()  # the teacher tracks the first few frames


def test_teacher_config_is_checked():
    with pytest.raises(OptionError, match="teacher_lookahead"):
        TrackingConfig(teacher_lookahead=0)
    with pytest.raises(OptionError, match="teacher_kd must be >= 0, got -1.0"):
        TrackingConfig(teacher_kd=-1.0)


def test_reference_action_is_absent_by_default(lib2020):
    plain = TrackingTask(lib2020, TrackingConfig(num_envs=1, nthread=1))
    assert "reference_action" not in plain.obs_shapes
    assert "reference_action" not in plain.reset(seed=0).obs


def test_start_counts_leave_lookahead_and_min_steps():
    np.testing.assert_array_equal(start_counts(np.array([37, 15, 16, 5]), 5, 10), [22, 0, 1, 0])


def test_default_starts_never_in_the_last_10_frames(lib2020):
    cfg = TrackingConfig()
    counts = start_counts(lib2020.num_frames, max(cfg.ref_steps), cfg.min_steps)
    assert (lib2020.num_frames - counts == END_MARGIN).all()
    # the valid starts are the library's own (ClipLibrary.sample_starts)
    np.testing.assert_array_equal(counts, lib2020.start_weights())


def test_sample_starts_uniform_over_valid_frames():
    rng = np.random.default_rng(0)
    counts = np.array([3, 0, 2])
    clip, frame = sample_starts(rng, counts, 50_000)
    assert set(zip(clip.tolist(), frame.tolist(), strict=True)) == {
        (0, 0),
        (0, 1),
        (0, 2),
        (2, 0),
        (2, 1),
    }
    freq = np.unique(clip * 10 + frame, return_counts=True)[1] / clip.size
    np.testing.assert_allclose(freq, 0.2, atol=0.01)


def test_reset_sets_reference_pose_at_valid_starts(task, lib2020):
    ts = task.reset(seed=3)
    counts = start_counts(lib2020.num_frames, 5, TrackingConfig().min_steps)
    assert (task.time_step < counts[task.clip_index]).all()
    g = task.ref.offset[task.clip_index] + task.time_step
    np.testing.assert_array_equal(task.sim.qpos, task.ref.qpos[g])
    np.testing.assert_array_equal(task.sim.qvel, task.ref.qvel[g])
    assert (task.sim.time == 0).all() and (task.sim.act == 0).all()
    np.testing.assert_allclose(
        ts.obs["time_in_clip"][:, 0],
        task.time_step * lib2020.dt / task.ref.duration[task.clip_index],
        rtol=1e-6,
    )
    np.testing.assert_array_equal(ts.obs["clip_id"][:, 0], task.clip_index)
    assert {k: v.shape[1:] for k, v in ts.obs.items()} == task.obs_shapes
    assert ts.obs["proprio"].dtype == np.float32 and set(ts.reward_terms) == set(task.reward_terms)
    # the reference observation of frame t+1.. relative to the body at the reference pose of frame t
    rel = ts.obs["reference"][:, dict(task.obs_layout["reference"])["reference_rel_joints"]]
    expected = (task.ref.qpos[g + 1, 7:] - task.ref.qpos[g, 7:])[:, task.body.actuator_joint_ids]
    np.testing.assert_allclose(rel[:, : task.body.nu], expected, atol=1e-6)
    # the same seed gives the same starts
    c, t = task.clip_index.copy(), task.time_step.copy()
    task.reset(seed=3)
    np.testing.assert_array_equal(task.clip_index, c)
    np.testing.assert_array_equal(task.time_step, t)


def test_truncation_at_clip_end_then_auto_reset(task, lib2020):
    task.reset(seed=0)
    n = task.num_envs
    last = lib2020.num_frames - 5 - 1
    # every env two steps before the end of its clip
    clips = np.arange(n) % len(lib2020)
    task.reset_to(np.arange(n), clips, last[clips] - 2)
    for k in range(2):
        ts = task.step(pd_actions(task))
        # the episode could last 2 steps from its start frame (read before the auto-reset)
        np.testing.assert_array_equal(ts.info["max_episode_length"], 2)
        if k == 0:
            assert not (ts.terminated | ts.truncated).any()
            np.testing.assert_array_equal(ts.final_obs["proprio"], ts.obs["proprio"])
            # body position error: our FK of the simulated state against the reference frame
            from comic.mocap.features import forward_kinematics

            g = task.ref.offset[task.clip_index] + task.time_step
            pos = forward_kinematics(task.body, task.sim.qpos)["body_pos_world"]
            dist = np.linalg.norm(pos - task.ref.body_pos_world[g], axis=-1).mean(axis=-1)
            np.testing.assert_allclose(ts.info["body_pos_error"], dist, atol=1e-9)
            assert (dist > 0).all() and (dist < 0.2).all()
    assert ts.truncated.all() and not ts.terminated.any()
    assert (ts.info["termination_error"] < task.config.termination_threshold).all()
    # final_obs is the last observation of the ended episode; obs the first of the next one
    np.testing.assert_allclose(
        ts.final_obs["time_in_clip"][:, 0],
        last[clips] * lib2020.dt / task.ref.duration[clips],
        rtol=1e-5,
    )
    assert not np.allclose(ts.final_obs["proprio"], ts.obs["proprio"])
    g = task.ref.offset[task.clip_index] + task.time_step
    np.testing.assert_array_equal(task.sim.qpos, task.ref.qpos[g])
    np.testing.assert_array_equal(ts.obs["clip_id"][:, 0], task.clip_index)
    terms = sum(ts.reward_terms.values())
    np.testing.assert_allclose(ts.reward, terms)


def test_start_at_clip_start_tracks_whole_clips(lib2020):
    task = TrackingTask(lib2020, TrackingConfig(num_envs=5, nthread=1, start_at_clip_start=True))
    task.reset(seed=3)
    # environment i tracks clip i mod 2 from its first frame, in the reference pose
    np.testing.assert_array_equal(task.clip_index, [0, 1, 0, 1, 0])
    np.testing.assert_array_equal(task.time_step, 0)
    np.testing.assert_array_equal(task.sim.qpos, task.ref.qpos[task.ref.offset[task.clip_index]])
    last = lib2020.num_frames - 5 - 1
    ts = task.step(pd_actions(task))
    # the longest the episode could be is the whole clip but its lookahead
    np.testing.assert_array_equal(ts.info["max_episode_length"], last[task.clip_index])
    # finished episodes restart at frame 0 of some clip
    task.reset_to(np.arange(5), task.clip_index, last[task.clip_index] - 1)
    ts = task.step(pd_actions(task))
    assert ts.truncated.all()
    np.testing.assert_array_equal(task.time_step, 0)
    np.testing.assert_array_equal(task.start_step, 0)


def test_termination_when_error_exceeds_threshold(lib2020):
    task = TrackingTask(lib2020, TrackingConfig(num_envs=4, nthread=2, termination_threshold=0.05))
    task.reset(seed=1)
    rng = np.random.default_rng(0)
    ended = np.zeros(4, bool)
    for _ in range(20):
        before = task.time_step.copy()
        ts = task.step(rng.uniform(-1, 1, (4, task.action_size)))
        err = ts.info["termination_error"]
        np.testing.assert_array_equal(ts.terminated, err > 0.05)
        assert not (ts.terminated & ts.truncated).any()
        # a terminated env restarts: its frame counter jumps to a fresh start
        assert (
            task.time_step[ts.terminated]
            < start_counts(lib2020.num_frames, 5, TrackingConfig().min_steps)[
                task.clip_index[ts.terminated]
            ]
        ).all()
        assert (
            task.time_step[~(ts.terminated | ts.truncated)]
            == before[~(ts.terminated | ts.truncated)] + 1
        ).all()
        ended |= ts.terminated
        # the termination term is 0.5 (1 - err / tau), negative on the step that terminates
        np.testing.assert_allclose(ts.reward_terms["termination"], 0.5 * (1 - err / 0.05))
    assert ended.all()


def test_unstable_env_is_reset_counted_and_others_untouched(lib2020):
    cfg = TrackingConfig(num_envs=3, nthread=2)
    a, b = TrackingTask(lib2020, cfg), TrackingTask(lib2020, cfg)
    for t in (a, b):
        t.reset(seed=5)
    before = {k: v.copy() for k, v in b.obs.items()}
    action = pd_actions(a)
    b.sim.qvel[1] = 1e5  # over max_abs_qvel; MuJoCo would also warn eventually
    ta, tb = a.step(action), b.step(action)
    assert tb.info["faults"].tolist() == [False, True, False] and b.faults_total == 1
    assert tb.terminated[1] and not tb.truncated[1] and tb.reward[1] == 0.0
    for group in ("proprio", "reference", "time_in_clip"):
        assert np.isfinite(tb.obs[group]).all() and np.isfinite(tb.final_obs[group]).all()
        # the unusable final observation is replaced by the last good one
        np.testing.assert_array_equal(tb.final_obs[group][1], before[group][1])
        for i in (0, 2):
            np.testing.assert_array_equal(ta.obs[group][i], tb.obs[group][i])
    np.testing.assert_array_equal(ta.reward[[0, 2]], tb.reward[[0, 2]])
    # the faulted env restarted at a reference pose and steps on normally
    g = b.ref.offset[b.clip_index[1]] + b.time_step[1]
    np.testing.assert_array_equal(b.sim.qpos[1], b.ref.qpos[g])
    ts = b.step(pd_actions(b))
    assert not ts.info["faults"].any()
    # NaN in the state: MuJoCo's own check fires
    b.sim.qpos[2, 12] = np.nan
    ts = b.step(pd_actions(b))
    assert ts.info["faults"].tolist() == [False, False, True] and b.faults_total == 2
    assert all(np.isfinite(v).all() for k, v in ts.obs.items())


def test_step_before_reset_and_bad_action_shape(lib2020):
    task = TrackingTask(lib2020, TrackingConfig(num_envs=2, nthread=1))
    with pytest.raises(RuntimeError):
        task.step(np.zeros((2, task.action_size)))
    task.reset(seed=0)
    with pytest.raises(ValueError, match="action must be"):
        task.step(np.zeros((3, task.action_size)))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"num_envs": 0}, "num_envs"),
        ({"ref_steps": (2, 1)}, "increasing"),
        ({"ref_steps": ()}, "ref_steps"),
        ({"termination_threshold": 0.0}, "termination_threshold"),
        ({"min_steps": 0}, "min_steps"),
        ({"proprio": ("joints_pos", "nope")}, "unknown"),
        ({"obs_dtype": "int8"}, "obs_dtype"),
    ],
)
def test_config_is_validated(kwargs, match):
    with pytest.raises(OptionError, match=match):
        TrackingConfig(**kwargs)


def test_frame_time_must_be_a_multiple_of_the_physics_step(lib2020):
    with pytest.raises(ValueError, match="multiple"):
        TrackingTask(lib2020, TrackingConfig(num_envs=1, physics_timestep=0.007))


def test_observation_subset_and_float64(lib2020):
    cfg = TrackingConfig(
        num_envs=2,
        nthread=1,
        proprio=("joints_pos", "gyro_control"),
        reference=("reference_rel_joints",),
        obs_dtype="float64",
    )
    task = TrackingTask(lib2020, cfg)
    ts = task.reset(seed=0)
    assert ts.obs["proprio"].shape == (2, 56 + 3) and ts.obs["reference"].shape == (2, 5 * 56)
    assert ts.obs["proprio"].dtype == np.float64


def test_reward_terms_hand_worked():
    b = 2
    err = np.array([0.0, 0.15])
    com = np.zeros((b, 3))
    com_ref = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    jv = np.zeros((b, 56))
    jv_ref = np.zeros((b, 56))
    jv_ref[1, 0] = 1.0
    app = np.zeros((b, 5, 3))
    app_ref = np.zeros((b, 5, 3))
    app_ref[1, 0, 0] = 0.1
    q = np.tile([1.0, 0, 0, 0], (b, 31, 1))
    q_ref = q.copy()
    q_ref[1, 0] = [np.cos(0.25), np.sin(0.25), 0, 0]  # 0.5 rad about x: distance 0.25
    terms = rewards.comic_reward_terms(err, 0.3, com, com_ref, jv, jv_ref, app, app_ref, q, q_ref)
    np.testing.assert_allclose(sum(terms.values())[0], 0.5 + 0.5 * (0.1 + 1 + 0.15 + 0.65))
    np.testing.assert_allclose(terms["termination"][1], 0.25)
    np.testing.assert_allclose(terms["center_of_mass"][1], 0.05 * np.exp(-10 * 0.01))
    np.testing.assert_allclose(terms["joints_velocity"][1], 0.5 * np.exp(-0.1))
    np.testing.assert_allclose(terms["appendages"][1], 0.075 * np.exp(-40 * 0.01))
    np.testing.assert_allclose(terms["body_quaternions"][1], 0.325 * np.exp(-2 * 0.25**2))
    # inputs are not normalised in place
    q_ref2 = q_ref * 2
    rewards.bounded_quat_dist(q, q_ref2)
    np.testing.assert_array_equal(q_ref2, q_ref * 2)


def test_termination_error_hand_worked():
    j, jr = np.zeros((1, 4)), np.array([[0.4, 0.0, 0.0, 0.0]])
    b, br = np.zeros((1, 2, 3)), np.zeros((1, 2, 3))
    br[0, 0, 0] = 0.6
    np.testing.assert_allclose(rewards.termination_error(j, jr, b, br), 0.5 * 0.1 + 0.5 * 0.1)


def test_quaternion_helpers():
    from comic.mocap import rotations

    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    np.testing.assert_allclose(
        rotations.quat_mul(q, rotations.quat_conj(q)), np.tile([1.0, 0, 0, 0], (5, 1)), atol=1e-12
    )
    import mujoco

    for i in range(5):
        m = np.zeros(9)
        mujoco.mju_quat2Mat(m, q[i])
        np.testing.assert_allclose(rotations.quat_to_mat(q[i]), m.reshape(3, 3), atol=1e-12)
        aa = rewards.quat_to_axisangle(q[i])
        back = np.zeros(4)
        mujoco.mju_axisAngle2Quat(back, aa / max(np.linalg.norm(aa), 1e-12), np.linalg.norm(aa))
        assert np.allclose(back, q[i]) or np.allclose(back, -q[i])
    np.testing.assert_array_equal(rewards.quat_to_axisangle(np.array([1.0, 0, 0, 0])), np.zeros(3))


@pytest.mark.parametrize("acc", [True, False], ids=["acc_stage", "vel_stage"])
def test_persistent_batch_gives_identical_episodes(lib2020, acc):
    runs = []
    for persistent in (False, True):
        cfg = TrackingConfig(
            num_envs=3, nthread=2, persistent=persistent, acc_sensors_at_new_state=acc
        )
        task = TrackingTask(lib2020, cfg)
        task.reset(seed=4)
        rng = np.random.default_rng(0)
        obs = []
        for _ in range(25):  # long enough for episode ends and resets
            ts = task.step(np.clip(pd_actions(task) + rng.normal(0, 0.3, (3, 56)), -1, 1))
            obs.append(np.concatenate([ts.obs["proprio"], ts.final_obs["proprio"]], axis=1))
        runs.append(np.stack(obs))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_get_state_set_state_continues_exactly(lib2020, tmp_path):
    import pickle

    cfg = TrackingConfig(num_envs=3, nthread=2)
    task = TrackingTask(lib2020, cfg)
    task.reset(seed=2)
    rng = np.random.default_rng(0)
    actions = np.clip(rng.normal(0, 0.5, (30, 3, 56)), -1, 1)
    for a in actions[:10]:
        task.step(a)
    snap = pickle.loads(pickle.dumps(task.get_state()))
    after = [task.step(a) for a in actions[10:]]
    other = TrackingTask(lib2020, cfg)
    other.reset(seed=99)
    other.set_state(snap)
    again = [other.step(a) for a in actions[10:]]
    assert any((ts.terminated | ts.truncated).any() for ts in after)  # resets were replayed too
    for x, y in zip(after, again, strict=True):
        np.testing.assert_array_equal(x.obs["proprio"], y.obs["proprio"])
        np.testing.assert_array_equal(x.reward, y.reward)
    with pytest.raises(ValueError, match="environments"):
        TrackingTask(lib2020, TrackingConfig(num_envs=2, nthread=1)).set_state(snap)


def test_solver_warmstart_can_be_disabled(lib2020):
    import mujoco

    task = TrackingTask(lib2020, TrackingConfig(num_envs=2, nthread=1, solver_warmstart=False))
    assert task.tm.model.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_WARMSTART)
    task.reset(seed=0)
    ts = task.step(pd_actions(task))
    assert not ts.info["faults"].any() and np.isfinite(ts.reward).all()


def test_hold_start_pose_activations_hold_the_start_pose(lib2020):
    """With `hold_start_pose` each position actuator's target is its joint's start angle, so by
    MuJoCo's own force law it pushes with zero force there (dm_control's zero activations pull
    toward the middle of each joint's range instead); the observation shows the activations."""
    import mujoco

    held = TrackingTask(lib2020, TrackingConfig(num_envs=4, nthread=1, hold_start_pose=True))
    plain = TrackingTask(lib2020, TrackingConfig(num_envs=4, nthread=1))
    ts, ts0 = held.reset(seed=1), plain.reset(seed=1)
    np.testing.assert_array_equal(held.sim.qpos, plain.sim.qpos)
    assert (plain.sim.act == 0).all() and not (held.sim.act == 0).all()
    m = held.tm.model
    d = mujoco.MjData(m)
    for row in range(held.num_envs):
        forces = {}
        for name, sim in (("held", held.sim), ("plain", plain.sim)):
            d.qpos[:], d.qvel[:], d.act[:] = sim.qpos[row], 0.0, sim.act[row]
            mujoco.mj_forward(m, d)
            forces[name] = d.actuator_force.copy()
        inside = np.abs(held.sim.act[row]) < 1.0  # targets the actuator can reach
        assert inside.sum() > 40
        np.testing.assert_allclose(forces["held"][inside], 0.0, atol=1e-6)
        assert np.abs(forces["plain"]).max() > 50.0  # Nm: the jolt it removes
    act = dict(held.obs_layout["proprio"])["actuator_activation"]
    np.testing.assert_allclose(ts.obs["proprio"][:, act], held.sim.act, atol=1e-6)
    assert (ts0.obs["proprio"][:, act] == 0).all()


def test_the_value_may_go_without_the_clip_id(lib2020):
    """`value_clip_id=False` (figure 5's comparison): the clip id is still observed, read by no
    network."""
    from comic.tasks.types import VALUE

    seen = TrackingTask(lib2020, TrackingConfig(num_envs=1, nthread=1))
    blind = TrackingTask(lib2020, TrackingConfig(num_envs=1, nthread=1, value_clip_id=False))
    assert VALUE in seen.obs_spec["clip_id"].roles
    assert blind.obs_spec["clip_id"].roles == ()
    assert "clip_id" in blind.reset(0).obs
