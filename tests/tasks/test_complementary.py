"""The complementary tasks of joint training: getting up and catching a ball, on constructed
states; the joint task mix."""

from __future__ import annotations

import numpy as np
import pytest

from comic.agents.config import TrainConfig
from comic.errors import OptionError
from comic.tasks.catch import CatchConfig, CatchTask, throw_velocity
from comic.tasks.get_up import GetUpConfig, GetUpTask, drop_states, stand_reward, standing_frames
from comic.tasks.walker import WalkerConfig

ONE = WalkerConfig(nthread=1)


@pytest.fixture(scope="module")
def standing(lib2020, body2020):
    return standing_frames(lib2020, body2020)


@pytest.fixture(scope="module")
def lying(standing):
    return drop_states(standing, 4, seed=0, nthread=1)


def test_dropped_bodies_lie_on_the_ground(lying, body2020):
    assert lying.shape == (4, body2020.nq) and np.isfinite(lying).all()
    assert np.all(lying[:, 2] < 0.5)  # the root lies low: the body has fallen


def test_get_up_rewards_head_height_and_runs_its_time(standing, lying):
    h = stand_reward(np.array([1.7, 0.2]), 1.7)
    np.testing.assert_allclose(h, [1.0, np.exp(-(1.5**2))])
    options = GetUpConfig(lying_fraction=0.0, float_height=0.0, episode_steps=5, walker=ONE)
    target = 1.7
    task = GetUpTask(4, options, standing, lying, target)
    ts = task.reset(0)
    assert not ts.info["lying_start"].any()
    ts = task.step(np.zeros((4, task.action_size)))  # standing: head near its standing height
    assert np.all(ts.info["head_height"] > 1.4)
    np.testing.assert_allclose(ts.reward, stand_reward(ts.info["head_height"], target))
    lie = GetUpTask(
        4, GetUpConfig(lying_fraction=1.0, episode_steps=5, walker=ONE), standing, lying, target
    )
    lie.reset(1)
    ts = lie.step(np.zeros((4, lie.action_size)))
    assert ts.info["lying_start"].all() and np.all(ts.info["head_height"] < 0.7)
    assert np.all(ts.reward < stand_reward(np.full(4, 1.0), target))
    for _ in range(3):
        ts = lie.step(np.zeros((4, lie.action_size)))
        assert not (ts.terminated | ts.truncated).any()
    ts = lie.step(np.zeros((4, lie.action_size)))  # the fifth step ends every episode
    assert ts.truncated.all() and not ts.terminated.any()


def test_get_up_starts_mix_lying_and_standing_as_asked(standing, lying):
    task = GetUpTask(64, GetUpConfig(lying_fraction=0.25, walker=ONE), standing, lying, 1.7)
    task.reset(3)
    share = task.lying_start.mean()
    assert abs(share - 0.25) < 3 * np.sqrt(0.25 * 0.75 / 64)


def test_throw_velocity_reaches_the_target():
    start, target = np.array([[3.0, 0.0, 1.5]]), np.array([[0.0, 0.2, 1.2]])
    t = np.array([0.8])
    v = throw_velocity(start, target, t)
    np.testing.assert_allclose(start + v * t - [0, 0, 0.5 * 9.81 * t[0] ** 2], target)


@pytest.fixture(scope="module")
def catch(standing):
    return CatchTask(2, CatchConfig(episode_steps=50, walker=ONE), standing, 1.7)


def _place(task, walker_qpos, ball_pos, ball_vel=(0.0, 0.0, 0.0)):
    n = task.num_envs
    qpos, qvel = np.zeros((n, task.tm.model.nq)), np.zeros((n, task.tm.model.nv))
    qpos[:, : task.body.nq] = walker_qpos
    qpos[:, task.tm.ball_qpos] = np.concatenate([ball_pos, [1.0, 0, 0, 0]])
    qvel[:, task.tm.ball_qvel.start : task.tm.ball_qvel.start + 3] = ball_vel
    task._place(np.arange(n), qpos, qvel)
    task.steps[:] = 0


