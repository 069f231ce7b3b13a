"""A planner that may reset the simulator: how much of each clip can be tracked at all (`comic bench planner`).

No policy can use what this planner uses: it copies the simulation state into all B environments
and tries action sequences from it. At every second frame of a clip, from its first frame on, a
cross-entropy search (CEM) looks for offsets that, added to the feedback teacher's actions
(`TrackingConfig` defaults), score the most tracking reward over the next `horizon` control steps
(plus one per step survived); the first `commit` steps of the best sequence found are kept, and the
search goes on from the state they reach. The episode ends as the task's do, at its termination
threshold; the fraction of the clip tracked is the whole-clip normalised episode length of the
learning benchmark, so it reads as a rough ceiling beside the learners' curves (a better optimiser
could go further).

    comic bench planner                                   # all 15 bundled clips, ~7 min on one core
    comic bench planner --clips deepmimic_walk --horizon 12
    comic bench planner --data deepmimic_loops --clips deepmimic_walk_loop
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from benchmarks.common import print_figures
from comic.tasks.tracking import TrackingTask


@dataclass(frozen=True)
class PlannerConfig:
    """The cross-entropy search (its samples are the task's environments)."""

    horizon: int = 6
    """Control steps each candidate sequence is scored over."""
    commit: int = 2
    """Steps of the best sequence kept before searching again."""
    iterations: int = 4
    """CEM iterations per search."""
    elites: int = 8
    """Best samples the next iteration's mean and std are fitted to."""
    sigma: float = 0.3
    """Initial std of the offsets (actions are in [-1, 1])."""


def broadcast_state(state: dict, row: int, num_envs: int) -> dict:
    """A `TrackingTask.get_state` snapshot with environment `row` copied into every environment."""

    def copy(v):
        if isinstance(v, dict):
            return {k: copy(x) for k, x in v.items()}
        if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == num_envs:
            return np.repeat(v[row : row + 1], num_envs, axis=0)
        return v

    return copy(state)


def _score(task: TrackingTask, start: dict, offsets: np.ndarray) -> np.ndarray:
    """[B] reward plus steps survived of each environment's offset sequence [B, h, nu] from `start`."""
    task.set_state(start)
    alive = np.ones(task.num_envs, bool)
    score = np.zeros(task.num_envs)
    for t in range(offsets.shape[1]):
        step = task.step(np.clip(task.obs["reference_action"] + offsets[:, t], -1.0, 1.0))
        score += np.where(alive, step.reward + 1.0, 0.0)
        alive &= ~np.asarray(step.terminated)
        if np.asarray(step.truncated).any():  # all rows share the frame: the clip ends for all
            break
    return score


class Plan(NamedTuple):
    """The planner's episode on one clip from its first frame."""

    tracked: float
    """Steps of the episode, the last one included, over the steps it could have lasted."""
    reward_per_step: float
    """The task's tracking reward, averaged over the episode's steps."""
    offsets: np.ndarray
    """[steps, nu]: what it added to the teacher's actions at each step (frame t: row t)."""


def plan_clip(task: TrackingTask, clip: int, config: PlannerConfig, seed: int = 0) -> float:
    """The fraction of clip `clip` the planner tracks from its first frame (`Plan.tracked`)."""
    return plan_offsets(task, clip, config, seed).tracked


def plan_offsets(task: TrackingTask, clip: int, config: PlannerConfig, seed: int = 0) -> Plan:
    """The planner's episode on clip `clip` from its first frame."""
    if not task.config.reference_action:
        raise ValueError("the planner adds to the teacher: build the task with reference_action")
    b, nu = task.num_envs, task.action_size
    task.reset(seed)
    task.reset_to(np.arange(b), np.full(b, clip), np.zeros(b, np.int64))
    bound = int(task.ref.num_frames[clip]) - task.max_ref_step - 1  # the episode's steps
    rng = np.random.default_rng(seed)
    mean = np.zeros((config.horizon, nu))
    steps, kept, reward = 0, [], 0.0
    while steps < bound:
        start = broadcast_state(task.get_state(), 0, b)
        h = min(config.horizon, bound - steps)
        mean, std = mean[:h], np.full((h, nu), config.sigma)
        for _ in range(config.iterations):
            offsets = mean + std * rng.standard_normal((b, h, nu))
            offsets[0] = mean
            elite = offsets[np.argsort(-_score(task, start, offsets))[: config.elites]]
            mean, std = elite.mean(axis=0), np.maximum(elite.std(axis=0), 0.02)
        best = elite[0]
        task.set_state(start)
        for t in range(min(config.commit, h)):
            step = task.step(np.clip(task.obs["reference_action"] + best[t], -1.0, 1.0))
            steps += 1
            kept.append(best[t])
            reward += float(step.reward[0])
            if step.terminated[0] or step.truncated[0]:
                return Plan(steps / bound, reward / steps, np.array(kept))
        mean = np.concatenate([best[config.commit :], np.zeros((config.commit, nu))])
        mean = np.pad(mean, ((0, max(0, config.horizon - len(mean))), (0, 0)))
    return Plan(steps / bound, reward / max(steps, 1), np.array(kept))


def plan_bundled_clips(
    names: list[str] | None = None,
    samples: int = 64,
    config: PlannerConfig = PlannerConfig(),
    seed: int = 0,
    verbose: bool = False,
    data: str = "deepmimic",
) -> dict[str, float]:
    """`plan_offsets` on the clips `names` (default: all) of `data` (a bundled set or a path): each
    name gives the fraction tracked and NAME/reward_per_step the reward per step, with 'mean' and
    'mean/reward_per_step' over the clips."""
    from comic.mocap.data import open_library
    from comic.tasks.tracking import TrackingConfig

    lib = open_library(data)
    names = names or list(lib.names)
    task = TrackingTask(lib, TrackingConfig(num_envs=samples, reference_action=True))
    out: dict[str, float] = {}
    for name in names:
        t0 = time.perf_counter()
        plan = plan_offsets(task, lib.index(name), config, seed)
        out[name], out[f"{name}/reward_per_step"] = plan.tracked, plan.reward_per_step
        if verbose:
            print(
                f"{name:28s} tracked {plan.tracked:.2f}  reward per step {plan.reward_per_step:.3f}"
                f"  ({time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
    out["mean"] = float(np.mean([out[n] for n in names]))
    out["mean/reward_per_step"] = float(np.mean([out[f"{n}/reward_per_step"] for n in names]))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--clips", nargs="+", default=None, help="clip names (default: all)")
    p.add_argument("--samples", type=int, default=64, help="CEM samples (environments)")
    p.add_argument("--horizon", type=int, default=PlannerConfig.horizon)
    p.add_argument("--sigma", type=float, default=PlannerConfig.sigma)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", default="deepmimic", help="the clips' data set (e.g. deepmimic_loops)")
    args = p.parse_args()
    config = PlannerConfig(horizon=args.horizon, sigma=args.sigma)
    out = plan_bundled_clips(args.clips, args.samples, config, args.seed, True, args.data)
    print(
        f"{'mean over clips':28s} tracked {out['mean']:.3f}  "
        f"reward per step {out['mean/reward_per_step']:.3f}"
    )
    print_figures(out)


if __name__ == "__main__":
    main()
