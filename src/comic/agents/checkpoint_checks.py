"""What a checkpoint may hold, checked as it is read: a file that holds anything else (a counter
of 10**18 or -1, a 5000-digit number, parameters that are a list, a clip index -1) is unreadable
(`CheckpointError`), as a truncated one is, so that a resume passes over it to the one before.

Also the names `comic train` gives the options a resumed run's config differs in.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from comic.errors import CheckpointError
from comic.tasks.types import BatchedTask

MAX_COUNT = 2**53
"""No counter of a checkpoint (env steps, updates, metrics rows) reaches this (it is where a
float64 stops counting in ones): a larger one is damage, not progress."""
COUNTERS = ("env_steps", "updates", "csv_rows")
INDEX_ARRAYS = ("clip_index", "time_step", "start_step", "_clip", "_frame", "_start")
"""Task snapshot arrays that index clips and frames (tracking's, the toy task's): whole numbers
>= 0 (`check_task_snapshots` bounds them above by the task's clips as a resume
reads the file, and `restore_task` again as it restores them)."""


def check_contents(tree: dict[str, Any], path: object) -> None:
    """Refuse (`CheckpointError`) a checkpoint body whose counters, sections or task indices are
    not what our code writes: a counter not a whole number in [0, `MAX_COUNT`), a wall time not a
    finite number >= 0, parameters not a mapping, an index array below 0, ..."""

    def bad(problem: str) -> CheckpointError:
        return CheckpointError(path, f"malformed: {problem}")

    for name in COUNTERS:
        if name in tree or name == "env_steps":
            v = tree.get(name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or not 0 <= v < MAX_COUNT:
                raise bad(f"{name} is {_short(v)}, not a whole number in 0..2**53")
    for name in ("wall_s", "next_eval"):
        v = tree.get(name, 0.0)
        ok = isinstance(v, int | float | np.number) and not isinstance(v, bool) and v >= 0
        if not ok or (name == "wall_s" and not math.isfinite(v)):
            raise bad(f"{name} is {_short(v)}, not a {'finite ' * (name == 'wall_s')}number >= 0")
    ts = tree["train_state"]
    if not isinstance(ts, dict) or not isinstance(ts.get("params"), dict):
        raise bad("its train_state holds no parameters (a mapping of arrays)")
    if not isinstance(ts.get("obs_stats", {}), dict):
        raise bad("its observation statistics are not a mapping")
    if not _finite(ts["params"]):
        raise CheckpointError(
            path, "the policy's parameters are not finite (the run diverged): lower --learning-rate"
        )
    for name, want in (("tasks", dict), ("window", dict), ("actor", dict), ("kind", str)):
        if tree.get(name) is not None and not isinstance(tree[name], want):
            raise bad(f"{name} is a {type(tree[name]).__name__}, not a {want.__name__}")
    for task, snapshot in tree.get("tasks", {}).items():
        if not (isinstance(snapshot, list | tuple) and len(snapshot) == 2):
            raise bad(f"the snapshot of task {task!r} is not a (kind, state) pair")
        state = snapshot[1]
        if isinstance(state, dict) and isinstance(state.get("episodes"), dict):
            state = state["episodes"]  # the warp task's
        for key in INDEX_ARRAYS if isinstance(state, dict) else ():
            v = state.get(key)
            if v is not None and not _whole_numbers(v):
                raise bad(f"task {task!r}: {key} holds {_short(v)}, not whole numbers >= 0")


def _finite(tree: Any) -> bool:
    """Whether every float array in the nested dicts and lists `tree` is finite."""
    if isinstance(tree, dict):
        return all(_finite(v) for v in tree.values())
    if isinstance(tree, list):
        return all(_finite(v) for v in tree)
    if isinstance(tree, np.ndarray | np.generic) and tree.dtype.kind == "f":
        return bool(np.isfinite(tree).all())
    return True


def _whole_numbers(v: Any) -> bool:
    a = np.asarray(v) if isinstance(v, np.ndarray | np.generic | int) else None
    return a is not None and a.dtype.kind in "iu" and bool((a >= 0).all())


def _short(v: Any) -> str:
    """`v` as a message shows it: at most 40 characters."""
    text = repr(v.tolist() if isinstance(v, np.ndarray) and v.size <= 8 else v)
    return text if len(text) <= 40 else text[:37] + "..."


def check_task_indices(task: BatchedTask, state: Any) -> None:
    """A `ValueError` where a task snapshot's clip or frame indices lie beyond the task's clips
    (tracking: `clip_index`, `time_step`, `start_step`; the toy task: `_clip`, `_frame`,
    `_start`): numpy would read a clip index -1 as the last clip and go on."""
    if not isinstance(state, dict):
        raise ValueError(f"the task's snapshot is a {type(state).__name__}, not a mapping")
    if isinstance(state.get("episodes"), dict):  # the warp task keeps them apart
        state = state["episodes"]
    ref, config = getattr(task, "ref", None), getattr(task, "config", object())
    if ref is not None and hasattr(ref, "num_frames") and "clip_index" in state:
        frames = np.asarray(ref.num_frames)
        clip, names = np.asarray(state["clip_index"]), ("time_step", "start_step")
    elif hasattr(config, "num_clips") and hasattr(config, "clip_length") and "_clip" in state:
        frames = np.full(int(config.num_clips), int(config.clip_length))
        clip, names = np.asarray(state["_clip"]), ("_frame", "_start")
    else:
        return
    if clip.dtype.kind not in "iu" or not ((clip >= 0) & (clip < len(frames))).all():
        raise ValueError(f"a clip index of the task's snapshot is outside 0..{len(frames) - 1}")
    for name in names:
        frame = np.asarray(state.get(name, 0))
        if np.shape(frame) not in ((), clip.shape) or frame.dtype.kind not in "iu":
            raise ValueError(f"the task's snapshot holds no whole-number {name} per environment")
        if not ((frame >= 0) & (frame < frames[clip])).all():
            raise ValueError(f"a {name} of the task's snapshot is beyond its clip's frames")


OPTION_NAMES = {"total_steps": "steps", "name": "task"}
"""Config leaves whose command-line option is not --<leaf> (the task's name is --task)."""


def option_differences(was: Any, now: Any) -> list[str]:
    """'--option (the run's X, now Y)' for each leaf of the config dicts `was` and `now`
    (`config_to_dict`'s) that differs, named as `comic train` names it: the leaf's name, its
    groups' prefixes left out (`vmpo.beta` is --beta)."""
    out = []
    for k in sorted(set(was) | set(now)):
        a, b = was.get(k), now.get(k)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            out += option_differences(a, b)
        else:
            option = "--" + OPTION_NAMES.get(k, k).replace("_", "-")
            out.append(f"{option} (the run's {a!r}, now {b!r})")
    return out


def check_task_snapshots(ck: dict[str, Any], tasks: dict[str, BatchedTask]) -> None:
    """Refuse (`CheckpointError`) checkpoint `ck` (`load_checkpoint`'s) where it keeps no snapshot
    of one of `tasks` or one whose clip or frame indices lie beyond that task's clips
    (`check_task_indices`): the bounds come from the task, so `read_checkpoint_file` cannot see
    them, and a resume passes over such a file as over a truncated one. A checkpoint of another
    kind (skills, distill: no tasks) passes, for the resume to refuse as what it is."""
    path = ck.get("path", "checkpoint")
    for name, task in tasks.items() if ck.get("kind") is None else ():
        snapshot = ck["tasks"].get(name)
        if snapshot is None or len(snapshot) != 2:
            raise CheckpointError(path, f"malformed: it keeps no snapshot of task {name!r}")
        if snapshot[0] == "state" and hasattr(task, "set_state"):
            try:
                check_task_indices(task, snapshot[1])
            except ValueError as e:
                raise CheckpointError(path, f"malformed: task {name!r}: {e}") from None
