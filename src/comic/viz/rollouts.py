"""A tracking run's mean policy on whole clips, frame by frame, for videos (`comic render --run`).

Each clip is tracked from its first frame, as the whole-clip evaluation does
(`comic.tasks.tracking_entry.whole_clip_evaluation`), so the fractions the videos show are those
`comic eval` reports."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from comic.agents.runs import Run, open_run
from comic.sim.vision import EGOCENTRIC
from comic.tasks import tracking
from comic.tasks.corridors import CorridorTask
from comic.tasks.tracking import ClipRollout, TrackingTask
from comic.tasks.walker import WalkerTask


def rollout_clips(
    run_dir: str | Path | Run,
    clips: tuple[str, ...] = (),
    checkpoint: str | Path | None = None,
    task: TrackingTask | None = None,
    max_steps: int | None = None,
) -> list[ClipRollout]:
    """Run the mean policy of a tracking run's checkpoint on each clip of `clips` (default: every
    clip long enough) from its first frame, as the whole-clip evaluation does (for at most
    `max_steps` steps each). `task`: a tracking task of the run's clips to use (any number of
    environments; the first one counts)."""
    run = run_dir if isinstance(run_dir, Run) else open_run(run_dir)
    task = task if task is not None else run.tracking_task()
    names = task.library.names
    unknown = [c for c in clips if c not in names]
    if unknown:
        raise ValueError(
            f"clips {unknown} are not in the run's data; its clips: {', '.join(names)}"
        )
    short = [c for c in clips if names.index(c) not in task.usable_clips]
    if short:
        raise ValueError(f"clips {short} are too short to start an episode in")
    acting = run.policy(task, run.checkpoint(checkpoint))
    return [
        tracking.rollout_clip(task, names.index(name), acting.act(task.num_envs), max_steps)
        for name in (clips or tuple(names[c] for c in task.usable_clips))
    ]


@dataclass(frozen=True)
class TaskRollout:
    """The mean policy in one episode of a walker task, frame by frame."""

    task: str
    model: mujoco.MjModel
    """The task's model (the walker in its arena: a ball, boxes)."""
    qpos: np.ndarray
    """[n, model.nq] the poses of the episode's first n frames (the arena's bodies included)."""
    reward: np.ndarray
    """[n] the reward of each step."""
    terminated: bool
    fps: float
    terms: dict[str, np.ndarray] = field(default_factory=dict)
    """Reward term name -> [n] its weighted share of each step's reward."""
    markers: np.ndarray | None = None
    """[n, 3] the task's target at each frame, where it has one (go-to-target)."""
    camera: str | None = None
    """A camera of the model whose view is shown beside the body (the corridors' egocentric
    camera, at the resolution the policy sees)."""


def walker_task_names(run: Run) -> tuple[str, ...]:
    """The walker tasks of a run that are not tracking: its main task and its joint ones."""
    return tuple(n for n in run.task_names if n != "tracking")


def rollout_task(
    run_dir: str | Path | Run, name: str, checkpoint: str | Path | None = None, seed: int = 0,
    max_steps: int = 1000,
) -> TaskRollout:  # fmt: skip
    """The mean policy of task `name` of a run (its main or a joint task) for one episode from a
    start of the task's own (seeded), at most `max_steps` steps."""
    run = run_dir if isinstance(run_dir, Run) else open_run(run_dir)
    task = run.task(name)
    if not isinstance(task, WalkerTask):
        raise ValueError(f"task {name!r} is not a walker task: nothing to render")
    target = getattr(task, "target", None)
    act = run.policy(task, run.checkpoint(checkpoint), name).act(1, seed)
    step = task.reset(seed)
    model, camera = task.tm.model, None
    if isinstance(task, CorridorTask):  # its course, as environment 0 has it for the episode
        model, camera = task.course_model(0), EGOCENTRIC
    qpos, reward, first = [task.sim.qpos[0].copy()], [], np.ones(1, bool)
    terms: dict[str, list[float]] = {}
    markers = [] if target is None else [target[0].copy()]
    for _ in range(max_steps):
        obs = {g: v.reshape(1, -1) for g, v in step.obs.items()}
        step = task.step(np.clip(act(obs, first), -1.0, 1.0))
        reward.append(float(step.reward[0]))
        for k, v in step.reward_terms.items():
            terms.setdefault(k, []).append(float(v[0]))
        first = step.terminated | step.truncated
        if first[0]:
            break
        qpos.append(task.sim.qpos[0].copy())
        if target is not None:
            markers.append(target[0].copy())
    return TaskRollout(
        name, model, np.array(qpos), np.array(reward), bool(step.terminated[0]),
        1.0 / task.control_timestep, {k: np.array(v) for k, v in terms.items()},
        np.array(markers) if markers else None, camera,
    )  # fmt: skip
