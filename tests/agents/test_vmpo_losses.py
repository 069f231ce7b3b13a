"""V-MPO losses against hand-worked numbers: top-k E-step, temperature and KL duals, beta-KL,
lambda-returns with termination vs truncation, per-term value loss."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from comic.agents import distributions as d
from comic.agents import losses, vmpo
from comic.errors import OptionError


def _raw(x: float) -> jnp.ndarray:
    return jnp.float32(math.log(math.expm1(x)))  # softplus^-1


def _duals(temperature=1.0, alpha=5.0) -> losses.Duals:
    return losses.Duals(_raw(temperature), _raw(alpha), _raw(alpha), _raw(alpha))


def _zero_kl(shape):
    z = jnp.zeros(shape)
    return d.DecoupledKL(z, z, z)


CFG = vmpo.VMPOConfig(
    top_k_fraction=0.5, epsilon_temperature=0.1, epsilon_mean=0.01, epsilon_cov=0.001
)


def test_top_k_selection_and_weights():
    adv = jnp.array([[1.0, 5.0], [3.0, 2.0]])  # [T=2, B=2]; top half = {5, 3}
    logp = jnp.array([[-1.0, -2.0], [-3.0, -4.0]])
    loss, out = losses.vmpo_policy_loss(logp, adv, _zero_kl((2, 2)), _duals(1.0), CFG, False)
    w5 = 1.0 / (1.0 + math.exp(-2.0))  # e^5 / (e^5 + e^3)
    np.testing.assert_allclose(out.normalized_weights, [[0.0, w5], [1.0 - w5, 0.0]], atol=1e-6)
    assert float(out.num_top_k) == pytest.approx(2.0)
    # M-step: -sum w log pi = -(w5 * -2 + (1 - w5) * -3)
    assert float(out.policy_loss) == pytest.approx(2.0 * w5 + 3.0 * (1.0 - w5), abs=1e-5)


def test_temperature_dual_loss_value_and_direction():
    adv = jnp.array([[1.0, 5.0], [3.0, 2.0]])
    logp = jnp.zeros((2, 2))
    _, out = losses.vmpo_policy_loss(logp, adv, _zero_kl((2, 2)), _duals(2.0), CFG, False)
    # eta (eps + log mean_{top-k} exp(A / eta)) with eta = 2 over {5, 3}
    expected = 2.0 * (0.1 + math.log((math.exp(2.5) + math.exp(1.5)) / 2.0))
    assert float(out.temperature_loss) == pytest.approx(expected, abs=1e-5)

    def temp_loss(raw_t):
        duals = _duals(2.0)._replace(temperature=raw_t)
        return losses.vmpo_policy_loss(logp, adv, _zero_kl((2, 2)), duals, CFG, False)[
            1
        ].temperature_loss

    # d/d eta of eta*eps + eta*log mean exp(A/eta) = eps + log mean exp(A/eta) - E_w[A]/eta
    w = math.exp(2.5) / (math.exp(2.5) + math.exp(1.5))
    d_eta = 0.1 + math.log((math.exp(2.5) + math.exp(1.5)) / 2) - (w * 5 + (1 - w) * 3) / 2.0
    d_raw = d_eta * jax.nn.sigmoid(_raw(2.0))  # chain rule through softplus
    assert float(jax.grad(temp_loss)(_raw(2.0))) == pytest.approx(float(d_raw), rel=1e-4)


def test_kl_dual_losses_hand():
    adv = jnp.zeros((1, 4))
    kl_mean = jnp.array([[0.02, 0.04, 0.0, 0.02]])  # mean 0.02 > eps_mean 0.01
    kl_cov = jnp.array([[0.0, 0.0, 0.0, 0.0004]])  # mean 1e-4 < eps_cov 1e-3
    kl = d.DecoupledKL(kl_mean, kl_cov, jnp.zeros((1, 4)))
    _, out = losses.vmpo_policy_loss(jnp.zeros((1, 4)), adv, kl, _duals(1.0, 5.0), CFG, False)
    # penalty: alpha * mean KL summed over constraints; dual: alpha * (eps - mean KL)
    assert float(out.kl_penalty_loss) == pytest.approx(5.0 * (0.02 + 1e-4), rel=1e-4)
    assert float(out.dual_kl_loss) == pytest.approx(
        5.0 * (0.01 - 0.02) + 5.0 * (0.001 - 1e-4), rel=1e-4
    )

    def dual_loss(duals):
        return losses.vmpo_policy_loss(jnp.zeros((1, 4)), adv, kl, duals, CFG, False)[0]

    g = jax.grad(dual_loss)(_duals(1.0, 5.0))
    assert float(g.alpha_mean) < 0  # KL above its bound: descent raises alpha_mean
    assert float(g.alpha_cov) > 0  # KL below its bound: descent lowers alpha_cov
    assert float(g.alpha_weights) == 0.0  # no mixture-weight constraint requested
    g = jax.grad(lambda du: losses.vmpo_policy_loss(jnp.zeros((1, 4)), adv, kl, du, CFG, True)[0])(
        _duals()
    )
    assert float(g.alpha_weights) > 0  # weights KL 0 < eps_weights


def test_kl_penalty_pulls_policy_not_alpha():
    """The penalty term's gradient reaches the KL (policy) with the alpha held constant."""

    def loss(kl_m):
        kl = d.DecoupledKL(kl_m, jnp.zeros((1, 2)), jnp.zeros((1, 2)))
        return losses.vmpo_policy_loss(
            jnp.zeros((1, 2)), jnp.zeros((1, 2)), kl, _duals(1.0, 3.0), CFG, False
        )[0]

    g = jax.grad(loss)(jnp.array([[0.1, 0.3]]))
    np.testing.assert_allclose(g, [[1.5, 1.5]], rtol=1e-4)  # alpha / N per example


