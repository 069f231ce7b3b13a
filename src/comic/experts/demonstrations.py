"""An expert set's labelled states as `comic distill` reads them: the set's rollouts, the states a
policy visits relabelled by the expert there (DAgger), and random windows of them."""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from comic.agents.actor import policy_groups
from comic.agents.evaluation import Policy
from comic.agents.spec import AgentSpec, flatten_obs
from comic.errors import UserError
from comic.experts.commands import ROLLOUTS, read_rollouts
from comic.tasks.tracking import TrackingTask
from comic.tasks.types import BatchedTask


class Demonstrations(NamedTuple):
    """An expert set's labelled states, episode after episode: [N, ...] rows."""

    obs: dict[str, np.ndarray]
    """Group -> [N, size] flattened observations (the policy's groups only)."""
    label: np.ndarray
    """[N, A] the expert's clean action."""
    first: np.ndarray
    """[N] float 0/1: the row starts an episode."""


def read_set(
    directory: str | Path, spec: AgentSpec, shapes: dict[str, tuple[int, ...]]
) -> Demonstrations:
    """The labelled states of every rollout of an expert set, checked against the task's groups."""
    out = Path(directory)
    files = sorted((out / ROLLOUTS).glob("*.npz"))
    if not files:
        raise UserError(f"--experts {out}", "holds no rollouts (plan it with --rollouts 1 or more)")
    groups = policy_groups(spec)[spec.names[0]]
    obs: dict[str, list[np.ndarray]] = {g: [] for g in groups}
    labels, firsts = [], []
    for path in files:
        ro = read_rollouts(path)
        missing = [g for g in groups if g not in ro.obs]
        if missing:
            raise UserError(path, f"holds no observation group {missing} that the policy reads")
        for r in range(ro.alive.shape[0]):
            n = int(ro.alive[r].sum())
            if n == 0:
                continue
            flat = flatten_obs({g: ro.obs[g][r, :n] for g in groups}, shapes)
            for g in groups:
                if flat[g].shape[1:] != (int(np.prod(shapes[g])),):
                    raise UserError(
                        path, f"its '{g}' is {flat[g].shape[1:]}, the task's {shapes[g]}"
                    )
                obs[g].append(flat[g].astype(np.float32))
            labels.append(ro.label[r, :n].astype(np.float32))
            firsts.append(_episode_start(n))
    return Demonstrations(
        {g: np.concatenate(v) for g, v in obs.items()},
        np.concatenate(labels),
        np.concatenate(firsts),
    )


def _episode_start(n: int) -> np.ndarray:
    """[n] float32 `first` flags of one episode of n rows: 1 then 0s."""
    return np.eye(1, n, dtype=np.float32)[0]


def join(*parts: Demonstrations) -> Demonstrations:
    """The parts' episodes one after another, in one concatenation."""
    return Demonstrations(
        {g: np.concatenate([p.obs[g] for p in parts]) for g in parts[0].obs},
        np.concatenate([p.label for p in parts]),
        np.concatenate([p.first for p in parts]),
    )


def policy_states(
    task: TrackingTask,
    act: Policy,
    clip: int,
    offsets: np.ndarray,
    groups: tuple[str, ...],
    noise: float,
    rng: np.random.Generator,
) -> Demonstrations:
    """The states policy `act` (plus N(0, noise^2)) visits on clip `clip` from its first frame in
    every environment of `task` (built with the teacher), each labelled by the expert of plan
    `offsets` [T, nu] at that state and step: clip(teacher + offsets[t]). Up to the plan's end
    or each environment's fall."""
    from comic.experts.planner import expert_action

    n = task.num_envs
    task.reset(int(rng.integers(2**31)))
    task.reset_to(np.arange(n), np.full(n, clip), np.zeros(n, np.int64))
    obs: dict[str, list[np.ndarray]] = {g: [] for g in groups}
    labels, alive = [], []
    running, first = np.ones(n, bool), np.ones(n, bool)
    for t in range(len(offsets)):
        flat = flatten_obs(task.obs, task.obs_shapes)
        for g in groups:
            obs[g].append(flat[g].astype(np.float32))
        labels.append(expert_action(task, np.broadcast_to(offsets[t], (n, offsets.shape[1]))))
        alive.append(running.copy())
        action = act(flat, first) + noise * rng.standard_normal((n, task.action_size))
        step = task.step(np.clip(action, -1.0, 1.0))
        first = np.zeros(n, bool)
        running &= ~(np.asarray(step.terminated) | np.asarray(step.truncated))
        if not running.any():
            break
    keep = np.stack(alive, axis=1)  # [n, T]
    per_row = [int(k.sum()) for k in keep]
    rows = [r for r in range(n) if per_row[r]]
    stacked = {g: np.stack(v, axis=1) for g, v in obs.items()}
    label = np.stack(labels, axis=1).astype(np.float32)
    return Demonstrations(
        {g: np.concatenate([v[r, : per_row[r]] for r in rows]) for g, v in stacked.items()},
        np.concatenate([label[r, : per_row[r]] for r in rows]),
        np.concatenate([_episode_start(per_row[r]) for r in rows]),
    )


def expert_plans(directory: str, task: BatchedTask) -> dict[int, np.ndarray]:
    """Clip index in `task`'s library -> the expert's offsets, for every planned clip of a set."""
    from comic.tasks.expert_plans import planned_offsets

    assert isinstance(task, TrackingTask)
    return planned_offsets(directory, tuple(task.library.names))


def sample_sequences(
    demos: Demonstrations, rng: np.random.Generator, batch: int, length: int
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """`batch` random windows of `length` consecutive rows, time first: (obs {g: [L, B, size]},
    label [L, B, A], first [L, B]); each window starts a recurrent state afresh."""
    n = len(demos.label)
    length = min(length, n)
    idx = rng.integers(0, n - length + 1, size=batch)[None] + np.arange(length)[:, None]
    first = demos.first[idx].copy()
    first[0] = 1.0
    return {g: v[idx] for g, v in demos.obs.items()}, demos.label[idx], first
