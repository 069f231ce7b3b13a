"""The actor: the stochastic policy run in batched tasks, recording `Trajectory`s [T, B].

The batch's rows are the tasks' environments, task after task (one task, or several sharing the
low level: `AgentSpec.tasks`). Each step, every task's high level gives z for its rows, the shared
low level gives the actions of all rows at once, and each task steps its own rows.

`Actor` keeps the unroll on the host (numpy buffers; the tasks' arrays are numpy). `DeviceActor`,
for tasks whose arrays are JAX arrays on a device (`on_device`: the warp tracking task), keeps the
whole unroll there: the same policy step and the same per-step record (`transition`), with device
buffers and the episode figures summed on the device (`make_actor` picks one).
"""

from __future__ import annotations

import dataclasses
import functools
import time
import warnings
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from comic.agents import distributions as dists
from comic.agents.checkpoints import restore_task, restore_tree, task_snapshot
from comic.agents.learner import make_update
from comic.agents.networks import NetworkConfig, Networks, Params, make_networks, reset_carry
from comic.agents.spec import AgentSpec, ObsStats, concat_rows, flatten_obs, normalize_obs
from comic.agents.vmpo import TrainState, Trajectory, VMPOConfig
from comic.errors import CheckpointError, RunError
from comic.tasks.types import HIGH, LEARNER, LOW, BatchedTask, TimeStep, obs_shapes


def policy_groups(spec: AgentSpec) -> dict[str, tuple[str, ...]]:
    """Task -> the observation groups its policy (high and low level) reads."""
    return {t.name: tuple(dict.fromkeys(t.of_role(HIGH) + t.of_role(LOW))) for t in spec.tasks}


def make_policy_step(
    networks: Networks, deterministic: bool, names: tuple[str, ...] | None = None
) -> Callable[..., Any]:
    """Jitted `(params, obs_stats, obs {task: {group: [B_k, *]}}, carry, first [B], key) ->
    (action [B, A], eps [B, D], z [B, D], carry, key)` on raw observations (normalised inside with
    `obs_stats`), over the rows of the tasks `names` (default: all of the spec's), in order.

    Stochastic: z = mu + sigma * eps from each task's high level and an action sampled from pi_LL;
    deterministic (evaluation): z = mu and the mode of pi_LL.
    """
    names = networks.spec.names if names is None else names

    def step(params: Params, obs_stats: ObsStats, obs: dict, carry: Any, first: Any, key: Any):
        obs = normalize_obs(obs, obs_stats, networks.spec)
        carry = reset_carry(carry, first)
        posts = [networks.encode(params, n, obs[n]) for n in names]
        mean = concat_rows([p.mean for p in posts], 0)
        std = concat_rows([p.std for p in posts], 0)
        key, k_z, k_a = jax.random.split(key, 3)
        eps = jnp.zeros_like(mean) if deterministic else jax.random.normal(k_z, mean.shape)
        z = mean + std * eps
        low = concat_rows([networks.inputs(n, LOW, obs[n]) for n in names], 0)
        dist, carry = networks.low_level_step(params, low, z, carry)
        action = dists.mode(dist) if deterministic else dists.sample(dist, k_a)
        return action, eps, z, carry, key

    return jax.jit(step)


@dataclasses.dataclass(frozen=True)
class AgentFunctions:
    """The networks and their jitted functions for one configuration."""

    networks: Networks
    update: Callable[..., Any] | None
    act: Callable[..., Any]
    """Stochastic policy step over all tasks (`make_policy_step`)."""
    act_mean: Callable[..., Any]
    """Deterministic policy step over all tasks."""
    act_mean_by_task: dict[str, Callable[..., Any]]
    """Deterministic policy step over one task's rows (evaluation, one task at a time)."""


