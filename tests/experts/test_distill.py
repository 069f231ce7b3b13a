"""`comic distill`: an expert set learnt by supervised learning into a run directory that `comic
eval` reads and `comic train --init-from` starts from exactly; resumed, it continues exactly."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import jax
import numpy as np
import pytest

from comic.agents.actor import agent_functions
from comic.agents.checkpoints import checkpoint_files, load_checkpoint
from comic.agents.config import TrainConfig
from comic.agents.networks import NetworkConfig
from comic.agents.runs import evaluate, open_run
from comic.agents.spec import spec_from_task
from comic.agents.train import _fresh_state, train
from comic.errors import RunError, RunExistsError, UserError
from comic.experts import commands as cmd
from comic.experts import distill as ds
from comic.experts.planner import PlannerConfig
from comic.tasks import registry

NETWORK = NetworkConfig(width=16, latent_size=4)


def _plan_set(tmp_path_factory, lib, samples, search, rollouts, fall_termination=False):
    """An expert set of `lib`'s clips planned by `search`; its directory."""
    root = tmp_path_factory.mktemp("experts")
    lib.save(root / "clips")
    config = cmd.PlanConfig(data=str(root / "clips"), out=str(root / "set"), samples=samples,
                            search=search, rollouts=rollouts,
                            fall_termination=fall_termination)  # fmt: skip
    cmd.plan(config)
    return config.out


@pytest.fixture(scope="module")
def expert_set(tmp_path_factory, request):
    """An expert set of the two test clips: a one-sample search, three rollouts per clip."""
    search = PlannerConfig(method="cem", horizon=2, commit=2, iterations=1, elites=2)
    return _plan_set(tmp_path_factory, request.getfixturevalue("lib2020"), 3, search, 3)


def _config(expert_set, run_dir, **changes):
    base = ds.DistillConfig(
        experts=expert_set,
        run_dir=str(run_dir),
        network=NETWORK,
        steps=60,
        batch_size=8,
        sequence_length=4,
        learning_rate=1e-3,
        eval_every_steps=0,
        eval_envs=2,
        log_every_steps=20,
        progress=False,
    )
    return dataclasses.replace(base, **changes)


def _rows(run_dir):
    with open(run_dir / "metrics.csv") as f:
        return list(csv.DictReader(f))


def test_distillation_lowers_the_action_error_and_writes_a_run_eval_reads(expert_set, tmp_path):
    run = tmp_path / "run"
    summary = ds.distill(
        _config(expert_set, run, steps=150, log_every_steps=50, learning_rate=3e-3)
    )
    rows = _rows(run)
    assert [int(r["step"]) for r in rows] == [50, 100, 150]
    mse = [float(r["action_mse"]) for r in rows]
    print("action error by row", mse)
    assert mse[-1] < 0.5 * mse[0]
    assert np.isfinite(summary["eval/clip/normalised_episode_length"])
    figures = evaluate(run, num_envs=2)
    assert figures["env_steps"] == 0.0 and 0.0 <= figures["clip/normalised_episode_length"] <= 1
    with pytest.raises(RunExistsError, match="already holds a run"):
        ds.distill(_config(expert_set, run))


@pytest.mark.slow  # the default run covers distillation's checkpoints: the tiny distillation test
def test_a_resumed_distillation_is_the_uninterrupted_one(expert_set, tmp_path):
    """With DAgger rounds at steps 10, 20 and 30: a run stopped at 20 and resumed to 40 ends
    with the parameters of the run that went to 40 at once (the rounds are its files)."""
    dagger = {"dagger_every_steps": 10, "dagger_envs": 2}
    ds.distill(_config(expert_set, tmp_path / "whole", steps=40, **dagger))
    ds.distill(_config(expert_set, tmp_path / "parts", steps=20, **dagger))
    with pytest.raises(RunError, match="differ"):
        ds.distill(_config(expert_set, tmp_path / "parts", steps=40, beta=0.5), resume=True)
    # the run's own options are taken: a resume names only what it changes
    again = ds.DistillConfig(experts=expert_set, run_dir=str(tmp_path / "parts"), steps=40)
    assert sorted(p.name for p in (tmp_path / "parts" / ds.DAGGER).iterdir()) == [
        "step_000000000010.npz"
    ]
    ds.distill(dataclasses.replace(again, progress=False), resume=True)
    whole, parts = (
        load_checkpoint(checkpoint_files(tmp_path / d)[-1])["train_state"].params
        for d in ("whole", "parts")
    )
    jax.tree_util.tree_map(np.testing.assert_array_equal, whole, parts)
    assert [r["step"] for r in _rows(tmp_path / "parts")] == ["20", "40"]
    rounds = sorted(p.name for p in (tmp_path / "parts" / ds.DAGGER).iterdir())
    assert rounds == sorted(p.name for p in (tmp_path / "whole" / ds.DAGGER).iterdir())
    assert len(rounds) == 3


