"""A tracking run's mean policy on whole clips, frame by frame, for videos (`comic render --run`).

Each clip is tracked from its first frame, as the whole-clip evaluation does
(`comic.tasks.tracking.whole_clip_evaluation`), so the fractions the videos show are those
`comic eval` reports."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from comic.agents.actor import agent_functions
from comic.agents.checkpoints import load_run
from comic.agents.config import TrainConfig
from comic.agents.evaluation import mean_policy
from comic.agents.spec import spec_from_task
from comic.body import Body
from comic.tasks import tracking
from comic.tasks.tracking import ClipRollout, TrackingTask, TrackingTaskConfig


def run_tracking_task(config: TrainConfig) -> TrackingTask:
    """A one-environment tracking task of a run's clips; a clear error for other runs."""
    if not isinstance(config.task, TrackingTaskConfig):
        raise ValueError(f"{config.run_dir} is a {config.task_name!r} run, not a tracking run")
    return tracking.build(config.task, 1)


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
    fns = agent_functions(config.network, spec_from_task(task, config.task_name), None)
    ts = jax.tree_util.tree_map(jnp.asarray, ck["train_state"])
    step = fns.act_mean_by_task[config.task_name]
    return [
        tracking.rollout_clip(
            task,
            names.index(name),
            mean_policy(fns.networks, ts.params, ts.obs_stats, task.num_envs, 0, step),
        )
        for name in (clips or tuple(names[c] for c in task.usable_clips))
    ]


@dataclass(frozen=True)
class EpisodeRollout:
    """One episode of a walker task: poses [T, nq] (the start and after each step but the last),
    rewards [T], the task's target [T, 3] at each pose where it has one, frames per second."""

    body: Body
    qpos: np.ndarray
    reward: np.ndarray
    markers: np.ndarray | None
    fps: float


def rollout_episode(
    run_dir: str | Path, checkpoint: str | Path | None = None, seed: int = 0
) -> EpisodeRollout:
    """The mean policy of a run's checkpoint for one episode of its task (one environment)."""
    from comic.agents.spec import flatten_obs
    from comic.tasks import registry
    from comic.tasks.types import obs_shapes

    config, ck = load_run(run_dir, checkpoint)
    task: Any = registry.build_task(config.task, 1)
    if not hasattr(task, "sim"):
        raise ValueError(f"{run_dir}: its task {config.task_name!r} is not a walker task")
    if hasattr(task, "boxes"):
        raise ValueError(
            f"{run_dir}: rendering a corridor ({config.task_name!r}) is not built yet: the video "
            "would show the body on a flat floor"
        )
    fns = agent_functions(config.network, spec_from_task(task, config.task_name), None)
    ts = jax.tree_util.tree_map(jnp.asarray, ck["train_state"])
    act = mean_policy(
        fns.networks, ts.params, ts.obs_stats, 1, 0, fns.act_mean_by_task[config.task_name]
    )
    step = task.reset(seed)
    target = getattr(task, "target", None)
    qpos, reward, markers = [], [], []
    first = np.ones(1, bool)
    while True:
        qpos.append(task.sim.qpos[0].copy())
        if target is not None:
            markers.append(target[0].copy())
        action = act(flatten_obs(step.obs, obs_shapes(task)), first)
        step = task.step(np.clip(action, -1.0, 1.0))
        reward.append(float(step.reward[0]))
        first[:] = False
        if step.terminated[0] or step.truncated[0]:
            break
    return EpisodeRollout(
        task.body,
        np.asarray(qpos),
        np.asarray(reward),
        np.asarray(markers) if markers else None,
        1.0 / task.control_timestep,
    )