def test_latent_kl_loss_hand():
    post = d.Gaussian(
        jnp.array([[[1.0, 0.0]], [[0.0, 0.0]]]), jnp.array([[[1.0, 0.5]], [[1.0, 1.0]]])
    )
    loss, mean_kl = losses.latent_kl_loss(post, beta=1e-2)  # [T=2, B=1, D=2]
    kl0 = 0.5 * (1.0 + 0.25 - 1.0 - math.log(0.25))  # 0.818147, the second step is the prior: 0
    assert float(mean_kl) == pytest.approx(kl0 / 2, abs=1e-6)
    assert float(loss) == pytest.approx(1e-2 * kl0 / 2, abs=1e-8)


def _returns(term, trunc, lam, gamma=0.5):
    r = jnp.ones((3, 1, 1))
    v = jnp.array([10.0, 20.0, 30.0]).reshape(3, 1, 1)
    t = jnp.array(term, jnp.float32).reshape(3, 1)
    u = jnp.array(trunc, jnp.float32).reshape(3, 1)
    return np.asarray(losses.lambda_returns(r, v, t, u, gamma, lam))[:, 0, 0]


def test_returns_no_boundary():
    # lambda 1: G2 = 1 + .5*30 = 16, G1 = 1 + .5*16 = 9, G0 = 1 + .5*9 = 5.5
    np.testing.assert_allclose(_returns([0, 0, 0], [0, 0, 0], 1.0), [5.5, 9.0, 16.0])
    # lambda 0: one-step targets r + gamma V(s')
    np.testing.assert_allclose(_returns([0, 0, 0], [0, 0, 0], 0.0), [6.0, 11.0, 16.0])
    # lambda .5: G1 = 1 + .5 (.5*20 + .5*16) = 10, G0 = 1 + .5 (.5*10 + .5*10) = 6
    np.testing.assert_allclose(_returns([0, 0, 0], [0, 0, 0], 0.5), [6.0, 10.0, 16.0])


def test_returns_termination_cuts_bootstrap():
    # terminated after t=1: G1 = 1 (no bootstrap), G0 = 1 + .5 * 1; t=2 is a new episode
    np.testing.assert_allclose(_returns([0, 1, 0], [0, 0, 0], 1.0), [1.5, 1.0, 16.0])


def test_returns_truncation_bootstraps_from_final_state():
    # truncated after t=1: G1 = 1 + .5 * V(final s'_1) = 11, G0 = 1 + .5 * 11
    np.testing.assert_allclose(_returns([0, 0, 0], [0, 1, 0], 1.0), [6.5, 11.0, 16.0])
    # lambda .5: G0 = 1 + .5 (.5 * V(s'_0) + .5 * G1) = 1 + .5 (5 + 5.5) = 6.25
    np.testing.assert_allclose(_returns([0, 0, 0], [0, 1, 0], 0.5), [6.25, 11.0, 16.0])