@functools.lru_cache(maxsize=8)
def agent_functions(
    network: NetworkConfig,
    spec: AgentSpec,
    vmpo: VMPOConfig | None,
    train_low_level: bool = True,
) -> AgentFunctions:
    """Built once per configuration so that runs in one process (tests, train then evaluate)
    compile once."""
    networks = make_networks(network, spec)
    update = make_update(networks, vmpo, train_low_level) if vmpo is not None else None
    act_mean = make_policy_step(networks, deterministic=True)
    names = spec.names
    by_task = (
        {names[0]: act_mean}
        if len(names) == 1
        else {n: make_policy_step(networks, True, (n,)) for n in names}
    )
    return AgentFunctions(
        networks, update, make_policy_step(networks, deterministic=False), act_mean, by_task
    )


@dataclasses.dataclass
class ActorState:
    """What the actor carries between unrolls (checkpointed): numpy arrays, or, for `DeviceActor`,
    JAX arrays on the device."""

    key: Any
    """The policy's JAX key as its key data."""
    carry: tuple[Any, ...]
    timestep: dict[str, TimeStep]
    """Task -> its latest `TimeStep`."""
    first: Any
    """[B] bool: timestep.obs starts an episode."""
    episode_return: Any
    episode_length: Any


@dataclasses.dataclass
class UnrollStats:
    """Episode and timing figures of one unroll."""

    reward_sum: float = 0.0
    steps: int = 0
    term_sums: dict[str, float] = dataclasses.field(default_factory=dict)
    """`term_key` -> the term's sum over the unroll."""
    episode_returns: list[float] = dataclasses.field(default_factory=list)
    episode_lengths: list[float] = dataclasses.field(default_factory=list)
    physics_s: float = 0.0
    inference_s: float = 0.0
    episode_totals: tuple[Any, Any, Any] | None = None
    """A device unroll's ended episodes as (count, sum of returns, sum of lengths) instead of the
    two lists; its `reward_sum`, `term_sums` and these are JAX scalars on the device until the
    metrics row reads them (`comic.agents.metrics.read_figures`)."""


def term_keys(spec: AgentSpec) -> tuple[str, ...]:
    """The logged reward terms: 'term' for one task, 'task/term' for several."""
    if len(spec.tasks) == 1:
        return spec.tasks[0].reward_terms
    return tuple(f"{t.name}/{k}" for t in spec.tasks for k in t.reward_terms)


def stack_terms(reward_terms: dict[str, Any], terms: tuple[str, ...], xp: Any = np) -> Any:
    """The terms' contributions as one float32 array [B, K] (numpy, or `xp` = jax.numpy)."""
    return xp.stack([xp.asarray(reward_terms[k], xp.float32) for k in terms], axis=-1)


def reward_contributions(ts: TimeStep, terms: tuple[str, ...], name: str = "task") -> np.ndarray:
    """Each term's contribution to the reward, [B, K]; they must sum to the reward."""
    r = stack_terms(ts.reward_terms, terms)
    if not (np.isfinite(r).all() and np.isfinite(ts.reward).all()):
        raise RunError(
            f"task {name!r}", "its reward is not finite: the policy's parameters are not finite "
            "(the run diverged): lower --learning-rate",
        )  # fmt: skip
    if not np.allclose(r.sum(-1), ts.reward, atol=1e-4):
        raise ValueError(
            f"the reward of task {name!r} is not the sum of its reward terms {terms}: the terms "
            "must be weighted contributions (comic.tasks.types.TimeStep)"
        )
    return r


