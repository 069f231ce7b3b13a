"""Training loop on the toy task: learning, determinism by seed, checkpoints and exact resume."""

from __future__ import annotations

import csv
import dataclasses
import json

import jax
import numpy as np
import pytest

from comic.agents import actor as ac
from comic.agents import checkpoints as ckpt
from comic.agents import commands, runs
from comic.agents import evaluation as ev
from comic.agents import train as tr
from comic.agents.config import CONFIG_VERSION, TrainConfig, config_from_dict, config_to_dict
from comic.agents.networks import NetworkConfig, make_networks
from comic.agents.spec import init_obs_stats, spec_from_task
from comic.agents.vmpo import VMPOConfig
from comic.errors import OptionError
from comic.tasks.toy import ToyTaskConfig, ToyTrackingTask
from comic.tasks.tracking import TrackingConfig, TrackingTaskConfig

FAST_VMPO = VMPOConfig(
    discount=0.9, learning_rate=1e-3, epsilon_mean=0.05, epsilon_cov=1e-3, target_period=5
)


def _config(tmp_path, name="run", arch="mlp", **kw) -> TrainConfig:
    base = dict(
        task=ToyTaskConfig(),
        network=NetworkConfig(architecture=arch, width=32, latent_size=4),
        vmpo=FAST_VMPO,
        num_envs=8,
        unroll_length=8,
        total_steps=6 * 64,
        seed=3,
        run_dir=str(tmp_path / name),
        eval_every_steps=128,
        eval_envs=4,
        log_every_updates=2,
        progress=False,
    )
    base.update(kw)
    return TrainConfig(**base)


def _params(run_dir):
    ck = ckpt.load_checkpoint(ckpt.latest_checkpoint(run_dir))
    return ck["train_state"].params


def _rows(run_dir):
    rows = list(csv.DictReader(open(run_dir / "metrics.csv")))
    for r in rows:  # timing columns differ between runs by nature
        for k in (
            "wall_s",
            "steps_per_s",
            "time/physics_frac",
            "time/inference_frac",
            "time/learn_frac",
        ):
            r.pop(k)
    return rows


def test_learns_toy_tracking(tmp_path):
    """Mean-policy tracking reward and episode length rise well above the untrained policy's
    (about 0.41 and 0.37 on this task) within 100k steps (~20 s on 2 cores)."""
    cfg = _config(
        tmp_path,
        num_envs=32,
        unroll_length=16,
        total_steps=100_000,
        eval_every_steps=0,
        eval_envs=32,
        log_every_updates=50,
    )
    out = tr.train(cfg)
    assert out["eval/reward_per_step"] > 0.8, out
    assert out["eval/normalised_episode_length"] > 0.85, out
    assert out["eval/body_pos_error_cm"] < 6.0, out


@pytest.mark.slow
def test_toy_keeps_what_it_learns(tmp_path):
    """The README's toy run at its defaults (the learner's included) for 1.5M env steps (about 3
    minutes on one core): the defaults before 2026-12-22 (learning rate 1e-3, target period 3,
    no guard) peaked at 0.89 reward per step by 0.3M and fell to 0.50 by 1.5M (0.56 of the best);
    now every evaluation from the best on keeps at least 0.9 of it (0.95 on this machine; the
    10M-step runs of BENCHMARKS.md keep 0.986-0.996), and the mean's KL holds its bound."""
    from comic.agents.report import eval_summary, kl_summaries, read_run

    cfg = TrainConfig(
        task=ToyTaskConfig(),
        total_steps=1_500_000,
        eval_every_steps=100_000,
        run_dir=str(tmp_path / "toy"),
        progress=False,
    )
    tr.train(cfg)
    config, rows = read_run(tmp_path / "toy")
    e = eval_summary(rows, "eval/reward_per_step")
    assert e is not None and e.best > 0.85, e
    assert e.held_fraction >= 0.9, e
    mean_kl = kl_summaries(config, rows)[0]
    assert mean_kl.mean_ratio <= 2.0 and mean_kl.max_ratio <= 10.0, mean_kl


