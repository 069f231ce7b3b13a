"""The V-MPO agent of CoMic (paper sections 3 and 5.2; V-MPO: Song et al. 2020): its configuration,
the `Trajectory` the actor records, the `TrainState` pytree, and `agent_loss`, which composes the
pure losses of `comic.agents.losses` over the tasks of a batch (`comic.agents.learner` applies it):

- per task: its value heads, one per reward term, and their lambda-returns; its high level's
  posterior over z and the beta-KL of eq. 1; its own V-MPO E- and M-step (temperature and KL
  multipliers), so tasks with rewards of other scales do not compete for the top-k samples;
- the shared low level: the log-likelihood of the actions under pi_LL(a | s, z) and its KL to the
  target network; for the `product` low level an extra fixed-weight KL(pi_target || pi)
  regulariser (section 3);
- an imitation loss (our addition, not the paper's; weight 0 turns it off): the squared distance of
  the policy's mode to a teacher action the task observes, PD position targets toward the
  reference pose a few frames ahead; its weight decays to 0, and V-MPO alone takes it from there.

The policy pi(a | s, s_ref) marginalises z; we follow the reparameterised route: the actor draws
z = mu + sigma * eps and stores eps, the learner rebuilds z from eps under the online (gradient) and
the target (constraint) high level, so the V-MPO log-likelihood trains both levels together. With a
frozen low level (transfer) the high level alone learns, and its action is z: V-MPO then acts on
log pi_HL(z | o) of the z the actor drew, the low level being part of the environment.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax

from comic.agents import distributions as dists
from comic.agents.losses import (
    Duals,
    PolicyLossOutputs,
    dual_values,
    lambda_returns,
    latent_kl_loss,
    value_loss,
    vmpo_policy_loss,
)
from comic.agents.networks import Carry, Networks, Params
from comic.agents.spec import (
    ObsStats,
    concat_rows,
    split_rows,
)
from comic.errors import OptionError, require_finite
from comic.tasks.types import LOW


def _softplus_inverse(y: float) -> float:
    return float(jnp.log(jnp.expm1(y)))


@dataclass(frozen=True)
class VMPOConfig:
    """Hyperparameters of the V-MPO learner. The defaults suit one learner step per small [8, 64]
    batch on a CPU and keep each update inside the trust region the KL bounds define (the trials
    behind them: BENCHMARKS.md, "The learner's trust region").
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
    learning_rate: float = 3e-4
    """Adam step size of the policy's networks (high and low level). 3e-4: with the target period
    and `kl_guard` it keeps what the toy task learns (1e-3 runs past the bounds, 1e-4 leaves the
    value heads behind)."""
    value_learning_rate: float | None = None
    """Adam step size of the value heads (None: `learning_rate`)."""
    dual_learning_rate: float = 1e-2
    """Adam step size of the dual variables (temperature and KL multipliers)."""
    kl_guard: float = 4.0
    """Hold every update under this many times each KL bound: where the step Adam proposes would
    take the policy's KL to the target past it (measured on the batch after the step), the
    policy's part of the step is scaled by sqrt(kl_guard / ratio), the KL being about quadratic
    in the step (0: no guard). The Lagrange multipliers react too late to stop a single large
    step; the guard costs one more forward pass of the policy per update."""
    min_alpha: float = 0.0
    """Floor on the KL multipliers alpha (each is softplus(dual) + min_alpha), so that a penalty
    stays in place while a KL sits under its bound (0: none; `kl_guard` is what holds them)."""
    max_grad_norm: float = 40.0
    """Global gradient-norm clip of the network gradients."""
    target_period: int = 30
    """Learner steps (batches) between copies of the online parameters into the target network.
    The KL penalty pulls only on the steps after the first one of a period (right after a copy the
    KL and its gradient are zero), so a short period leaves the bounds nearly unenforced: 30 holds
    them where 3 and 10 let the toy task forget."""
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
    learn by V-MPO alone, as does a weight of 0 (the paper's recipe). 1: the teacher alone
    tracks more of the clips than V-MPO reaches from scratch in an hour."""
    imitation_updates: int = 0
    """Learner steps over which the imitation weight decays linearly to 0, leaving the reward to
    improve on the teacher (0: it never decays; a decay over 10,000 steps lost ground as the
    policy left the teacher). 10,000 steps of [8, 64] batches are 5.1M environment steps."""
    hold_obs_stats: bool = False
    """Keep the observation statistics as the run starts with them: for a run started from a
    distilled policy (`--init-from`), which is then the same function of the raw observations
    throughout; updated, the RL's states outweigh the distillation's within a few hundred
    thousand env steps, and that alone took the distilled skills from 0.765 to 0.710 of the 17
    clips (BENCHMARKS.md, "Fine-tuning by RL")."""
    value_warmup: int = 0
    """Learner steps at the start that train the value heads alone, the policy and the duals
    held: for a run started from a distilled policy (`--init-from`), whose value has never been
    trained, so that its first policy steps do not follow the advantages of a random value."""
    anchor_weight: float = 0.0
    """Weight of the anchor loss (with `--init-from`; 0: none): the squared distance (summed over
    actions) of the policy's mode to the mode of the policy the run started from, on the same
    states and with z rebuilt from the same noise under each one's high level. Unlike the KL
    bounds, which hold each step near the target network and so let the policy drift step by
    step, the anchor pulls toward one fixed policy (the distilled skills) on every state RL
    visits, so that fine-tuning improves on it without forgetting it."""

    def __post_init__(self) -> None:
        require_finite(self)
        if not 0.0 <= self.discount <= 1.0:
            raise OptionError("discount", self.discount, "must be in [0, 1]")
        if not 0.0 <= self.lambda_ <= 1.0:
            raise OptionError("lambda_", self.lambda_, "must be in [0, 1]")
        if not 0.0 < self.top_k_fraction <= 1.0:
            raise OptionError("top_k_fraction", self.top_k_fraction, "must be in (0, 1]")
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
                raise OptionError(name, getattr(self, name), "must be > 0")
        for name in (
            "beta",
            "product_kl_weight",
            "value_loss_weight",
            "imitation_weight",
            "min_alpha",
            "anchor_weight",
        ):
            if getattr(self, name) < 0:
                raise OptionError(name, getattr(self, name), "must be >= 0")
        for name in ("target_period", "epochs", "minibatches"):
            if getattr(self, name) < 1:
                raise OptionError(name, getattr(self, name), "must be >= 1")
        if self.value_learning_rate is not None and not self.value_learning_rate > 0:
            raise OptionError("value_learning_rate", self.value_learning_rate, "must be > 0")
        for name in ("imitation_updates", "value_warmup"):
            if getattr(self, name) < 0:
                raise OptionError(name, getattr(self, name), "must be >= 0")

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
    anchor_loss: chex.Array
    """Squared distance of the policy's mode to the anchor policy's (NaN without an anchor)."""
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
    step_scale: chex.Array | float = 1.0
    """The factor `VMPOConfig.kl_guard` scaled the policy's step by (1: not held back)."""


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
    values = networks.value(params, name, obs)  # [T, B, K] (K = 1: one head for the total)
    next_values = networks.value(params, name, traj.next_obs[name])
    rewards = traj.reward_terms[name]
    if values.shape[-1] != rewards.shape[-1]:  # a single value head learns the total reward
        rewards = jnp.sum(rewards, axis=-1, keepdims=True)
    returns = lambda_returns(
        rewards,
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


class _PolicyParts(NamedTuple):
    """What the policy loss needs of the online and target policies on one unroll."""

    log_probs: list[chex.Array]
    """Per task [T, B_k]: log pi of the taken action (the low level's, or the high level's z)."""
    kls: list[dists.DecoupledKL]
    """Per task: the decoupled KL(pi_target || pi), fields [T, B_k]."""
    entropy: chex.Array
    dist: dists.Distribution | None
    """The low level's action distribution [T, B] (None with a frozen low level)."""
    target_dist: dists.Distribution | None


def _latents(posteriors: list[dists.Gaussian], traj: Trajectory) -> chex.Array:
    """[T, B, D] z = mu + sigma * eps of each task's posterior, eps the noise the actor drew."""
    rows = [p.mean.shape[1] for p in posteriors]
    noise = split_rows(traj.latent_noise, rows, axis=1)
    return concat_rows([g.mean + g.std * e for g, e in zip(posteriors, noise, strict=True)], 1)


def _low_inputs(traj: Trajectory, networks: Networks) -> dict[str, chex.Array]:
    """The low level's inputs of every task's rows, [T, B, ...]."""
    return concat_rows([networks.inputs(n, LOW, traj.obs[n]) for n in networks.spec.names], 1)


def _policy(
    params: Params,
    target_params: Params,
    traj: Trajectory,
    networks: Networks,
    posteriors: list[tuple[dists.Gaussian, dists.Gaussian]],
    train_low_level: bool,
) -> _PolicyParts:
    """The online and target policies on `traj`, given each task's (online, target) posterior
    over z. With a trained low level the policy is pi_LL(a | s, z), z rebuilt from the stored
    noise under each network's high level; with a frozen one it is the high level's pi_HL(z | o)."""
    names = networks.spec.names
    rows = [traj.terminated[n].shape[1] for n in names]
    if not train_low_level:
        taken = split_rows(traj.latent, rows, axis=1)
        return _PolicyParts(
            log_probs=[dists.log_prob(p, x) for (p, _), x in zip(posteriors, taken, strict=True)],
            kls=[dists.decoupled_kl(jax.lax.stop_gradient(t), p) for p, t in posteriors],
            entropy=_mean([jnp.mean(dists.entropy_estimate(p)) for p, _ in posteriors]),
            dist=None,
            target_dist=None,
        )
    z, z_target = (_latents([g[i] for g in posteriors], traj) for i in (0, 1))
    low = _low_inputs(traj, networks)
    dist = networks.low_level_unroll(params, low, z, traj.first, traj.carry)
    target_dist = jax.lax.stop_gradient(
        networks.low_level_unroll(target_params, low, z_target, traj.first, traj.carry)
    )
    kl_all = dists.decoupled_kl(target_dist, dist)
    return _PolicyParts(
        log_probs=split_rows(dists.log_prob(dist, traj.action), rows, axis=1),
        kls=[
            dists.DecoupledKL(*x)
            for x in zip(*(split_rows(f, rows, 1) for f in kl_all), strict=True)
        ],
        entropy=jnp.mean(dists.entropy_estimate(dist)),
        dist=dist,
        target_dist=target_dist,
    )


def policy_kl_ratio(
    params: Params,
    target_params: Params,
    traj: Trajectory,
    networks: Networks,
    config: VMPOConfig,
    train_low_level: bool = True,
) -> chex.Array:
    """The largest of the policy's KLs to the target on `traj` in multiples of their bounds: the
    mean's, the covariance's and (mixture low level) the weights', each averaged over the samples
    and the tasks. What `VMPOConfig.kl_guard` holds each update under."""
    names = networks.spec.names
    posteriors = [
        (networks.encode(params, n, traj.obs[n]), networks.encode(target_params, n, traj.obs[n]))
        for n in names
    ]
    kls = _policy(params, target_params, traj, networks, posteriors, train_low_level).kls
    ratios = [
        _mean([jnp.mean(k.mean) for k in kls]) / config.epsilon_mean,
        _mean([jnp.mean(k.cov) for k in kls]) / config.epsilon_cov,
    ]
    if networks.config.architecture == "mixture" and train_low_level:
        ratios.append(_mean([jnp.mean(k.weights) for k in kls]) / config.epsilon_weights)
    return jnp.max(jnp.stack(ratios))


def agent_loss(
    params: Params,
    duals: dict[str, Duals],
    target_params: Params,
    traj: Trajectory,
    networks: Networks,
    config: VMPOConfig,
    imitation_weight: chex.Array | float = 0.0,
    train_low_level: bool = True,
    anchor_params: Params | None = None,
) -> tuple[chex.Array, Diagnostics]:
    """Total loss of one unroll, summed over the batch's tasks: each task's V-MPO policy loss (its
    own E-step and multipliers) + value loss + beta-KL of its high level; the product KL
    regulariser of the low level; imitation_weight * the imitation loss where a task observes
    'reference_action'; with `anchor_params`, `config.anchor_weight` * the anchor loss. `traj`
    holds observations already normalised (`normalize_obs`).

    `train_low_level=False` (a frozen low level): the policy V-MPO improves is the high level,
    whose action is z (`traj.latent`), and the low level is left out of the loss."""
    names = networks.spec.names
    arch = networks.config.architecture
    parts = [_task_loss(params, target_params, traj, n, networks, config) for n in names]
    rows = [traj.terminated[n].shape[1] for n in names]
    pi = _policy(
        params, target_params, traj, networks,
        [(p.posterior, p.target_posterior) for p in parts], train_low_level,
    )  # fmt: skip
    log_probs, kls, entropy, dist, target_dist = pi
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
    imitation = _imitation(dist, traj, names, rows) if dist is not None else None
    if imitation is not None:
        loss = loss + imitation_weight * imitation
    else:
        imitation = jnp.full((), jnp.nan)
    anchor = jnp.full((), jnp.nan)
    if anchor_params is not None and dist is not None:
        anchor = _anchor(dist, anchor_params, traj, networks)
        loss = loss + config.anchor_weight * anchor
    return loss, _diagnostics(
        loss, names, parts, policy, duals, kls, product_kl, (imitation, anchor), entropy,
        config.min_alpha,
    )  # fmt: skip


def _anchor(
    dist: dists.Distribution, anchor_params: Params, traj: Trajectory, networks: Networks
) -> chex.Array:
    """The squared distance (summed over actions, averaged over the samples) of the policy's mode
    to the anchor policy's on `traj`, z rebuilt from the actor's noise under the anchor's own
    high level (`VMPOConfig.anchor_weight`)."""
    posteriors = [networks.encode(anchor_params, n, traj.obs[n]) for n in networks.spec.names]
    z = _latents(posteriors, traj)
    anchor = networks.low_level_unroll(
        anchor_params, _low_inputs(traj, networks), z, traj.first, traj.carry
    )
    target = jax.lax.stop_gradient(dists.mode(anchor))
    return jnp.mean(jnp.sum((dists.mode(dist) - target) ** 2, axis=-1))


def _imitation(
    dist: dists.Distribution, traj: Trajectory, names: tuple[str, ...], rows: list[int]
) -> chex.Array | None:
    """The squared distance (summed over actions) of the policy's mode to the teacher's action,
    averaged over the rows of the tasks that observe one ('reference_action'); None without."""
    modes = split_rows(dists.mode(dist), rows, axis=1)
    teach = [(m, traj.obs[n]["reference_action"]) for n, m in zip(names, modes, strict=True)
             if "reference_action" in traj.obs[n]]  # fmt: skip
    if not teach:
        return None
    return _mean([jnp.mean(jnp.sum((m - t) ** 2, axis=-1)) for m, t in teach])


def _diagnostics(
    loss: chex.Array,
    names: tuple[str, ...],
    parts: list[_TaskLoss],
    policy: list[tuple[chex.Array, PolicyLossOutputs]],
    duals: dict[str, Duals],
    kls: list[dists.DecoupledKL],
    product_kl: chex.Array,
    pulls: tuple[chex.Array, chex.Array],
    entropy: chex.Array,
    min_alpha: float,
) -> Diagnostics:
    """The logged scalars; figures of each task averaged over the tasks."""

    def per_task(fn: Any) -> chex.Array:
        return _mean([fn(i) for i in range(len(parts))])

    def explained(i: int) -> chex.Array:
        ret, val = jnp.sum(parts[i].returns, axis=-1), jnp.sum(parts[i].values, axis=-1)
        return 1.0 - jnp.var(ret - val) / (jnp.var(ret) + 1e-8)

    pos = [dual_values(duals[n], min_alpha) for n in names]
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
        imitation_loss=pulls[0],
        anchor_loss=pulls[1],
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
