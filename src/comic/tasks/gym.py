"""Gymnasium adapters of the batched tasks (paper sections 4 and 5), for other RL libraries.

Every task of the registry (`comic.tasks.registry`) is a gymnasium environment, registered as
`comic/<CamelName>-v0`: comic/Tracking-v0, comic/GoToTarget-v0, comic/Gaps-v0, comic/Walls-v0,
comic/GetUp-v0, comic/Catch-v0 and comic/Toy-v0. A task registered later gets its id from
`register()` (called again), and `TaskEnv(name)` / `TaskVectorEnv(name)` take any registered name.

- `TaskVectorEnv`: a `gymnasium.vector.VectorEnv` over one batched task (all environments in one
  batch, stepped in C on every core). It resets finished environments in the same step
  (`AutoresetMode.SAME_STEP`): `infos['final_obs']` holds their last observations (gymnasium's
  object array, None where running; `infos['final_obs_batched']` as [B, ...] arrays), masked by
  `infos['_final_obs']`.
- `TaskEnv`: a single environment with gymnasium's one-episode-at-a-time semantics (after
  `terminated or truncated`, call `reset`).
- `TrackingVectorEnv` and `TrackingEnv`: the same over tracking, built from a clip library (a
  `ClipLibrary` or a `--data` name) and `TrackingConfig` fields, as comic/Tracking-v0 takes them.

Both take the task's options (its registry entry's `config_type`) and, as keyword arguments,
fields to change in them or in the `WalkerConfig` they hold (e.g. `nthread=1`). Observations are a
`Dict` of the task's observation groups (`obs_spec`; learner-only groups are left out): a `Box` of
the group's shape and dtype, unbounded but for one-hot indices ([0, n - 1], int32) and the
corridors' first-person images (depth [0, max_depth] m, rgb [0, 1], float32 [H, W, C]). Actions
are position targets in [-1, 1]. The named reward terms come in `info['reward/<term>']`. A
non-finite action faults only its environment (the walker tasks: its physics is reset,
`info['faults']`, the episode terminated). Seeded resets reproduce.

    import gymnasium as gym, comic.tasks.gym
    env = gym.make("comic/Gaps-v0", nthread=1)
    vec = gym.make_vec("comic/Gaps-v0", num_envs=16)   # one batched simulator
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from comic.errors import OptionError
from comic.mocap.data import DEFAULT_DATA
from comic.mocap.library import ClipLibrary
from comic.tasks import registry
from comic.tasks.tracking import TrackingConfig, TrackingTask
from comic.tasks.types import LEARNER, BatchedTask, ObsGroup, TimeStep

TRACKING = "tracking"
ENV_ID = "comic/Tracking-v0"

IMAGE_BOUNDS: dict[str, Callable[[Any], tuple[float, float]]] = {
    "depth": lambda task: (0.0, float(task.options.max_depth)),
    "rgb": lambda task: (0.0, 1.0),
}
"""Image groups (the corridors' `vision`) -> the range of their values, from the task."""


def env_id(task: str) -> str:
    """The gymnasium id of registered task `task`: 'go_to_target' -> 'comic/GoToTarget-v0'."""
    return f"comic/{''.join(part.capitalize() for part in task.split('_'))}-v0"


# ---------------------------------------------------------------------------------------------
# Spaces and options.
# ---------------------------------------------------------------------------------------------


def group_space(task: BatchedTask, group: str, spec: ObsGroup) -> spaces.Box:
    """The space of one environment's observation group `group` of `task`."""
    if spec.onehot:
        return spaces.Box(0, spec.onehot - 1, spec.shape, np.int32)
    dtype = np.dtype(getattr(task, "obs_dtype", np.float32))
    low, high = IMAGE_BOUNDS[group](task) if group in IMAGE_BOUNDS else (-np.inf, np.inf)
    return spaces.Box(low, high, spec.shape, dtype)


def single_observation_space(task: BatchedTask) -> spaces.Dict:
    """The observation space of one environment of `task`: its groups but the learner's."""
    return spaces.Dict(
        {
            g: group_space(task, g, spec)
            for g, spec in task.obs_spec.items()
            if LEARNER not in spec.roles
        }
    )


def single_action_space(task: BatchedTask) -> spaces.Box:
    return spaces.Box(-1.0, 1.0, (task.action_size,), np.float32)


def replace_options(options: Any, changes: dict[str, Any]) -> Any:
    """The options dataclass `options` with `changes`: its own fields, or those of the
    dataclasses it holds (e.g. a `WalkerConfig`'s `nthread`); an error for a name none has."""
    if not changes:
        return options
    own = {f.name for f in dataclasses.fields(options)}
    new = {k: v for k, v in changes.items() if k in own}
    rest = {k: v for k, v in changes.items() if k not in own}
    for f in dataclasses.fields(options):
        sub = getattr(options, f.name)
        if f.name in new or not dataclasses.is_dataclass(sub) or isinstance(sub, type):
            continue
        mine = {k: v for k, v in rest.items() if k in _field_names(sub)}
        if mine:
            new[f.name] = replace_options(sub, mine)
            rest = {k: v for k, v in rest.items() if k not in mine}
    if rest:
        name = next(iter(rest))
        raise OptionError(name, rest[name], f"is no option of {type(options).__name__}")
    return dataclasses.replace(options, **new)


def _field_names(options: Any) -> set[str]:
    """Every field name of a dataclass and of the dataclasses it holds."""
    names = set()
    for f in dataclasses.fields(options):
        names.add(f.name)
        sub = getattr(options, f.name)
        if dataclasses.is_dataclass(sub) and not isinstance(sub, type):
            names |= _field_names(sub)
    return names


def build_task(
    task: str, num_envs: int, options: Any = None, overrides: dict[str, Any] | None = None
) -> BatchedTask:
    """The registered task `task` with `num_envs` environments: its options (default: the
    entry's defaults) with `overrides`."""
    entry = registry.get(task)
    options = entry.config_type() if options is None else options
    if not isinstance(options, entry.config_type):
        raise OptionError("options", type(options).__name__, f"{task} takes {entry.config_type}")
    return entry.build(replace_options(options, overrides or {}), num_envs, False)


def _infos(ts: TimeStep) -> dict[str, np.ndarray]:
    info = {f"reward/{k}": v for k, v in ts.reward_terms.items()}
    info.update(ts.info)
    return info


def _copy(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Copies of the task's arrays (a reset writes into them in place)."""
    return {k: np.array(v) for k, v in obs.items()}


# ---------------------------------------------------------------------------------------------
# The vector environments.
# ---------------------------------------------------------------------------------------------


class BatchedVectorEnv(VectorEnv):
    """The `num_envs` environments of a built batched task as one gymnasium vector environment
    (same-step autoreset). `task_name`: its registry name (the skills wrapper's networks use it)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, task: BatchedTask, task_name: str):
        self.task, self.task_name = task, task_name
        self.num_envs = task.num_envs
        self.single_observation_space = single_observation_space(task)
        self.single_action_space = single_action_space(task)
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, self.num_envs
        )
        self.action_space = gymnasium.vector.utils.batch_space(
            self.single_action_space, self.num_envs
        )
        self._seed = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start every environment afresh; the same `seed` gives the same starts (None: the
        last seed + 1)."""
        if seed is not None:
            self._seed = int(seed)
        else:
            self._seed += 1
        ts = self.task.reset(self._seed)
        return _copy(ts.obs), _infos(ts)

    def step(self, actions):
        ts = self.task.step(np.asarray(actions, dtype=np.float64))
        infos = _infos(ts)
        done = ts.terminated | ts.truncated
        if done.any():
            # gymnasium's convention: an object array of per-env observations, None where running
            final = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(done):
                final[i] = {k: v[i] for k, v in ts.final_obs.items()}
            infos["final_obs"] = final
            infos["_final_obs"] = done
            infos["final_obs_batched"] = ts.final_obs
        return _copy(ts.obs), ts.reward, ts.terminated, ts.truncated, infos


class TaskVectorEnv(BatchedVectorEnv):
    """`num_envs` environments of registered task `task` (same-step autoreset)."""

    def __init__(
        self, task: str = "go_to_target", num_envs: int = 16, options: Any = None, **overrides: Any
    ):
        """`options`: the task's options (default: its defaults); `overrides`: fields of them."""
        super().__init__(build_task(task, num_envs, options, overrides), task)


def _library(library: ClipLibrary | str | Path) -> ClipLibrary:
    if isinstance(library, ClipLibrary):
        return library
    from comic.mocap.data import open_library

    return open_library(library)


def _tracking_config(
    config: TrackingConfig | None, num_envs: int, overrides: dict[str, Any]
) -> TrackingConfig:
    base = config or TrackingConfig()
    return dataclasses.replace(base, num_envs=num_envs, **overrides)


class TrackingVectorEnv(BatchedVectorEnv):
    """`num_envs` tracking environments as one gymnasium vector environment (same-step autoreset)."""

    def __init__(
        self,
        library: ClipLibrary | str | Path = DEFAULT_DATA,
        num_envs: int = 16,
        config: TrackingConfig | None = None,
        **config_overrides: Any,
    ):
        """`library`: clips or a `--data` name (see `comic.mocap.data.open_library`);
        `config_overrides`: `TrackingConfig` fields."""
        config = _tracking_config(config, num_envs, config_overrides)
        super().__init__(TrackingTask(_library(library), config), TRACKING)


# ---------------------------------------------------------------------------------------------
# The single environments.
# ---------------------------------------------------------------------------------------------


class BatchedEnv(gymnasium.Env):
    """The one environment of a built batched task (`num_envs` 1) with gymnasium's episode
    semantics."""

    metadata = {"render_modes": []}

    def __init__(self, task: BatchedTask, task_name: str):
        if task.num_envs != 1:
            raise ValueError(f"a single environment needs a task of 1 env, got {task.num_envs}")
        self.task, self.task_name = task, task_name
        self.observation_space = single_observation_space(task)
        self.action_space = single_action_space(task)
        self._next: dict[str, np.ndarray] | None = None
        self._seeded = False

    def _next_info(self) -> dict[str, np.ndarray]:
        """The reset info of an episode the task began when the last one ended."""
        return {}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None or not self._seeded or self._next is None:
            # the task's own generator drives episode starts; seed it from gymnasium's
            ts = self.task.reset(int(self.np_random.integers(2**31)))
            self._seeded = True
            obs, info = ts.obs, _infos(ts)
        else:
            # the batched task already began the next episode when the last one ended
            obs, info = self._next, self._next_info()
        self._next = None
        return _row(obs), _row(info)

    def step(self, action):
        if self._next is not None:
            raise RuntimeError("the episode has ended: call reset()")
        ts = self.task.step(np.asarray(action, dtype=np.float64)[None])
        done = bool(ts.terminated[0] or ts.truncated[0])
        if done:
            self._next = _copy(ts.obs)
        return (
            _row(ts.final_obs),
            float(ts.reward[0]),
            bool(ts.terminated[0]),
            bool(ts.truncated[0]),
            _row(_infos(ts)),
        )


class TaskEnv(BatchedEnv):
    """One environment of registered task `task`."""

    def __init__(self, task: str = "go_to_target", options: Any = None, **overrides: Any):
        """`options`: the task's options (default: its defaults); `overrides`: fields of them."""
        super().__init__(build_task(task, 1, options, overrides), task)


class TrackingEnv(BatchedEnv):
    """One tracking environment with gymnasium's episode semantics."""

    def __init__(
        self,
        library: ClipLibrary | str | Path = DEFAULT_DATA,
        config: TrackingConfig | None = None,
        **config_overrides: Any,
    ):
        config = _tracking_config(config, 1, config_overrides)
        super().__init__(TrackingTask(_library(library), config), TRACKING)

    def _next_info(self) -> dict[str, np.ndarray]:
        return {"clip_index": self.task.clip_index.copy()}  # type: ignore[attr-defined]


def _row(d: dict[str, np.ndarray]) -> dict[str, Any]:
    """Row 0 of every [1, ...] array (copies, so later steps cannot change them)."""
    return {k: np.array(v[0]) for k, v in d.items()}


def register() -> list[str]:
    """Register every task of the registry with gymnasium (single env and vector entry point),
    each once: comic/Tracking-v0 takes a clip library (`TrackingEnv`), the others their options
    (`TaskEnv`). Returns the ids registered by this call."""
    new = []
    for name in registry.names():
        eid = env_id(name)
        if eid in gymnasium.registry:
            continue
        if name == TRACKING:
            entry, vector, kwargs = "TrackingEnv", "TrackingVectorEnv", {}
        else:
            entry, vector, kwargs = "TaskEnv", "TaskVectorEnv", {"task": name}
        gymnasium.register(
            id=eid,
            entry_point=f"comic.tasks.gym:{entry}",
            vector_entry_point=f"comic.tasks.gym:{vector}",
            kwargs=kwargs,
        )
        new.append(eid)
    return new


register()
