"""What the agent knows of its tasks: their observation groups and roles, reward terms and rows in
a batch (`AgentSpec`), and the running statistics that standardise the observations (`ObsStats`).

The rows of a batch are the tasks' environments, task after task in `AgentSpec.tasks` order;
`concat_rows` and `split_rows` go between the tasks' blocks and the batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import chex
import jax.numpy as jnp
import numpy as np

from comic.tasks.types import HIGH, LOW, ObsGroup

Obs = dict[str, chex.Array]
"""One task's observation groups, flattened: group -> [..., size]."""


@dataclass(frozen=True)
class TaskSpec:
    """What the networks take from one task of the batch: its rows, observation groups and terms."""

    name: str
    groups: tuple[tuple[str, ObsGroup], ...]
    """(group name, its `ObsGroup`), in network order."""
    reward_terms: tuple[str, ...]

    def of_role(self, role: str) -> tuple[str, ...]:
        """The groups that `role` reads, in order."""
        return tuple(g for g, spec in self.groups if role in spec.roles)

    def size(self, role: str) -> int:
        """The input size of `role`: its groups flattened (one-hots as one-hots) and concatenated."""
        spec = dict(self.groups)
        return sum(spec[g].size for g in self.of_role(role))


@dataclass(frozen=True)
class AgentSpec:
    """Sizes the networks take from the tasks: one high level and one value per task, one low level.
    In a batch, the rows are the tasks' environments, task after task in this order."""

    action_size: int
    tasks: tuple[TaskSpec, ...]

    def __post_init__(self) -> None:
        if not self.tasks:
            raise ValueError("an agent needs at least one task")
        names = [t.name for t in self.tasks]
        if len(set(names)) != len(names):
            raise ValueError(f"task names repeat: {names}")
        low = {(t.of_role(LOW), t.size(LOW)) for t in self.tasks}
        if len(low) != 1:
            raise ValueError(f"the tasks give the shared low level different inputs: {sorted(low)}")
        for t in self.tasks:
            if not t.of_role(HIGH):
                raise ValueError(f"task {t.name!r} has no observation group for the high level")

    @property
    def low_size(self) -> int:
        """Size of the low level's observation input (without z)."""
        return self.tasks[0].size(LOW)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.tasks)

    def task(self, name: str) -> TaskSpec:
        return self.tasks[self.names.index(name)]


def task_spec(task: Any, name: str | None = None) -> TaskSpec:
    """The `TaskSpec` of a `BatchedTask` (its `obs_spec` and `reward_terms`), named `name` (default:
    the task's `name` attribute)."""
    name = name or getattr(task, "name", None) or type(task).__name__
    return TaskSpec(name, tuple(task.obs_spec.items()), tuple(task.reward_terms))


def spec_from_tasks(tasks: Sequence[Any] | dict[str, Any]) -> AgentSpec:
    """The `AgentSpec` of tasks that share one batch (a dict names them; else their `name`)."""
    items = list(tasks.items()) if isinstance(tasks, dict) else [(None, t) for t in tasks]
    actions = {int(t.action_size) for _, t in items}
    if len(actions) != 1:
        raise ValueError(f"the tasks have different action sizes {sorted(actions)}")
    return AgentSpec(actions.pop(), tuple(task_spec(t, n) for n, t in items))


def single_task_spec(
    action_size: int,
    reward_terms: tuple[str, ...],
    groups: dict[str, ObsGroup],
    name: str = "task",
) -> AgentSpec:
    """The `AgentSpec` of one task given by its observation groups (no task object needed)."""
    return AgentSpec(action_size, (TaskSpec(name, tuple(groups.items()), tuple(reward_terms)),))


def spec_from_task(task: Any, name: str | None = None) -> AgentSpec:
    """The `AgentSpec` of one `BatchedTask` (named as `task_spec` does)."""
    return spec_from_tasks({name: task} if name else [task])


def concat_rows(parts: Sequence[chex.Array], axis: int) -> chex.Array:
    """The tasks' rows side by side (one task: its array as it is)."""
    return parts[0] if len(parts) == 1 else jnp.concatenate(parts, axis=axis)


def split_rows(x: chex.Array, sizes: Sequence[int], axis: int) -> list[chex.Array]:
    """Inverse of `concat_rows`: `x` cut into blocks of `sizes` rows along `axis`."""
    if len(sizes) == 1:
        return [x]
    cuts = np.cumsum(sizes)[:-1].tolist()
    return list(jnp.split(x, cuts, axis=axis))