def test_returns_per_term_independent():
    r = jnp.stack([jnp.ones((3, 2)), 2 * jnp.ones((3, 2))], axis=-1)  # [T=3, B=2, K=2]
    v = jnp.zeros((3, 2, 2))
    z = jnp.zeros((3, 2))
    g = losses.lambda_returns(r, v, z, z, 1.0, 1.0)
    np.testing.assert_allclose(g[0], [[3.0, 6.0], [3.0, 6.0]])


def test_value_loss_per_term():
    values = jnp.zeros((2, 1, 2))
    returns = jnp.array([[[1.0, 2.0]], [[3.0, 0.0]]])
    total, per_term = losses.value_loss(values, returns)
    np.testing.assert_allclose(per_term, [0.5 * (1 + 9) / 2, 0.5 * 4 / 2])
    assert float(total) == pytest.approx(2.5 + 1.0)


def test_config_validation():
    with pytest.raises(OptionError, match="top_k_fraction"):
        vmpo.VMPOConfig(top_k_fraction=0.0)
    with pytest.raises(OptionError, match="discount"):
        vmpo.VMPOConfig(discount=1.5)


def test_imitation_weight_decays_linearly_to_zero():
    cfg = vmpo.VMPOConfig(imitation_weight=2.0, imitation_updates=100)
    assert [float(cfg.imitation_weight_at(s)) for s in (0, 25, 100, 400)] == [2.0, 1.5, 0.0, 0.0]
    never = vmpo.VMPOConfig(imitation_weight=0.5, imitation_updates=0)
    assert float(never.imitation_weight_at(10**6)) == 0.5
    with pytest.raises(OptionError, match="imitation_weight"):
        vmpo.VMPOConfig(imitation_weight=-1.0)
    with pytest.raises(OptionError, match="imitation_updates"):
        vmpo.VMPOConfig(imitation_updates=-1)


def test_imitation_loss_is_the_squared_distance_of_the_mode_to_the_teacher():
    from comic.agents import networks as nw
    from comic.agents import spec as spec_mod
    from comic.tasks.types import HIGH, LEARNER, LOW, VALUE, ObsGroup

    groups = {
        "proprio": ObsGroup((3,), (HIGH, LOW, VALUE), normalize=True),
        "reference": ObsGroup((4,), (HIGH, VALUE), normalize=True),
        "reference_action": ObsGroup((2,), (LEARNER,)),
    }
    spec = spec_mod.single_task_spec(2, ("a", "b"), groups)
    n = nw.make_networks(nw.NetworkConfig(width=16, latent_size=4), spec)
    params = n.init(jax.random.PRNGKey(0))
    t, b = 3, 2
    rng = np.random.default_rng(0)
    obs = {
        "proprio": jnp.asarray(rng.normal(size=(t, b, 3)), jnp.float32),
        "reference": jnp.asarray(rng.normal(size=(t, b, 4)), jnp.float32),
    }
    teacher = jnp.asarray(rng.uniform(-1, 1, size=(t, b, 2)), jnp.float32)
    zeros = jnp.zeros((t, b))
    traj = vmpo.Trajectory(
        obs={"task": obs | {"reference_action": teacher}},
        next_obs={"task": obs},
        reward_terms={"task": jnp.ones((t, b, 2))},
        terminated={"task": zeros},
        truncated={"task": zeros},
        action=jnp.zeros((t, b, 2)),
        latent_noise=jnp.zeros((t, b, 4)),  # z is the encoder mean
        latent=jnp.zeros((t, b, 4)),
        first=zeros.at[0].set(1.0),
        carry=(),
    )
    cfg = vmpo.VMPOConfig()
    duals = {"task": _duals()}
    z = n.encode(params, "task", obs).mean
    mean = n.low_level_unroll(params, obs["proprio"], z, traj.first, ()).mean
    expected = np.mean(np.sum((np.asarray(mean) - np.asarray(teacher)) ** 2, axis=-1))
    loss0, diag = vmpo.agent_loss(params, duals, params, traj, n, cfg, 0.0)
    loss3, _ = vmpo.agent_loss(params, duals, params, traj, n, cfg, 3.0)
    assert float(diag.imitation_loss) == pytest.approx(expected, rel=1e-5)
    assert float(loss3 - loss0) == pytest.approx(3.0 * expected, rel=1e-4)
    no_teacher = traj._replace(obs={"task": obs})
    _, diag = vmpo.agent_loss(params, duals, params, no_teacher, n, cfg, 3.0)
    assert np.isnan(diag.imitation_loss)


