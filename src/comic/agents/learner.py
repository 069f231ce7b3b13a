"""The V-MPO learner's machinery: optimisers (a loaded low level frozen by `optax.multi_transform`),
the initial `TrainState`, minibatches of whole unrolls, and the jitted `make_update`."""

from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax

from comic.agents.losses import Duals
from comic.agents.networks import Networks, Params
from comic.agents.spec import (
    ObsStats,
    concat_rows,
    init_obs_stats,
    normalize_obs,
    stats_key,
    update_obs_stats,
)
from comic.agents.vmpo import (
    Diagnostics,
    TrainState,
    Trajectory,
    VMPOConfig,
    _softplus_inverse,
    agent_loss,
    policy_kl_ratio,
)
from comic.tasks.types import LOW

FROZEN_LEVELS = ("low_level",)
"""What a frozen low level keeps fixed: its parameters (and the statistics of its inputs)."""


def make_optimizers(
    config: VMPOConfig, train_low_level: bool = True
) -> tuple[optax.GradientTransformation, optax.GradientTransformation]:
    """(network optimiser, dual optimiser: Adam). The networks' is clipped Adam per part of the
    parameters (`Params`' top-level keys): the value heads at `value_learning_rate`, the policy's
    levels at `learning_rate`; with `train_low_level=False` the low level's updates are zero, so
    its parameters stay bit-identical."""

    def adam(lr: float) -> optax.GradientTransformation:
        return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(lr))

    # The labels name the optimiser state's parts: "train" and "frozen" are those of runs saved
    # before the value heads had a step size of their own, so their checkpoints still load.
    value_lr = config.value_learning_rate
    parts = {"train": adam(config.learning_rate)}
    if not train_low_level:
        parts["frozen"] = optax.set_to_zero()
    if value_lr is not None:
        parts["value"] = adam(value_lr)

    def part(key: str) -> str:
        if key in FROZEN_LEVELS and not train_low_level:
            return "frozen"
        return "value" if key == "value" and value_lr is not None else "train"

    def labels(params: Params) -> Params:
        return {k: jax.tree_util.tree_map(lambda _, k=k: part(k), v) for k, v in params.items()}

    networks = parts["train"] if len(parts) == 1 else optax.multi_transform(parts, labels)
    return networks, optax.adam(config.dual_learning_rate)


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


def take_envs(traj: Trajectory, idx: dict[str, chex.Array], names: tuple[str, ...]) -> Trajectory:
    """The unrolls of environments idx[task] [n_k] of each task (indices within the task's rows):
    per-task [T, B_k, ...] fields sliced on axis 1; the shared [T, B, ...] fields and the recurrent
    state ([B, H] leaves, axis 0) on the rows those environments have in the batch."""
    # `names` gives the tasks' order in the batch: dicts that went through JAX come back sorted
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


def _scaled(tree: Any, scale: chex.Array) -> Any:
    return jax.tree_util.tree_map(lambda u: u * scale, tree)


def make_update(networks: Networks, config: VMPOConfig, train_low_level: bool = True) -> Any:
    """The jitted learner step `update(state, traj) -> (state, Diagnostics)`: merge the batch into
    the observation statistics, normalise, `epochs * minibatches` gradient steps on the networks
    and the duals (minibatches of whole unrolls, reshuffled each epoch), then the target copy every
    `target_period` batches. Diagnostics are averaged over the gradient steps. For the first
    `value_warmup` batches only the value heads move (the policy's and the duals' steps are zero);
    with `hold_obs_stats` the observation statistics stay as they are. `anchor` (the parameters
    of the policy the run started from) adds `anchor_weight` * the anchor loss. With
    `train_low_level=False` the low level and the statistics of its inputs stay as they are."""
    opt, dual_opt = make_optimizers(config, train_low_level)
    grad_fn = jax.grad(agent_loss, argnums=(0, 1), has_aux=True)
    spec = networks.spec
    frozen_stats = tuple(
        stats_key(t.name, g, gs) for t in spec.tasks for g, gs in t.groups
        if LOW in gs.roles and not train_low_level
    )  # fmt: skip

    def sgd_step(carry, minibatch: Trajectory, target_params: Params, pulls, live):
        params, duals, opt_state, dual_opt_state = carry
        imitation_weight, anchor = pulls
        (g_params, g_duals), diag = grad_fn(
            params, duals, target_params, minibatch, networks, config, imitation_weight,
            train_low_level, anchor,
        )  # fmt: skip
        updates, opt_state = opt.update(g_params, opt_state, params)
        scale = jnp.ones(())
        if config.kl_guard > 0:
            ratio = policy_kl_ratio(
                optax.apply_updates(params, updates), target_params, minibatch, networks, config,
                train_low_level,
            )  # fmt: skip
            scale = jnp.where(ratio > config.kl_guard, jnp.sqrt(config.kl_guard / ratio), 1.0)
        updates = {k: v if k == "value" else _scaled(v, scale * live) for k, v in updates.items()}
        params = optax.apply_updates(params, updates)
        dual_updates, dual_opt_state = dual_opt.update(g_duals, dual_opt_state, duals)
        duals = optax.apply_updates(duals, _scaled(dual_updates, live))
        diag = diag._replace(grad_norm=optax.tree.norm(g_params), step_scale=scale)
        return (params, duals, opt_state, dual_opt_state), diag

    def update(
        state: TrainState, traj: Trajectory, anchor: Params | None = None
    ) -> tuple[TrainState, Diagnostics]:
        obs_stats = state.obs_stats
        if networks.config.normalize_observations and not config.hold_obs_stats:
            obs_stats = update_obs_stats(obs_stats, traj.obs, spec, frozen_stats)
        traj = traj._replace(
            obs=normalize_obs(traj.obs, obs_stats, spec),
            next_obs=normalize_obs(traj.next_obs, obs_stats, spec),
        )
        carry = (state.params, state.duals, state.opt_state, state.dual_opt_state)
        pulls = (config.imitation_weight_at(state.step), anchor)
        live = jnp.where(state.step < config.value_warmup, 0.0, 1.0)  # 0: the value warms up
        if config.epochs * config.minibatches == 1:
            carry, diag = sgd_step(carry, traj, state.target_params, pulls, live)
        else:
            # The shuffle is a function of the step count: same seed, same run.
            key = jax.random.fold_in(jax.random.key(0), state.step)
            rows = {n: traj.terminated[n].shape[1] for n in spec.names}
            idx = _minibatch_indices(key, rows, config.epochs, config.minibatches)

            def body(c, i):
                return sgd_step(c, take_envs(traj, i, spec.names), state.target_params, pulls, live)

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
