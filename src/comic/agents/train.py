"""Skill learning by RL tracking (paper section 3): batched actor, V-MPO learner, `comic train | eval`.

One process: the actor runs the policy (jitted over the B environments of a `BatchedTask`) for T
steps into a `Trajectory` [T, B], the learner takes one V-MPO step on it, and so on. A run
directory holds:

    config.json        the TrainConfig
    metrics.csv        one row per `log_every_updates` updates and per evaluation (train, learner
                       and eval columns; eval columns empty on rows without an evaluation)
    tb/                the same scalars for TensorBoard
    checkpoints/       step_<env steps>.pkl, written atomically every `checkpoint_minutes`
    final_eval.json    the evaluation at the end of the last `train` call

`resume=True` restarts from the newest checkpoint, which holds the learner state, the actor's RNG
key, recurrent state and pending observation, and the task (its `get_state()`, or the task
pickled: simulator state and RNG): the resumed run is the uninterrupted run, update for update. A
task that offers neither is reset on resume (with a warning), and the run is then not identical.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import math
import os
import pickle
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tyro.conf import Positional

from comic.agents import distributions as dists
from comic.agents.config import TaskConfig, TaskName, TrainConfig, config_from_dict, config_to_dict
from comic.agents.networks import (
    AgentSpec,
    Architecture,
    NetworkConfig,
    Networks,
    ObsStats,
    Params,
    Preset,
    flatten_obs,
    make_networks,
    normalize_obs,
    param_counts,
    reset_carry,
    spec_from_task,
)
from comic.agents.vmpo import (
    Diagnostics,
    TrainState,
    Trajectory,
    VMPOConfig,
    init_train_state,
    make_update,
)
from comic.tasks.tracking import TrackingConfig, TrackingTask
from comic.tasks.types import BatchedTask, TimeStep

POLICY_GROUPS = ("proprio", "reference")
"""Observation groups the policy (encoder and low level) sees; the value sees all groups but
`TEACHER_GROUPS`."""
TEACHER_GROUPS = ("reference_action",)
"""Observation groups only the imitation loss reads, at the step's own state: the trajectory's
next_obs (for the value's bootstrap) leaves them out."""
RUN_CONTROL_FIELDS = ("total_steps", "progress", "checkpoint_minutes", "keep_checkpoints")
"""Config fields a resumed run may change; any other difference is an error."""


# ---------------------------------------------------------------------------------------------
# Tasks.
# ---------------------------------------------------------------------------------------------


def build_task(config: TaskConfig, num_envs: int, reference_action: bool = False) -> BatchedTask:
    """The batched task named by `config` with `num_envs` environments; `reference_action` adds
    the tracking task's teacher observation (for `VMPOConfig.imitation_weight`)."""
    if config.name == "toy":
        from comic.tasks.toy import ToyTaskConfig, ToyTrackingTask

        return ToyTrackingTask(num_envs, ToyTaskConfig(num_clips=config.toy_num_clips))  # type: ignore[return-value]
    from comic.mocap.data import open_library

    library = open_library(config.dataset, config.subset)
    tracking = tracking_config(config, num_envs=num_envs, reference_action=reference_action)
    return TrackingTask(library, tracking)  # type: ignore[return-value]


def tracking_config(config: TaskConfig, **fields: Any) -> TrackingConfig:
    """The `TrackingConfig` of `config`'s teacher, with `fields` (num_envs, nthread, ...)."""
    return TrackingConfig(
        teacher_lookahead=config.teacher_lookahead,
        teacher_kp=config.teacher_kp,
        teacher_kd=config.teacher_kd,
        **fields,
    )


def whole_clip_task(task: BatchedTask) -> BatchedTask | None:
    """A copy of a tracking task whose episodes start at each clip's first frame, one environment
    per clip (`TrackingConfig.start_at_clip_start`); None for other tasks."""
    if not isinstance(task, TrackingTask):
        return None
    n = task.usable_clips.size
    config = dataclasses.replace(task.config, num_envs=n, start_at_clip_start=True)
    return TrackingTask(task.library, config)  # type: ignore[return-value]


def reward_contributions(
    ts: TimeStep, terms: tuple[str, ...], weights: dict[str, float] | None
) -> np.ndarray:
    """Each term's share of the reward, [B, K], so that the per-term values sum to the value.

    With `weights` (the task's `reward_weights`) the share is weight * term; without, the terms
    must already sum to the reward.
    """
    r = np.stack([np.asarray(ts.reward_terms[k], np.float32) for k in terms], axis=-1)
    if weights is not None:
        return r * np.asarray([weights[k] for k in terms], np.float32)
    return r


def _check_contributions(ts: TimeStep, contrib: np.ndarray) -> None:
    if not np.allclose(contrib.sum(-1), ts.reward, atol=1e-4):
        raise ValueError(
            "the task's reward is not the sum of its reward terms and it has no `reward_weights`: "
            "per-term values cannot add up to the value"
        )


# ---------------------------------------------------------------------------------------------
# Actor.
# ---------------------------------------------------------------------------------------------


def make_policy_step(networks: Networks, deterministic: bool) -> Callable[..., Any]:
    """Jitted `(params, obs_stats, obs [B, *], carry, first [B], key) -> (action [B, A], eps [B, D],
    carry, key)` on raw observations (normalised inside with `obs_stats`).

    Stochastic: z = mu + sigma * eps from the encoder and an action sampled from pi_LL;
    deterministic (evaluation): z = mu and the mode of pi_LL.
    """

    def step(
        params: Params,
        obs_stats: ObsStats,
        obs: dict[str, jax.Array],
        carry: Any,
        first: jax.Array,
        key: jax.Array,
    ):
        obs = normalize_obs(obs, obs_stats)
        carry = reset_carry(carry, first)
        post = networks.encode(params, obs)
        key, k_z, k_a = jax.random.split(key, 3)
        if deterministic:
            eps = jnp.zeros_like(post.mean)
        else:
            eps = jax.random.normal(k_z, post.mean.shape)
        z = post.mean + post.std * eps
        dist, carry = networks.low_level_step(params, obs["proprio"], z, carry)
        action = dists.mode(dist) if deterministic else dists.sample(dist, k_a)
        return action, eps, carry, key

    return jax.jit(step)


@functools.lru_cache(maxsize=8)
def agent_functions(
    network: NetworkConfig, spec: AgentSpec, vmpo: VMPOConfig | None
) -> tuple[Networks, Callable[..., Any] | None, Callable[..., Any], Callable[..., Any]]:
    """(networks, jitted update, stochastic policy step, deterministic policy step), built once per
    configuration so that runs in one process (tests, train then evaluate) compile once."""
    networks = make_networks(network, spec)
    update = make_update(networks, vmpo) if vmpo is not None else None
    return (
        networks,
        update,
        make_policy_step(networks, deterministic=False),
        make_policy_step(networks, deterministic=True),
    )


@dataclasses.dataclass
class ActorState:
    """What the actor carries between unrolls (all numpy; checkpointed)."""

    key: np.ndarray
    carry: tuple[np.ndarray, ...]
    timestep: TimeStep
    first: np.ndarray
    """[B] bool: timestep.obs starts an episode."""
    episode_return: np.ndarray
    episode_length: np.ndarray


@dataclasses.dataclass
class UnrollStats:
    """Episode and timing figures of one unroll."""

    reward_sum: float = 0.0
    steps: int = 0
    term_sums: dict[str, float] = dataclasses.field(default_factory=dict)
    episode_returns: list[float] = dataclasses.field(default_factory=list)
    episode_lengths: list[float] = dataclasses.field(default_factory=list)
    physics_s: float = 0.0
    inference_s: float = 0.0


class Actor:
    """Runs the stochastic policy in a batched task and records `Trajectory`s [T, B]."""

    def __init__(self, networks: Networks, task: BatchedTask):
        self.networks = networks
        self.task = task
        self.obs_shapes = dict(task.obs_shapes)
        self.terms = tuple(task.reward_terms)
        self.weights = getattr(task, "reward_weights", None)
        self._step = agent_functions(networks.config, networks.spec, None)[2]

    def initial_state(self, seed: int) -> ActorState:
        ts = self.task.reset(seed)
        b = self.task.num_envs
        carry = tuple(np.asarray(c) for c in self.networks.initial_carry(b))
        key = np.asarray(jax.random.key_data(jax.random.key(seed + 1)))
        return ActorState(key, carry, ts, np.ones(b, bool), np.zeros(b), np.zeros(b, np.int64))

    def unroll(
        self, params: Params, obs_stats: ObsStats, state: ActorState, length: int
    ) -> tuple[Trajectory, ActorState, UnrollStats]:
        """Step all environments `length` times; returns the trajectory (numpy leaves)."""
        stats = UnrollStats(term_sums={k: 0.0 for k in self.terms})
        b = self.task.num_envs
        obs_buf = {
            g: np.zeros((length, b, int(np.prod(s)) if s else 1), np.float32)
            for g, s in self.obs_shapes.items()
        }
        next_buf = {g: np.zeros_like(v) for g, v in obs_buf.items() if g not in TEACHER_GROUPS}
        act_buf = np.zeros((length, b, self.task.action_size), np.float32)
        eps_buf = np.zeros((length, b, self.networks.config.latent_size), np.float32)
        rew_buf = np.zeros((length, b, len(self.terms)), np.float32)
        term_buf = np.zeros((length, b), np.float32)
        trunc_buf = np.zeros((length, b), np.float32)
        first_buf = np.zeros((length, b), np.float32)
        carry0 = state.carry
        key = jax.random.wrap_key_data(jnp.asarray(state.key))
        carry: Any = tuple(jnp.asarray(c) for c in state.carry)
        ts, first = state.timestep, state.first
        ep_ret, ep_len = state.episode_return.copy(), state.episode_length.copy()
        for t in range(length):
            obs = flatten_obs(ts.obs, self.obs_shapes)
            t0 = time.perf_counter()
            action, eps, carry, key = self._step(
                params, obs_stats, {g: obs[g] for g in POLICY_GROUPS}, carry, first, key
            )
            action = np.asarray(action)
            t1 = time.perf_counter()
            nts = self.task.step(np.clip(action, -1.0, 1.0))
            t2 = time.perf_counter()
            stats.inference_s += t1 - t0
            stats.physics_s += t2 - t1
            contrib = reward_contributions(nts, self.terms, self.weights)
            if self.weights is None and t == 0:
                _check_contributions(nts, contrib)
            for g in obs_buf:
                obs_buf[g][t] = obs[g]
            for g, v in flatten_obs(nts.final_obs, self.obs_shapes).items():
                if g in next_buf:
                    next_buf[g][t] = v
            act_buf[t], eps_buf[t], rew_buf[t] = action, np.asarray(eps), contrib
            term_buf[t], trunc_buf[t], first_buf[t] = nts.terminated, nts.truncated, first
            done = np.asarray(nts.terminated) | np.asarray(nts.truncated)
            ep_ret += nts.reward
            ep_len += 1
            stats.reward_sum += float(np.sum(nts.reward))
            stats.steps += b
            for k in self.terms:
                stats.term_sums[k] += float(np.sum(nts.reward_terms[k]))
            if done.any():
                stats.episode_returns.extend(ep_ret[done].tolist())
                stats.episode_lengths.extend(ep_len[done].tolist())
                ep_ret[done], ep_len[done] = 0.0, 0
            ts, first = nts, done
        traj = Trajectory(
            obs_buf, next_buf, act_buf, eps_buf, rew_buf, term_buf, trunc_buf, first_buf, carry0
        )
        new_state = ActorState(
            key=np.asarray(jax.random.key_data(key)),
            carry=tuple(np.asarray(c) for c in carry),
            timestep=ts,
            first=first,
            episode_return=ep_ret,
            episode_length=ep_len,
        )
        return traj, new_state, stats


# ---------------------------------------------------------------------------------------------
# Evaluation.
# ---------------------------------------------------------------------------------------------


EVAL_FIGURES = (
    "reward_per_step",
    "normalised_episode_length",
    "episode_length",
    "body_pos_error_cm",
)
"""The headline figures of an evaluation, also logged for the whole-clip one as 'clip/<figure>'."""


def evaluate_policy(
    networks: Networks,
    params: Params,
    obs_stats: ObsStats,
    task: BatchedTask,
    seed: int,
    max_steps: int = 100_000,
    step_fn: Callable[..., Any] | None = None,
) -> dict[str, float]:
    """Run the mean policy (z = encoder mean, the mode of pi_LL) for one episode per environment;
    the figures are `evaluate_actions`'.
    `step_fn`: a `make_policy_step(networks, deterministic=True)` to reuse (saves a compile)."""
    act = mean_policy(networks, params, obs_stats, task.num_envs, seed, step_fn)
    return evaluate_actions(task, act, seed, max_steps)


def mean_policy(
    networks: Networks,
    params: Params,
    obs_stats: ObsStats,
    num_envs: int,
    seed: int,
    step_fn: Callable[..., Any] | None = None,
) -> Callable[[dict[str, np.ndarray], np.ndarray], np.ndarray]:
    """`act(obs, first) -> action [B, A]` of the mean policy over `num_envs` environments (it
    carries the recurrent state between calls); `step_fn` as in `evaluate_policy`."""
    step = step_fn if step_fn is not None else make_policy_step(networks, deterministic=True)
    carry: Any = networks.initial_carry(num_envs)
    key = jax.random.key(seed)

    def act(obs: dict[str, np.ndarray], first: np.ndarray) -> np.ndarray:
        nonlocal carry, key
        action, _, carry, key = step(
            params, obs_stats, {g: obs[g] for g in POLICY_GROUPS}, carry, first, key
        )
        return np.asarray(action)

    return act


@dataclasses.dataclass(frozen=True)
class Episodes:
    """One evaluation episode per environment, figure by figure [B]."""

    length: np.ndarray
    """[B] steps the episode lasted (up to the evaluation's step limit)."""
    normalised_length: np.ndarray
    """[B] length over the longest the episode could have been (the task's
    info['max_episode_length'] at its end), at most 1; NaN if the task gives none or it did
    not end."""
    reward_sum: np.ndarray
    """[B] the episode's return (undiscounted tracking reward)."""
    term_sums: dict[str, np.ndarray]
    """Reward term -> [B] its sum over the episode."""
    body_pos_error_sum: np.ndarray
    """[B] info['body_pos_error'] (metres) summed over the episode's steps; NaN if absent."""
    finished: np.ndarray
    """[B] bool: the episode ended within the step limit."""

    def figures(self) -> dict[str, float]:
        """The averages over all episodes' steps (reward and terms per step, body position error
        in cm) and over episodes (length, normalised length); see `evaluate_actions`."""
        n = max(float(self.length.sum()), 1.0)
        norm = self.normalised_length
        out = {
            "reward_per_step": float(self.reward_sum.sum()) / n,
            "episode_length": float(self.length.mean()),
            "normalised_episode_length": float(np.mean(norm))
            if not np.isnan(norm).all()
            else math.nan,
            "body_pos_error_cm": 100.0 * float(self.body_pos_error_sum.sum()) / n,
            "episodes": float(self.finished.sum()),
        }
        out.update({f"reward/{k}": float(v.sum()) / n for k, v in self.term_sums.items()})
        return out


def run_episodes(
    task: BatchedTask,
    act: Callable[[dict[str, np.ndarray], np.ndarray], np.ndarray],
    seed: int,
    max_steps: int = 100_000,
) -> Episodes:
    """Run `act(obs, first) -> action [B, A]` (flattened observation groups; first [B]: the
    observation starts an episode) for one episode per environment, from `task.reset(seed)`."""
    shapes = dict(task.obs_shapes)
    b = task.num_envs
    ts = task.reset(seed)
    first = np.ones(b, bool)
    active = np.ones(b, bool)
    length = np.zeros(b)
    reward_sum = np.zeros(b)
    term_sums = {k: np.zeros(b) for k in task.reward_terms}
    err_sum = np.zeros(b)
    has_err = True
    norm_len = np.full(b, np.nan)
    steps = 0
    while active.any() and steps < max_steps:
        action = act(flatten_obs(ts.obs, shapes), first)
        ts = task.step(np.clip(action, -1.0, 1.0))
        steps += 1
        length += active
        reward_sum += np.where(active, ts.reward, 0.0)
        for k, v in term_sums.items():
            v += np.where(active, ts.reward_terms[k], 0.0)
        has_err &= "body_pos_error" in ts.info
        if has_err:
            err_sum += np.where(active, ts.info["body_pos_error"], 0.0)
        done = (np.asarray(ts.terminated) | np.asarray(ts.truncated)) & active
        if done.any() and "max_episode_length" in ts.info:
            bound = np.asarray(ts.info["max_episode_length"], np.float64)
            norm_len[done] = np.minimum(length[done] / np.maximum(bound[done], 1.0), 1.0)
        active &= ~done
        first = np.asarray(ts.terminated) | np.asarray(ts.truncated)
    return Episodes(
        length=length,
        normalised_length=norm_len,
        reward_sum=reward_sum,
        term_sums=term_sums,
        body_pos_error_sum=err_sum if has_err else np.full(b, np.nan),
        finished=~active,
    )


def evaluate_actions(
    task: BatchedTask,
    act: Callable[[dict[str, np.ndarray], np.ndarray], np.ndarray],
    seed: int,
    max_steps: int = 100_000,
) -> dict[str, float]:
    """Run `act` as `run_episodes` does, one episode per environment.

    Returns the average tracking reward per step, each reward term per step, the mean episode
    length, the episode length normalised by the longest the episode could have been (the task's
    info['max_episode_length'] at its end; NaN if the task gives none), the mean body
    position error in cm (info['body_pos_error'], metres; NaN if absent), over those episodes.
    """
    return run_episodes(task, act, seed, max_steps).figures()


def evaluate_with_whole_clips(
    networks: Networks,
    params: Params,
    obs_stats: ObsStats,
    task: BatchedTask,
    clip_task: BatchedTask | None,
    seed: int,
    step_fn: Callable[..., Any] | None = None,
    per_clip: bool = False,
) -> dict[str, float]:
    """`evaluate_policy` on `task`, and on `clip_task` (a `whole_clip_task`; its episodes are fixed,
    so it takes no seed) with its headline figures added as 'clip/<figure>'; `per_clip` adds each
    clip's episode: the fraction tracked and the reward per step ('clip/<name>/tracked',
    'clip/<name>/reward_per_step')."""
    out = evaluate_policy(networks, params, obs_stats, task, seed, step_fn=step_fn)
    if clip_task is not None:
        act = mean_policy(networks, params, obs_stats, clip_task.num_envs, 0, step_fn)
        episodes = run_episodes(clip_task, act, 0)
        whole = episodes.figures()
        out |= {f"clip/{k}": whole[k] for k in EVAL_FIGURES}
        if per_clip and isinstance(clip_task, TrackingTask):
            # environment i tracks the i-th usable clip (`TrackingConfig.start_at_clip_start`)
            for i, c in enumerate(clip_task.usable_clips):
                name = clip_task.library.names[c]
                out[f"clip/{name}/tracked"] = float(episodes.normalised_length[i])
                per_step = episodes.reward_sum[i] / max(episodes.length[i], 1.0)
                out[f"clip/{name}/reward_per_step"] = float(per_step)
    return out


# ---------------------------------------------------------------------------------------------
# Checkpoints.
# ---------------------------------------------------------------------------------------------


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_checkpoint(run_dir: Path, payload: dict[str, Any], keep: int) -> Path:
    """Write checkpoints/step_<env_steps>.pkl atomically and delete all but the newest `keep`."""
    ckpt_dir = run_dir / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    path = ckpt_dir / f"step_{payload['env_steps']:012d}.pkl"
    _atomic_write(path, pickle.dumps(jax.device_get(payload), protocol=pickle.HIGHEST_PROTOCOL))
    for old in sorted(ckpt_dir.glob("step_*.pkl"))[:-keep]:
        old.unlink()
    return path


def task_snapshot(task: BatchedTask) -> tuple[str, Any]:
    """What a checkpoint keeps of the task: ('state', task.get_state()) if the task offers
    get_state/set_state, else ('pickle', bytes) if it pickles, else ('none', None)."""
    if hasattr(task, "get_state") and hasattr(task, "set_state"):
        return ("state", task.get_state())
    try:
        return ("pickle", pickle.dumps(task, protocol=pickle.HIGHEST_PROTOCOL))
    except (TypeError, AttributeError, pickle.PicklingError):
        return ("none", None)


def restore_task(task: BatchedTask, snapshot: tuple[str, Any]) -> BatchedTask:
    """The task as `task_snapshot` saw it (for 'none', `task` unchanged: the caller resets it)."""
    kind, data = snapshot
    if kind == "state":
        task.set_state(data)  # type: ignore[attr-defined]
        return task
    if kind == "pickle":
        return pickle.loads(data)
    return task


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The newest checkpoint of a run, or None."""
    found = sorted((Path(run_dir) / "checkpoints").glob("step_*.pkl"))
    return found[-1] if found else None


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read a checkpoint written by `save_checkpoint` (a pickle: load only your own runs)."""
    with open(path, "rb") as f:
        return pickle.load(f)


# ---------------------------------------------------------------------------------------------
# Training.
# ---------------------------------------------------------------------------------------------


def _metric_columns(terms: tuple[str, ...]) -> list[str]:
    train = [
        "env_steps",
        "updates",
        "wall_s",
        "steps_per_s",
        "reward_per_step",
        "episode_length",
        "episode_return",
        "episodes",
    ]
    train += [f"reward/{k}" for k in terms]
    train += [f"learner/{f}" for f in Diagnostics._fields]
    train += ["time/physics_frac", "time/inference_frac", "time/learn_frac"]
    return train + [f"eval/{k}" for k in _eval_keys(terms)]


def _eval_keys(terms: tuple[str, ...]) -> list[str]:
    """The evaluation figures logged (under 'eval/'): headline, per reward term, whole-clip."""
    return [*EVAL_FIGURES, *[f"reward/{t}" for t in terms], *[f"clip/{k}" for k in EVAL_FIGURES]]


def _check_resume_config(saved: TrainConfig, config: TrainConfig) -> None:
    a, b = config_to_dict(saved), config_to_dict(config)
    diff = sorted(k for k in a if k not in RUN_CONTROL_FIELDS and a[k] != b[k])
    if diff:
        raise ValueError(
            f"--resume with a config that differs from the run's config.json in {diff}"
        )


def train(
    config: TrainConfig,
    resume: bool = False,
    task: BatchedTask | None = None,
    eval_task: BatchedTask | None = None,
) -> dict[str, Any]:
    """Train by V-MPO for `config.total_steps` environment steps; returns a summary with the final
    evaluation. `task`/`eval_task` replace the tasks `config.task` names (tests, other callers)."""
    run_dir = Path(config.run_dir)
    cfg_path = run_dir / "config.json"
    ckpt_path = latest_checkpoint(run_dir)
    if cfg_path.exists():
        saved = run_config(run_dir)
        if not resume:
            raise FileExistsError(
                f"{run_dir} already holds a run: pass resume=True (--resume) or another run_dir"
            )
        _check_resume_config(saved, config)
    imitate = config.vmpo.imitation_weight > 0
    task = task if task is not None else build_task(config.task, config.num_envs, imitate)
    if task.num_envs != config.num_envs:
        raise ValueError(
            f"task has {task.num_envs} environments, config.num_envs is {config.num_envs}"
        )
    eval_task = eval_task if eval_task is not None else build_task(config.task, config.eval_envs)
    clip_task = whole_clip_task(eval_task) if config.eval_whole_clips else None
    spec = spec_from_task(task)
    networks, update, _, eval_step = agent_functions(config.network, spec, config.vmpo)
    assert update is not None
    actor = Actor(networks, task)
    terms = tuple(task.reward_terms)
    # Written once the task is built, so a run that failed to start leaves no run directory behind.
    run_dir.mkdir(parents=True, exist_ok=True)
    _atomic_write(cfg_path, json.dumps(config_to_dict(config), indent=2).encode())

    if resume and ckpt_path is not None:
        ck = load_checkpoint(ckpt_path)
        state: TrainState = jax.tree_util.tree_map(jnp.asarray, ck["train_state"])
        actor.task = task = restore_task(task, ck["task"])
        actor_state = ck["actor"]
        if ck["task"][0] == "none":
            warnings.warn(
                f"{type(task).__name__} can be neither pickled nor saved (get_state/set_state): "
                "the resumed run restarts its episodes and is not identical to an uninterrupted one",
                stacklevel=2,
            )
            fresh = actor.initial_state(config.seed + ck["updates"])
            actor_state = dataclasses.replace(fresh, key=actor_state.key)
        env_steps, updates, csv_rows, elapsed0 = (
            ck["env_steps"],
            ck["updates"],
            ck["csv_rows"],
            ck["wall_s"],
        )
        next_eval = ck["next_eval"]
        window_saved = ck["window"]
    else:
        state = init_train_state(networks, config.vmpo, jax.random.key(config.seed))
        actor_state = actor.initial_state(config.seed)
        env_steps, updates, csv_rows, elapsed0 = 0, 0, 0, 0.0
        next_eval = config.eval_every_steps if config.eval_every_steps > 0 else math.inf
        window_saved = None

    counts = param_counts(state.params)
    print(
        f"comic train: {config.network.architecture} low level, D={config.network.latent_size}, "
        f"beta={config.vmpo.beta}, parameters {counts}",
        file=sys.stderr,
    )

    columns = _metric_columns(terms)
    csv_path = run_dir / "metrics.csv"
    _truncate_csv(csv_path, csv_rows, columns)
    from tensorboardX import SummaryWriter

    writer = SummaryWriter(str(run_dir / "tb"), purge_step=env_steps if env_steps else None)
    from tqdm import tqdm

    bar = tqdm(
        total=config.total_steps,
        initial=min(env_steps, config.total_steps),
        unit="step",
        disable=not config.progress,
        dynamic_ncols=True,
        file=sys.stderr,
    )
    start = time.perf_counter()
    last_ckpt = start
    window: dict[str, Any] = _new_window()
    if window_saved is not None:  # the updates since the last row, so the next row is complete
        window.update(window_saved)
    eval_metrics: dict[str, float] = {}
    csv_file = open(csv_path, "a", newline="")
    csv_writer = csv.DictWriter(csv_file, fieldnames=columns)

    def checkpoint() -> None:
        payload = {
            "train_state": state,
            "actor": actor_state,
            "task": task_snapshot(task),
            "env_steps": env_steps,
            "updates": updates,
            "csv_rows": csv_rows,
            "next_eval": next_eval,
            "wall_s": elapsed0 + time.perf_counter() - start,
            "window": {k: v for k, v in window.items() if k != "t0"},
        }
        csv_file.flush()
        save_checkpoint(run_dir, payload, config.keep_checkpoints)

    try:
        while env_steps < config.total_steps:
            traj, actor_state, stats = actor.unroll(
                state.params, state.obs_stats, actor_state, config.unroll_length
            )
            t0 = time.perf_counter()
            state, diag = update(state, traj)
            diag = jax.device_get(diag)
            t_learn = time.perf_counter() - t0
            env_steps += config.steps_per_update
            updates += 1
            _accumulate(window, stats, diag, t_learn)
            bar.update(config.steps_per_update)
            do_eval = env_steps >= next_eval
            if do_eval:
                eval_metrics = evaluate_with_whole_clips(
                    networks,
                    state.params,
                    state.obs_stats,
                    eval_task,
                    clip_task,
                    seed=config.seed + 7919 * updates,
                    step_fn=eval_step,
                )
                while next_eval <= env_steps:
                    next_eval += config.eval_every_steps
            # Rows fall only on the update schedule (not at a segment's end), so a resumed run
            # writes the rows of the uninterrupted one.
            if updates % config.log_every_updates == 0 or do_eval:
                wall = elapsed0 + time.perf_counter() - start
                row = _window_row(
                    window, terms, env_steps, updates, wall, eval_metrics if do_eval else {}
                )
                csv_writer.writerow(row)
                csv_rows += 1
                for k, v in row.items():
                    if k not in ("env_steps", "updates") and v != "" and np.isfinite(v):
                        writer.add_scalar(k, v, env_steps)
                bar.set_postfix(
                    {
                        "r/step": f"{row['reward_per_step']:.3f}",
                        "ep_len": f"{row['episode_length']:.1f}",
                        "sps": f"{row['steps_per_s']:.0f}",
                    }
                )
                window = _new_window()
            if not np.isfinite(diag.loss):
                raise FloatingPointError(f"non-finite loss at update {updates}: {diag}")
            if time.perf_counter() - last_ckpt > 60.0 * config.checkpoint_minutes:
                checkpoint()
                last_ckpt = time.perf_counter()
        checkpoint()
    finally:
        bar.close()
        writer.close()
        csv_file.close()

    final = evaluate_with_whole_clips(
        networks,
        state.params,
        state.obs_stats,
        eval_task,
        clip_task,
        seed=config.seed + 104729,
        step_fn=eval_step,
    )
    summary = {
        "env_steps": env_steps,
        "updates": updates,
        "wall_s": elapsed0 + time.perf_counter() - start,
        **{f"eval/{k}": v for k, v in final.items()},
    }
    _atomic_write(run_dir / "final_eval.json", json.dumps(json_safe(summary), indent=2).encode())
    return summary


def _truncate_csv(path: Path, rows: int, columns: list[str]) -> None:
    """Keep the header and the first `rows` rows (those the checkpoint had seen); a fresh file gets
    the header."""
    lines = path.read_text().splitlines(keepends=True) if path.exists() else []
    header = ",".join(columns) + "\n"
    _atomic_write(path, (header + "".join(lines[1 : 1 + rows])).encode())


def _new_window() -> dict[str, Any]:
    return {"stats": [], "diag": [], "learn_s": 0.0, "t0": time.perf_counter()}


def _accumulate(
    window: dict[str, Any], stats: UnrollStats, diag: Diagnostics, t_learn: float
) -> None:
    window["stats"].append(stats)
    window["diag"].append(diag)
    window["learn_s"] += t_learn


def _window_row(
    window: dict[str, Any],
    terms: tuple[str, ...],
    env_steps: int,
    updates: int,
    wall: float,
    eval_metrics: dict[str, float],
) -> dict[str, Any]:
    stats: list[UnrollStats] = window["stats"]
    steps = sum(s.steps for s in stats)
    lengths = [x for s in stats for x in s.episode_lengths]
    returns = [x for s in stats for x in s.episode_returns]
    elapsed = max(time.perf_counter() - window["t0"], 1e-9)
    physics, inference = sum(s.physics_s for s in stats), sum(s.inference_s for s in stats)
    row: dict[str, Any] = {
        "env_steps": env_steps,
        "updates": updates,
        "wall_s": wall,
        "steps_per_s": steps / elapsed,
        "reward_per_step": sum(s.reward_sum for s in stats) / max(steps, 1),
        "episode_length": float(np.mean(lengths)) if lengths else math.nan,
        "episode_return": float(np.mean(returns)) if returns else math.nan,
        "episodes": len(lengths),
        "time/physics_frac": physics / elapsed,
        "time/inference_frac": inference / elapsed,
        "time/learn_frac": window["learn_s"] / elapsed,
    }
    for k in terms:
        row[f"reward/{k}"] = sum(s.term_sums[k] for s in stats) / max(steps, 1)
    for f in Diagnostics._fields:
        row[f"learner/{f}"] = float(np.mean([getattr(d, f) for d in window["diag"]]))
    for k in _eval_keys(terms):
        row[f"eval/{k}"] = eval_metrics.get(k, "")
    return row


# ---------------------------------------------------------------------------------------------
# Evaluation of a run, and the functions behind `comic train` / `comic eval`.
# ---------------------------------------------------------------------------------------------


def evaluate(
    run_dir: str | Path,
    checkpoint: str | Path | None = None,
    num_envs: int | None = None,
    seed: int = 12345,
    task: BatchedTask | None = None,
    per_clip: bool = False,
) -> dict[str, float]:
    """Evaluate the mean policy of a run's newest (or the given) checkpoint; see
    `evaluate_with_whole_clips` (`per_clip` as there)."""
    config, ck = load_run(run_dir, checkpoint)
    task = task if task is not None else build_task(config.task, num_envs or config.eval_envs)
    networks, _, _, eval_step = agent_functions(config.network, spec_from_task(task), None)
    ts = jax.tree_util.tree_map(jnp.asarray, ck["train_state"])
    out = evaluate_with_whole_clips(
        networks, ts.params, ts.obs_stats, task, whole_clip_task(task), seed, eval_step, per_clip
    )
    return {"env_steps": float(ck["env_steps"]), **out}


def run_config(run_dir: str | Path) -> TrainConfig:
    """The config saved in the run directory `run_dir` (its config.json)."""
    cfg_path = Path(run_dir) / "config.json"
    if not cfg_path.exists():
        raise FileNotFoundError(f"{run_dir}: no config.json, not a comic run directory")
    return config_from_dict(json.loads(cfg_path.read_text()))


def load_run(
    run_dir: str | Path, checkpoint: str | Path | None = None
) -> tuple[TrainConfig, dict[str, Any]]:
    """The config of the run in `run_dir` and its newest (or the given) checkpoint."""
    run_dir = Path(run_dir)
    config = run_config(run_dir)
    path = Path(checkpoint) if checkpoint is not None else latest_checkpoint(run_dir)
    if path is None or not path.exists():
        raise FileNotFoundError(f"{path or run_dir}: no checkpoint to load")
    return config, load_checkpoint(path)


@dataclasses.dataclass(frozen=True)
class ClipRollout:
    """The mean policy tracking one clip from its first frame, until the episode ends."""

    clip: str
    qpos: np.ndarray
    """[n, nq] the simulated pose at the episode's first n frames (the pose at the step that ended
    the episode is not kept: the task has reset it)."""
    ref_qpos: np.ndarray
    """[n, nq] the reference pose at the same frames."""
    reward: np.ndarray
    """[n] the tracking reward of each step."""
    terminated: bool
    """The episode ended by a tracking failure (False: it reached the clip's end)."""
    max_length: int
    """Steps the episode could have lasted."""

    @property
    def tracked(self) -> float:
        """The fraction of the clip tracked: the normalised episode length."""
        return min(len(self.reward) / max(self.max_length, 1), 1.0)


def run_tracking_task(config: TrainConfig) -> TrackingTask:
    """A one-environment tracking task of a run's clips; a clear error for other runs."""
    if config.task.name != "tracking":
        raise ValueError(f"{config.run_dir} is a {config.task.name!r} run, not a tracking run")
    return build_task(config.task, 1)  # type: ignore[return-value]


def rollout_clips(
    run_dir: str | Path,
    clips: tuple[str, ...] = (),
    checkpoint: str | Path | None = None,
    task: TrackingTask | None = None,
) -> list[ClipRollout]:
    """Run the mean policy of a tracking run's checkpoint on each clip of `clips` (default: every
    clip long enough) from its first frame, as the whole-clip evaluation does. `task`: a tracking
    task of the run's clips to use (any number of environments; the first one counts)."""
    config, ck = load_run(run_dir, checkpoint)
    task = task if task is not None else run_tracking_task(config)
    names = task.library.names
    unknown = [c for c in clips if c not in names]
    if unknown:
        raise ValueError(
            f"clips {unknown} are not in the run's data; its clips: {', '.join(names)}"
        )
    short = [c for c in clips if names.index(c) not in task.usable_clips]
    if short:
        raise ValueError(f"clips {short} are too short to start an episode in")
    networks, _, _, eval_step = agent_functions(config.network, spec_from_task(task), None)
    ts = jax.tree_util.tree_map(jnp.asarray, ck["train_state"])
    return [
        _rollout(
            task,
            names.index(name),
            mean_policy(networks, ts.params, ts.obs_stats, task.num_envs, 0, eval_step),
        )
        for name in (clips or tuple(names[c] for c in task.usable_clips))
    ]


def _rollout(
    task: TrackingTask, c: int, act: Callable[[dict[str, np.ndarray], np.ndarray], np.ndarray]
) -> ClipRollout:
    """`act` (a fresh `mean_policy`) on clip `c` of `task` from its first frame."""
    task.reset(0)
    n = task.num_envs
    task.reset_to(np.arange(n), np.full(n, c), np.zeros(n, np.int64))
    ref_row = task.ref.offset[c]
    qpos, ref_qpos, reward = [task.sim.qpos[0].copy()], [task.ref.qpos[ref_row]], []
    shapes: dict[str, tuple[int, ...]] = dict(task.obs_shapes)
    obs, first = task.obs, np.ones(n, bool)
    while True:
        step = task.step(np.clip(act(flatten_obs(obs, shapes), first), -1.0, 1.0))
        reward.append(float(step.reward[0]))
        first = np.asarray(step.terminated) | np.asarray(step.truncated)
        if first[0]:
            break
        qpos.append(task.sim.qpos[0].copy())
        ref_qpos.append(task.ref.qpos[ref_row + task.time_step[0]])
        obs = step.obs
    return ClipRollout(
        clip=task.library.names[c],
        qpos=np.array(qpos),
        ref_qpos=np.array(ref_qpos),
        reward=np.array(reward),
        terminated=bool(step.terminated[0]),
        max_length=int(step.info["max_episode_length"][0]),
    )


def json_safe(d: dict[str, Any]) -> dict[str, Any]:
    """NaN and infinities as null, so the output is strict JSON."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def train_cli(
    architecture: Architecture = "mlp",
    latent_size: int = 60,
    beta: float = 1e-4,
    data: str = "deepmimic",
    subset: str | None = None,
    steps: int = 10_000_000,
    seed: int = 0,
    num_envs: int = 64,
    unroll_length: int = 8,
    preset: Preset = "cpu",
    run_dir: str = "runs/comic",
    resume: bool = False,
    task: TaskName = "tracking",
    eval_every_steps: int = 500_000,
    imitation: float = VMPOConfig.imitation_weight,
    imitation_updates: int = VMPOConfig.imitation_updates,
    teacher_lookahead: int = TaskConfig.teacher_lookahead,
    teacher_kp: float = TaskConfig.teacher_kp,
    teacher_kd: float = TaskConfig.teacher_kd,
) -> None:
    """Learn a skill space by tracking motion capture with V-MPO (paper section 3).

    Args:
      architecture: low-level policy: mlp, lstm, mixture or product.
      latent_size: D, the size of the latent skill embedding.
      beta: weight of the KL of the latent to N(0, I).
      data: bundled data set ('deepmimic') or a clip file path (e.g. dm_control's cmu_2020 HDF5).
      subset: clip subset of the data (walk_tiny, run_jump_tiny, locomotion_small, all, get_up).
      steps: environment steps to train for.
      seed: seed of parameters, noise and resets.
      num_envs: environments stepped together.
      unroll_length: steps per environment in each learner batch.
      preset: network sizes: cpu (128 wide) or paper (1024 wide).
      run_dir: output directory (config.json, metrics.csv, tb/, checkpoints/).
      resume: continue the run in run_dir from its newest checkpoint.
      task: tracking (the humanoid) or toy (the point-mass task, for a quick check).
      eval_every_steps: environment steps between evaluations of the mean policy.
      imitation: weight of the imitation loss towards the reference-pose teacher (tracking only;
        0 is pure V-MPO, as in the paper).
      imitation_updates: learner steps over which the imitation weight decays to 0 (0: never).
      teacher_lookahead: the teacher targets the reference frame this many steps ahead.
      teacher_kp: the teacher's feedback on the joint angle error (0 with kd 0: open loop).
      teacher_kd: the teacher's feedback on the joint speed error, times the control timestep.
    """
    config = TrainConfig(
        task=TaskConfig(
            name=task,
            dataset=data,
            subset=subset,
            teacher_lookahead=teacher_lookahead,
            teacher_kp=teacher_kp,
            teacher_kd=teacher_kd,
        ),
        network=NetworkConfig(architecture=architecture, latent_size=latent_size, preset=preset),
        vmpo=VMPOConfig(
            beta=beta,
            imitation_weight=imitation if task == "tracking" else 0.0,
            imitation_updates=imitation_updates,
        ),
        num_envs=num_envs,
        unroll_length=unroll_length,
        total_steps=steps,
        seed=seed,
        run_dir=run_dir,
        eval_every_steps=eval_every_steps,
    )
    if resume and (Path(run_dir) / "config.json").exists():
        # Continue with the saved config; only the step budget comes from the command line.
        config = dataclasses.replace(run_config(run_dir), total_steps=steps)
    try:
        summary = train(config, resume=resume)
    except KeyboardInterrupt:
        newest = latest_checkpoint(Path(config.run_dir))
        raise SystemExit(
            f"interrupted; newest checkpoint: {newest or 'none yet'}; continue with: "
            f"comic train --run-dir {config.run_dir} --resume"
        ) from None
    print(json.dumps(json_safe(summary)))


def eval_cli(
    run: Positional[str],
    checkpoint: str | None = None,
    num_envs: int | None = None,
    seed: int = 12345,
    per_clip: bool = True,
) -> None:
    """Evaluate a run's mean policy; the last line printed is a JSON object of the figures.

    Args:
      run: the run directory.
      checkpoint: a checkpoint file of the run (default: the newest).
      num_envs: evaluation environments, one episode each (default: the run's eval_envs).
      seed: seed of the evaluation episodes' starts.
      per_clip: also each clip's tracked fraction and reward per step from its first frame
        (tracking runs; clip/<name>/...).
    """
    out = evaluate(run, checkpoint=checkpoint, num_envs=num_envs, seed=seed, per_clip=per_clip)
    for k, v in out.items():
        print(f"{k:32s} {v:.4f}")
    print(json.dumps(json_safe(out)))