def test_dagger_labels_the_policys_states_with_the_expert(expert_set, lib2020):
    """Each state the policy visits at step t is labelled clip(teacher + the plan's offset t),
    its rows stop where the body falls or the plan ends, and each row starts an episode."""
    from comic.tasks.tracking import TrackingConfig, TrackingTask

    task = TrackingTask(lib2020, TrackingConfig(num_envs=3, nthread=1, reference_action=True))
    offsets = np.random.default_rng(0).normal(0, 0.1, (12, task.action_size))
    zero = lambda obs, first: np.zeros((3, task.action_size))  # noqa: E731
    groups = ("proprio", "reference", "reference_action")
    demos = ds.policy_states(task, zero, 1, offsets, groups, 0.2, np.random.default_rng(1))
    assert demos.first.sum() == 3 and demos.first[0] == 1
    n = len(demos.label)
    assert 3 <= n <= 3 * len(offsets)
    starts = np.flatnonzero(demos.first)
    for begin, end in zip(starts, [*starts[1:], n], strict=True):
        t = np.arange(end - begin)
        teacher = demos.obs["reference_action"][begin:end]
        np.testing.assert_allclose(
            demos.label[begin:end], np.clip(teacher + offsets[t], -1, 1), atol=1e-6
        )


def test_init_from_starts_from_exactly_the_distilled_policy(expert_set, tmp_path):
    run = tmp_path / "run"
    ds.distill(_config(expert_set, run, steps=20))
    opened = open_run(run)
    saved, ck = opened.config, opened.checkpoint()
    config = dataclasses.replace(
        saved, init_from=str(run), run_dir=str(tmp_path / "tuned"), num_envs=4, unroll_length=4
    )
    task = registry.entry_of(config.task).build(config.task, 4, False)
    fns = agent_functions(config.network, spec_from_task(task, "tracking"), config.vmpo)
    state = _fresh_state(config, fns)
    theirs = ck["train_state"]
    for part in ("high_level", "low_level"):
        jax.tree_util.tree_map(
            np.testing.assert_array_equal, state.params[part], theirs.params[part]
        )
        jax.tree_util.tree_map(
            np.testing.assert_array_equal, state.target_params[part], theirs.params[part]
        )
    jax.tree_util.tree_map(np.testing.assert_array_equal, state.obs_stats, theirs.obs_stats)
    other = dataclasses.replace(config, network=dataclasses.replace(NETWORK, width=8))
    with pytest.raises(RunError, match="network options differ"):
        _fresh_state(other, agent_functions(other.network, fns.networks.spec, other.vmpo))
    # comic train does not resume a distillation: it says how to start from one
    with pytest.raises(RunError, match="--init-from"):
        train(saved, resume=True)


@pytest.mark.slow  # the default run covers a benchmark's helper
def test_takeover_drives_the_expert_from_the_states_the_policy_reached(expert_set, tmp_path):
    """`comic bench takeover`: without noise the expert alone replays its plan to its end; from
    the policy's states at step k, the expert's steps are counted from k, as the policy's are."""
    from comic.bench.takeover import measure, takeover
    from comic.tasks.expert_plans import PLANS, read_plan
    from comic.tasks.tracking import TrackingTask

    run = tmp_path / "run"
    ds.distill(_config(expert_set, run, steps=20))
    opened = open_run(run)
    base = opened.tracking_task(2)
    task = TrackingTask(base.library, dataclasses.replace(base.config, reference_action=True))
    act = opened.policy(task).act(2)
    name = task.library.names[1]
    offsets = read_plan(Path(expert_set) / PLANS / f"{name}.npz")[0]
    k = len(offsets) // 2
    alone = takeover(task, act, 1, offsets, k, "expert alone", 0.0, 0)
    np.testing.assert_array_equal(alone, len(offsets) - k)
    for who in ("policy", "expert"):
        got = takeover(task, act, 1, offsets, k, who, 0.05, 0)
        assert ((got == -1) | ((1 <= got) & (got <= len(offsets) - k))).all(), (who, got)
    figures = measure(str(run), expert_set, name, [k], 2, 0.0, 0)
    assert figures[f"at_{k}/expert_alone_steps"] == len(offsets) - k
    with pytest.raises(UserError, match="--at"):
        measure(str(run), expert_set, name, [len(offsets)], 2, 0.0, 0)
    with pytest.raises(UserError, match="no plan"):
        measure(str(run), str(tmp_path), name, [k], 2, 0.0, 0)


