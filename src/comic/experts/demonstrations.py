"""An expert set's labelled states as `comic distill` reads them: the set's rollouts, the states a
policy visits relabelled by the expert there (DAgger), and random windows of them."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from comic.agents.actor import policy_groups
from comic.agents.evaluation import Policy
from comic.agents.spec import AgentSpec, flatten_obs
from comic.errors import UserError
from comic.experts.commands import ROLLOUTS, read_rollouts
from comic.tasks.tracking import TrackingTask
from comic.tasks.types import BatchedTask

if TYPE_CHECKING:
    from comic.experts.planner import PlannerConfig


class Demonstrations(NamedTuple):
    """An expert set's labelled states, episode after episode: [N, ...] rows."""

    obs: dict[str, np.ndarray]
    """Group -> [N, size] flattened observations (the policy's groups only)."""
    label: np.ndarray
    """[N, A] the expert's clean action."""
    first: np.ndarray
    """[N] float 0/1: the row starts an episode."""
    clip: np.ndarray
    """[N] int: the clip of the row (its index in the run's library; -1: not known, rows of a
    DAgger round written before the clip was kept)."""


def read_set(
    directory: str | Path,
    spec: AgentSpec,
    shapes: dict[str, tuple[int, ...]],
    names: Sequence[str],
) -> Demonstrations:
    """The labelled states of every rollout of an expert set, checked against the task's groups;
    `names`: the run's clips, in its library's order."""
    out = Path(directory)
    files = sorted((out / ROLLOUTS).glob("*.npz"))
    if not files:
        raise UserError(f"--experts {out}", "holds no rollouts (plan it with --rollouts 1 or more)")
    groups = policy_groups(spec)[spec.names[0]]
    obs: dict[str, list[np.ndarray]] = {g: [] for g in groups}
    labels, firsts, clips = [], [], []
    for path in files:
        if path.stem not in names:
            raise UserError(path, "is of a clip that the set's data does not hold")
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
            clips.append(np.full(n, list(names).index(path.stem), np.int64))
    return Demonstrations(
        {g: np.concatenate(v) for g, v in obs.items()},
        np.concatenate(labels),
        np.concatenate(firsts),
        np.concatenate(clips),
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
        np.concatenate([p.clip for p in parts]),
    )


def _run_policy(
    task: TrackingTask, act: Policy, clip: int, steps: int, noise: float, rng: np.random.Generator
) -> Iterator[tuple[int, np.ndarray, dict[str, np.ndarray]]]:
    """Policy `act` (plus N(0, noise^2)) on clip `clip` from its first frame in every environment
    of `task`, for up to `steps` steps or until every environment's episode ended: before each
    step t, (t, [n] the environments still running, the flattened observations)."""
    n = task.num_envs
    task.reset(int(rng.integers(2**31)))
    task.reset_to(np.arange(n), np.full(n, clip), np.zeros(n, np.int64))
    running, first = np.ones(n, bool), np.ones(n, bool)
    for t in range(steps):
        flat = flatten_obs(task.obs, task.obs_shapes)
        yield t, running.copy(), flat
        action = act(flat, first) + noise * rng.standard_normal((n, task.action_size))
        step = task.step(np.clip(action, -1.0, 1.0))
        first = np.zeros(n, bool)
        running &= ~(np.asarray(step.terminated) | np.asarray(step.truncated))
        if not running.any():
            return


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
    obs: dict[str, list[np.ndarray]] = {g: [] for g in groups}
    labels, alive = [], []
    for t, running, flat in _run_policy(task, act, clip, len(offsets), noise, rng):
        for g in groups:
            obs[g].append(flat[g].astype(np.float32))
        labels.append(expert_action(task, np.broadcast_to(offsets[t], (n, offsets.shape[1]))))
        alive.append(running)
    keep = np.stack(alive, axis=1)  # [n, T]
    per_row = [int(k.sum()) for k in keep]
    rows = [r for r in range(n) if per_row[r]]
    stacked = {g: np.stack(v, axis=1) for g, v in obs.items()}
    label = np.stack(labels, axis=1).astype(np.float32)
    return Demonstrations(
        {g: np.concatenate([v[r, : per_row[r]] for r in rows]) for g, v in stacked.items()},
        np.concatenate([label[r, : per_row[r]] for r in rows]),
        np.concatenate([_episode_start(per_row[r]) for r in rows]),
        np.full(sum(per_row), clip, np.int64),
    )


