"""Gymnasium adapters of the batched tracking task (paper section 4), for other RL libraries.

- `TrackingVectorEnv`: a `gymnasium.vector.VectorEnv` over one `TrackingTask` (all environments in
  one batch, stepped in C on every core). It resets finished environments in the same step
  (`AutoresetMode.SAME_STEP`): `infos['final_obs']` holds their last observations (gymnasium's
  object array, None where running; `infos['final_obs_batched']` as [B, ...] arrays), masked by
  `infos['_final_obs']`.
- `TrackingEnv`: a single environment, registered as `comic/Tracking-v0`, with gymnasium's
  one-episode-at-a-time semantics (after `terminated or truncated`, call `reset`).

Observations are a `Dict` of 'proprio', 'reference', 'clip_id' and 'time_in_clip' (see
`comic.tasks.tracking`); actions are position targets in [-1, 1]. The named reward terms come in
`info['reward/<term>']`.

    import gymnasium as gym, comic.tasks.gym
    env = gym.make("comic/Tracking-v0", library="deepmimic")
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from comic.mocap.data import DEFAULT_DATA
from comic.mocap.library import ClipLibrary
from comic.tasks.tracking import TrackingConfig, TrackingTask
from comic.tasks.types import TimeStep

ENV_ID = "comic/Tracking-v0"


def _library(library: ClipLibrary | str | Path) -> ClipLibrary:
    if isinstance(library, ClipLibrary):
        return library
    from comic.mocap.data import open_library

    return open_library(library)


def _config(
    config: TrackingConfig | None, num_envs: int, overrides: dict[str, Any]
) -> TrackingConfig:
    base = config or TrackingConfig()
    return dataclasses.replace(base, num_envs=num_envs, **overrides)


def single_observation_space(task: TrackingTask) -> spaces.Dict:
    """The observation space of one environment of `task`."""
    f = task.obs_dtype
    return spaces.Dict(
        {
            "proprio": spaces.Box(-np.inf, np.inf, task.obs_shapes["proprio"], f),
            "reference": spaces.Box(-np.inf, np.inf, task.obs_shapes["reference"], f),
            "clip_id": spaces.Box(0, len(task.library) - 1, (1,), np.int32),
            "time_in_clip": spaces.Box(-np.inf, np.inf, (1,), f),
        }
    )


def _infos(ts: TimeStep) -> dict[str, np.ndarray]:
    info = {f"reward/{k}": v for k, v in ts.reward_terms.items()}
    info.update(ts.info)
    return info


class TrackingVectorEnv(VectorEnv):
    """`num_envs` tracking environments as one gymnasium vector environment (same-step autoreset)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        library: ClipLibrary | str | Path = DEFAULT_DATA,
        num_envs: int = 16,
        config: TrackingConfig | None = None,
        **config_overrides: Any,
    ):
        """`library`: clips or a `--data` name (see `comic.mocap.data.open_library`);
        `config_overrides`: `TrackingConfig` fields."""
        self.task = TrackingTask(_library(library), _config(config, num_envs, config_overrides))
        self.num_envs = num_envs
        self.single_observation_space = single_observation_space(self.task)
        self.single_action_space = spaces.Box(-1.0, 1.0, (self.task.action_size,), np.float32)
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, num_envs)
        self._seed = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._seed = int(seed)
        else:
            self._seed += 1
        ts = self.task.reset(self._seed)
        return ts.obs, _infos(ts)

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
        return ts.obs, ts.reward, ts.terminated, ts.truncated, infos


class TrackingEnv(gymnasium.Env):
    """One tracking environment with gymnasium's episode semantics."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        library: ClipLibrary | str | Path = DEFAULT_DATA,
        config: TrackingConfig | None = None,
        **config_overrides: Any,
    ):
        self.task = TrackingTask(_library(library), _config(config, 1, config_overrides))
        self.observation_space = single_observation_space(self.task)
        self.action_space = spaces.Box(-1.0, 1.0, (self.task.action_size,), np.float32)
        self._next: dict[str, np.ndarray] | None = None
        self._seeded = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None or not self._seeded or self._next is None:
            # the task's own generator drives episode starts; seed it from gymnasium's
            ts = self.task.reset(int(self.np_random.integers(2**31)))
            self._seeded = True
            obs, info = ts.obs, _infos(ts)
        else:
            # the batched task already began the next episode when the last one ended
            obs, info = self._next, {"clip_index": self.task.clip_index.copy()}
        self._next = None
        return _row(obs), _row(info)

    def step(self, action):
        if self._next is not None:
            raise RuntimeError("the episode has ended: call reset()")
        ts = self.task.step(np.asarray(action, dtype=np.float64)[None])
        done = bool(ts.terminated[0] or ts.truncated[0])
        if done:
            self._next = ts.obs
        return (
            _row(ts.final_obs),
            float(ts.reward[0]),
            bool(ts.terminated[0]),
            bool(ts.truncated[0]),
            _row(_infos(ts)),
        )


def _row(d: dict[str, np.ndarray]) -> dict[str, Any]:
    """Row 0 of every [1, ...] array (copies, so later steps cannot change them)."""
    return {k: np.array(v[0]) for k, v in d.items()}


def register() -> None:
    """Register `comic/Tracking-v0` (single env and vector entry point) with gymnasium, once."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID,
            entry_point="comic.tasks.gym:TrackingEnv",
            vector_entry_point="comic.tasks.gym:TrackingVectorEnv",
        )


register()
