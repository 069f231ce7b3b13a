"""The pure losses of V-MPO and CoMic (paper sections 3 and 5.2; V-MPO: Song et al. 2020), over
shape-annotated arrays (`[T, B, ...]`: time-major unrolls of B environments; `K` reward terms):

- `lambda_returns`: per-term lambda-returns that bootstrap from the true last state of an episode
  that was truncated (time or clip end) and not from one that terminated (failure).
- `value_loss`: one value head per reward term (section 5.2), their sum is the value.
- `vmpo_policy_loss`: `rlax.vmpo_loss` with learned Lagrange multipliers: the temperature of the
  E-step over the top-k advantages, and the M-step KL bounds on the mean and covariance; for the
  `mixture` low level a third bound on the mixture weights (on-policy RHPO).
- `latent_kl_loss`: beta * KL(pi_HL(z | s, s_ref) || N(0, I)) (eq. 1).

`comic.agents.vmpo.agent_loss` composes them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import chex
import jax
import jax.numpy as jnp

from comic.agents import distributions as dists

if TYPE_CHECKING:
    from comic.agents.vmpo import VMPOConfig

_DUAL_FLOOR = 1e-8


class Duals(NamedTuple):
    """Unconstrained dual variables; softplus maps them to the positive multipliers."""

    temperature: chex.Array
    alpha_mean: chex.Array
    alpha_cov: chex.Array
    alpha_weights: chex.Array


def lambda_returns(
    rewards: chex.Array,
    next_values: chex.Array,
    terminated: chex.Array,
    truncated: chex.Array,
    discount: float,
    lambda_: float,
) -> chex.Array:
    """lambda-returns per reward term that respect episode boundaries inside the unroll.

    G_t = r_t + gamma (1 - term_t) [(1 - lambda c_t) V(s'_t) + lambda c_t G_{t+1}],
    c_t = 1 - (term_t or trunc_t), and G_T = V(s'_{T-1}) closes the unroll. So a truncated step
    bootstraps from the value of its true last state, a terminated step does not bootstrap, and a
    step inside an episode mixes one-step and longer returns.

    Args:
      rewards: [T, B, K] reward contributions.
      next_values: [T, B, K] V(s'_t), the value of the state each action led to (next_obs).
      terminated: [T, B] 0/1.
      truncated: [T, B] 0/1.
      discount: gamma.
      lambda_: lambda in [0, 1].
    Returns:
      [T, B, K] returns (no gradient flows into next_values).
    """
    chex.assert_rank([rewards, next_values, terminated, truncated], [3, 3, 2, 2])
    chex.assert_equal_shape([rewards, next_values])
    chex.assert_equal_shape([terminated, truncated])
    chex.assert_equal_shape_prefix([rewards, terminated], 2)
    next_values = jax.lax.stop_gradient(next_values)
    term = terminated.astype(rewards.dtype)[..., None]
    cont = (1.0 - jnp.maximum(terminated, truncated).astype(rewards.dtype))[..., None]

    def body(g_next: chex.Array, xs: tuple[chex.Array, ...]) -> tuple[chex.Array, chex.Array]:
        r, v, te, c = xs
        g = r + discount * (1.0 - te) * ((1.0 - lambda_ * c) * v + lambda_ * c * g_next)
        return g, g

    _, returns = jax.lax.scan(
        body, next_values[-1], (rewards, next_values, term, cont), reverse=True
    )
    return returns


def value_loss(values: chex.Array, returns: chex.Array) -> tuple[chex.Array, chex.Array]:
    """Squared error of each term's value head: values, returns [T, B, K] ->
    (0.5 * mean over [T, B] of the sum over K, per-term losses [K])."""
    chex.assert_equal_shape([values, returns])
    err = 0.5 * (jax.lax.stop_gradient(returns) - values) ** 2
    per_term = jnp.mean(err, axis=(0, 1))
    return jnp.sum(per_term), per_term


def latent_kl_loss(posterior: dists.Gaussian, beta: float) -> tuple[chex.Array, chex.Array]:
    """beta * E[KL(pi_HL(z | s, s_ref) || N(0, I))] (eq. 1), posterior [T, B, D] ->
    (loss, mean KL), the expectation taken as the mean over [T, B]."""
    kl = dists.standard_normal_kl(posterior)
    mean_kl = jnp.mean(kl)
    return beta * mean_kl, mean_kl


class PolicyLossOutputs(NamedTuple):
    """Parts of the V-MPO policy loss (scalars)."""

    policy_loss: chex.Array
    temperature_loss: chex.Array
    kl_penalty_loss: chex.Array
    dual_kl_loss: chex.Array
    num_top_k: chex.Array
    normalized_weights: chex.Array
    """[T, B] E-step weights (zero outside the top k)."""


def dual_values(duals: Duals, min_alpha: float = 0.0) -> Duals:
    """Positive multipliers from the unconstrained duals: softplus, the KL multipliers at least
    `min_alpha`."""
    t, *alphas = (jax.nn.softplus(x) + _DUAL_FLOOR for x in duals)
    return Duals(t, *(a + min_alpha for a in alphas))


def vmpo_policy_loss(
    log_probs: chex.Array,
    advantages: chex.Array,
    kl: dists.DecoupledKL,
    duals: Duals,
    config: VMPOConfig,
    constrain_weights: bool,
) -> tuple[chex.Array, PolicyLossOutputs]:
    """The V-MPO policy loss via `rlax.vmpo_loss`.

    E-step: keep the top-k advantages, weight them by softmax(A / eta) and fit the temperature eta
    to the bound epsilon_temperature. M-step: maximise the weighted log-likelihood under the
    decoupled KL bounds (mean, covariance and, for the mixture, weights), each with its own
    Lagrange multiplier alpha.

    Args:
      log_probs: [T, B] log pi_theta(a_t | s_t, z_t) of the taken actions.
      advantages: [T, B] G_t - V(s_t) (summed over terms; no gradient).
      kl: decoupled KL(pi_target || pi_theta), fields [T, B].
      duals: unconstrained duals (scalars).
      config: the bounds.
      constrain_weights: add the mixture-weight bound (mixture low level).
    Returns:
      (scalar loss: mean of rlax's per-example loss, its parts).
    """
    # Imported here: rlax brings distrax and TensorFlow Probability (seconds of import), which
    # only the learner needs, not an actor process that only acts.
    import rlax

    chex.assert_equal_shape([log_probs, advantages, kl.mean, kl.cov, kl.weights])
    chex.assert_rank(log_probs, 2)
    # rlax receives the multipliers already positive (its projection is the identity), so the KL
    # multipliers can have a floor the temperature has not
    values = dual_values(duals, config.min_alpha)
    penalty = lambda alpha, eps: rlax.LagrangePenalty(alpha=alpha, epsilon=jnp.float32(eps))  # noqa: E731
    constraints = [
        (kl.mean, penalty(values.alpha_mean, config.epsilon_mean)),
        (kl.cov, penalty(values.alpha_cov, config.epsilon_cov)),
    ]
    if constrain_weights:
        constraints.append((kl.weights, penalty(values.alpha_weights, config.epsilon_weights)))
    loss, out = rlax.vmpo_loss(
        sample_log_probs=log_probs,
        advantages=jax.lax.stop_gradient(advantages),
        temperature_constraint=penalty(values.temperature, config.epsilon_temperature),
        kl_constraints=constraints,
        projection_operator=lambda x: x,
        top_k_fraction=config.top_k_fraction,
    )
    return jnp.mean(loss), PolicyLossOutputs(
        policy_loss=jnp.mean(out.policy_loss),
        temperature_loss=jnp.mean(out.temperature_loss),
        kl_penalty_loss=jnp.mean(out.kl_loss),
        dual_kl_loss=jnp.mean(out.alpha_loss),
        num_top_k=out.num_samples,
        normalized_weights=out.normalized_weights,
    )
