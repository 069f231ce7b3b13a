"""The contract between batched tasks and agents.

A task holds B environments. `reset` and `step` take and return arrays with leading dimension B;
finished environments are reset automatically inside `step`: the returned `obs` is then the first
observation of the new episode, and `final_obs` holds the last observation of the episode that ended
(for bootstrapping on truncation).

A task declares its observation groups (`obs_spec`: group -> `ObsGroup`, in the order the networks
concatenate them) with the roles they play, and its reward terms, named and already weighted: the
terms of a step sum to its reward. Agents read only this contract (`comic.agents` names no task).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

HIGH = "high"
"""Role: the high level (the task's own policy, which outputs the latent z) sees the group."""
LOW = "low"
"""Role: the low level pi_LL(a | s, z) sees the group (proprioception only: it is shared by tasks)."""
VALUE = "value"
"""Role: the value function sees the group."""
LEARNER = "learner"
"""Role: only the learner's losses read the group, at the step's own state (e.g. a teacher's action);
no network sees it and the trajectory's next observation leaves it out."""
ROLES = (HIGH, LOW, VALUE, LEARNER)


@dataclass(frozen=True)
class ObsGroup:
    """One observation group: its per-environment shape, roles and encoding."""

    shape: tuple[int, ...]
    """Per-environment shape; networks see it flattened."""
    roles: tuple[str, ...]
    """Which of `ROLES` read the group (none: observed, read by no network, as the clip id with
    `TrackingConfig.value_clip_id` off)."""
    normalize: bool = False
    """Standardise by running mean and variance (the learner keeps them, `ObsStats`)."""
    onehot: int = 0
    """> 0: the group is an index [1] that networks see as a one-hot of this size."""

    def __post_init__(self) -> None:
        bad = [r for r in self.roles if r not in ROLES]
        if bad:
            raise ValueError(f"observation roles must be some of {ROLES}, got {self.roles}")
        if LEARNER in self.roles and len(self.roles) > 1:
            raise ValueError("a 'learner' group is read by the losses only: no other role")

    @property
    def size(self) -> int:
        """Flattened size (one-hot groups: the one-hot's)."""
        return self.onehot if self.onehot else int(np.prod(self.shape)) if self.shape else 1


class TimeStep(NamedTuple):
    obs: dict[str, np.ndarray]
    """Observation group name → [B, ...] (e.g. 'proprio', 'reference', 'clip_id', 'time_in_clip')."""
    reward: np.ndarray
    """[B] total reward of the transition just taken (0 after reset)."""
    reward_terms: dict[str, np.ndarray]
    """Term name → [B] its weighted contribution: the terms sum to `reward`."""
    terminated: np.ndarray
    """[B] bool: the episode ended by failure (no bootstrap)."""
    truncated: np.ndarray
    """[B] bool: the episode ended by time/clip end (bootstrap from `final_obs`)."""
    final_obs: dict[str, np.ndarray]
    """Like `obs`; rows of environments that just ended hold their last observation, others equal `obs`."""
    info: dict[str, np.ndarray]
    """Diagnostics, e.g. 'termination_error' [B], 'clip_index' [B], 'faults' [B]; evaluation reads
    'max_episode_length' [B] (normalised episode length) and 'body_pos_error' [B] where present."""


class BatchedTask(Protocol):
    num_envs: int
    action_size: int
    obs_spec: dict[str, ObsGroup]
    """Observation group → its shape and roles, in network order."""
    reward_terms: tuple[str, ...]

    def reset(self, seed: int) -> TimeStep: ...

    def step(self, action: np.ndarray) -> TimeStep:
        """`action` [B, action_size] in [-1, 1]."""
        ...


def obs_shapes(task: BatchedTask) -> dict[str, tuple[int, ...]]:
    """Group → per-environment shape, from the task's `obs_spec`."""
    return {g: spec.shape for g, spec in task.obs_spec.items()}
