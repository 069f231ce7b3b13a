"""Evaluation of the mean policy (z = the high level's mean, the mode of pi_LL): one episode per
environment, and the fixed evaluations a task adds (tracking: every clip once from its first
frame, `comic.tasks.registry.Evaluation`)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from comic.agents.actor import AgentFunctions, agent_functions, policy_groups
from comic.agents.networks import Networks, Params
from comic.agents.spec import ObsStats, flatten_obs
from comic.errors import OptionError
from comic.tasks import registry
from comic.tasks.rewards import upright_steps
from comic.tasks.types import BatchedTask, obs_shapes

EVAL_FIGURES = (
    "reward_per_step",
    "normalised_episode_length",
    "normalised_upright_length",
    "episode_length",
    "body_pos_error_cm",
)
"""The headline figures of an evaluation, also logged for a task's fixed evaluations under their
prefix (tracking: 'clip/<figure>')."""

Policy = Callable[[dict[str, np.ndarray], np.ndarray], np.ndarray]
"""`act(obs, first) -> action [B, A]`: flattened observation groups [B, size], first [B] (the
observation starts an episode)."""


def mean_policy(
    networks: Networks,
    params: Params,
    obs_stats: ObsStats,
    num_envs: int,
    seed: int,
    step_fn: Callable[..., Any] | None = None,
    task: str | None = None,
) -> Policy:
    """`act(obs, first) -> action [B, A]` of the mean policy of `task` (default: the agent's only
    task) over `num_envs` environments; it carries the recurrent state between calls. `step_fn`: the
    jitted deterministic step of that task (`AgentFunctions.act_mean_by_task`), to save a compile."""
    name = networks.spec.names[0] if task is None else task
    step = step_fn
    if step is None:
        step = agent_functions(networks.config, networks.spec, None).act_mean_by_task[name]
    groups = policy_groups(networks.spec)[name]
    carry: Any = networks.initial_carry(num_envs)
    key = jax.random.key(seed)

    def act(obs: dict[str, np.ndarray], first: np.ndarray) -> np.ndarray:
        nonlocal carry, key
        policy_obs = {name: {g: obs[g] for g in groups}}
        action, _, _, carry, key = step(params, obs_stats, policy_obs, carry, first, key)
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
    normalised_upright: np.ndarray
    """[B] as `normalised_length`, of the steps before the body fell (`rewards.upright_steps` of
    the task's info['root_drop']); NaN also if the task gives no such figure."""
    reward_sum: np.ndarray
    """[B] the episode's return (undiscounted reward)."""
    term_sums: dict[str, np.ndarray]
    """Reward term -> [B] its sum over the episode."""
    body_pos_error_sum: np.ndarray
    """[B] info['body_pos_error'] (metres) summed over the episode's steps; NaN if absent."""
    finished: np.ndarray
    """[B] bool: the episode ended within the step limit."""

    def subset(self, envs: np.ndarray | tuple[int, ...]) -> Episodes:
        """The episodes of environments `envs` alone."""
        idx = np.asarray(envs, np.int64)
        arrays = {
            f.name: getattr(self, f.name)[idx]
            for f in dataclasses.fields(self)
            if f.name != "term_sums"
        }
        return Episodes(**arrays, term_sums={k: v[idx] for k, v in self.term_sums.items()})

    def figures(self) -> dict[str, float]:
        """The averages over all episodes' steps (reward and terms per step, body position error
        in cm) and over episodes (length, normalised length); see `evaluate_actions`."""
        n = max(float(self.length.sum()), 1.0)
        norm = self.normalised_length
        upright = self.normalised_upright
        out = {
            "reward_per_step": float(self.reward_sum.sum()) / n,
            "episode_length": float(self.length.mean()),
            "normalised_episode_length": float(np.mean(norm))
            if not np.isnan(norm).all()
            else math.nan,
            "normalised_upright_length": float(np.mean(upright))
            if not np.isnan(upright).all()
            else math.nan,
            "body_pos_error_cm": 100.0 * float(self.body_pos_error_sum.sum()) / n,
            "episodes": float(self.finished.sum()),
        }
        out.update({f"reward/{k}": float(v.sum()) / n for k, v in self.term_sums.items()})
        return out


def run_episodes(task: BatchedTask, act: Policy, seed: int, max_steps: int = 100_000) -> Episodes:
    """Run `act(obs, first) -> action [B, A]` (flattened observation groups; first [B]: the
    observation starts an episode) for one episode per environment, from `task.reset(seed)`.

    An action row that is not finite (NaN or inf: a diverged policy) is a fault, never tracking:
    its episode ends there as terminated, that step not counted (no length, no reward: the task
    steps that row with a zero action, which nothing reads), and its normalised length is the
    steps it lasted before over the longest it could have been then (the task's
    info['max_episode_length'] at that state): a policy of NaN parameters scores 0."""
    shapes = obs_shapes(task)
    b = task.num_envs
    ts = task.reset(seed)
    first = np.ones(b, bool)
    active = np.ones(b, bool)
    length = np.zeros(b)
    reward_sum = np.zeros(b)
    term_sums = {k: np.zeros(b) for k in task.reward_terms}
    err_sum = np.zeros(b)
    has_err = True
    has_drop, drops = True, []
    norm_len, bounds = np.full(b, np.nan), np.full(b, np.nan)
    steps = 0
    while active.any() and steps < max_steps:
        action = act(flatten_obs(ts.obs, shapes), first)
        broken = active & ~np.isfinite(np.reshape(action, (b, -1))).all(axis=1)
        if broken.any():
            bound = ts.info.get("max_episode_length")
            if bound is not None:
                bound = np.maximum(np.asarray(bound, np.float64)[broken], 1.0)
                norm_len[broken] = np.minimum(length[broken] / bound, 1.0)
                bounds[broken] = bound
            active &= ~broken
            action = np.where(broken[:, None], 0.0, np.reshape(action, (b, -1)))
        ts = task.step(np.clip(action, -1.0, 1.0))
        steps += 1
        length += active
        reward_sum += np.where(active, ts.reward, 0.0)
        for k, v in term_sums.items():
            v += np.where(active, ts.reward_terms[k], 0.0)
        has_err &= "body_pos_error" in ts.info
        has_drop &= "root_drop" in ts.info
        if has_drop:
            drops.append(np.asarray(ts.info["root_drop"], np.float64).copy())
        if has_err:
            err_sum += np.where(active, ts.info["body_pos_error"], 0.0)
        done = (np.asarray(ts.terminated) | np.asarray(ts.truncated)) & active
        if done.any() and "max_episode_length" in ts.info:
            bound = np.maximum(np.asarray(ts.info["max_episode_length"], np.float64)[done], 1.0)
            norm_len[done] = np.minimum(length[done] / bound, 1.0)
            bounds[done] = bound
        active &= ~done
        first = np.asarray(ts.terminated) | np.asarray(ts.truncated)
    norm_up = np.full(b, np.nan)
    if has_drop and drops:
        drop = np.stack(drops)  # [steps, B]
        upright = [upright_steps(drop[: int(length[e]), e]) for e in range(b)]
        norm_up = np.minimum(np.asarray(upright) / bounds, 1.0)
    return Episodes(
        length=length,
        normalised_length=norm_len,
        normalised_upright=norm_up,
        reward_sum=reward_sum,
        term_sums=term_sums,
        body_pos_error_sum=err_sum if has_err else np.full(b, np.nan),
        finished=~active,
    )


def evaluate_actions(
    task: BatchedTask, act: Policy, seed: int, max_steps: int = 100_000
) -> dict[str, float]:
    """Run `act` as `run_episodes` does, one episode per environment.

    Returns the average reward per step, each reward term per step, the mean episode length, the
    episode length normalised by the longest the episode could have been (the task's
    info['max_episode_length'] at its end; NaN if the task gives none), the part of it before the
    body fell (`rewards.upright_steps`) on the same scale, the mean body position error in cm
    (info['body_pos_error'], metres; NaN if absent), over those episodes.
    """
    return run_episodes(task, act, seed, max_steps).figures()


def evaluate_policy(
    networks: Networks,
    params: Params,
    obs_stats: ObsStats,
    task: BatchedTask,
    seed: int,
    max_steps: int = 100_000,
    step_fn: Callable[..., Any] | None = None,
    name: str | None = None,
) -> dict[str, float]:
    """Run the mean policy of task `name` (default: the agent's only one) for one episode per
    environment of `task`; the figures are `evaluate_actions'`."""
    act = mean_policy(networks, params, obs_stats, task.num_envs, seed, step_fn, name)
    return evaluate_actions(task, act, seed, max_steps)


def evaluate_task(
    fns: AgentFunctions,
    params: Params,
    obs_stats: ObsStats,
    task: BatchedTask,
    evaluations: list[registry.Evaluation],
    seed: int,
    per_env: bool = False,
    name: str | None = None,
) -> dict[str, float]:
    """`evaluate_policy` on `task`, and each fixed evaluation (whose episodes are fixed, so it takes
    no seed) with its headline figures added under its prefix; `per_env` adds each of its
    environments' episodes: the fraction tracked, the fraction tracked upright and the reward per
    step ('<prefix><name>/tracked', '.../upright', '.../reward_per_step'), and the same of its
    groups' episodes together, with their number ('<prefix>group/<group>/tracked', '.../upright',
    '.../reward_per_step', '.../count')."""
    networks = fns.networks
    name = networks.spec.names[0] if name is None else name
    step = fns.act_mean_by_task[name]
    out = evaluate_policy(networks, params, obs_stats, task, seed, step_fn=step, name=name)
    for ev in evaluations:
        act = mean_policy(networks, params, obs_stats, ev.task.num_envs, 0, step, name)
        episodes = run_episodes(ev.task, act, 0)
        whole = episodes.figures()
        out |= {f"{ev.prefix}{k}": whole[k] for k in EVAL_FIGURES}
        if per_env:
            for group, envs in ev.groups:
                part = episodes.subset(envs).figures()
                out[f"{ev.prefix}group/{group}/tracked"] = part["normalised_episode_length"]
                out[f"{ev.prefix}group/{group}/upright"] = part["normalised_upright_length"]
                out[f"{ev.prefix}group/{group}/reward_per_step"] = part["reward_per_step"]
                out[f"{ev.prefix}group/{group}/count"] = float(len(envs))
            for i, env_name in enumerate(ev.names):
                out[f"{ev.prefix}{env_name}/tracked"] = float(episodes.normalised_length[i])
                out[f"{ev.prefix}{env_name}/upright"] = float(episodes.normalised_upright[i])
                per_step = episodes.reward_sum[i] / max(episodes.length[i], 1.0)
                out[f"{ev.prefix}{env_name}/reward_per_step"] = float(per_step)
    return out


def evaluate_agent(
    fns: AgentFunctions,
    params: Params,
    obs_stats: ObsStats,
    tasks: dict[str, BatchedTask],
    evaluations: dict[str, list[registry.Evaluation]],
    seed: int,
    per_env: bool = False,
) -> dict[str, float]:
    """`evaluate_task` for each task of the agent: its figures as they are for one task, under
    '<task>/' for several."""
    if len(tasks) == 1:
        ((name, task),) = tasks.items()
        return evaluate_task(fns, params, obs_stats, task, evaluations[name], seed, per_env, name)
    out: dict[str, float] = {}
    for name, task in tasks.items():
        figs = evaluate_task(fns, params, obs_stats, task, evaluations[name], seed, per_env, name)
        out |= {f"{name}/{k}": v for k, v in figs.items()}
    return out


def replace_walker_options(options: Any, **changes: Any) -> Any:
    """A task's options dataclass with `changes` made to every `WalkerConfig` in it (the options
    themselves or a field of them); an error naming the task where it has none."""
    from comic.tasks.walker import WalkerConfig

    def walk(o: Any) -> tuple[Any, bool]:
        if isinstance(o, WalkerConfig):
            return dataclasses.replace(o, **changes), True
        if not dataclasses.is_dataclass(o) or isinstance(o, type):
            return o, False
        found, new = False, {}
        for f in dataclasses.fields(o):
            v, hit = walk(getattr(o, f.name))
            if hit:
                new[f.name], found = v, True
        return (dataclasses.replace(o, **new) if found else o), found

    out, found = walk(options)
    if not found:
        raise OptionError(next(iter(changes)), changes, f"{type(options).__name__} has no walker")
    return out