class Actor:
    """Runs the stochastic policy in batched tasks and records `Trajectory`s [T, B]."""

    def __init__(self, networks: Networks, tasks: BatchedTask | dict[str, BatchedTask]):
        spec = networks.spec
        self.networks = networks
        self.tasks = dict(tasks) if isinstance(tasks, dict) else {spec.names[0]: tasks}
        if tuple(self.tasks) != spec.names:
            raise ValueError(f"tasks {tuple(self.tasks)} are not the agent's {spec.names}")
        self.rows = {n: task.num_envs for n, task in self.tasks.items()}
        self.num_envs = sum(self.rows.values())
        self.shapes = {n: obs_shapes(task) for n, task in self.tasks.items()}
        self.next_groups = {
            n: tuple(g for g, gs in task.obs_spec.items() if LEARNER not in gs.roles)
            for n, task in self.tasks.items()
        }
        """Task -> the groups a trajectory's next_obs keeps (learner groups are read at the step's
        own state only)."""
        self.groups = policy_groups(spec)
        self.terms = {t.name: t.reward_terms for t in spec.tasks}
        self.term_keys = term_keys(spec)
        self._step = agent_functions(networks.config, spec, None).act

    def initial_state(self, seed: int) -> ActorState:
        ts = {n: task.reset(seed + i) for i, (n, task) in enumerate(self.tasks.items())}
        b = self.num_envs
        carry = tuple(np.asarray(c) for c in self.networks.initial_carry(b))
        key = np.asarray(jax.random.key_data(jax.random.key(seed + 1)))
        return ActorState(key, carry, ts, np.ones(b, bool), np.zeros(b), np.zeros(b, np.int64))

    def unroll(
        self, params: Params, obs_stats: ObsStats, state: ActorState, length: int
    ) -> tuple[Trajectory, ActorState, UnrollStats]:
        """Step all environments `length` times; returns the trajectory (numpy leaves)."""
        stats = UnrollStats(term_sums={k: 0.0 for k in self.term_keys})
        buf = _Buffers(self, length)
        key = jax.random.wrap_key_data(jnp.asarray(state.key))
        carry: Any = tuple(jnp.asarray(c) for c in state.carry)
        ts, first = dict(state.timestep), state.first
        ep_ret, ep_len = state.episode_return.copy(), state.episode_length.copy()
        cuts = np.cumsum(list(self.rows.values()))[:-1]
        for t in range(length):
            obs = {n: flatten_obs(ts[n].obs, self.shapes[n]) for n in self.tasks}
            t0 = time.perf_counter()
            policy_obs = {n: {g: obs[n][g] for g in self.groups[n]} for n in self.tasks}
            action, eps, z, carry, key = self._step(
                params, obs_stats, policy_obs, carry, first, key
            )
            action = np.asarray(action)
            t1 = time.perf_counter()
            clipped = np.split(np.clip(action, -1.0, 1.0), cuts)
            nts = {
                n: task.step(a) for (n, task), a in zip(self.tasks.items(), clipped, strict=True)
            }
            t2 = time.perf_counter()
            stats.inference_s += t1 - t0
            stats.physics_s += t2 - t1
            buf.record(t, transition(self, obs, nts, action, np.asarray(eps), np.asarray(z), first))
            done, reward = done_and_reward(nts)
            ep_ret += reward
            ep_len += 1
            stats.reward_sum += float(np.sum(reward))
            stats.steps += self.num_envs
            for n, s in nts.items():
                for k in self.terms[n]:
                    tk = k if len(self.tasks) == 1 else f"{n}/{k}"
                    stats.term_sums[tk] += float(np.sum(s.reward_terms[k]))
            if done.any():
                stats.episode_returns.extend(ep_ret[done].tolist())
                stats.episode_lengths.extend(ep_len[done].tolist())
                ep_ret[done], ep_len[done] = 0.0, 0
            ts, first = nts, done
        traj = buf.trajectory(state.carry)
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
# Where each learner update's batch comes from: this process, or actors elsewhere (Ray).
# ---------------------------------------------------------------------------------------------


class Actors(Protocol):
    """The actors' side of the loop: a batch [T, B] per learner update."""

    term_keys: tuple[str, ...]
    columns: tuple[str, ...]
    """Their own metrics.csv columns (none in one process)."""

    def next(
        self, learner: TrainState, version: int
    ) -> tuple[Trajectory, UnrollStats, dict[str, float]]:
        """The batch of the learner's next update, `version` updates into the run; its unroll
        figures and the source's own figures (for `columns`)."""
        ...

    def summarise(self, figures: list[dict[str, float]], elapsed: float) -> dict[str, float]:
        """Their `columns` of a metrics row, from the figures of the window's updates."""
        ...

    def snapshot(self) -> dict[str, Any]:
        """What a checkpoint keeps of them: 'actor' and 'tasks'."""
        ...

    def close(self) -> None: ...


