"""The registry of tasks: each task is one module that registers a `TaskEntry`; `comic train --task
NAME`, the evaluation and the agent find it here.

Adding a task is one module plus one line of `MODULES` (or a `register` call from anywhere, as the
tests do with tasks defined in the test file).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from comic.tasks.types import BatchedTask

MODULES: dict[str, str] = {
    "tracking": "comic.tasks.tracking_entry",
    "toy": "comic.tasks.toy",
    "go_to_target": "comic.tasks.go_to_target",
    "gaps": "comic.tasks.corridors",
    "walls": "comic.tasks.corridors",
    "get_up": "comic.tasks.get_up",
    "catch": "comic.tasks.catch",
}
"""Built-in task name → the module that registers it (imported when the task is first asked for)."""
DEFAULT_TASK = "tracking"
"""The task `comic train` learns unless told otherwise."""


@dataclass(frozen=True)
class Evaluation:
    """A fixed set of evaluation episodes a task adds to the default one: one episode per
    environment of `task`, logged under `prefix` (headline figures) and, per environment, under
    `prefix + names[i] + '/'` (the fraction tracked and the reward per step)."""

    prefix: str
    task: Any
    """A `BatchedTask`."""
    names: tuple[str, ...] = ()
    groups: tuple[tuple[str, tuple[int, ...]], ...] = ()
    """(name, environments) of groups whose episodes are also counted together, beside the
    per-environment figures: '<prefix>group/<name>/' tracked, reward_per_step and count
    (tracking: the clips and the loops)."""


@dataclass(frozen=True)
class TaskEntry:
    """A registered task."""

    name: str
    config_type: type
    """Its options: a frozen dataclass with defaults (the CLI shows its fields)."""
    build: Callable[..., BatchedTask]
    """`build(options, num_envs, learner_groups)`: the batched task; `learner_groups` asks for the
    groups only the learner reads (e.g. tracking's teacher action)."""
    evaluations: Callable[[Any], list[Evaluation]] = lambda task: []
    """Fixed evaluations beyond the default one (tracking: every clip once from its first frame),
    built from an evaluation task."""
    teacher: bool = False
    """With `learner_groups` the task observes 'reference_action', a teacher's action for the
    learner's imitation loss (`VMPOConfig.imitation_weight`)."""


_TASKS: dict[str, TaskEntry] = {}


def register(entry: TaskEntry) -> TaskEntry:
    """Add (or replace) a task."""
    _TASKS[entry.name] = entry
    return entry


def names() -> tuple[str, ...]:
    """Every task name known: built in and registered."""
    return tuple(dict.fromkeys([*MODULES, *_TASKS]))


def get(name: str) -> TaskEntry:
    """The entry of task `name` (importing its module if it is built in)."""
    if name not in _TASKS and name in MODULES:
        importlib.import_module(MODULES[name])
    if name not in _TASKS:
        raise ValueError(f"unknown task {name!r}; tasks: {', '.join(names())}")
    return _TASKS[name]


def find(name: str) -> TaskEntry | None:
    """The entry of task `name`, or None when no task of that name is known."""
    try:
        return get(name)
    except ValueError:
        return None


def entry_of(options: Any) -> TaskEntry:
    """The entry whose options type `options` is."""
    for name in names():
        entry = get(name)
        if type(options) is entry.config_type:
            return entry
    raise ValueError(f"{type(options).__name__} is the options type of no registered task")


def build_task(options: Any, num_envs: int, learner_groups: bool = False) -> BatchedTask:
    """The batched task whose options are `options`, with `num_envs` environments."""
    return entry_of(options).build(options, num_envs, learner_groups)