def test_same_seed_same_parameters(tmp_path):
    a = _config(tmp_path, "a")
    tr.train(a)
    tr.train(dataclasses.replace(a, run_dir=str(tmp_path / "b")))
    tr.train(dataclasses.replace(a, run_dir=str(tmp_path / "c"), seed=4))
    pa, pb, pc = _params(tmp_path / "a"), _params(tmp_path / "b"), _params(tmp_path / "c")
    jax.tree_util.tree_map(np.testing.assert_array_equal, pa, pb)
    leaves_a, leaves_c = jax.tree_util.tree_leaves(pa), jax.tree_util.tree_leaves(pc)
    assert any(not np.array_equal(x, y) for x, y in zip(leaves_a, leaves_c, strict=True))
    assert _rows(tmp_path / "a") == _rows(tmp_path / "b")


def test_resume_continues_exactly(tmp_path):
    full = _config(tmp_path, "full", total_steps=8 * 64)
    tr.train(full)
    part = dataclasses.replace(full, run_dir=str(tmp_path / "part"), total_steps=3 * 64)
    tr.train(part)
    tr.train(dataclasses.replace(part, total_steps=8 * 64), resume=True)
    jax.tree_util.tree_map(
        np.testing.assert_array_equal, _params(tmp_path / "full"), _params(tmp_path / "part")
    )
    rows_full, rows_part = _rows(tmp_path / "full"), _rows(tmp_path / "part")
    assert len(rows_full) >= 4 and any(r["eval/reward_per_step"] for r in rows_full)
    assert rows_full == rows_part


def test_run_dir_guards(tmp_path):
    cfg = _config(tmp_path, total_steps=64)
    tr.train(cfg)
    with pytest.raises(FileExistsError, match="resume"):
        tr.train(cfg)
    with pytest.raises(ValueError, match="seed"):
        tr.train(dataclasses.replace(cfg, seed=99), resume=True)