def test_catch_ball_in_flight_follows_its_throw(catch, standing):
    catch.reset(0)
    far = standing[0].copy()
    far[0] += 50.0  # the body out of the ball's way
    start, v = np.array([0.0, 0.0, 1.5]), np.array([2.0, 0.0, 3.0])
    _place(catch, far, start, v)
    for _ in range(10):
        ts = catch.step(np.zeros((2, catch.action_size)))
    t = 10 * catch.control_timestep
    expected = start[2] + v[2] * t - 0.5 * 9.81 * t**2
    np.testing.assert_allclose(ts.info["ball_height"], expected, atol=0.01)
    assert not ts.terminated.any()
    obs = ts.obs["ball"]  # position and velocity in the root's frame: 50 m away, as thrown
    assert np.all(np.linalg.norm(obs[:, :3], axis=1) > 45)
    np.testing.assert_allclose(
        np.linalg.norm(obs[:, 3:], axis=1), np.linalg.norm([2.0, 0, v[2] - 9.81 * t]), atol=0.05
    )


def test_catch_rewards_and_endings_on_constructed_states(catch, standing):
    catch.reset(0)
    pose = standing[0]
    # a ball on the floor: dropped, the episode over
    _place(catch, pose, [pose[0] + 2.0, pose[1], catch.radius])
    ts = catch.step(np.zeros((2, catch.action_size)))
    assert ts.terminated.all()
    np.testing.assert_allclose(ts.reward_terms["ball_dropped"], -1.0)
    # a ball held at the right hand: contact
    catch.reset(0)
    rhand = catch.tm.body.body_names.index("rhand")
    _place(catch, pose, pose[:3] + [5.0, 0, 1.0])
    hand = catch.sim.sensordata[:, catch.tm.sensors["body_pos_world"].index].reshape(2, -1, 3)[
        0, rhand
    ]
    _place(catch, pose, hand)
    ts = catch.step(np.zeros((2, catch.action_size)))
    assert ts.info["hand_contact"].all()
    np.testing.assert_allclose(ts.reward_terms["hand_contact"], 0.5)
    assert np.all(ts.reward_terms["upright"] > 0.09)  # standing: close to the full 0.1
    assert not ts.terminated.any()
    # a fallen body: the episode over with the fall penalty
    catch.reset(0)
    flat = pose.copy()  # the standing pose turned onto its back, on the ground
    flat[2], flat[3:7] = 0.15, [np.cos(np.pi / 4), 0.0, -np.sin(np.pi / 4), 0.0]
    _place(catch, flat, flat[:3] + [5.0, 0, 1.5])
    ts = catch.step(np.zeros((2, catch.action_size)))
    assert ts.terminated.all()
    np.testing.assert_allclose(ts.reward_terms["fall"], -1.0)
    np.testing.assert_allclose(ts.reward, sum(ts.reward_terms.values()))


def test_joint_rows_follow_the_fractions_and_bad_entries_are_refused():
    config = TrainConfig(joint=("get_up=0.1", "catch=0.2"), num_envs=64)
    assert config.task_rows(64) == {"tracking": 45, "get_up": 6, "catch": 13}
    assert config.joint_fractions() == {"get_up": 0.1, "catch": 0.2}
    assert TrainConfig(joint=("get_up=0.001",)).task_rows(64)["get_up"] == 1
    for bad, match in (
        (("get_up",), "not NAME=FRACTION"),
        (("nope=0.1",), "unknown task; tasks: tracking, toy"),
        (("get_up=1.5",), r"fraction in \(0, 1\)"),
        (("tracking=0.1",), "not the main task"),
        (("get_up=0.6", "catch=0.5"), "leaves no environment"),
    ):
        with pytest.raises(OptionError, match=match):
            TrainConfig(joint=bad)