class Replanned(NamedTuple):
    """What one round of `replanned_states` did on one clip."""

    demos: Demonstrations
    searches: int
    """Searches run (states of the policy planned from)."""
    held: int
    """Searches whose episode lasted all the steps asked for (or to the clip's end)."""
    reached: int
    """Steps the policy's rollouts lasted, summed over the environments."""


def replanned_states(
    rows: TrackingTask,
    search_task: TrackingTask,
    act: Policy,
    clip: int,
    steps: int,
    search: PlannerConfig,
    every: int,
    ahead: int,
    most: int,
    groups: tuple[str, ...],
    noise: float,
    rng: np.random.Generator,
) -> Replanned:
    """DAgger's labels from the expert made closed-loop: policy `act` (plus N(0, noise^2)) runs
    clip `clip` from its first frame in every environment of `rows` (built with the teacher) for
    up to `steps` steps; from its states every `every` steps until it falls (at most `most` of
    them, drawn at random), the search `search` plans `ahead` steps afresh in `search_task`
    (`plan_clip_beam` from the snapshot), and each search's episode, replayed, gives its states
    labelled by its clean actions. Where the plan's own labels (`policy_states`) are the plan's
    offsets of that time, found for the expert's path, these are found for the policy's state."""
    from comic.experts.planner import broadcast_row, expert_action, plan_clip_beam, take_row

    n = rows.num_envs
    snaps: list[dict] = []
    reached = 0
    for t, running, _ in _run_policy(rows, act, clip, steps, noise, rng):
        reached += int(running.sum())
        if t % every == 0:
            state = rows.get_state()
            snaps += [take_row(state, int(r), n) for r in np.flatnonzero(running)]
    seed = int(rng.integers(2**31))
    if len(snaps) > most:
        snaps = [snaps[i] for i in np.sort(rng.choice(len(snaps), most, replace=False))]
    parts, held = [], 0
    for snap in snaps:
        plan = plan_clip_beam(search_task, clip, search, seed, start=snap, steps=ahead)
        if len(plan.offsets) == 0:
            continue
        held += plan.tracked >= 1.0
        rows.set_state(broadcast_row(snap, n))
        obs: dict[str, list[np.ndarray]] = {g: [] for g in groups}
        labels = []
        for offset in plan.offsets:
            flat = flatten_obs(rows.obs, rows.obs_shapes)
            for g in groups:
                obs[g].append(flat[g][0].astype(np.float32))
            label = expert_action(rows, np.broadcast_to(offset, (n, rows.action_size)))
            labels.append(label[0].astype(np.float32))
            step = rows.step(label)
            if bool(step.terminated[0]) or bool(step.truncated[0]):
                break
        parts.append(Demonstrations({g: np.stack(v) for g, v in obs.items()}, np.stack(labels),
                                    _episode_start(len(labels)),
                                    np.full(len(labels), clip, np.int64)))  # fmt: skip
    if not parts:
        empty = {g: np.zeros((0, *flatten_obs(rows.obs, rows.obs_shapes)[g].shape[1:]), np.float32)
                 for g in groups}  # fmt: skip
        parts = [Demonstrations(empty, np.zeros((0, rows.action_size), np.float32),
                                np.zeros(0, np.float32), np.zeros(0, np.int64))]  # fmt: skip
    return Replanned(join(*parts), len(snaps), int(held), reached)


def expert_plans(directory: str, task: BatchedTask) -> dict[int, np.ndarray]:
    """Clip index in `task`'s library -> the expert's offsets, for every planned clip of a set."""
    from comic.tasks.expert_plans import planned_offsets

    assert isinstance(task, TrackingTask)
    return planned_offsets(directory, tuple(task.library.names))


def sample_sequences(
    demos: Demonstrations,
    rng: np.random.Generator,
    batch: int,
    length: int,
    clip_weights: np.ndarray | None = None,
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """`batch` random windows of `length` consecutive rows, time first: (obs {g: [L, B, size]},
    label [L, B, A], first [L, B]); each window starts a recurrent state afresh. The windows start
    at rows drawn uniformly, or with `clip_weights` [clips] in proportion to the weight of the
    row's clip (a row of unknown clip weighs 1)."""
    n = len(demos.label)
    length = min(length, n)
    if clip_weights is None:
        start = rng.integers(0, n - length + 1, size=batch)
    else:
        w = np.append(clip_weights, 1.0)[demos.clip]
        start = np.minimum(rng.choice(n, size=batch, p=w / w.sum()), n - length)
    idx = start[None] + np.arange(length)[:, None]
    first = demos.first[idx].copy()
    first[0] = 1.0
    return {g: v[idx] for g, v in demos.obs.items()}, demos.label[idx], first