def test_checkpoint_round_trip_and_evaluate(tmp_path, capsys):
    cfg = _config(tmp_path, total_steps=2 * 64, keep_checkpoints=1)
    tr.train(cfg)
    run = tmp_path / "run"
    files = sorted((run / "checkpoints").glob("step_*"))
    assert [f.name for f in files] == ["step_000000000128.msgpack"]
    ck = ckpt.load_checkpoint(files[0])
    assert ck["env_steps"] == 128 and ck["tasks"]["toy"][0] == "state"
    # the toy task's random generator state (PCG64: 128-bit integers) survives the file
    rng = ck["tasks"]["toy"][1]["rng"]
    assert rng["bit_generator"] == "PCG64" and rng["state"]["state"] >= 0
    again = tmp_path / "again.msgpack"
    ckpt.write_checkpoint_file(again, ckpt.read_checkpoint_file(files[0]))
    assert again.read_bytes() == files[0].read_bytes()

    task = ToyTrackingTask(4)
    nets = make_networks(cfg.network, spec_from_task(task))
    direct = ev.evaluate_policy(
        nets, ck["train_state"].params, ck["train_state"].obs_stats, task, seed=5
    )
    via_run = runs.evaluate(run, seed=5)
    assert via_run["env_steps"] == 128
    for k, v in direct.items():
        assert via_run[k] == pytest.approx(v, nan_ok=True), k
    commands.eval_cli(str(run), seed=5)
    last = capsys.readouterr().out.strip().splitlines()[-1]
    parsed = json.loads(last, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert parsed["reward_per_step"] == pytest.approx(direct["reward_per_step"])
    assert ckpt.json_safe({"a": float("nan"), "b": 1.0}) == {"a": None, "b": 1.0}
    assert "clip/" not in last  # no per-clip figures: the toy task has no clips to track
    from comic.viz.rollouts import rollout_clips

    with pytest.raises(ValueError, match="'toy' run, not a tracking run"):
        rollout_clips(run)


def test_config_json_round_trip_and_validation(tmp_path):
    cfg = _config(tmp_path, arch="product")
    assert config_from_dict(json.loads(json.dumps(config_to_dict(cfg)))) == cfg
    with pytest.raises(ValueError, match="unknown"):
        config_from_dict({**config_to_dict(cfg), "learning_rat": 1.0})
    tracking = dataclasses.replace(cfg, task=TrackingTaskConfig(subset="x"))
    assert config_from_dict(json.loads(json.dumps(config_to_dict(tracking)))) == tracking
    # a run saved before the imitation teacher existed (config format 1) resumes without it
    old = {k: v for k, v in config_to_dict(cfg).items() if k != "version"}
    old["task"] = {"name": "tracking", "dataset": "deepmimic", "subset": None, "toy_num_clips": 4}
    del old["vmpo"]["imitation_weight"], old["vmpo"]["imitation_updates"]
    assert config_from_dict(old).vmpo.imitation_weight == 0.0
    assert cfg.vmpo.imitation_weight == 1.0
    # one saved before the teacher had feedback resumes with the open-loop teacher
    task = config_from_dict(old).task.tracking
    assert (task.teacher_lookahead, task.teacher_kp, task.teacher_kd) == (1, 0.0, 0.0)
    new = TrackingConfig()
    assert (new.teacher_lookahead, new.teacher_kp, new.teacher_kd) == (2, 1.0, 1.0)
    # format 1 toy runs, and fields renamed since
    old_toy = dict(old, task={"name": "toy", "dataset": "deepmimic", "toy_num_clips": 3})
    old_toy["eval_whole_clips"] = False
    back = config_from_dict(old_toy)
    assert back.task == ToyTaskConfig(num_clips=3) and back.task_evaluations is False
    # a config of this format missing a field names it and the version
    current = config_to_dict(cfg)
    del current["vmpo"]["beta"]
    match = rf"format version {CONFIG_VERSION}\) lacks VMPOConfig fields \['beta'\]"
    with pytest.raises(ValueError, match=match):
        config_from_dict(current)
    # formats 2 (before start_priority), 3 (before the cluster options), 4 (before
    # hold_start_pose) and 5 (before the learner's guard): the fields added since take the
    # values of the old behaviour
    v5 = config_to_dict(tracking) | {"version": 5}
    added = ("value_learning_rate", "kl_guard", "min_alpha")
    v5["vmpo"] = {k: v for k, v in v5["vmpo"].items() if k not in added}
    old_vmpo = config_from_dict(v5).vmpo
    assert old_vmpo.value_learning_rate is None  # the policy's step size
    assert old_vmpo.kl_guard == 0.0 and old_vmpo.min_alpha == 0.0  # no guard, no floor
    assert VMPOConfig().kl_guard > 0  # though runs of this format have one by default
    v4 = {**config_to_dict(tracking), "version": 4}
    held = dataclasses.replace(tracking.task.tracking, hold_start_pose=True)
    v4["task"] = {**v4["task"], "tracking": dataclasses.asdict(held)}
    assert config_from_dict(v4).task.tracking.hold_start_pose is True  # given: kept
    del v4["task"]["tracking"]["hold_start_pose"]
    assert config_from_dict(v4).task.tracking.hold_start_pose is False  # missing: as v4 ran
    v3 = {**config_to_dict(tracking), "version": 3}
    del v3["task"]["tracking"]["hold_start_pose"]
    del v3["cluster"]
    v3["vmpo"] = {k: v for k, v in v3["vmpo"].items() if k != "kl_guard"}
    unguarded = dataclasses.replace(tracking, vmpo=dataclasses.replace(tracking.vmpo, kl_guard=0.0))
    assert config_from_dict(v3) == unguarded
    v2 = {**v3, "version": 2}
    del v2["task"]["tracking"]["start_priority"]
    assert config_from_dict(v2) == unguarded
    newer = CONFIG_VERSION + 1
    with pytest.raises(ValueError, match=f"format version {newer}"):
        config_from_dict({**config_to_dict(cfg), "version": newer})
    with pytest.raises(OptionError, match="num_envs"):
        _config(tmp_path, num_envs=0)


def test_truncation_bootstrap_data_reaches_learner(tmp_path):
    """The actor stores the episode's final observation (not the reset one) for bootstrapping."""
    task = ToyTrackingTask(4)
    nets = make_networks(NetworkConfig(width=16, latent_size=4), spec_from_task(task))
    actor = ac.Actor(nets, task)
    state = actor.initial_state(0)
    stats0 = init_obs_stats(nets.spec)
    traj, state, stats = actor.unroll(nets.init(jax.random.key(0)), stats0, state, 40)
    done = (traj.terminated["toy"] + traj.truncated["toy"]) > 0
    assert done.any() and stats.episode_lengths
    t, b = np.argwhere(done)[0]
    # After a reset the next observation starts a new episode: next_obs (final) differs from obs[t+1].
    assert traj.first[t + 1, b] == 1
    obs, next_obs = traj.obs["toy"]["proprio"], traj.next_obs["toy"]["proprio"]
    assert not np.allclose(next_obs[t, b], obs[t + 1, b])
    not_done = np.argwhere(~done[:-1])[0]
    np.testing.assert_array_equal(next_obs[tuple(not_done)], obs[not_done[0] + 1, not_done[1]])


class _UnsavableToy(ToyTrackingTask):
    """A task with no get_state/set_state (a checkpoint keeps nothing of it)."""

    def __getattribute__(self, name):
        if name in ("get_state", "set_state"):
            raise AttributeError(name)
        return super().__getattribute__(name)


def test_resume_with_a_task_that_cannot_be_saved_warns(tmp_path):
    cfg = _config(tmp_path, total_steps=64)
    tr.train(cfg, task=_UnsavableToy(8), eval_task=ToyTrackingTask(4))
    assert ckpt.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "run"))["tasks"] == {
        "toy": ("none", None)
    }
    with pytest.warns(UserWarning, match="not identical"):
        out = tr.train(
            dataclasses.replace(cfg, total_steps=128),
            resume=True,
            task=_UnsavableToy(8),
            eval_task=ToyTrackingTask(4),
        )
    assert out["updates"] == 2