def test_dual_update_moves_each_multiplier_toward_its_bound_by_hand():
    """One step of the dual optimiser (Adam, whose first step is lr * sign(gradient)) on the
    unconstrained duals: the mean's KL above its bound raises alpha_mean to softplus(x + lr), the
    covariance's under its bound lowers alpha_cov to softplus(x - lr)."""
    from comic.agents.learner import make_optimizers

    cfg = vmpo.VMPOConfig(epsilon_mean=0.01, epsilon_cov=1e-3, dual_learning_rate=0.1)
    kl = d.DecoupledKL(jnp.full((1, 4), 0.03), jnp.full((1, 4), 1e-4), jnp.zeros((1, 4)))
    adv = jnp.zeros((1, 4))

    def loss(duals):
        return losses.vmpo_policy_loss(jnp.zeros((1, 4)), adv, kl, duals, cfg, False)[0]

    duals = _duals(1.0, 2.0)
    _, dual_opt = make_optimizers(cfg)
    updates, _ = dual_opt.update(jax.grad(loss)(duals), dual_opt.init(duals), duals)
    after = losses.dual_values(jax.tree_util.tree_map(lambda x, u: x + u, duals, updates))
    softplus = lambda x: math.log1p(math.exp(x))  # noqa: E731
    assert float(after.alpha_mean) == pytest.approx(softplus(float(duals.alpha_mean) + 0.1), 1e-5)
    assert float(after.alpha_cov) == pytest.approx(softplus(float(duals.alpha_cov) - 0.1), 1e-5)
    assert float(after.alpha_weights) == pytest.approx(2.0, 1e-5)  # unconstrained: no gradient


@pytest.mark.parametrize("value_lr", [None, 1e-2])
@pytest.mark.parametrize("train_low_level", [True, False])
def test_value_heads_step_at_their_own_learning_rate(value_lr, train_low_level):
    """Adam's first step is lr per parameter: the policy's levels move by `learning_rate`, the
    value heads by `value_learning_rate` (or `learning_rate`), a frozen low level not at all."""
    from comic.agents.learner import make_optimizers

    cfg = vmpo.VMPOConfig(learning_rate=1e-3, value_learning_rate=value_lr)
    params = {
        "high_level": {"t": jnp.ones(3)},
        "low_level": jnp.ones(2),
        "value": {"t": jnp.ones(2)},
    }
    opt, _ = make_optimizers(cfg, train_low_level)
    grads = jax.tree_util.tree_map(jnp.ones_like, params)
    step, _ = opt.update(grads, opt.init(params), params)
    np.testing.assert_allclose(step["high_level"]["t"], -1e-3, rtol=1e-4)
    np.testing.assert_allclose(step["low_level"], -1e-3 if train_low_level else 0.0, rtol=1e-4)
    np.testing.assert_allclose(step["value"]["t"], -(value_lr or 1e-3), rtol=1e-4)
    with pytest.raises(OptionError, match="value_learning_rate"):
        vmpo.VMPOConfig(value_learning_rate=0.0)


def test_min_alpha_floors_the_kl_multipliers_not_the_temperature():
    """softplus(dual) + min_alpha for each KL multiplier: the penalty is (alpha + floor) * KL."""
    cfg = vmpo.VMPOConfig(epsilon_mean=0.01, epsilon_cov=1e-3, min_alpha=0.5)
    kl = d.DecoupledKL(jnp.full((1, 2), 0.02), jnp.full((1, 2), 1e-4), jnp.zeros((1, 2)))
    duals = _duals(temperature=2.0, alpha=1.0)
    _, out = losses.vmpo_policy_loss(jnp.zeros((1, 2)), jnp.zeros((1, 2)), kl, duals, cfg, False)
    assert float(out.kl_penalty_loss) == pytest.approx(1.5 * (0.02 + 1e-4), rel=1e-4)
    values = losses.dual_values(duals, cfg.min_alpha)
    assert float(values.temperature) == pytest.approx(2.0, rel=1e-5)
    assert float(values.alpha_mean) == pytest.approx(1.5, rel=1e-5)
