"""The V-MPO learner of CoMic (paper section 3 and 5.2; V-MPO: Song et al. 2020).

Pure loss functions over shape-annotated arrays (`[T, B, ...]`: time-major unrolls of B
environments; `K` reward terms; `A` actions; `D` latent size), composed by `agent_loss` and applied
by a jitted `update` on a `TrainState` pytree:

- `lambda_returns`: per-term lambda-returns that bootstrap from the true last state of an episode
  that was truncated (time or clip end) and not from one that terminated (failure).
- `value_loss`: one value head per reward term (section 5.2), their sum is the value.
- `vmpo_policy_loss`: `rlax.vmpo_loss` with learned Lagrange multipliers: the temperature of the
  E-step over the top-k advantages, and the M-step KL bounds on the mean and covariance; for the
  `mixture` low level a third bound on the mixture weights (on-policy RHPO).
- `latent_kl_loss`: beta * KL(pi_HL(z | s, s_ref) || N(0, I)) (eq. 1).
- for the `product` low level, an extra fixed-weight KL(pi_target || pi) regulariser (section 3).
- an imitation loss (our addition, not the paper's; weight 0 turns it off): the squared distance of
  the policy's mode to a teacher action the task observes, PD position targets toward the
  reference pose a few frames ahead; its weight decays to 0, and V-MPO alone takes it from there.

The policy pi(a | s, s_ref) marginalises z; we follow the reparameterised route: the actor draws
z = mu + sigma * eps and stores eps, the learner rebuilds z from eps under the online (gradient) and
the target (constraint) encoder, so the V-MPO log-likelihood trains encoder and low level together.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import rlax

from comic.agents import distributions as dists
from comic.agents.networks import (
    Carry,
    Networks,
    ObsStats,
    Params,
    concat_rows,
    init_obs_stats,
    normalize_obs,
    split_rows,
    stats_key,
    update_obs_stats,
)
from comic.tasks.types import LOW

_DUAL_FLOOR = 1e-8


def _softplus_inverse(y: float) -> float:
    return float(jnp.log(jnp.expm1(y)))


@dataclass(frozen=True)
class VMPOConfig:
    """Hyperparameters of the V-MPO learner.

    The defaults suit one learner step per small [8, 64] batch on CPU. On the deepmimic data (cpu
    preset, one core, 10-minute trials) progress per environment step followed the number of
    target syncs: [32, 64] batches with a target period of 5 learnt at half the speed of [8, 64]
    with 3 or [4, 64] with 2-5; 16 gradient steps per batch or 4x wider KL bounds did not help, and
    a target period of 1 (no active KL bound) collapsed. Earlier, lr 3e-4, bounds (0.01, 1e-4) and a
    target period of 10 did not move in 430k steps. Paper-scale batches may want V-MPO's values.
    """

    discount: float = 0.99
    """Discount gamma per control step."""
    lambda_: float = 0.95
    """lambda of the lambda-returns (1.0 gives n-step returns to the end of the unroll)."""
    top_k_fraction: float = 0.5
    """Fraction of the samples with the highest advantages that the E-step keeps."""
    epsilon_temperature: float = 0.1
    """Bound epsilon_eta of the E-step temperature dual."""
    epsilon_mean: float = 0.05
    """KL bound on the policy mean(s) against the target network (summed over actions)."""
    epsilon_cov: float = 1e-3
    """KL bound on the policy covariance(s) against the target network (summed over actions)."""
    epsilon_weights: float = 0.01
    """KL bound on the mixture weights (mixture low level only: the RHPO constraint)."""
    beta: float = 1e-4
    """Weight of the KL of the latent to N(0, I) (eq. 1)."""
    product_kl_weight: float = 0.1
    """Weight of the fixed KL(pi_target || pi) regulariser of the product low level."""
    value_loss_weight: float = 0.5
    """Weight of the value loss against the policy loss."""
    init_temperature: float = 1.0
    """Initial temperature eta."""
    init_alpha: float = 5.0
    """Initial KL multipliers alpha."""
    learning_rate: float = 1e-3
    """Adam step size of the networks."""
    dual_learning_rate: float = 1e-2
    """Adam step size of the dual variables (temperature and KL multipliers)."""
    max_grad_norm: float = 40.0
    """Global gradient-norm clip of the network gradients."""
    target_period: int = 3
    """Learner steps (batches) between copies of the online parameters into the target network."""
    epochs: int = 1
    """Passes over each batch; with `minibatches`, the gradient steps taken per batch are
    epochs * minibatches (more learning per environment step, as on-policy methods on a CPU want)."""
    minibatches: int = 1
    """Minibatches per pass, split along the environments (whole unrolls stay together)."""
    imitation_weight: float = 1.0
    """Weight of the imitation loss: the squared distance (summed over actions) of the policy's
    mode to the task's 'reference_action' observation, a PD teacher that puts every position
    target at the reference joint angle two frames ahead, with feedback on the current joint
    error (`TrackingConfig.reference_action`). Tasks without that observation (the toy task)
    learn by V-MPO alone, as does a weight of 0 (the paper's recipe). On the deepmimic data the
    teacher alone tracks 66% of the whole clips (57% without feedback), more than either V-MPO or
    PPO reached in an hour from scratch (BENCHMARKS.md)."""
    imitation_updates: int = 10_000
    """Learner steps over which the imitation weight decays linearly to 0, leaving the reward to
    improve on the teacher (0: it never decays). 10,000 steps of [8, 64] batches are 5.1M
    environment steps."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.discount <= 1.0:
            raise ValueError(f"discount must be in [0, 1], got {self.discount}")
        if not 0.0 <= self.lambda_ <= 1.0:
            raise ValueError(f"lambda_ must be in [0, 1], got {self.lambda_}")
        if not 0.0 < self.top_k_fraction <= 1.0:
            raise ValueError(f"top_k_fraction must be in (0, 1], got {self.top_k_fraction}")
        for name in (
            "epsilon_temperature",
            "epsilon_mean",
            "epsilon_cov",
            "epsilon_weights",
            "init_temperature",
            "init_alpha",
            "learning_rate",
            "dual_learning_rate",
            "max_grad_norm",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("beta", "product_kl_weight", "value_loss_weight", "imitation_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("target_period", "epochs", "minibatches"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.imitation_updates < 0:
            raise ValueError(f"imitation_updates must be >= 0, got {self.imitation_updates}")

    def imitation_weight_at(self, step: chex.Array) -> chex.Array:
        """The imitation weight after `step` learner steps (linear decay, see `imitation_updates`)."""
        if self.imitation_updates == 0:
            return jnp.float32(self.imitation_weight)
        left = 1.0 - jnp.asarray(step, jnp.float32) / self.imitation_updates
        return self.imitation_weight * jnp.clip(left, 0.0, 1.0)


class Trajectory(NamedTuple):
    """An unroll of T steps in B environments, as the actor records it. The rows of the batch are
    the tasks' rows, task after task (`AgentSpec.tasks`); per-task fields are keyed by task name."""

    obs: dict[str, dict[str, chex.Array]]
    """Task -> group -> [T, B_k, size] observation before each action (flattened groups)."""
    next_obs: dict[str, dict[str, chex.Array]]
    """Task -> group -> [T, B_k, size] the state each action led to: the episode's last
    observation where it ended (the task's `final_obs`), otherwise obs[t + 1]; no learner groups."""
    reward_terms: dict[str, chex.Array]
    """Task -> [T, B_k, K_k] each term's contribution to the reward (they sum to the reward)."""
    terminated: dict[str, chex.Array]
    """Task -> [T, B_k] float 0/1: the episode failed after this step (no bootstrap)."""
    truncated: dict[str, chex.Array]
    """Task -> [T, B_k] float 0/1: the episode was cut after this step (bootstrap from next_obs)."""
    action: chex.Array
    """[T, B, A] the sampled (unclipped) action."""
    latent_noise: chex.Array
    """[T, B, D] eps with z = mu + sigma * eps."""
    latent: chex.Array
    """[T, B, D] the z the action was sampled from (the high level's action, when only it learns)."""
    first: chex.Array
    """[T, B] float 0/1: obs[t] starts an episode (the LSTM state resets there)."""
    carry: Carry
    """Recurrent state of the low level before step 0, [B, H] leaves (() if feed-forward)."""


class Duals(NamedTuple):
    """Unconstrained dual variables; softplus maps them to the positive multipliers."""

    temperature: chex.Array
    alpha_mean: chex.Array
    alpha_cov: chex.Array
    alpha_weights: chex.Array


class TrainState(NamedTuple):
    """Everything the learner updates, as one pytree (checkpointed whole)."""

    params: Params
    target_params: Params
    duals: dict[str, Duals]
    """Per task: the V-MPO multipliers of its own E- and M-steps."""
    opt_state: optax.OptState
    dual_opt_state: optax.OptState
    step: chex.Array
    """Learner steps taken (int32 scalar)."""
    obs_stats: ObsStats
    """Running observation statistics (the actor normalises with them too)."""


class Diagnostics(NamedTuple):
    """Scalars logged after each update."""

    loss: chex.Array
    policy_loss: chex.Array
    temperature_loss: chex.Array
    kl_penalty_loss: chex.Array
    dual_kl_loss: chex.Array
    value_loss: chex.Array
    latent_kl: chex.Array
    product_kl: chex.Array
    imitation_loss: chex.Array
    """Squared distance of the policy's mode to the reference action (NaN without a teacher)."""
    temperature: chex.Array
    alpha_mean: chex.Array
    alpha_cov: chex.Array
    alpha_weights: chex.Array
    kl_mean: chex.Array
    kl_cov: chex.Array
    kl_weights: chex.Array
    advantage_mean: chex.Array
    advantage_std: chex.Array
    return_mean: chex.Array
    value_mean: chex.Array
    explained_variance: chex.Array
    entropy: chex.Array
    num_top_k: chex.Array
    grad_norm: chex.Array


# ---------------------------------------------------------------------------------------------
# Pure loss functions.
# ---------------------------------------------------------------------------------------------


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


def dual_values(duals: Duals) -> Duals:
    """Positive multipliers from the unconstrained duals (softplus)."""
    return Duals(*(jax.nn.softplus(x) + _DUAL_FLOOR for x in duals))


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
    chex.assert_equal_shape([log_probs, advantages, kl.mean, kl.cov, kl.weights])
    chex.assert_rank(log_probs, 2)
    penalty = lambda alpha, eps: rlax.LagrangePenalty(alpha=alpha, epsilon=jnp.float32(eps))  # noqa: E731
    constraints = [
        (kl.mean, penalty(duals.alpha_mean, config.epsilon_mean)),
        (kl.cov, penalty(duals.alpha_cov, config.epsilon_cov)),
    ]
    if constrain_weights:
        constraints.append((kl.weights, penalty(duals.alpha_weights, config.epsilon_weights)))
    loss, out = rlax.vmpo_loss(
        sample_log_probs=log_probs,
        advantages=jax.lax.stop_gradient(advantages),
        temperature_constraint=penalty(duals.temperature, config.epsilon_temperature),
        kl_constraints=constraints,
        projection_operator=lambda x: jax.nn.softplus(x) + _DUAL_FLOOR,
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


# ---------------------------------------------------------------------------------------------
# The agent's loss and the jitted update.
# ---------------------------------------------------------------------------------------------


class _TaskLoss(NamedTuple):
    """One task's part of the loss, before the policy loss."""

    value_loss: chex.Array
    advantages: chex.Array
    """[T, B_k]"""
    returns: chex.Array
    """[T, B_k, K]"""
    values: chex.Array
    posterior: dists.Gaussian
    target_posterior: dists.Gaussian
    latent_kl_loss: chex.Array
    latent_kl: chex.Array


def _task_loss(
    params: Params,
    target_params: Params,
    traj: Trajectory,
    name: str,
    networks: Networks,
    config: VMPOConfig,
) -> _TaskLoss:
    """Values, per-term returns, advantages and the high level's posterior of task `name`."""
    obs = traj.obs[name]
    values = networks.value(params, name, obs)  # [T, B, K]
    next_values = networks.value(params, name, traj.next_obs[name])
    returns = lambda_returns(
        traj.reward_terms[name],
        next_values,
        traj.terminated[name],
        traj.truncated[name],
        config.discount,
        config.lambda_,
    )
    v_loss, _ = value_loss(values, returns)
    posterior = networks.encode(params, name, obs)  # [T, B, D]
    kl_loss, kl = latent_kl_loss(posterior, config.beta)
    return _TaskLoss(
        value_loss=v_loss,
        advantages=jnp.sum(returns - values, axis=-1),
        returns=returns,
        values=values,
        posterior=posterior,
        target_posterior=networks.encode(target_params, name, obs),
        latent_kl_loss=kl_loss,
        latent_kl=kl,
    )


def _mean(xs: list[chex.Array]) -> chex.Array:
    """The mean over tasks (one task: its value as it is)."""
    return xs[0] if len(xs) == 1 else jnp.mean(jnp.stack(xs))


def agent_loss(
    params: Params,
    duals: dict[str, Duals],
    target_params: Params,
    traj: Trajectory,
    networks: Networks,
    config: VMPOConfig,
    imitation_weight: chex.Array | float = 0.0,
    train_low_level: bool = True,
) -> tuple[chex.Array, Diagnostics]:
    """Total loss of one unroll, summed over the batch's tasks: each task's V-MPO policy loss (its
    own E-step and multipliers) + value loss + beta-KL of its high level; the product KL
    regulariser of the low level; imitation_weight * the imitation loss where a task observes
    'reference_action'. `traj` holds observations already normalised (`normalize_obs`).

    `train_low_level=False` (a frozen low level): the policy V-MPO improves is the high level,
    whose action is z (`traj.latent`), and the low level is left out of the loss."""
    names = networks.spec.names
    arch = networks.config.architecture
    parts = [_task_loss(params, target_params, traj, n, networks, config) for n in names]
    rows = [traj.terminated[n].shape[1] for n in names]
    noise = split_rows(traj.latent_noise, rows, axis=1)
    if train_low_level:
        z = concat_rows(
            [p.posterior.mean + p.posterior.std * e for p, e in zip(parts, noise, strict=True)], 1
        )
        z_target = concat_rows(
            [
                p.target_posterior.mean + p.target_posterior.std * e
                for p, e in zip(parts, noise, strict=True)
            ],
            1,
        )
        low = concat_rows([networks.inputs(n, LOW, traj.obs[n]) for n in names], 1)
        dist = networks.low_level_unroll(params, low, z, traj.first, traj.carry)
        target_dist = jax.lax.stop_gradient(
            networks.low_level_unroll(target_params, low, z_target, traj.first, traj.carry)
        )
        log_probs = split_rows(dists.log_prob(dist, traj.action), rows, axis=1)
        kl_all = dists.decoupled_kl(target_dist, dist)
        kls = [
            dists.DecoupledKL(*x)
            for x in zip(*(split_rows(f, rows, 1) for f in kl_all), strict=True)
        ]
        entropy = jnp.mean(dists.entropy_estimate(dist))
    else:
        taken = split_rows(traj.latent, rows, axis=1)
        log_probs = [dists.log_prob(p.posterior, x) for p, x in zip(parts, taken, strict=True)]
        kls = [
            dists.decoupled_kl(jax.lax.stop_gradient(p.target_posterior), p.posterior)
            for p in parts
        ]
        entropy = _mean([jnp.mean(dists.entropy_estimate(p.posterior)) for p in parts])

    loss = jnp.zeros(())
    policy: list[tuple[chex.Array, PolicyLossOutputs]] = []
    for n, p, lp, kl in zip(names, parts, log_probs, kls, strict=True):
        p_loss, p_out = vmpo_policy_loss(
            lp,
            p.advantages,
            kl,
            duals[n],
            config,
            constrain_weights=arch == "mixture" and train_low_level,
        )
        policy.append((p_loss, p_out))
        task_loss = p_loss + config.value_loss_weight * p.value_loss + p.latent_kl_loss
        loss = task_loss if len(names) == 1 else loss + task_loss
    if arch == "product" and train_low_level:
        assert isinstance(dist, dists.Gaussian) and isinstance(target_dist, dists.Gaussian)
        product_kl = jnp.mean(dists.gaussian_kl(target_dist, dist))
    else:
        product_kl = jnp.zeros(())
    loss = loss + config.product_kl_weight * product_kl
    imitation = jnp.full((), jnp.nan)
    if train_low_level:
        modes = split_rows(dists.mode(dist), rows, axis=1)
        teach = [(m, traj.obs[n]["reference_action"]) for n, m in zip(names, modes, strict=True)
                 if "reference_action" in traj.obs[n]]  # fmt: skip
        if teach:
            imitation = _mean([jnp.mean(jnp.sum((m - t) ** 2, axis=-1)) for m, t in teach])
            loss = loss + imitation_weight * imitation
    return loss, _diagnostics(loss, parts, policy, duals, kls, product_kl, imitation, entropy)


def _diagnostics(
    loss: chex.Array,
    parts: list[_TaskLoss],
    policy: list[tuple[chex.Array, PolicyLossOutputs]],
    duals: dict[str, Duals],
    kls: list[dists.DecoupledKL],
    product_kl: chex.Array,
    imitation: chex.Array,
    entropy: chex.Array,
) -> Diagnostics:
    """The logged scalars; figures of each task averaged over the tasks."""

    def per_task(fn: Any) -> chex.Array:
        return _mean([fn(i) for i in range(len(parts))])

    def explained(i: int) -> chex.Array:
        ret, val = jnp.sum(parts[i].returns, axis=-1), jnp.sum(parts[i].values, axis=-1)
        return 1.0 - jnp.var(ret - val) / (jnp.var(ret) + 1e-8)

    pos = [dual_values(d) for d in duals.values()]
    out = [o for _, o in policy]
    return Diagnostics(
        loss=loss,
        policy_loss=per_task(lambda i: out[i].policy_loss),
        temperature_loss=per_task(lambda i: out[i].temperature_loss),
        kl_penalty_loss=per_task(lambda i: out[i].kl_penalty_loss),
        dual_kl_loss=per_task(lambda i: out[i].dual_kl_loss),
        value_loss=per_task(lambda i: parts[i].value_loss),
        latent_kl=per_task(lambda i: parts[i].latent_kl),
        product_kl=product_kl,
        imitation_loss=imitation,
        temperature=per_task(lambda i: pos[i].temperature),
        alpha_mean=per_task(lambda i: pos[i].alpha_mean),
        alpha_cov=per_task(lambda i: pos[i].alpha_cov),
        alpha_weights=per_task(lambda i: pos[i].alpha_weights),
        kl_mean=per_task(lambda i: jnp.mean(kls[i].mean)),
        kl_cov=per_task(lambda i: jnp.mean(kls[i].cov)),
        kl_weights=per_task(lambda i: jnp.mean(kls[i].weights)),
        advantage_mean=per_task(lambda i: jnp.mean(parts[i].advantages)),
        advantage_std=per_task(lambda i: jnp.std(parts[i].advantages)),
        return_mean=per_task(lambda i: jnp.mean(jnp.sum(parts[i].returns, axis=-1))),
        value_mean=per_task(lambda i: jnp.mean(jnp.sum(parts[i].values, axis=-1))),
        explained_variance=per_task(explained),
        entropy=entropy,
        num_top_k=per_task(lambda i: out[i].num_top_k),
        grad_norm=jnp.zeros(()),
    )


FROZEN_LEVELS = ("low_level",)
"""What a frozen low level keeps fixed: its parameters (and the statistics of its inputs)."""


def make_optimizers(
    config: VMPOConfig, train_low_level: bool = True
) -> tuple[optax.GradientTransformation, optax.GradientTransformation]:
    """(network optimiser: clipped Adam, dual optimiser: Adam). With `train_low_level=False` the
    low level's updates are zero (`optax.multi_transform`), so its parameters stay bit-identical."""
    adam = optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate)
    )
    if not train_low_level:

        def labels(params: Params) -> Params:
            return {
                k: jax.tree_util.tree_map(
                    lambda _, k=k: "frozen" if k in FROZEN_LEVELS else "train", v
                )
                for k, v in params.items()
            }

        adam = optax.multi_transform({"train": adam, "frozen": optax.set_to_zero()}, labels)
    return adam, optax.adam(config.dual_learning_rate)


def init_duals(config: VMPOConfig, names: tuple[str, ...]) -> dict[str, Duals]:
    """Each task's duals at their initial values."""
    t0, a0 = _softplus_inverse(config.init_temperature), _softplus_inverse(config.init_alpha)
    return {
        n: Duals(jnp.float32(t0), jnp.float32(a0), jnp.float32(a0), jnp.float32(a0)) for n in names
    }


def init_train_state(
    networks: Networks,
    config: VMPOConfig,
    key: chex.PRNGKey,
    train_low_level: bool = True,
    params: Params | None = None,
    obs_stats: ObsStats | None = None,
) -> TrainState:
    """Fresh parameters (or `params`, e.g. with a loaded low level), target = online, duals at their
    initial values, step 0."""
    params = networks.init(key) if params is None else params
    duals = init_duals(config, networks.spec.names)
    opt, dual_opt = make_optimizers(config, train_low_level)
    return TrainState(
        params=params,
        target_params=jax.tree_util.tree_map(jnp.array, params),
        duals=duals,
        opt_state=opt.init(params),
        dual_opt_state=dual_opt.init(duals),
        step=jnp.zeros((), jnp.int32),
        obs_stats=init_obs_stats(networks.spec) if obs_stats is None else obs_stats,
    )


def take_envs(traj: Trajectory, idx: dict[str, chex.Array]) -> Trajectory:
    """The unrolls of environments idx[task] [n_k] of each task (indices within the task's rows):
    per-task [T, B_k, ...] fields sliced on axis 1; the shared [T, B, ...] fields and the recurrent
    state ([B, H] leaves, axis 0) on the rows those environments have in the batch."""
    names = list(traj.terminated)
    offsets = np.cumsum([0] + [traj.terminated[n].shape[1] for n in names])[:-1]
    rows = concat_rows([idx[n] + int(o) for n, o in zip(names, offsets, strict=True)], 0)

    def per_task(d: dict[str, Any]) -> dict[str, Any]:
        return {n: jax.tree_util.tree_map(lambda x, i=idx[n]: x[:, i], d[n]) for n in d}

    shared = lambda x: x[:, rows]  # noqa: E731
    return Trajectory(
        obs=per_task(traj.obs),
        next_obs=per_task(traj.next_obs),
        reward_terms=per_task(traj.reward_terms),
        terminated=per_task(traj.terminated),
        truncated=per_task(traj.truncated),
        action=shared(traj.action),
        latent_noise=shared(traj.latent_noise),
        latent=shared(traj.latent),
        first=shared(traj.first),
        carry=jax.tree_util.tree_map(lambda x: x[rows], traj.carry),
    )


def _minibatch_indices(
    key: chex.PRNGKey, rows: dict[str, int], epochs: int, minibatches: int
) -> dict[str, chex.Array]:
    """Per task [epochs * minibatches, B_k / minibatches] environment indices: a fresh permutation
    of each task's environments per epoch, cut into minibatches."""
    out = {}
    for i, (name, n) in enumerate(rows.items()):
        if n % minibatches:
            raise ValueError(f"{n} environments of {name!r} do not split into {minibatches}")
        k = key if len(rows) == 1 else jax.random.fold_in(key, i)
        perms = jax.vmap(lambda k, n=n: jax.random.permutation(k, n))(jax.random.split(k, epochs))
        out[name] = perms.reshape(epochs * minibatches, -1)
    return out


def make_update(networks: Networks, config: VMPOConfig, train_low_level: bool = True) -> Any:
    """The jitted learner step `update(state, traj) -> (state, Diagnostics)`: merge the batch into
    the observation statistics, normalise, `epochs * minibatches` gradient steps on the networks
    and the duals (minibatches of whole unrolls, reshuffled each epoch), then the target copy every
    `target_period` batches. Diagnostics are averaged over the gradient steps. With
    `train_low_level=False` the low level and the statistics of its inputs stay as they are."""
    opt, dual_opt = make_optimizers(config, train_low_level)
    grad_fn = jax.grad(agent_loss, argnums=(0, 1), has_aux=True)
    spec = networks.spec
    frozen_stats = tuple(
        stats_key(t.name, g, gs) for t in spec.tasks for g, gs in t.groups
        if LOW in gs.roles and not train_low_level
    )  # fmt: skip

    def sgd_step(carry, minibatch: Trajectory, target_params: Params, imitation_weight):
        params, duals, opt_state, dual_opt_state = carry
        (g_params, g_duals), diag = grad_fn(
            params, duals, target_params, minibatch, networks, config, imitation_weight,
            train_low_level,
        )  # fmt: skip
        updates, opt_state = opt.update(g_params, opt_state, params)
        params = optax.apply_updates(params, updates)
        dual_updates, dual_opt_state = dual_opt.update(g_duals, dual_opt_state, duals)
        duals = optax.apply_updates(duals, dual_updates)
        diag = diag._replace(grad_norm=optax.tree.norm(g_params))
        return (params, duals, opt_state, dual_opt_state), diag

    def update(state: TrainState, traj: Trajectory) -> tuple[TrainState, Diagnostics]:
        obs_stats = state.obs_stats
        if networks.config.normalize_observations:
            obs_stats = update_obs_stats(obs_stats, traj.obs, spec, frozen_stats)
        traj = traj._replace(
            obs=normalize_obs(traj.obs, obs_stats, spec),
            next_obs=normalize_obs(traj.next_obs, obs_stats, spec),
        )
        carry = (state.params, state.duals, state.opt_state, state.dual_opt_state)
        w = config.imitation_weight_at(state.step)
        if config.epochs * config.minibatches == 1:
            carry, diag = sgd_step(carry, traj, state.target_params, w)
        else:
            # The shuffle is a function of the step count: same seed, same run.
            key = jax.random.fold_in(jax.random.key(0), state.step)
            rows = {n: traj.terminated[n].shape[1] for n in spec.names}
            idx = _minibatch_indices(key, rows, config.epochs, config.minibatches)

            def body(c, i):
                return sgd_step(c, take_envs(traj, i), state.target_params, w)

            carry, diags = jax.lax.scan(body, carry, idx)
            diag = jax.tree_util.tree_map(lambda x: jnp.mean(x, axis=0), diags)
        params, duals, opt_state, dual_opt_state = carry
        step = state.step + 1
        sync = step % config.target_period == 0
        target = jax.tree_util.tree_map(
            lambda new, old: jnp.where(sync, new, old), params, state.target_params
        )
        return TrainState(params, target, duals, opt_state, dual_opt_state, step, obs_stats), diag

    return jax.jit(update)