class LocalActors:
    """The actor in this process: each update's batch is an unroll with the newest parameters."""

    columns: tuple[str, ...] = ()

    def __init__(self, actor: Actor, state: ActorState, unroll_length: int):
        self.actor, self.state, self.unroll_length = actor, state, unroll_length
        self.term_keys = actor.term_keys

    def next(
        self, learner: TrainState, version: int
    ) -> tuple[Trajectory, UnrollStats, dict[str, float]]:
        traj, self.state, stats = self.actor.unroll(
            learner.params, learner.obs_stats, self.state, self.unroll_length
        )
        return traj, stats, {}

    def summarise(self, figures: list[dict[str, float]], elapsed: float) -> dict[str, float]:
        return {}

    def snapshot(self) -> dict[str, Any]:
        tasks = {n: task_snapshot(t) for n, t in self.actor.tasks.items()}
        return {"actor": self.state, "tasks": tasks}

    def close(self) -> None:
        pass


def restore_actor(ck: dict[str, Any], actor: Actor, seed: int, what: str) -> ActorState:
    """The actor state of checkpoint `ck` (its tasks restored), in the structure of a fresh one."""
    try:
        fresh = actor.initial_state(seed + ck["updates"])
        saved = restore_tree(vars(fresh), ck["actor"], what, check_dtype=False)
        restored = [restore_task(t, ck["tasks"][n]) for n, t in actor.tasks.items()]
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(what, f"unreadable actor or task ({e!r})") from None
    if all(restored):
        return ActorState(**saved)
    warnings.warn(
        "a task has no get_state/set_state: the resumed run restarts its episodes and is "
        "not identical to an uninterrupted one",
        stacklevel=3,
    )
    return dataclasses.replace(fresh, key=saved["key"])


def _flat(shape: tuple[int, ...]) -> int:
    return int(np.prod(shape)) if shape else 1


def transition(
    actor: Actor,
    obs: dict[str, dict[str, Any]],
    nts: dict[str, TimeStep],
    action: Any,
    eps: Any,
    z: Any,
    first: Any,
    xp: Any = np,
) -> Trajectory:
    """One step's record, a `Trajectory` without its T axis (and no carry), float32: the
    observations `obs` {task: {group: [B_k, size]}} the policy saw, what the tasks' `TimeStep`s
    `nts` of the step say, the action [B, A], eps and z [B, D] and `first` [B]. numpy on the host
    (the reward terms checked to sum to the reward), or `xp` = jax.numpy under jit."""
    f32 = xp.float32

    def rewards(name: str, s: TimeStep) -> Any:
        if xp is np:
            return reward_contributions(s, actor.terms[name], name)
        return stack_terms(s.reward_terms, actor.terms[name], xp)

    final = {
        n: flatten_obs({g: s.final_obs[g] for g in actor.next_groups[n]}, actor.shapes[n])
        for n, s in nts.items()
    }
    return Trajectory(
        obs={n: {g: xp.asarray(obs[n][g], f32) for g in actor.tasks[n].obs_spec} for n in nts},
        next_obs={n: {g: xp.asarray(v, f32) for g, v in final[n].items()} for n in nts},
        reward_terms={n: rewards(n, s) for n, s in nts.items()},
        terminated={n: xp.asarray(s.terminated, f32) for n, s in nts.items()},
        truncated={n: xp.asarray(s.truncated, f32) for n, s in nts.items()},
        action=xp.asarray(action, f32),
        latent_noise=xp.asarray(eps, f32),
        latent=xp.asarray(z, f32),
        first=xp.asarray(first, f32),
        carry=(),
    )


def done_and_reward(nts: dict[str, TimeStep], xp: Any = np) -> tuple[Any, Any]:
    """The batch's [B] episode ends (terminated or truncated) and rewards of the tasks' steps."""
    done = xp.concatenate([xp.asarray(s.terminated) | xp.asarray(s.truncated)
                           for s in nts.values()])  # fmt: skip
    return done, xp.concatenate([s.reward for s in nts.values()])