@pytest.mark.slow  # the default run covers determinism: the resume tests
def test_minibatch_epochs_are_deterministic_and_take_more_steps(tmp_path):
    """epochs x minibatches gradient steps per batch: reproducible by seed, and not the one-step
    update (the parameters move differently)."""
    multi = dataclasses.replace(FAST_VMPO, epochs=2, minibatches=2)
    a = _config(tmp_path, "a", vmpo=multi)
    tr.train(a)
    tr.train(dataclasses.replace(a, run_dir=str(tmp_path / "b")))
    tr.train(_config(tmp_path, "one"))
    pa, pb, one = _params(tmp_path / "a"), _params(tmp_path / "b"), _params(tmp_path / "one")
    jax.tree_util.tree_map(np.testing.assert_array_equal, pa, pb)
    leaves = zip(jax.tree_util.tree_leaves(pa), jax.tree_util.tree_leaves(one), strict=True)
    assert any(not np.array_equal(x, y) for x, y in leaves)
    assert all(np.isfinite(x).all() for x in jax.tree_util.tree_leaves(pa))
    with pytest.raises(OptionError, match="minibatches must be >= 1"):
        VMPOConfig(minibatches=0)


def test_take_envs_slices_unrolls_and_carry():
    from comic.agents.learner import take_envs
    from comic.agents.vmpo import Trajectory

    t, b = 3, 4
    x = np.arange(t * b).reshape(t, b).astype(np.float32)
    traj = Trajectory(
        obs={"a": {"proprio": x[..., None]}},
        next_obs={"a": {"proprio": x[..., None] + 100}},
        reward_terms={"a": x[..., None]},
        terminated={"a": x},
        truncated={"a": x},
        action=x[..., None],
        latent_noise=x[..., None],
        latent=x[..., None],
        first=x,
        carry=(np.arange(b * 2).reshape(b, 2),),
    )
    mb = take_envs(traj, {"a": np.array([2, 0])}, ("a",))
    np.testing.assert_array_equal(mb.terminated["a"], x[:, [2, 0]])
    np.testing.assert_array_equal(mb.obs["a"]["proprio"][..., 0], x[:, [2, 0]])
    np.testing.assert_array_equal(mb.next_obs["a"]["proprio"][1, 0, 0], 100 + x[1, 2])
    np.testing.assert_array_equal(mb.carry[0], [[4, 5], [0, 1]])
    # two tasks: each task's fields by its own rows, the shared ones by the rows in the batch
    two = traj._replace(
        obs={"a": {"p": x[:, :3, None]}, "b": {"p": x[:, 3:, None]}},
        next_obs={"a": {}, "b": {}},
        reward_terms={"a": x[:, :3, None], "b": x[:, 3:, None]},
        terminated={"a": x[:, :3], "b": x[:, 3:]},
        truncated={"a": x[:, :3], "b": x[:, 3:]},
    )
    mb = take_envs(two, {"a": np.array([1]), "b": np.array([0])}, ("a", "b"))
    np.testing.assert_array_equal(mb.first, x[:, [1, 3]])
    # the rows follow the order given, not the dicts' (JAX returns dicts with sorted keys)
    swapped = two._replace(
        obs={"b": {"p": x[:, :3, None]}, "a": {"p": x[:, 3:, None]}},
        reward_terms={"b": x[:, :3, None], "a": x[:, 3:, None]},
        terminated={"b": x[:, :3], "a": x[:, 3:]},
        truncated={"b": x[:, :3], "a": x[:, 3:]},
    )
    mb2 = take_envs(swapped, {"a": np.array([0]), "b": np.array([1])}, ("b", "a"))
    np.testing.assert_array_equal(mb2.first, x[:, [1, 3]])
    np.testing.assert_array_equal(mb.obs["a"]["p"][..., 0], x[:, [1]])
    np.testing.assert_array_equal(mb.obs["b"]["p"][..., 0], x[:, [3]])
    np.testing.assert_array_equal(mb.first, x[:, [1, 3]])
    np.testing.assert_array_equal(mb.carry[0], [[2, 3], [6, 7]])


