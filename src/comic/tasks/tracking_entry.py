"""The tracking task as a training run names it: built on either backend, and its evaluations.

`comic.tasks.tracking` holds the task on the CPU (`TrackingTask`), its options and a run's options
(`TrackingTaskConfig`); `comic.tasks.tracking_warp` its twin on a device (`WarpTrackingTask`), built
from the CPU task. This module sits above both: `build` picks the backend a run asks for (importing
the warp twin only then), and it registers the task (`comic.tasks.registry.MODULES`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from comic.errors import ClipError, UserError
from comic.mocap.data import open_library
from comic.mocap.library import ClipLibrary
from comic.sim import mjwarp
from comic.tasks import registry
from comic.tasks.expert_plans import ExpertPath, expert_set, frame_offsets
from comic.tasks.tracking import TrackingConfig, TrackingTask, TrackingTaskConfig


def build(options: TrackingTaskConfig, num_envs: int, learner_groups: bool = False) -> TrackingTask:
    """The tracking task of a run: `num_envs` environments; `learner_groups` adds the teacher."""
    library = open_library(options.data, options.subset)
    config = dataclasses.replace(
        options.tracking, num_envs=num_envs, reference_action=learner_groups
    )
    if options.backend == "warp":
        mjwarp.require("--backend warp")
    try:
        task = _task(library, config, options.backend)
    except ClipError as e:  # say which option gave the clips
        raise ClipError(f"--data {options.data}", e.problem) from None
    if options.experts is not None and (
        learner_groups or options.residual or options.expert_starts
    ):
        ref, names = task.ref, tuple(library.names)
        planned = expert_set(options.experts, names)
        task.expert_offsets = frame_offsets(
            options.experts, names, planned, ref.offset, ref.num_frames, task.action_size
        )
        if options.expert_starts:
            task.expert_path = expert_path(task, {c: len(o) for c, o in planned.items()})
    task.residual, task.expert_starts = options.residual, options.expert_starts
    return task


def expert_path(task: TrackingTask, planned: dict[int, int]) -> ExpertPath:
    """The states of the experts' own episodes (`task.expert_offsets` on the teacher) on the
    `planned` clips (clip -> its plan's steps): each replayed from the clip's first frame in a
    one-environment copy of `task` for its plan's steps or until it ends (a fall)."""
    if task.expert_offsets is None:
        raise ValueError("the task has no experts")
    one = TrackingTask(task.library, dataclasses.replace(task.config, num_envs=1, nthread=1))
    one.expert_offsets = task.expert_offsets
    rows: list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]] = []
    for clip in sorted(set(planned) & set(task.usable_clips)):
        one.reset(0)
        one.reset_to(np.zeros(1, np.intp), np.full(1, clip), np.zeros(1, np.int64))
        for t in range(min(planned[clip], int(one._last_step[clip]))):
            rows.append((int(clip), t, one.sim.qpos[0].copy(), one.sim.qvel[0].copy(),
                         one.sim.act[0].copy()))  # fmt: skip
            step = one.step(one._teacher(None, exact=True))
            if bool(step.terminated[0]) or bool(step.truncated[0]):
                break
    if not rows:
        raise UserError("--expert-starts", "the expert set plans none of the run's clips")
    return ExpertPath(*(np.array(column) for column in zip(*rows, strict=True)))


def _task(library: ClipLibrary, config: TrackingConfig, backend: str) -> TrackingTask:
    if backend == "warp":
        from comic.tasks.tracking_warp import WarpTrackingTask

        return WarpTrackingTask(library, config)  # type: ignore[return-value]
    return TrackingTask(library, config)


def whole_clip_task(task: TrackingTask) -> TrackingTask:
    """A copy of a tracking task whose episodes start at each clip's first frame, one environment
    per clip (`TrackingConfig.start_at_clip_start`), on the same backend; a residual policy's
    expert with it."""
    n = task.usable_clips.size
    config = dataclasses.replace(task.config, num_envs=n, start_at_clip_start=True)
    copy = _task(task.library, config, getattr(task, "backend", "cpu"))
    if task.residual:
        copy.expert_offsets, copy.residual = task.expert_offsets, task.residual
    return copy


def whole_clip_evaluation(task: TrackingTask) -> list[registry.Evaluation]:
    """Every clip once from its first frame ('clip/...'): there the normalised episode length is
    the fraction of the whole clip tracked (from random starts even an untrained policy scores
    about 0.5); environment i tracks the i-th usable clip."""
    names = tuple(task.library.names[c] for c in task.usable_clips)
    return [registry.Evaluation("clip/", whole_clip_task(task), names, clip_groups(task))]


def clip_groups(task: TrackingTask) -> tuple[tuple[str, tuple[int, ...]], ...]:
    """The whole-clip evaluation's environments of the clips and of the loops (clips repeated
    cycle after cycle, `deepmimic_loops`'), each group where it has any: the headline figures of
    `comic eval` and `comic skills show`."""
    looped = [task.library.clips[c].report.get("loop_cycles", 1.0) > 1 for c in task.usable_clips]
    groups = (
        ("clips", tuple(i for i, loop in enumerate(looped) if not loop)),
        ("loops", tuple(i for i, loop in enumerate(looped) if loop)),
    )
    return tuple((name, envs) for name, envs in groups if envs)


registry.register(
    registry.TaskEntry(
        "tracking",
        TrackingTaskConfig,
        build,
        whole_clip_evaluation,
        teacher=True,  # type: ignore[arg-type]
    )
)