_NORM_CLIP = 10.0


class ObsStats(NamedTuple):
    """Running statistics of the normalised groups, by `stats_key`: key -> [size]; counts: key ->
    the number of samples seen."""

    mean: dict[str, chex.Array]
    m2: dict[str, chex.Array]
    """Sum of squared deviations from the mean."""
    counts: dict[str, chex.Array]


def stats_key(task: str, group: str, spec: ObsGroup) -> str:
    """The statistics a group is normalised by: the low level's groups share one across tasks (so a
    low level keeps the input scale it learnt with), the others are the task's own."""
    return group if LOW in spec.roles else f"{task}/{group}"


def _normalized(spec: AgentSpec) -> dict[str, list[tuple[str, str]]]:
    """stats key -> [(task, group)] of the normalised groups."""
    out: dict[str, list[tuple[str, str]]] = {}
    for t in spec.tasks:
        for g, gs in t.groups:
            if gs.normalize:
                out.setdefault(stats_key(t.name, g, gs), []).append((t.name, g))
    return out


def init_obs_stats(spec: AgentSpec) -> ObsStats:
    """Zero counts: `normalize_obs` is then the identity."""
    sizes = {
        key: dict(spec.task(tg[0][0]).groups)[tg[0][1]].size
        for key, tg in _normalized(spec).items()
    }
    zeros = lambda n: jnp.zeros(n, jnp.float32)  # noqa: E731
    return ObsStats(
        {k: zeros(n) for k, n in sizes.items()},
        {k: zeros(n) for k, n in sizes.items()},
        {k: jnp.zeros((), jnp.float32) for k in sizes},
    )


def update_obs_stats(
    stats: ObsStats, obs: dict[str, Obs], spec: AgentSpec, frozen: tuple[str, ...] = ()
) -> ObsStats:
    """Merge a batch obs[task][g] [..., size] into the running statistics (Chan et al.'s parallel
    update); the keys in `frozen` stay as they are."""
    mean, m2, count = dict(stats.mean), dict(stats.m2), dict(stats.counts)
    for key, members in _normalized(spec).items():
        if key in frozen:
            continue
        x = concat_rows([jnp.reshape(obs[t][g], (-1, obs[t][g].shape[-1])) for t, g in members], 0)
        n = jnp.float32(x.shape[0])
        total = stats.counts[key] + n
        b_mean = jnp.mean(x, axis=0)
        b_m2 = jnp.sum((x - b_mean) ** 2, axis=0)
        delta = b_mean - stats.mean[key]
        mean[key] = stats.mean[key] + delta * n / total
        m2[key] = stats.m2[key] + b_m2 + delta**2 * stats.counts[key] * n / total
        count[key] = total
    return ObsStats(mean, m2, count)


def normalize_obs(obs: dict[str, Obs], stats: ObsStats, spec: AgentSpec) -> dict[str, Obs]:
    """(x - mean) / std for the normalised groups of each task in `obs`, clipped to +-10; std floored
    at 0.01 (and 1 with no data yet); other groups pass through. obs[task][g] [..., size]."""
    out = {}
    for task, groups in obs.items():
        specs = dict(spec.task(task).groups)
        out[task] = dict(groups)
        for g, x in groups.items():
            if g not in specs or not specs[g].normalize:
                continue
            key = stats_key(task, g, specs[g])
            count = stats.counts[key]
            var = stats.m2[key] / jnp.maximum(count, 1.0)
            std = jnp.where(count > 0, jnp.sqrt(jnp.maximum(var, 1e-4)), 1.0)
            mean = jnp.where(count > 0, stats.mean[key], 0.0)
            out[task][g] = jnp.clip((x - mean) / std, -_NORM_CLIP, _NORM_CLIP)
    return out


def flatten_obs(obs: dict[str, Any], obs_shapes: dict[str, tuple[int, ...]]) -> dict[str, Any]:
    """Reshape each group [..., *obs_shapes[g]] -> [..., prod(shape)] (scalars [...] -> [..., 1]); numpy
    in, numpy out, so the actor can flatten before transferring to JAX."""
    out = {}
    for g, x in obs.items():
        shape = tuple(obs_shapes.get(g, x.shape[1:]))
        lead = x.shape[: x.ndim - len(shape)]
        out[g] = x.reshape(*lead, int(np.prod(shape)) if shape else 1)
    return out