def test_distill_names_what_is_not_an_expert_set(tmp_path):
    with pytest.raises(UserError, match="not an expert set"):
        ds.distill(_config(str(tmp_path), tmp_path / "run"))
    assert not (tmp_path / "run").exists()


def test_init_from_and_low_level_from_exclude_each_other():
    with pytest.raises(Exception, match="drop --low-level-from"):
        TrainConfig(init_from="a", low_level_from="b")


@pytest.mark.parametrize("loss", ["nll", "mse"])
def test_the_loss_is_the_chosen_fit_plus_beta_times_the_latent_kl(lib2020, loss):
    """From the update's own figures: loss = (the nll or the mode's squared error) + beta KL, and
    the step moves the low level."""
    import optax

    from comic.tasks.tracking import TrackingConfig, TrackingTask

    task = TrackingTask(lib2020, TrackingConfig(num_envs=2, nthread=1))
    spec = spec_from_task(task, "tracking")
    networks = agent_functions(NETWORK, spec, None).networks
    params = networks.init(jax.random.key(0))
    rng = np.random.default_rng(0)
    sizes = {g: gs.size for g, gs in spec.task("tracking").groups}
    obs = {g: rng.normal(size=(4, 3, n)).astype(np.float32) for g, n in sizes.items()}
    label = rng.uniform(-1, 1, (4, 3, task.action_size)).astype(np.float32)
    first = np.zeros((4, 3), np.float32)
    update = ds.make_update(networks, optax.sgd(0.1), beta=0.5, loss=loss)
    stats = ds.init_obs_stats(spec)
    new, _, figures = update(params, optax.sgd(0.1).init(params), stats, obs, label, first,
                             jax.random.key(1))  # fmt: skip
    total, nll, mse, kl = (float(x) for x in figures)
    assert total == pytest.approx((nll if loss == "nll" else mse) + 0.5 * kl, rel=1e-5)
    moved = jax.tree_util.tree_map(lambda a, b: float(np.abs(np.asarray(a) - b).max()), new, params)
    assert max(jax.tree_util.tree_leaves(moved["low_level"])) > 0


@pytest.fixture(scope="module")
def beam_set(tmp_path_factory, request):
    """An expert set of the two test clips planned by a small beam search, one rollout each."""
    search = PlannerConfig(method="beam", beams=2, window=2, lookahead=2, elites=2)
    return _plan_set(tmp_path_factory, request.getfixturevalue("lib2020"), 4, search, 1)


def test_search_labels_are_the_searchs_actions_from_the_policys_own_states(lib2020):
    """`--dagger-labels search`: each searched episode starts at a state the policy visited (every
    third step of its rollout), lasts at most the steps asked for, and is labelled by the search's
    clean actions: with no spread, the teacher's at each state of the episode."""
    from comic.tasks.tracking import TrackingConfig, TrackingTask

    config = TrackingConfig(num_envs=2, nthread=1, reference_action=True)
    rows = TrackingTask(lib2020, config)
    searcher = TrackingTask(lib2020, dataclasses.replace(config, num_envs=4))
    zero = lambda obs, first: np.zeros((2, rows.action_size))  # noqa: E731
    groups = ("proprio", "reference", "reference_action")
    search = PlannerConfig(method="beam", beams=2, window=2, lookahead=2, sigma=0.0)
    got = ds.replanned_states(rows, searcher, zero, 1, 12, search, 3, 4, 3, groups, 0.0,
                              np.random.default_rng(0))  # fmt: skip
    starts = np.flatnonzero(got.demos.first)
    assert got.searches == len(starts) == 3 and got.held <= 3
    assert np.all(np.diff([*starts, len(got.demos.label)]) <= 4)
    teacher = np.clip(got.demos.obs["reference_action"], -1, 1)
    np.testing.assert_allclose(got.demos.label, teacher, atol=1e-6)
    visited = ds.policy_states(rows, zero, 1, np.zeros((12, rows.action_size)), groups, 0.0,
                               np.random.default_rng(0))  # fmt: skip
    assert got.reached == len(visited.label)
    every_third = visited.obs["proprio"][:12][::3]
    for s in starts:
        gaps = np.abs(every_third - got.demos.obs["proprio"][s]).max(axis=1)
        assert gaps.min() < 1e-5, gaps


