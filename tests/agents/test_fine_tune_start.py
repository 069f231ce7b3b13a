"""How a fine-tuning run starts from a distilled policy and stays near it: `--value-warmup N`
trains the value heads alone for N learner steps (the policy and the duals bit-identical
meanwhile), `--hold-obs-stats` keeps the observation statistics it starts with,
`--reset-action-std S` gives the loaded low level the action std S everywhere, its mean kept, and
`--anchor-weight W` pulls the policy's mode toward the loaded policy's."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from comic.agents import actor as ac
from comic.agents import networks as nw
from comic.agents.distributions import Mixture
from comic.agents.learner import init_train_state, make_update
from comic.agents.spec import init_obs_stats, spec_from_task
from comic.agents.vmpo import VMPOConfig
from comic.errors import OptionError
from comic.tasks.toy import ToyTrackingTask
from tests.agents.test_networks import TINY


def _same(a, b) -> bool:
    leaves = zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True)
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in leaves)


def _toy_batch():
    task = ToyTrackingTask(16)
    nets = nw.make_networks(nw.NetworkConfig(width=32, latent_size=4), spec_from_task(task))
    actor = ac.Actor(nets, task)
    params = nets.init(jax.random.key(0))
    traj, _, _ = actor.unroll(params, init_obs_stats(nets.spec), actor.initial_state(0), 16)
    return nets, params, traj, task.action_size


def test_the_value_warms_up_alone_then_the_policy_moves():
    nets, params, traj, _ = _toy_batch()
    config = VMPOConfig(value_warmup=2, target_period=100)
    state = init_train_state(nets, config, jax.random.key(0), params=params)
    update = make_update(nets, config)
    start = state
    for _ in range(2):
        state, diag = update(state, traj)
    policy = lambda p: {k: v for k, v in p.items() if k != "value"}  # noqa: E731
    assert _same(policy(state.params), policy(start.params))
    assert _same(state.duals, start.duals)
    assert not _same(state.params["value"], start.params["value"])
    assert float(diag.step_scale) > 0  # the guard saw a zero policy step: nothing to scale
    state, _ = update(state, traj)  # the third step: the policy learns as without a warm-up
    assert not _same(policy(state.params), policy(start.params))
    assert not _same(state.duals, start.duals)
    assert not _same(state.obs_stats, start.obs_stats)  # updated from every batch by default
    held = VMPOConfig(hold_obs_stats=True, target_period=100)
    state = init_train_state(nets, held, jax.random.key(0), params=params)
    state, _ = make_update(nets, held)(state, traj)
    assert _same(state.obs_stats, start.obs_stats)
    assert not _same(policy(state.params), policy(start.params))
    with pytest.raises(OptionError, match="value_warmup"):
        VMPOConfig(value_warmup=-1)


@pytest.mark.parametrize("arch", ["mlp", "lstm", "mixture"])
def test_a_reset_action_std_keeps_the_mean(arch):
    config = nw.NetworkConfig(architecture=arch, width=16, latent_size=4)
    nets = nw.make_networks(config, TINY)
    params = nets.init(jax.random.PRNGKey(0))
    x = jax.random.normal(jax.random.PRNGKey(1), (5, 3))
    z = jax.random.normal(jax.random.PRNGKey(2), (5, 4))
    before, _ = nets.low_level_step(params, x, z, nets.initial_carry(5))
    reset = nw.with_action_std(params, config, 0.07)
    after, _ = nets.low_level_step(reset, x, z, nets.initial_carry(5))
    if isinstance(after, Mixture):
        np.testing.assert_allclose(after.stds, 0.07, rtol=1e-5)
        np.testing.assert_array_equal(after.means, before.means)
        np.testing.assert_array_equal(after.logits, before.logits)
    else:
        np.testing.assert_array_equal(after.mean, before.mean)
        np.testing.assert_allclose(after.std, 0.07, rtol=1e-5)
        assert not np.allclose(after.std, before.std, rtol=0.05)
    assert _same(reset["high_level"], params["high_level"])
    assert all(
        bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(reset["low_level"])
    )


@pytest.mark.parametrize(
    ("arch", "init_from", "std", "says"),
    [
        ("mlp", None, 0.1, "resets a loaded policy: give --init-from"),
        ("product", "run", 0.1, "the product low level's mean weighs its factors"),
        ("mlp", "run", 0.001, "must be above the network's min_action_std"),
    ],
)
def test_a_reset_action_std_is_refused_where_it_cannot_hold(tmp_path, arch, init_from, std, says):
    from tests.agents.test_train import _config

    with pytest.raises(OptionError, match=says):
        _config(tmp_path, arch=arch, init_from=init_from, reset_action_std=std)
    assert _config(tmp_path, init_from="run", reset_action_std=0.1).reset_action_std == 0.1


def _constant_mode(params, value: float):
    """`params` whose low level's mode is `value` for every action in every state (the mean is
    tanh of the head's mean half, made constant atanh(value))."""
    return nw.with_constant_head_half(params, "mean", float(np.arctanh(value)))


