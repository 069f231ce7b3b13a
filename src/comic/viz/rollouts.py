"""A tracking run's mean policy on whole clips, frame by frame, for videos (`comic render --run`).

Each clip is tracked from its first frame, as the whole-clip evaluation does
(`comic.tasks.tracking.whole_clip_evaluation`), so the fractions the videos show are those
`comic eval` reports."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from comic.agents.actor import agent_functions
from comic.agents.checkpoints import load_run, policy_of
from comic.agents.config import TrainConfig
from comic.agents.evaluation import mean_policy
from comic.agents.spec import spec_from_task
from comic.sim.vision import EGOCENTRIC
from comic.tasks import registry, tracking
from comic.tasks.corridors import CorridorTask
from comic.tasks.tracking import ClipRollout, TrackingTask, TrackingTaskConfig
from comic.tasks.walker import WalkerTask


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
    max_steps: int | None = None,
) -> list[ClipRollout]:
    """Run the mean policy of a tracking run's checkpoint on each clip of `clips` (default: every
    clip long enough) from its first frame, as the whole-clip evaluation does (for at most
    `max_steps` steps each). `task`: a tracking task of the run's clips to use (any number of
    environments; the first one counts)."""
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
    params, obs_stats = policy_of(ck, fns.networks)
    step = fns.act_mean_by_task[config.task_name]
    return [
        tracking.rollout_clip(
            task,
            names.index(name),
            mean_policy(fns.networks, params, obs_stats, task.num_envs, 0, step),
            max_steps,
        )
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


def run_task_names(config: TrainConfig) -> tuple[str, ...]:
    """The walker tasks of a run that are not tracking: its main task and its joint ones."""
    names = (config.task_name, *config.joint_fractions())
    return tuple(n for n in names if n != "tracking")


def rollout_task(
    run_dir: str | Path, name: str, checkpoint: str | Path | None = None, seed: int = 0,
    max_steps: int = 1000,
) -> TaskRollout:  # fmt: skip
    """The mean policy of task `name` of a run (its main or a joint task) for one episode from a
    start of the task's own (seeded), at most `max_steps` steps."""
    config, ck = load_run(run_dir, checkpoint)
    if name not in (config.task_name, *config.joint_fractions()):
        raise ValueError(f"{config.run_dir} trains no task {name!r}")
    entry = registry.get(name)
    options = config.task if name == config.task_name else entry.config_type()
    task = entry.build(options, 1, False)
    if not isinstance(task, WalkerTask):
        raise ValueError(f"task {name!r} is not a walker task: nothing to render")
    target = getattr(task, "target", None)
    fns = agent_functions(config.network, spec_from_task(task, name), None)
    params, obs_stats = policy_of(ck, fns.networks)
    act = mean_policy(fns.networks, params, obs_stats, 1, seed, fns.act_mean_by_task[name])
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
