"""A tracking expert by search with the simulator in hand (the first stage of two-stage skills:
Merel et al. 2019, "Neural probabilistic motor primitives"; MoCapAct, 2022).

No policy can use what this search uses: it copies the simulation state into all B environments of
a `TrackingTask` and tries action sequences from it. At every `commit`-th frame of a clip, from
its first frame on, a cross-entropy search (CEM) looks for offsets that, added to the feedback
teacher's actions (`TrackingConfig.reference_action`), score the most tracking reward over the
next `horizon` control steps (plus one per step survived); the first `commit` steps of the best
sequence are kept, and the search goes on from the state they reach, warm-started from the rest
of the sequence. Where the kept steps end the episode (the tracking error passes the task's
threshold), the search backtracks: it returns to the state `backtrack` steps earlier (then twice,
three times as far) and searches again from there with more iterations, up to `retries` times at
one place, and the episode is the longest one found.

The expert is the teacher plus the offsets: a_t = clip(teacher(s_t, t) + offset_t, -1, 1). Its
teacher part is feedback on the body's state (PD on the joint error a few frames ahead), so the
expert can be asked for an action at states near its own trajectory without searching again,
which is what noisy rollouts of the expert (the data the distillation learns from) need.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

from comic.errors import OptionError
from comic.tasks.tracking import TrackingTask


@dataclass(frozen=True)
class PlannerConfig:
    """The search (its samples are the task's environments): a beam search or CEM, and CEM's
    backtracking."""

    method: Literal["beam", "cem"] = "beam"
    """'beam': keep the `beams` best states and branch from each (`plan_clip_beam`); 'cem': one
    state, a cross-entropy search over the next `horizon` steps (`plan_clip`)."""
    beams: int = 16
    """Beam: the states kept after each window, each branching into samples / beams."""
    window: int = 3
    """Beam: control steps each branch holds its offset for before the beams are chosen again."""
    lookahead: int = 30
    """Beam: steps of the teacher alone after each window that score how well a branch goes on
    (reward plus one per step survived); 0: none."""
    lookahead_noise: float = 0.0
    """Beam: std of Gaussian noise on the lookahead's actions, one draw per window shared by every
    branch (common random numbers), so that branches whose futures fall under small errors rank
    lower: a plan through states the teacher holds under noise (0: the teacher alone)."""
    lookahead_draws: int = 1
    """Beam: lookaheads per window, each from the branches' states with its own noise draw
    (shared by every branch), their scores averaged: with `lookahead_noise`, a branch ranks by
    how its future holds under several errors rather than under one (costs that many times the
    lookahead's steps)."""
    lookahead_through_falls: bool = False
    """Beam, in a task with `fall_termination`: the lookahead runs on through a fall (its future
    ends only where the tracking error does) while the committed path still ends at one. With the
    lookahead stopped at falls too, the walk loop's search ended at step 61-66 (seeds 0, 1); with
    it running through them, at step 255, upright to 245; but roll and spinkick, upright 0.90 and
    0.89 with the lookahead stopped at falls, are 0.20 and 0.49 through them (BENCHMARKS.md,
    "Tracked and upright")."""
    error_weight: float = 10.0
    """Beam: weight of the tracking error (the task's termination error) at the end of a window
    in the score, against the reward summed since the clip's first frame."""
    horizon: int = 6
    """Control steps each candidate sequence is scored over."""
    commit: int = 2
    """Steps of the best sequence kept before searching again."""
    iterations: int = 4
    """CEM iterations per search."""
    elites: int = 8
    """Best samples the next iteration's mean and std are fitted to."""
    sigma: float = 0.2
    """Std of the offsets (actions are in [-1, 1]): the beam's branches', CEM's first
    iteration's (its figures of before 2026-12-22 used 0.3)."""
    backtrack: int = 0
    """Steps back from where the episode fell that the first retry starts from; the k-th retry
    after a fall at the same place goes back k times as far (0: no backtracking, the search as
    `comic bench planner` measured it)."""
    retries: int = 0
    """Retries after falls at one place (the furthest step reached) before the longest episode
    found is accepted; the k-th searches with (1 + k) times the iterations until it passes that
    place."""

    def __post_init__(self) -> None:
        if self.method not in ("beam", "cem"):
            raise OptionError("method", self.method, "must be 'beam' or 'cem'")
        if self.lookahead < 0 or not self.error_weight >= 0 or not self.lookahead_noise >= 0:
            raise OptionError(
                "lookahead/error_weight/lookahead_noise",
                (self.lookahead, self.error_weight, self.lookahead_noise),
                "must be >= 0",
            )
        for name in ("horizon", "commit", "iterations", "elites", "beams", "window",
                     "lookahead_draws"):  # fmt: skip
            if getattr(self, name) < 1:
                raise OptionError(name, getattr(self, name), "must be >= 1")
        if self.commit > self.horizon:
            raise OptionError("commit", self.commit, f"must be <= horizon ({self.horizon})")
        for name in ("backtrack", "retries"):
            if getattr(self, name) < 0:
                raise OptionError(name, getattr(self, name), "must be >= 0")
        if not self.sigma >= 0:
            raise OptionError("sigma", self.sigma, "must be >= 0")


def _map_rows(state: dict, num_envs: int, fn) -> dict:
    """`state` with `fn` applied to every array whose first axis is the `num_envs` environments."""

    def go(v):
        if isinstance(v, dict):
            return {k: go(x) for k, x in v.items()}
        if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == num_envs:
            return fn(v)
        return v

    return go(state)


def take_rows(state: dict, rows: np.ndarray, num_envs: int) -> dict:
    """Environments `rows` [n] of a `TrackingTask.get_state` snapshot of `num_envs` environments,
    as a snapshot of n (a row may repeat)."""
    return _map_rows(state, num_envs, lambda v: v[rows].copy())


def take_row(state: dict, row: int, num_envs: int) -> dict:
    """Environment `row` of a `TrackingTask.get_state` snapshot, as a snapshot of one row."""
    return _map_rows(state, num_envs, lambda v: v[row : row + 1].copy())


def broadcast_row(state: dict, num_envs: int) -> dict:
    """A one-row snapshot (`take_row`) repeated into `num_envs` environments."""
    return _map_rows(state, 1, lambda v: np.repeat(v, num_envs, axis=0))


def broadcast_state(state: dict, row: int, num_envs: int) -> dict:
    """A `TrackingTask.get_state` snapshot with environment `row` copied into every environment."""
    return broadcast_row(take_row(state, row, num_envs), num_envs)


def expert_action_of(obs: dict[str, np.ndarray], offsets: np.ndarray) -> np.ndarray:
    """The expert's action [B, nu] from observation groups that hold the teacher's action
    ('reference_action'): the teacher plus `offsets` [B, nu], clipped to [-1, 1]."""
    return np.clip(obs["reference_action"] + offsets, -1.0, 1.0)


def expert_action(task: TrackingTask, offsets: np.ndarray) -> np.ndarray:
    """The expert's action [B, nu] in `task`'s current state (`expert_action_of` its obs)."""
    return expert_action_of(task.obs, offsets)


def _score(task: TrackingTask, start: dict, offsets: np.ndarray) -> np.ndarray:
    """[B] reward plus steps survived of each environment's offset sequence [B, h, nu] from `start`."""
    task.set_state(start)
    alive = np.ones(task.num_envs, bool)
    score = np.zeros(task.num_envs)
    for t in range(offsets.shape[1]):
        step = task.step(expert_action(task, offsets[:, t]))
        score += np.where(alive, step.reward + 1.0, 0.0)
        alive &= ~np.asarray(step.terminated)
        if np.asarray(step.truncated).any():  # all rows share the frame: the clip ends for all
            break
    return score


class Plan(NamedTuple):
    """The expert's episode on one clip from its first frame."""

    tracked: float
    """Steps of the episode, the last one included, over the steps it could have lasted."""
    reward_per_step: float
    """The task's tracking reward, averaged over the episode's steps."""
    offsets: np.ndarray
    """[steps, nu]: what it added to the teacher's actions at each step (frame t: row t)."""
    rewards: np.ndarray
    """[steps] the task's reward at each step."""
    retries: int
    """Backtracking searches it ran."""


def _search(
    task: TrackingTask, start: dict, mean: np.ndarray, config: PlannerConfig, rng, iterations: int
) -> np.ndarray:
    """The best offset sequence [h, nu] that CEM finds from `start` around `mean` [h, nu]."""
    b = task.num_envs
    std = np.full(mean.shape, config.sigma)
    for _ in range(iterations):
        offsets = mean + std * rng.standard_normal((b, *mean.shape))
        offsets[0] = mean
        elite = offsets[np.argsort(-_score(task, start, offsets))[: config.elites]]
        mean, std = elite.mean(axis=0), np.maximum(elite.std(axis=0), 0.02)
    return elite[0]


Progress = Callable[[int, int, int], None]
"""`progress(steps kept, steps of the clip, retries so far)`, called after each search."""


def _start(task: TrackingTask, clip: int, seed: int, start: dict | None = None) -> int:
    """Every environment at the clip's first frame, or in the one-row snapshot `start`
    (`take_row`) of a state on the clip; the steps an episode from there can last."""
    if not task.config.reference_action:
        raise ValueError("the planner adds to the teacher: build the task with reference_action")
    b = task.num_envs
    frame = 0
    if start is None:
        task.reset(seed)
        task.reset_to(np.arange(b), np.full(b, clip), np.zeros(b, np.int64))
    else:  # the snapshot holds all a reset would set
        if int(start["clip_index"][0]) != clip:
            raise ValueError(f"the snapshot is of clip {int(start['clip_index'][0])}, not {clip}")
        task.set_state(broadcast_row(start, b))
        frame = int(start["time_step"][0])
    return max(int(task.ref.num_frames[clip]) - task.max_ref_step - 1 - frame, 0)


def _plan(offsets: list[np.ndarray] | np.ndarray, rewards: list[float] | np.ndarray, bound: int,
          nu: int, retries: int) -> Plan:  # fmt: skip
    return Plan(
        tracked=len(offsets) / max(bound, 1),
        reward_per_step=float(np.sum(rewards)) / max(len(offsets), 1),
        offsets=np.asarray(offsets).reshape(-1, nu),
        rewards=np.asarray(rewards, dtype=np.float64).reshape(-1),
        retries=retries,
    )


def plan_clip(
    task: TrackingTask,
    clip: int,
    config: PlannerConfig,
    seed: int = 0,
    progress: Progress | None = None,
    saved: dict | None = None,
    save: Callable[[dict], None] | None = None,
) -> Plan:
    """The expert's episode on clip `clip` from its first frame, by the search `config.method`
    names: the longest one it found (the more rewarded of equally long ones). The beam search
    hands its state to `save` as it goes and goes on from a `saved` one (`plan_clip_beam`)."""
    if config.method == "beam":
        return plan_clip_beam(task, clip, config, seed, progress, saved=saved, save=save)
    if saved is not None:
        raise ValueError("only the beam search goes on from a saved state")
    return plan_clip_cem(task, clip, config, seed, progress)


class _Stage(NamedTuple):
    """The beams after one window."""

    state: dict
    """Their snapshot (one row per beam)."""
    score: np.ndarray
    """[k] reward summed from the clip's first frame."""
    parent: np.ndarray
    """[k] the beam of the stage before that each branched from."""
    offsets: np.ndarray
    """[k, w, nu] the offsets of their last window."""
    rewards: np.ndarray
    """[k, w] its rewards."""


def _trace(stages: list[_Stage], beam: int) -> tuple[list[np.ndarray], list[float]]:
    """The offsets and rewards, step by step from the first frame, of beam `beam` of the last
    stage."""
    offsets: list[np.ndarray] = []
    rewards: list[float] = []
    for st in reversed(stages[1:]):
        offsets[:0], rewards[:0] = list(st.offsets[beam]), list(st.rewards[beam])
        beam = int(st.parent[beam])
    return offsets, rewards


def _lookahead(task: TrackingTask, steps: int, noise: np.ndarray | None = None) -> np.ndarray:
    """[B] reward plus one per step survived of the teacher alone over the next `steps` steps,
    plus `noise` [steps, nu] on every branch's actions where given."""
    shape = (task.num_envs, task.action_size)
    offsets = np.zeros((steps, task.action_size)) if noise is None else noise
    alive = np.ones(task.num_envs, bool)
    score = np.zeros(task.num_envs)
    for t in range(steps):
        step = task.step(expert_action(task, np.broadcast_to(offsets[t], shape)))
        score += np.where(alive, step.reward + 1.0, 0.0)
        alive &= ~np.asarray(step.terminated)
    return score


def _lookaheads(task: TrackingTask, after: dict, steps: int, config: PlannerConfig, rng
                ) -> np.ndarray:  # fmt: skip
    """[B] `_lookahead` from the snapshot `after` (the task stands in it), averaged over
    `config.lookahead_draws` draws of `config.lookahead_noise`."""
    total = np.zeros(task.num_envs)
    with _through_falls(task, config.lookahead_through_falls):
        for k in range(config.lookahead_draws):
            if k:
                task.set_state(after)
            noise = None  # (no draw at 0: the plans of before stay as they were)
            if config.lookahead_noise:
                noise = config.lookahead_noise * rng.standard_normal((steps, task.action_size))
            total += _lookahead(task, steps, noise)
    return total / config.lookahead_draws


@contextlib.contextmanager
def _through_falls(task: TrackingTask, through: bool) -> Iterator[None]:
    """Within it (`through`), a fall does not end `task`'s episodes; the task's options after."""
    kept = task.config
    if through:
        task.config = dataclasses.replace(kept, fall_termination=False)
    try:
        yield
    finally:
        task.config = kept


_Best = tuple[list[np.ndarray], list[float]]
"""The longest episode found so far: its offsets and rewards, step by step."""


def _snapshot(stages: list[_Stage], done: int, best: _Best,
              counts: tuple[int, int, int], rng: np.random.Generator) -> dict:  # fmt: skip
    """The beam search's state between two windows, as plain data (`_resumed` reads it)."""
    nu = stages[0].offsets.shape[-1]
    return {
        "stages": [st._asdict() for st in stages],
        "done": done,
        "best_offsets": np.asarray(best[0], np.float64).reshape(-1, nu),
        "best_rewards": np.asarray(best[1], np.float64),
        "frontier_level_retries": list(counts),
        "rng": rng.bit_generator.state,
    }


def _resumed(saved: dict | None, rng: np.random.Generator, root: _Stage
             ) -> tuple[list[_Stage], int, _Best, int, int, int]:  # fmt: skip
    """(stages, done, best, frontier, level, retries) of a `_snapshot`, `rng` set to its state;
    without one, those of a search at its `root`."""
    if saved is None:
        return [root], 0, ([], []), 0, 0, 0
    rng.bit_generator.state = saved["rng"]
    stages = [_Stage(**st) for st in saved["stages"]]
    best = (list(saved["best_offsets"]), [float(r) for r in saved["best_rewards"]])
    frontier, level, retries = (int(c) for c in saved["frontier_level_retries"])
    return stages, int(saved["done"]), best, frontier, level, retries


def plan_clip_beam(
    task: TrackingTask,
    clip: int,
    config: PlannerConfig,
    seed: int = 0,
    progress: Progress | None = None,
    start: dict | None = None,
    steps: int | None = None,
    saved: dict | None = None,
    save: Callable[[dict], None] | None = None,
) -> Plan:
    """A beam search from the clip's first frame, as SAMCON (Liu et al. 2010) tracks mocap: the
    `beams` kept states each branch into B / beams samples, each holding one random offset (std
    `sigma`; one per beam is the teacher alone) for `window` steps; the branches still alive are
    scored by their reward since the first frame, less `error_weight` times their tracking error,
    plus the teacher's `lookahead` from there (with `lookahead_noise` on its actions, averaged
    over `lookahead_draws`), and the best `beams` are kept. Where every branch falls, the search
    goes back `backtrack` steps (then twice as far, ...) and draws again, up to `retries` times
    at one place; the episode is the longest found. `save`, where given, gets the search's state
    (plain data) before each window; from such a state, `saved`, it goes on exactly.

    With `start` (a one-row snapshot, `take_row`, of a state on the clip: a policy's, say) it
    searches from there instead, and with `steps` for at most that many steps; the lookahead
    still sees as far as the clip goes on. That is the expert asked at a state its own plan never
    reached (`comic distill --dagger-labels search`)."""
    b, nu = task.num_envs, task.action_size
    end = _start(task, clip, seed, start)
    bound = end if steps is None else min(steps, end)
    rng = np.random.default_rng(seed)
    root = _Stage(take_rows(task.get_state(), np.zeros(1, np.intp), b), np.zeros(1),
                  np.zeros(1, np.intp), np.zeros((1, 0, nu)), np.zeros((1, 0)))  # fmt: skip
    stages, done, best, frontier, level, retries = _resumed(saved, rng, root)
    while done < bound:
        if save is not None:
            save(_snapshot(stages, done, best, (frontier, level, retries), rng))
        st, w = stages[-1], min(config.window, bound - done)
        k = len(st.score)
        parent = np.arange(b) % k
        task.set_state(take_rows(st.state, parent, k))
        offsets = np.repeat(config.sigma * rng.standard_normal((b, 1, nu)), w, axis=1)
        offsets[:k] = 0.0
        alive, lived = np.ones(b, bool), np.zeros(b, np.intp)
        rewards = np.zeros((b, w))
        for t in range(w):
            step = task.step(expert_action(task, offsets[:, t]))
            rewards[:, t] = np.where(alive, step.reward, 0.0)
            lived += alive
            alive &= ~np.asarray(step.terminated)
        score = st.score[parent] + rewards.sum(axis=1)
        rank = score - config.error_weight * np.asarray(step.info["termination_error"])
        after = task.get_state()
        if config.lookahead and alive.any() and done + w < end:
            rank = rank + _lookaheads(task, after, min(config.lookahead, end - done - w),
                                      config, rng)  # fmt: skip
        if alive.any():
            top = np.argsort(-np.where(alive, rank, -np.inf))[: min(config.beams, alive.sum())]
            stages.append(_Stage(take_rows(after, top, b), score[top], parent[top],
                                 offsets[top], rewards[top]))  # fmt: skip
            done += w
            if progress is not None:
                progress(done, bound, retries)
            continue
        # every branch fell in this window: the episode of the one that lived longest
        row = int(np.lexsort((score, lived))[-1])
        kept, got = _trace(stages, int(parent[row]))
        kept, got = kept + list(offsets[row, : lived[row]]), got + list(rewards[row, : lived[row]])
        if (len(kept), sum(got)) > (len(best[0]), sum(best[1])):
            best = (kept, got)
        if len(kept) > frontier:
            frontier, level = len(kept), 0
        level += 1
        if level > config.retries or config.backtrack == 0:
            break
        retries += 1
        back = -(-level * config.backtrack // config.window)  # windows, rounded up
        del stages[max(1, len(stages) - back) :]
        done = sum(s.rewards.shape[1] for s in stages)
    else:
        best = _trace(stages, int(np.argmax(stages[-1].score)))
    return _plan(*best, bound, nu, retries)


def plan_clip_cem(
    task: TrackingTask,
    clip: int,
    config: PlannerConfig,
    seed: int = 0,
    progress: Progress | None = None,
) -> Plan:
    """A cross-entropy search from the clip's first frame, with its progressive backtracking
    (the module's docstring): the longest episode its searches and retries found (the more
    rewarded of equally long ones)."""
    b, nu = task.num_envs, task.action_size
    bound = _start(task, clip, seed)
    rng = np.random.default_rng(seed)
    # before each kept step: the state (row 0) and the search's warm start there, so a retry can
    # go back to any of them
    states: list[dict] = []
    warm: list[np.ndarray] = []
    kept: list[np.ndarray] = []
    rewards: list[float] = []
    best: tuple[list[np.ndarray], list[float]] = ([], [])
    frontier, level, retries = 0, 0, 0
    mean = np.zeros((config.horizon, nu))
    while len(kept) < bound:
        start = broadcast_state(task.get_state(), 0, b)
        h = min(config.horizon, bound - len(kept))
        # a retry searches harder until it is past where the last try fell
        effort = config.iterations * (1 + (level if len(kept) < frontier else 0))
        seq = _search(task, start, mean[:h], config, rng, effort)
        if progress is not None:
            progress(len(kept), bound, retries)
        task.set_state(start)
        terminated = False
        for t in range(min(config.commit, h)):
            states.append(take_row(task.get_state(), 0, b))
            warm.append(np.pad(seq[t:], ((0, t), (0, 0))))
            step = task.step(expert_action(task, seq[t]))
            kept.append(seq[t])
            rewards.append(float(step.reward[0]))
            terminated = bool(step.terminated[0])
            if terminated or step.truncated[0]:
                break
        if not terminated:
            if len(kept) >= bound or step.truncated[0]:
                best = (kept, rewards)
                break
            mean = np.concatenate([seq[config.commit :], np.zeros((config.commit, nu))])
            mean = np.pad(mean, ((0, max(0, config.horizon - len(mean))), (0, 0)))
            continue
        if (len(kept), sum(rewards)) > (len(best[0]), sum(best[1])):
            best = (list(kept), list(rewards))
        if len(kept) > frontier:
            frontier, level = len(kept), 0
        level += 1
        if level > config.retries or config.backtrack == 0:
            break
        # the k-th retry from one frontier goes back k * backtrack steps from where it fell
        back = max(0, len(kept) - 1 - level * config.backtrack)
        retries += 1
        task.set_state(broadcast_row(states[back], b))
        mean = warm[back]
        del states[back:], warm[back:], kept[back:], rewards[back:]
    return _plan(*best, bound, nu, retries)


class Rollouts(NamedTuple):
    """Episodes of the expert from a clip's first frame, each step's executed action the expert's
    plus noise: what the distillation learns from. Steps after a row's episode ended are masked."""

    obs: dict[str, np.ndarray]
    """Group -> [R, T, ...] the observations before each step ('proprio', 'reference', ...)."""
    label: np.ndarray
    """[R, T, nu] the expert's clean action at that state: clip(teacher + offset_t)."""
    executed: np.ndarray
    """[R, T, nu] the action taken: label plus Gaussian noise, clipped."""
    alive: np.ndarray
    """[R, T] bool: the row's episode was still running at this step."""
    reward: np.ndarray
    """[R, T] the task's reward of each step (0 where not alive)."""


def expert_rollouts(
    task: TrackingTask,
    clip: int,
    offsets: np.ndarray,
    noise: float,
    seed: int = 0,
    noise_steps: int = 0,
) -> Rollouts:
    """`task.num_envs` episodes of the expert (the teacher plus `offsets` [T, nu]) on clip `clip`
    from its first frame, with N(0, noise^2) added to every executed action except in row 0,
    which is the expert itself. The expert is asked at each row's own state: its teacher part is
    feedback on that state, its offsets are those of the step. `noise_steps` > 0 adds the noise
    in one burst of that many steps per row, the rows' bursts spread evenly over the clip, the
    expert alone before and after: rows that leave the expert's path late in the clip and
    recover onto it (or fall), where noise at every step ends every row early."""
    r, steps = task.num_envs, len(offsets)
    burst = min(noise_steps, steps)
    first = np.zeros(r, np.int64)
    if burst and r > 1:
        first[1:] = np.round(np.linspace(0, steps - burst, r - 1)).astype(np.int64)
    rng = np.random.default_rng(seed)
    task.reset(seed)
    task.reset_to(np.arange(r), np.full(r, clip), np.zeros(r, np.int64))
    obs: dict[str, list[np.ndarray]] = {k: [] for k in task.obs}
    label = np.zeros((r, steps, task.action_size), np.float32)
    executed = np.zeros_like(label)
    alive = np.zeros((r, steps), bool)
    reward = np.zeros((r, steps), np.float32)
    running = np.ones(r, bool)
    for t in range(steps):
        for k, v in task.obs.items():
            obs[k].append(v.copy())
        label[:, t] = expert_action(task, np.broadcast_to(offsets[t], (r, task.action_size)))
        noisy = (first <= t) & (t < first + burst) if burst else np.ones(r, bool)
        scale = np.where(noisy, noise, 0.0)[:, None]
        scale[0] = 0.0
        executed[:, t] = np.clip(
            label[:, t] + scale * rng.standard_normal(label[:, t].shape), -1, 1
        )
        alive[:, t] = running
        step = task.step(executed[:, t])
        reward[:, t] = np.where(running, step.reward, 0.0)
        running &= ~(np.asarray(step.terminated) | np.asarray(step.truncated))
        if not running.any():
            break
    stacked = {k: np.stack(v, axis=1) for k, v in obs.items()}
    t_end = len(obs[next(iter(obs))])
    pad = lambda x: np.pad(x, [(0, 0), (0, steps - t_end)] + [(0, 0)] * (x.ndim - 2))  # noqa: E731
    return Rollouts(
        obs={k: pad(v) for k, v in stacked.items()},
        label=label,
        executed=executed,
        alive=alive,
        reward=reward,
    )
