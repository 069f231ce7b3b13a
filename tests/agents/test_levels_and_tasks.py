"""The agent across tasks: a task defined here and registered, a fresh high level over a low level
loaded from a tracking run and frozen, and several tasks in one batch sharing the low level."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from comic.agents import checkpoints as ckpt
from comic.agents import train as tr
from comic.agents.actor import Actor
from comic.agents.config import TrainConfig, config_from_dict
from comic.agents.learner import init_duals
from comic.agents.networks import NetworkConfig, make_networks
from comic.agents.spec import normalize_obs, spec_from_tasks
from comic.agents.vmpo import VMPOConfig, agent_loss
from comic.tasks import registry
from comic.tasks.toy import ToyTaskConfig, ToyTrackingTask
from comic.tasks.tracking import TrackingConfig, TrackingTask, TrackingTaskConfig
from comic.tasks.types import HIGH, LOW, VALUE, ObsGroup
from comic.tasks.walker import Transition, WalkerConfig, WalkerTask

NETWORK = NetworkConfig(width=16, latent_size=8)


# ---------------------------------------------------------------------------------------------
# A new task, in this file only: stand still, rewarded on the head's height.
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StandConfig:
    """Options of the standing task."""

    head_height: float = 1.5
    """The head height (m) rewarded most."""
    episode_steps: int = 20
    """Steps an episode lasts at most."""


class StandTask(WalkerTask):
    """Stand from the first frame of a clip; reward exp(-(h - target)^2) of the head height h,
    episodes end when the head drops below 0.6 m or after `episode_steps`."""

    name = "stand_still"
    reward_terms = ("head_height",)
    _state_arrays = ("steps",)

    def __init__(self, num_envs: int, options: StandConfig, pose: np.ndarray):
        super().__init__(WalkerConfig(num_envs=num_envs, nthread=1), control_timestep=0.03)
        self.options, self.pose = options, pose
        self.head = self.body.body_names.index("head")
        self.steps = np.zeros(num_envs, np.int64)
        self.obs_spec = {"proprio": ObsGroup((self.proprio_size,), (HIGH, LOW, VALUE), True)}

    def _start(self, envs: np.ndarray) -> None:
        self.steps[envs] = 0
        n = envs.size
        qvel = 0.01 * self._rng.standard_normal((n, self.body.nv))
        self._place(envs, np.repeat(self.pose[None], n, axis=0), qvel)

    def _transition(self, f, faults) -> Transition:
        self.steps += 1
        h = f.body_pos_world[:, self.head, 2]
        terms = {"head_height": np.exp(-((h - self.options.head_height) ** 2))}
        terminated = h < 0.6
        truncated = (self.steps >= self.options.episode_steps) & ~terminated
        return Transition(terms, terminated, truncated, {})

    def _observe(self, f, rows):
        return {"proprio": self.proprioception(f, rows)}


@pytest.fixture()
def stand_registered(lib2020):
    pose = lib2020.clips[0].qpos[0]

    def build(options: StandConfig, num_envs: int, learner_groups: bool = False) -> StandTask:
        return StandTask(num_envs, options, pose)

    registry.register(registry.TaskEntry("stand_still", StandConfig, build))
    yield
    registry._TASKS.pop("stand_still")


def _run(run_dir, task, **kw) -> TrainConfig:
    base = dict(network=NETWORK, num_envs=4, unroll_length=8, eval_every_steps=0, eval_envs=2)
    return TrainConfig(task=task, run_dir=str(run_dir), progress=False, **(base | kw))


def test_a_new_task_learns_a_high_level_over_a_frozen_tracking_low_level(
    lib2020, stand_registered, tmp_path
):
    tracking = tmp_path / "tracking"
    task = TrackingTask(lib2020, TrackingConfig(num_envs=4, nthread=1, reference_action=True))
    eval_task = TrackingTask(lib2020, TrackingConfig(num_envs=2, nthread=1))
    tr.train(
        _run(tracking, TrackingTaskConfig(), total_steps=2 * 32), task=task, eval_task=eval_task
    )
    source = ckpt.load_checkpoint(ckpt.latest_checkpoint(tracking))["train_state"]

    stand = tmp_path / "stand"
    config = _run(stand, StandConfig(), total_steps=4 * 32, low_level_from=str(tracking))
    out = tr.train(config)  # the registry builds the task from its options
    assert out["updates"] == 4 and np.isfinite(out["eval/reward_per_step"])
    assert 0.0 < out["eval/reward/head_height"] <= 1.0
    trained = ckpt.load_checkpoint(ckpt.latest_checkpoint(stand))["train_state"]
    # the low level, and the statistics of its input, are the tracking run's, bit for bit
    jax.tree_util.tree_map(
        np.testing.assert_array_equal, trained.params["low_level"], source.params["low_level"]
    )
    jax.tree_util.tree_map(
        np.testing.assert_array_equal,
        trained.target_params["low_level"],
        source.params["low_level"],
    )
    for field in ("mean", "m2", "counts"):
        ours, theirs = getattr(trained.obs_stats, field), getattr(source.obs_stats, field)
        np.testing.assert_array_equal(ours["proprio"], theirs["proprio"])
    # while the fresh high level learnt
    nets = make_networks(
        NETWORK, spec_from_tasks([StandTask(1, StandConfig(), lib2020.clips[0].qpos[0])])
    )
    fresh = nets.init(jax.random.key(config.seed))["high_level"]
    moved = jax.tree_util.tree_map(
        lambda a, b: not np.array_equal(a, b), fresh, trained.params["high_level"]
    )
    assert all(jax.tree_util.tree_leaves(moved))
    saved = config_from_dict(json.loads((stand / "config.json").read_text()))
    assert saved == config and not saved.train_low_level


@pytest.mark.slow  # the default run covers low levels: test_a_new_task_learns_a_high_level_over_a_frozen_tracking_low_level
def test_a_low_level_of_other_network_options_is_refused(lib2020, stand_registered, tmp_path):
    tracking = tmp_path / "tracking"
    task = TrackingTask(lib2020, TrackingConfig(num_envs=4, nthread=1))
    eval_task = TrackingTask(lib2020, TrackingConfig(num_envs=2, nthread=1))
    tr.train(
        _run(tracking, TrackingTaskConfig(), total_steps=32, vmpo=VMPOConfig(imitation_weight=0)),
        task=task,
        eval_task=eval_task,
    )
    config = _run(
        tmp_path / "stand", StandConfig(), total_steps=32, low_level_from=str(tracking),
        network=dataclasses.replace(NETWORK, latent_size=4),
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"network options differ .*'latent_size': \(8, 4\)"):
        tr.train(config)
    assert not (tmp_path / "stand").exists()  # a run that failed to start leaves no directory
    # options that set only fresh parameters' first values may differ: a new high level over
    # the frozen low level may start with another std
    from comic.agents.runs import source_checkpoint

    wider = dataclasses.replace(config, network=dataclasses.replace(NETWORK, init_latent_std=2.0))
    assert "train_state" in source_checkpoint(str(tracking), "--low-level-from", wider)


# ---------------------------------------------------------------------------------------------
# Two tasks in one batch.
# ---------------------------------------------------------------------------------------------


def _two_tasks():
    """Two toy tasks whose high levels see different inputs (3 and 2 reference frames), 3 and 5
    environments, sharing the point mass's proprioception (the low level's input)."""
    return {
        "a": ToyTrackingTask(3, ToyTaskConfig(num_clips=4, reference_steps=3)),
        "b": ToyTrackingTask(5, ToyTaskConfig(num_clips=2, reference_steps=2)),
    }


@pytest.mark.slow  # the default run covers mixed batches: test_mixed_batch_trains_through_the_loop
def test_mixed_batch_each_high_level_learns_from_its_rows_the_low_level_from_all():
    tasks = _two_tasks()
    spec = spec_from_tasks(tasks)
    nets = make_networks(NETWORK, spec)
    params = nets.init(jax.random.key(0))
    actor = Actor(nets, tasks)
    from comic.agents.spec import init_obs_stats

    traj, _, _ = actor.unroll(params, init_obs_stats(spec), actor.initial_state(0), 12)
    assert traj.action.shape == (12, 8, 2) and traj.obs["b"]["reference"].shape == (12, 5, 4)
    assert traj.reward_terms["a"].shape == (12, 3, 2)
    stats = init_obs_stats(spec)
    cfg = VMPOConfig()
    duals = init_duals(cfg, spec.names)

    def grads(t):
        t = jax.tree_util.tree_map(jnp.asarray, t)
        t = t._replace(
            obs=normalize_obs(t.obs, stats, spec), next_obs=normalize_obs(t.next_obs, stats, spec)
        )
        return jax.grad(lambda p: agent_loss(p, duals, params, t, nets, cfg)[0])(params)

    def perturbed(name):
        obs = {n: dict(g) for n, g in traj.obs.items()}
        obs[name]["reference"] = obs[name]["reference"] + 0.5
        return traj._replace(obs=obs)

    g0, ga, gb = grads(traj), grads(perturbed("a")), grads(perturbed("b"))
    same = lambda x, y: all(jax.tree_util.tree_leaves(jax.tree_util.tree_map(np.array_equal, x, y)))  # noqa: E731
    norm = lambda x: float(sum(np.sum(np.square(v)) for v in jax.tree_util.tree_leaves(x)))  # noqa: E731
    for name in ("a", "b"):
        assert norm(g0["high_level"][name]) > 0 and norm(g0["value"][name]) > 0
    # a change in b's rows moves none of a's gradients, and the other way round ...
    assert same(gb["high_level"]["a"], g0["high_level"]["a"]) and same(
        gb["value"]["a"], g0["value"]["a"]
    )
    assert same(ga["high_level"]["b"], g0["high_level"]["b"]) and same(
        ga["value"]["b"], g0["value"]["b"]
    )
    assert not same(ga["high_level"]["a"], g0["high_level"]["a"])
    assert not same(gb["high_level"]["b"], g0["high_level"]["b"])
    # ... while the shared low level's gradient depends on the rows of both
    assert not same(ga["low_level"], g0["low_level"]) and not same(gb["low_level"], g0["low_level"])


def test_mixed_batch_trains_through_the_loop(tmp_path):
    config = _run(
        tmp_path / "mixed",
        ToyTaskConfig(),
        num_envs=8,
        total_steps=4 * 64,
        eval_every_steps=128,
        log_every_updates=2,
    )
    evals = {"a": ToyTrackingTask(2, ToyTaskConfig(num_clips=4, reference_steps=3)),
             "b": ToyTrackingTask(2, ToyTaskConfig(num_clips=2, reference_steps=2))}  # fmt: skip
    out = tr.train(config, tasks=_two_tasks(), eval_tasks=evals)
    assert out["updates"] == 4
    for name in ("a", "b"):
        assert 0.0 < out[f"eval/{name}/reward_per_step"] <= 1.0
    header = (tmp_path / "mixed" / "metrics.csv").read_text().splitlines()[0].split(",")
    assert {"reward/a/position", "reward/b/velocity", "eval/b/reward_per_step"} <= set(header)
    state = ckpt.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "mixed"))["train_state"]
    assert set(state.params["high_level"]) == set(state.duals) == {"a", "b"}


@pytest.mark.slow  # about 40 s: a joint run's eval of every task (--runslow)
def test_eval_of_a_joint_run_reports_every_task(lib2020, tmp_path, capsys):
    """`comic eval` of a joint run gives each of its tasks' figures under '<task>/', as the run's
    own evaluations do, not the tracking task's alone."""
    import json

    from comic.agents.commands import eval_cli, train_cli

    lib2020.save(tmp_path / "clips")
    run = tmp_path / "joint"
    train_cli(
        ["--data", str(tmp_path / "clips"), "--joint", "get_up=0.25", "--num-envs", "8",
         "--steps", "64", "--eval-every-steps", "0", "--eval-envs", "2", "--width", "16",
         "--latent-size", "8", "--no-progress", "--run-dir", str(run)]
    )  # fmt: skip
    own = json.loads((run / "final_eval.json").read_text())
    capsys.readouterr()
    eval_cli(str(run), num_envs=2)
    figures = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("tracking/reward_per_step", "tracking/clip/normalised_episode_length",
                "get_up/reward_per_step", "get_up/episode_length"):  # fmt: skip
        assert f"eval/{key}" in own and key in figures, key
    assert (
        figures["tracking/clip/normalised_episode_length"]
        == own["eval/tracking/clip/normalised_episode_length"]
    )  # the whole clips are fixed episodes: the same figure