@pytest.mark.slow  # the default run covers the train CLI: its other tests
def test_train_cli_saves_the_teacher_options(tmp_path, capsys):
    """The options come from the dataclasses (prefixes left out); the tracking task's teacher
    options land in its TrackingConfig, and a task without a teacher saves no imitation weight."""
    config, resume = commands.parse_train_args(
        ["--teacher-lookahead", "1", "--teacher-kp", "0", "--teacher-kd", "0.5", "--beta", "2e-4"]
    )
    teacher = config.task.tracking
    assert (teacher.teacher_lookahead, teacher.teacher_kp, teacher.teacher_kd) == (1, 0, 0.5)
    assert config.vmpo.beta == 2e-4 and config.vmpo.imitation_weight == 1.0 and not resume
    run = tmp_path / "cli"
    commands.train_cli(
        ["--task", "toy", "--steps", "64", "--num-envs", "8", "--unroll-length", "8",
         "--eval-every-steps", "0", "--run-dir", str(run), "--num-clips", "3"]
    )  # fmt: skip
    saved = config_from_dict(json.loads((run / "config.json").read_text()))
    assert saved.task == ToyTaskConfig(num_clips=3)
    assert saved.vmpo.imitation_weight == 0.0  # the toy task has no teacher
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["env_steps"] >= 64
    # resume takes the saved config as its defaults: the printed command finishes the budget
    again, resume = commands.parse_train_args(["--run-dir", str(run), "--resume"])
    assert resume and again == saved
    more, _ = commands.parse_train_args(["--run-dir", str(run), "--resume", "--steps", "128"])
    assert more == dataclasses.replace(saved, total_steps=128)


def test_train_cli_interrupted_says_how_to_resume(tmp_path, monkeypatch):
    def interrupted(config, resume=False):
        raise KeyboardInterrupt

    from comic.errors import Stopped

    monkeypatch.setattr(tr, "train", interrupted)
    # before any checkpoint there is nothing to resume, and it says so (no --resume advice)
    with pytest.raises(Stopped, match="before the run saved a checkpoint$") as e:
        commands.train_cli(["--task", "toy", "--run-dir", str(tmp_path / "run")])
    assert e.value.status == 130
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    (tmp_path / "run" / "checkpoints" / "step_000000000064.msgpack").write_bytes(b"")
    with pytest.raises(
        Stopped,
        match="step_000000000064.msgpack; continue with: .*comic train --run-dir .* --resume",
    ):
        commands.train_cli(["--task", "toy", "--run-dir", str(tmp_path / "run")])