def test_the_anchor_loss_is_the_squared_distance_of_the_modes():
    nets, params, traj, actions = _toy_batch()
    config = VMPOConfig(anchor_weight=1.0, target_period=100)
    online, anchor = _constant_mode(params, 0.3), _constant_mode(params, -0.2)
    state = init_train_state(nets, config, jax.random.key(0), params=online)
    update = make_update(nets, config)
    _, diag = update(state, traj, anchor)  # diagnostics of the parameters before the step
    np.testing.assert_allclose(float(diag.anchor_loss), actions * 0.5**2, rtol=1e-5)
    _, diag = update(state, traj, online)
    assert float(diag.anchor_loss) == 0.0
    _, diag = update(state, traj)
    assert np.isnan(float(diag.anchor_loss))  # no anchor, no figure


def test_the_anchor_holds_the_policy_near_where_it_started():
    nets, params, traj, _ = _toy_batch()
    distances = {}
    for weight in (0.0, 100.0):
        config = VMPOConfig(anchor_weight=weight, target_period=5, learning_rate=3e-3)
        state = init_train_state(nets, config, jax.random.key(0), params=params)
        update = make_update(nets, config)
        for _ in range(20):
            state, diag = update(state, traj, params)
        distances[weight] = float(update(state, traj, params)[1].anchor_loss)
    assert distances[0.0] > 0
    assert distances[100.0] < 0.5 * distances[0.0]


def test_an_anchor_needs_a_policy_to_start_from(tmp_path):
    from tests.agents.test_train import _config

    with pytest.raises(OptionError, match="anchor_weight.*give --init-from"):
        _config(tmp_path, vmpo=VMPOConfig(anchor_weight=1.0))
    with pytest.raises(OptionError, match="anchor_weight"):
        VMPOConfig(anchor_weight=-1.0)
    assert (
        _config(tmp_path, init_from="run", vmpo=VMPOConfig(anchor_weight=1.0)).vmpo.anchor_weight
        == 1.0
    )


def test_an_anchored_run_logs_its_pull_and_resumes_exactly(tmp_path):
    import csv

    from comic.agents import checkpoints as ckpt
    from comic.agents import train as tr
    from tests.agents.test_train import _config

    tr.train(_config(tmp_path, "base", total_steps=2 * 64))
    anchored = lambda name, steps: _config(  # noqa: E731
        tmp_path, name, total_steps=steps, init_from=str(tmp_path / "base"),
        vmpo=VMPOConfig(anchor_weight=10.0, target_period=5),
    )  # fmt: skip
    tr.train(anchored("full", 6 * 64))
    tr.train(anchored("part", 2 * 64))
    tr.train(anchored("part", 6 * 64), resume=True)
    rows = list(csv.DictReader(open(tmp_path / "full" / "metrics.csv")))
    pulls = [float(r["learner/anchor_loss"]) for r in rows]
    assert len(pulls) >= 2 and all(np.isfinite(pulls)) and max(pulls) > 0
    params = [ckpt.load_checkpoint(ckpt.latest_checkpoint(tmp_path / d))["train_state"].params
              for d in ("full", "part")]  # fmt: skip
    jax.tree_util.tree_map(np.testing.assert_array_equal, *params)