class _Buffers:
    """The numpy arrays an unroll is written into: a `Trajectory` of [T, B, ...] (no carry)."""

    def __init__(self, actor: Actor, length: int):
        b, spec = actor.num_envs, actor.networks.spec
        obs = {
            n: {g: np.zeros((length, actor.rows[n], _flat(gs.shape)), np.float32)
                for g, gs in actor.tasks[n].obs_spec.items()}
            for n in actor.tasks
        }  # fmt: skip
        next_obs = {
            n: {g: np.zeros_like(obs[n][g]) for g in actor.next_groups[n]} for n in actor.tasks
        }
        rewards = {
            n: np.zeros((length, actor.rows[n], len(actor.terms[n])), np.float32)
            for n in actor.tasks
        }
        d = actor.networks.config.latent_size
        self.steps = Trajectory(
            obs=obs,
            next_obs=next_obs,
            reward_terms=rewards,
            terminated={n: np.zeros((length, actor.rows[n]), np.float32) for n in actor.tasks},
            truncated={n: np.zeros((length, actor.rows[n]), np.float32) for n in actor.tasks},
            action=np.zeros((length, b, spec.action_size), np.float32),
            latent_noise=np.zeros((length, b, d), np.float32),
            latent=np.zeros((length, b, d), np.float32),
            first=np.zeros((length, b), np.float32),
            carry=(),
        )

    def record(self, t: int, step: Trajectory) -> None:
        """Write the one-step record `step` (`transition`) at time `t`."""
        jax.tree_util.tree_map(lambda buf, value: buf.__setitem__(t, value), self.steps, step)

    def trajectory(self, carry0: Any) -> Trajectory:
        return self.steps._replace(carry=carry0)


# ---------------------------------------------------------------------------------------------
# The unroll on a device: tasks whose arrays are JAX arrays there (the warp tracking task).
# ---------------------------------------------------------------------------------------------


def on_device(task: BatchedTask) -> bool:
    """Whether `task` takes and returns JAX arrays on a device (its `on_device` attribute)."""
    return bool(getattr(task, "on_device", False))


def make_actor(networks: Networks, tasks: BatchedTask | dict[str, BatchedTask]) -> Actor:
    """A `DeviceActor` where every task's arrays live on a device, else an `Actor`."""
    every = tasks.values() if isinstance(tasks, dict) else [tasks]
    cls = DeviceActor if all(on_device(t) for t in every) else Actor
    return cls(networks, tasks)


class DeviceSums(NamedTuple):
    """A device unroll's running figures (JAX scalars on the device)."""

    reward: Any
    terms: dict[str, Any]
    """`term_key` -> the term's sum."""
    episodes: Any
    """Episodes that ended."""
    episode_return: Any
    """Sum of their returns."""
    episode_length: Any
    """Sum of their lengths."""