@pytest.mark.slow  # the default run covers DAgger rounds: the tiny distillation test
def test_distill_with_search_labels_writes_its_rounds(beam_set, expert_set, tmp_path):
    """A DAgger round by search writes its states like one by plan; a set planned by CEM and a clip
    not in the set are refused before anything is written."""
    from comic.errors import OptionError

    run = tmp_path / "run"
    config = _config(beam_set, run, steps=40, dagger_every_steps=20, dagger_labels="search",
                     replan_steps=3, replan_most=2, dagger_envs=1)  # fmt: skip
    ds.distill(config)
    rounds = sorted((run / ds.DAGGER).glob("step_*.npz"))
    assert [p.name for p in rounds] == ["step_000000000020.npz"]
    _, arrays = cmd.read_labelled(rounds[0])
    assert len(arrays["label"]) > 0 and arrays["first"][0] == 1
    with pytest.raises(OptionError, match="beam"):
        ds.distill(_config(expert_set, tmp_path / "cem", dagger_labels="search"))
    with pytest.raises(OptionError, match="replan_clips"):
        ds.distill(_config(beam_set, tmp_path / "bad", dagger_labels="search",
                           replan_clips=("no_such_clip",)))  # fmt: skip
    assert not (tmp_path / "cem").exists() and not (tmp_path / "bad").exists()


def test_search_labels_search_in_the_sets_task(tmp_path_factory, lib2020, monkeypatch):
    """`--dagger-labels search` of a set planned with `--fall-termination` searches where falls
    end episodes, as the set's own search did."""
    search = PlannerConfig(method="beam", beams=2, window=2, lookahead=2, elites=2,
                           lookahead_through_falls=True)  # fmt: skip
    falls = _plan_set(tmp_path_factory, lib2020, 4, search, 1, fall_termination=True)
    searched = []
    search_task = ds._Loop._search_task

    def spy(self):
        searched.append(search_task(self))
        return searched[-1]

    monkeypatch.setattr(ds._Loop, "_search_task", spy)
    run = tmp_path_factory.mktemp("runs") / "run"
    ds.distill(_config(falls, run, steps=40, dagger_every_steps=20, dagger_labels="search",
                       replan_steps=3, replan_most=1, dagger_envs=1))  # fmt: skip
    assert searched and all(t.config.fall_termination for t in searched)


def test_sequences_start_by_clip_weight_and_rows_know_their_clip(expert_set, lib2020):
    """Each labelled state of the set carries its clip (the rollouts' file), and with clip weights
    [1, 9] nine in ten sequences start at states of the second clip; without, the draw is the
    uniform one it always was."""
    from comic.experts.demonstrations import read_set, sample_sequences
    from comic.tasks.tracking import TrackingConfig, TrackingTask

    task = TrackingTask(lib2020, TrackingConfig(num_envs=1, nthread=1))
    spec = spec_from_task(task, "tracking")
    demos = read_set(expert_set, spec, task.obs_shapes, lib2020.names)
    for c, name in enumerate(lib2020.names):
        ro = cmd.read_rollouts(f"{expert_set}/{cmd.ROLLOUTS}/{name}.npz")
        assert (demos.clip == c).sum() == ro.alive.sum() > 0
    obs, label, first = sample_sequences(demos, np.random.default_rng(3), 4000, 1,
                                         np.array([1.0, 9.0]))  # fmt: skip
    rows = {tuple(r) for r in demos.label[demos.clip == 1]}
    share = np.mean([tuple(r) in rows for r in label[0]])
    assert 0.87 < share < 0.93, share
    plain = sample_sequences(demos, np.random.default_rng(3), 8, 2)[1]
    start = np.random.default_rng(3).integers(0, len(demos.label) - 1, size=8)
    np.testing.assert_array_equal(plain[0], demos.label[start])


@pytest.mark.parametrize("weights", [("nope=2",), ("deepmimic_walk",), ("x=-1",)])
def test_bad_clip_weights_are_refused(expert_set, tmp_path, weights):
    from comic.errors import OptionError

    with pytest.raises(OptionError, match="clip_weights"):
        ds.distill(_config(expert_set, tmp_path / "run", clip_weights=weights))
    assert not (tmp_path / "run").exists()