def test_episode_figures_by_hand():
    """Per-step figures average over all episodes' steps, lengths over episodes."""
    eps = ev.Episodes(
        length=np.array([2.0, 4.0]),
        normalised_length=np.array([0.5, 1.0]),
        normalised_upright=np.array([0.25, 0.25]),
        reward_sum=np.array([1.0, 2.0]),
        term_sums={"a": np.array([0.6, 0.0])},
        body_pos_error_sum=np.array([0.02, 0.04]),
        finished=np.array([True, False]),
    )
    assert eps.figures() == pytest.approx(
        {
            "reward_per_step": 0.5,
            "episode_length": 3.0,
            "normalised_episode_length": 0.75,
            "normalised_upright_length": 0.25,
            "body_pos_error_cm": 1.0,
            "episodes": 1.0,
            "reward/a": 0.1,
        }
    )


def test_metrics_row_of_device_sums_by_hand():
    """A device unroll's figures (JAX scalars: ended episodes counted and summed, not listed) give
    the row a host unroll's lists would: means over the window's episodes, per-step sums."""
    import jax.numpy as jnp

    from comic.agents.metrics import metric_columns, new_window, window_row
    from comic.agents.vmpo import Diagnostics

    f = jnp.float32
    device = ac.UnrollStats(
        reward_sum=f(6.0), steps=8, term_sums={"a": f(2.0)}, episode_totals=(2, f(3.0), 10)
    )
    host = ac.UnrollStats(
        reward_sum=2.0, steps=8, term_sums={"a": 1.0}, episode_returns=[3.0], episode_lengths=[4]
    )
    columns = metric_columns(("a",), [])
    window = new_window() | {
        "stats": [device, host],
        "diag": [Diagnostics(*[0.0] * len(Diagnostics._fields))],
    }
    row = window_row(window, ("a",), columns, 16, 2, 1.0, {})
    assert (row["episodes"], row["episode_length"], row["episode_return"]) == (3, 14 / 3, 2.0)
    assert (row["reward_per_step"], row["reward/a"]) == (0.5, 3 / 16)


def test_run_episodes_counts_each_env_until_its_episode_ends():
    """Toy episodes end at the step limit of the task; per env, the return is the sum of the
    rewards of its own steps and nothing after its end."""
    task = ToyTrackingTask(3)
    rewards = []

    def act(obs, first):
        return np.zeros((3, task.action_size))

    eps = ev.run_episodes(task, act, seed=1)
    ts = task.reset(1)
    active = np.ones(3, bool)
    length = np.zeros(3)
    while active.any():
        ts = task.step(np.zeros((3, task.action_size)))
        rewards.append(np.where(active, ts.reward, 0.0))
        length += active
        active &= ~(ts.terminated | ts.truncated)
    np.testing.assert_array_equal(eps.length, length)
    np.testing.assert_allclose(eps.reward_sum, np.sum(rewards, axis=0))
    assert eps.finished.all()
    assert ev.evaluate_actions(task, act, seed=1) == pytest.approx(eps.figures(), nan_ok=True)


def test_replace_walker_options_reaches_every_task_layout():
    """`comic eval --hold-start-pose` overrides the walker option wherever a task keeps it: as
    a field (tracking, get-up) or as the options themselves (go-to-target); a task without a
    walker is an error naming the option."""
    from comic.tasks.get_up import GetUpConfig
    from comic.tasks.go_to_target import GoToTargetConfig

    tracking = ev.replace_walker_options(TrackingTaskConfig(subset="x"), hold_start_pose=True)
    assert tracking.tracking.hold_start_pose is True and tracking.subset == "x"
    assert ev.replace_walker_options(GetUpConfig(), hold_start_pose=True).walker.hold_start_pose
    assert ev.replace_walker_options(GoToTargetConfig(), hold_start_pose=True).hold_start_pose
    assert TrackingTaskConfig().tracking.hold_start_pose is False  # dm_control's start
    with pytest.raises(OptionError, match="hold_start_pose.*ToyTaskConfig has no walker"):
        ev.replace_walker_options(ToyTaskConfig(), hold_start_pose=True)