class DeviceActor(Actor):
    """`Actor` for tasks whose arrays are JAX arrays on a device: the unroll stays there. The
    observations go to the jitted policy step and its actions to the tasks without leaving the
    device, each step's record (`transition`) and the episode bookkeeping are one jitted function,
    the trajectory is their records stacked (device arrays, which the learner takes as they are),
    and the episode figures are summed on the device (`UnrollStats.episode_totals`), read once per
    metrics row. What goes to the host per step is only what the tasks themselves read (the warp
    tracking task: whether any environment restarts). The state's arrays are device arrays too."""

    def __init__(self, networks: Networks, tasks: BatchedTask | dict[str, BatchedTask]):
        super().__init__(networks, tasks)
        if not all(on_device(t) for t in self.tasks.values()):
            raise ValueError("a DeviceActor's tasks must all be on a device (on_device)")
        cuts = [int(c) for c in np.cumsum(list(self.rows.values()))[:-1]]
        step = self._step

        def act(params: Params, obs_stats: ObsStats, obs: dict, carry: Any, first: Any, key: Any):
            """The policy step, and each task's rows of the clipped action."""
            action, eps, z, carry, key = step(params, obs_stats, obs, carry, first, key)
            return action, eps, z, carry, key, jnp.split(jnp.clip(action, -1.0, 1.0), cuts)

        self._act = jax.jit(act)
        self._record = jax.jit(self._record_step)
        self._no_sums = jax.jit(
            lambda: DeviceSums(
                jnp.zeros(()), {k: jnp.zeros(()) for k in self.term_keys},
                jnp.zeros((), jnp.int32), jnp.zeros(()), jnp.zeros((), jnp.int32),
            )
        )  # fmt: skip

    def initial_state(self, seed: int) -> ActorState:
        s = super().initial_state(seed)
        ret, length = s.episode_return.astype(np.float32), s.episode_length.astype(np.int32)
        return self.to_device(dataclasses.replace(s, episode_return=ret, episode_length=length))

    def to_device(self, state: ActorState) -> ActorState:
        """`state` with its arrays on the device (one restored from a checkpoint is numpy; one
        already there stays as it is)."""
        return ActorState(**{k: jax.device_put(v) for k, v in vars(state).items()})

    def _record_step(
        self,
        obs: dict[str, dict[str, Any]],
        nts: dict[str, TimeStep],
        action: Any,
        eps: Any,
        z: Any,
        first: Any,
        episodes: tuple[Any, Any],
        sums: DeviceSums,
    ) -> tuple[Trajectory, tuple[Any, Any], DeviceSums, Any]:
        """The step's record, the episodes' running (return, length) [B], the unroll's sums and
        the next step's `first` [B] (jitted; `Actor.unroll`'s bookkeeping)."""
        record = transition(self, obs, nts, action, eps, z, first, jnp)
        done, reward = done_and_reward(nts, jnp)
        ret, length = episodes[0] + reward, episodes[1] + 1
        term_sums = jnp.concatenate([record.reward_terms[n].sum(0) for n in self.tasks])
        sums = DeviceSums(
            reward=sums.reward + reward.sum(),
            terms={k: sums.terms[k] + term_sums[i] for i, k in enumerate(self.term_keys)},
            episodes=sums.episodes + done.sum(),
            episode_return=sums.episode_return + jnp.where(done, ret, 0.0).sum(),
            episode_length=sums.episode_length + jnp.where(done, length, 0).sum(),
        )
        episodes = (jnp.where(done, 0.0, ret), jnp.where(done, 0, length))
        return record, episodes, sums, done

    def unroll(
        self, params: Params, obs_stats: ObsStats, state: ActorState, length: int
    ) -> tuple[Trajectory, ActorState, UnrollStats]:
        """Step all environments `length` times; the trajectory's leaves, the new state's and the
        figures' sums are JAX arrays on the device."""
        state = self.to_device(state)
        key = jax.random.wrap_key_data(state.key)
        carry, ts, first = state.carry, dict(state.timestep), state.first
        episodes = (state.episode_return, state.episode_length)
        sums = self._no_sums()
        records = []
        physics_s = inference_s = 0.0
        for _ in range(length):
            obs = {n: flatten_obs(ts[n].obs, self.shapes[n]) for n in self.tasks}
            policy_obs = {n: {g: obs[n][g] for g in self.groups[n]} for n in self.tasks}
            t0 = time.perf_counter()
            action, eps, z, carry, key, actions = self._act(
                params, obs_stats, policy_obs, carry, first, key
            )
            jax.block_until_ready(actions)  # a wait, not a copy: times the policy apart
            t1 = time.perf_counter()
            nts = {
                n: task.step(a) for (n, task), a in zip(self.tasks.items(), actions, strict=True)
            }
            t2 = time.perf_counter()
            inference_s += t1 - t0
            physics_s += t2 - t1
            steps = {n: s._replace(obs={}, info={}) for n, s in nts.items()}  # what is recorded
            record, episodes, sums, first = self._record(
                obs, steps, action, eps, z, first, episodes, sums
            )
            records.append(record)
            ts = nts
        traj = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *records)
        stats = UnrollStats(
            reward_sum=sums.reward,
            steps=length * self.num_envs,
            term_sums=dict(sums.terms),
            physics_s=physics_s,
            inference_s=inference_s,
            episode_totals=(sums.episodes, sums.episode_return, sums.episode_length),
        )
        new_state = ActorState(
            key=jax.random.key_data(key),
            carry=carry,
            timestep=ts,
            first=first,
            episode_return=episodes[0],
            episode_length=episodes[1],
        )
        return traj._replace(carry=state.carry), new_state, stats
