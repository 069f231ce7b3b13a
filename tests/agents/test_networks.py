"""Network structure: parameter counts match across kinds, components blind to z, LSTM resets."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from comic.agents import networks as nw
from comic.agents import spec as sp
from comic.agents.distributions import Gaussian, Mixture
from comic.errors import OptionError
from comic.tasks.types import HIGH, LOW, VALUE, ObsGroup


def _spec(proprio=3, reference=4, actions=2, terms=("a", "b"), clips=3, index=False):
    """One task of the tracking task's layout: proprio and reference seen by the high level,
    proprio by the low level, both and a clip id (one-hot, or an index) by the value."""
    groups = {
        "proprio": ObsGroup((proprio,), (HIGH, LOW, VALUE), normalize=True),
        "reference": ObsGroup((reference,), (HIGH, VALUE), normalize=True),
        "clip_id": ObsGroup((1,), (VALUE,), onehot=clips)
        if index
        else ObsGroup((clips,), (VALUE,)),
    }
    return sp.single_task_spec(actions, terms, groups)


TINY = _spec()


def _tiny(arch: str) -> nw.Networks:
    return nw.make_networks(nw.NetworkConfig(architecture=arch, width=16, latent_size=4), TINY)


@pytest.mark.parametrize("preset", ["cpu", "paper"])
def test_low_level_parameter_counts_are_similar(preset):
    spec = _spec(proprio=180, reference=900, actions=56, terms=("r",) * 5, clips=40)
    counts = {}
    for arch in nw.ARCHITECTURES:
        n = nw.make_networks(nw.NetworkConfig(architecture=arch, preset=preset), spec)
        counts[arch] = nw.param_counts(jax.eval_shape(n.init, jax.random.PRNGKey(0)))["low_level"]
    ref = counts["mlp"]
    for c in counts.values():
        assert abs(c - ref) / ref < 0.05, counts
    if preset == "paper":
        assert ref > 2_000_000  # three 1024-wide layers


def test_components_do_not_see_z_but_weights_do():
    for arch in ("mixture", "product"):
        n = _tiny(arch)
        params = n.init(jax.random.PRNGKey(1))
        comp = n.low_level.apply  # inspect the intermediate component outputs
        s = jnp.ones((1, 3))
        _, inter1 = comp(
            {"params": params["low_level"]}, s, jnp.zeros((1, 4)), (), capture_intermediates=True
        )
        _, inter2 = comp(
            {"params": params["low_level"]}, s, jnp.ones((1, 4)), (), capture_intermediates=True
        )
        heads1 = inter1["intermediates"]["_ComponentTorso_0"]["GaussianHead_0"]["__call__"][0]
        heads2 = inter2["intermediates"]["_ComponentTorso_0"]["GaussianHead_0"]["__call__"][0]
        np.testing.assert_array_equal(heads1.mean, heads2.mean)
        np.testing.assert_array_equal(heads1.std, heads2.std)
        w1 = inter1["intermediates"]["_ComponentTorso_0"]["__call__"][0][0]
        w2 = inter2["intermediates"]["_ComponentTorso_0"]["__call__"][0][0]
        assert not np.allclose(w1, w2)


def test_distribution_kinds_and_shapes():
    for arch, kind in (
        ("mlp", Gaussian),
        ("lstm", Gaussian),
        ("mixture", Mixture),
        ("product", Gaussian),
    ):
        n = _tiny(arch)
        params = n.init(jax.random.PRNGKey(0))
        dist, carry = n.low_level_step(
            params, jnp.ones((5, 3)), jnp.ones((5, 4)), n.initial_carry(5)
        )
        assert isinstance(dist, kind)
        if kind is Mixture:
            assert dist.means.shape == (5, 4, 2) and dist.logits.shape == (5, 4)
        else:
            assert dist.mean.shape == (5, 2)
            assert np.all(np.abs(dist.mean) <= 1.0)
        # product and MLP start near init_action_std
        if arch in ("mlp", "product"):
            np.testing.assert_allclose(dist.std, 0.3, rtol=0.2)


def test_lstm_unroll_matches_stepping_with_resets():
    n = _tiny("lstm")
    params = n.init(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    proprio = jnp.array(rng.normal(size=(6, 2, 3)), jnp.float32)
    z = jnp.array(rng.normal(size=(6, 2, 4)), jnp.float32)
    first = jnp.array([[1, 0], [0, 0], [0, 1], [0, 0], [1, 0], [0, 0]], jnp.float32)
    carry0 = tuple(jnp.ones((2, n.lstm_size)) for _ in range(2))
    unrolled = n.low_level_unroll(params, proprio, z, first, carry0)
    carry = carry0
    for t in range(6):
        carry = nw.reset_carry(carry, first[t])
        dist, carry = n.low_level_step(params, proprio[t], z[t], carry)
        np.testing.assert_allclose(unrolled.mean[t], dist.mean, atol=1e-5)
    # The reset matters: without it the output at t=2 for env 1 differs.
    d_noreset, _ = n.low_level_step(params, proprio[2], z[2], carry0)
    assert not np.allclose(d_noreset.mean[1], unrolled.mean[2, 1])


def test_value_heads_and_clip_one_hot():
    n = _tiny("mlp")
    params = n.init(jax.random.PRNGKey(0))
    obs = {
        "proprio": jnp.zeros((4, 3)),
        "reference": jnp.zeros((4, 4)),
        "clip_id": jax.nn.one_hot(jnp.arange(4) % 3, 3),
    }
    v = n.value(params, "task", obs)
    assert v.shape == (4, 2)
    assert not np.allclose(v[0], v[1])  # the clip id changes the value
    np.testing.assert_allclose(v[0], v[3])  # same clip, same state
    idx = nw.make_networks(nw.NetworkConfig(width=16, latent_size=4), _spec(index=True))
    obs_idx = dict(obs, clip_id=jnp.arange(4)[:, None] % 3)
    np.testing.assert_allclose(idx.value(params, "task", obs_idx), v, atol=1e-6)


def test_config_validation():
    with pytest.raises(OptionError, match="architecture"):
        nw.NetworkConfig(architecture="transformer")  # type: ignore[arg-type]
    with pytest.raises(OptionError, match="latent_size"):
        nw.NetworkConfig(latent_size=0)


def test_observation_statistics_merge_and_normalise():
    rng = np.random.default_rng(0)
    a = {"proprio": rng.normal(2.0, 3.0, size=(4, 5, 3)), "reference": rng.normal(size=(4, 5, 4))}
    b = {"proprio": rng.normal(-1.0, 0.5, size=(2, 5, 3)), "reference": rng.normal(size=(2, 5, 4))}
    stats = sp.init_obs_stats(TINY)
    x = jnp.asarray(a["proprio"], jnp.float32)
    np.testing.assert_allclose(
        sp.normalize_obs({"task": {**a, "proprio": x}}, stats, TINY)["task"]["proprio"], x
    )  # no data: identity
    stats = sp.update_obs_stats(sp.update_obs_stats(stats, {"task": a}, TINY), {"task": b}, TINY)
    both = np.concatenate([a["proprio"], b["proprio"]]).reshape(-1, 3)
    assert float(stats.counts["proprio"]) == 30
    np.testing.assert_allclose(stats.mean["proprio"], both.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats.m2["proprio"] / 30, both.var(0), rtol=1e-4)
    obs = {"task": {"proprio": jnp.asarray(both), "reference": jnp.zeros((30, 4))}}
    z = sp.normalize_obs(obs, stats, TINY)["task"]["proprio"]
    np.testing.assert_allclose(np.mean(z, 0), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.std(z, 0), 1.0, rtol=1e-4)


def test_one_value_head_and_a_value_blind_to_the_clip():
    """Figure 5's comparison: `value_heads='single'` gives one output; a clip id that no network
    reads (tracking's `value_clip_id=False`) leaves the value the same on every clip."""
    config = nw.NetworkConfig(width=16, latent_size=4, value_heads="single")
    n = nw.make_networks(config, TINY)
    params = n.init(jax.random.PRNGKey(0))
    obs = {
        "proprio": jnp.zeros((4, 3)),
        "reference": jnp.zeros((4, 4)),
        "clip_id": jax.nn.one_hot(jnp.arange(4) % 3, 3),
    }
    assert n.value(params, "task", obs).shape == (4, 1)
    groups = dict(TINY.tasks[0].groups, clip_id=ObsGroup((3,), ()))
    blind = nw.make_networks(
        nw.NetworkConfig(width=16, latent_size=4), sp.single_task_spec(2, ("a", "b"), groups)
    )
    v = blind.value(blind.init(jax.random.PRNGKey(0)), "task", obs)
    np.testing.assert_allclose(v[0], v[1])
    with pytest.raises(OptionError, match="value_heads"):
        nw.NetworkConfig(value_heads="both")  # type: ignore[arg-type]
