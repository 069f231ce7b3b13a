"""Go to a target (paper section 5, transfer): the walker on an 8 x 8 m floor is rewarded 1 on
every step its root is within 1 m (horizontally) of a target on the floor.

Equal to dm_control's `locomotion.tasks.go_to_target.GoToTarget` with the position-controlled CMU
humanoid (2020) and the settings of dm_control's `examples/basic_cmu_2019.py` (control step 0.03 s,
physics step 0.005 s, 30 s episodes): the walker starts in its upright pose at rest, walker and
target uniform over the floor; with `moving_target` (the paper's "a new target after reaching it")
the target moves to a new uniform place once the walker has been rewarded 10 times at it; the
episode fails when a non-foot geom touches the ground. The task observes the target in the walker's
root frame ('target'). tests/tasks/test_go_to_target_oracle.py compares it with dm_control's.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from comic.errors import OptionError
from comic.sim.model import Arena
from comic.tasks import registry
from comic.tasks.types import HIGH, LOW, VALUE, ObsGroup
from comic.tasks.walker import (
    CONTROL_TIMESTEP,
    Transition,
    WalkerConfig,
    WalkerFeatures,
    WalkerTask,
    to_ego,
)

UPRIGHT_HEIGHT = 1.143
"""Root height of the 2020 walker's upright start pose (dm_control's `_UPRIGHT_POS_V2020`)."""
UPRIGHT_QUAT = np.array([0.859, 1.0, 1.0, 0.859]) / np.linalg.norm([0.859, 1.0, 1.0, 0.859])
"""Its root orientation (dm_control's `_UPRIGHT_QUAT`, normalised as `set_pose` does)."""


@dataclass(frozen=True)
class GoToTargetConfig(WalkerConfig):
    """Options of the go-to-target task (dm_control's defaults and example settings)."""

    floor_size: float = 8.0
    """Side of the square floor (m); walker and target start uniformly on it."""
    distance_tolerance: float = 1.0
    """Rewarded while the root is closer than this (m, horizontally) to the target."""
    moving_target: bool = True
    """Move the target after `steps_before_moving_target` rewarded steps (the paper's setting;
    dm_control's default is False)."""
    steps_before_moving_target: int = 10
    """Rewarded steps at a target before it moves."""
    control_timestep: float = CONTROL_TIMESTEP
    """Seconds per control step."""
    time_limit: float = 30.0
    """Episodes end (truncated) once the physics time reaches this (s)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.floor_size > 0:
            raise OptionError("floor_size", self.floor_size, "must be > 0")
        if not self.distance_tolerance > 0:
            raise OptionError("distance_tolerance", self.distance_tolerance, "must be > 0")
        if self.steps_before_moving_target < 1:
            raise OptionError(
                "steps_before_moving_target", self.steps_before_moving_target, "must be >= 1"
            )
        if not self.time_limit > 0:
            raise OptionError("time_limit", self.time_limit, "must be > 0")


def upright_qpos(qpos0: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """[n, nq] the walker's upright start pose (joints at qpos0) at horizontal positions xy [n, 2]."""
    qpos = np.repeat(qpos0[None], len(xy), axis=0)
    qpos[:, 0:2] = xy
    qpos[:, 2] = UPRIGHT_HEIGHT
    qpos[:, 3:7] = UPRIGHT_QUAT
    return qpos


def nonfoot_ground_contacts(counts: np.ndarray) -> np.ndarray:
    """[B] contacts of non-foot geoms with the ground from the 'ground_contacts' sensors
    [B, sets, 3] (per ground set: all, left foot subtree, right foot subtree)."""
    return (counts[..., 0] - counts[..., 1] - counts[..., 2]).sum(axis=-1)


class GoToTargetTask(WalkerTask):
    """B environments of go-to-target; per environment the target [3] and the rewarded steps at it."""

    name = "go_to_target"
    reward_terms = ("at_target",)
    _state_arrays = ("target", "reward_count")

    def __init__(self, config: GoToTargetConfig = GoToTargetConfig()):
        super().__init__(config, config.control_timestep, arena=Arena(ground_contacts=True))
        self.options = config
        self.target = np.zeros((config.num_envs, 3))
        """[B, 3] the target's world position (on the floor, z = 0)."""
        self.reward_count = np.zeros(config.num_envs, np.int64)
        """[B] rewarded steps since the target last moved (counted with `moving_target` only)."""
        self._qpos0 = self.tm.model.qpos0[: self.body.nq].copy()
        self.obs_spec = {
            "proprio": ObsGroup((self.proprio_size,), (HIGH, LOW, VALUE), normalize=True),
            "target": ObsGroup((3,), (HIGH, VALUE), normalize=True),
        }

    def _next_target_xy(self, n: int) -> np.ndarray:
        """[n, 2] new target positions (uniform over the floor)."""
        return self._uniform_xy(n)

    def _uniform_xy(self, n: int) -> np.ndarray:
        half = self.options.floor_size / 2
        return self._rng.uniform(-half, half, (n, 2))

    def _start(self, envs: np.ndarray) -> None:
        n = envs.size
        self.target[envs, :2] = self._next_target_xy(n)
        self.target[envs, 2] = 0.0
        self.reward_count[envs] = 0
        self._place(
            envs, upright_qpos(self._qpos0, self._uniform_xy(n)), np.zeros((n, self.body.nv))
        )

    def start_at(self, envs: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, target: np.ndarray):
        """Start environments `envs` [n] at qpos [n, nq], qvel [n, nv] with targets [n, 3]."""
        self.target[envs] = target
        self.reward_count[envs] = 0
        self._place(envs, qpos, qvel)

    def _transition(self, f: WalkerFeatures, faults: np.ndarray) -> Transition:
        o = self.options
        counts = self.tm.sensors["ground_contacts"].take(self.sim.sensordata)
        terminated = nonfoot_ground_contacts(counts) > 0
        if o.moving_target:
            # dm_control moves the target (after_step) before it rewards the step (get_reward)
            move = np.flatnonzero(self.reward_count >= o.steps_before_moving_target)
            if move.size:
                self.target[move, :2] = self._next_target_xy(move.size)
                self.reward_count[move] = 0
        distance = np.linalg.norm(self.target[:, :2] - f.root_xpos[:, :2], axis=1)
        at_target = distance < o.distance_tolerance
        if o.moving_target:
            self.reward_count += at_target
        truncated = (self.sim.time >= o.time_limit) & ~terminated
        terms = {"at_target": at_target.astype(np.float64)}
        return Transition(terms, terminated, truncated, {"target_distance": distance})

    def _observe(self, f: WalkerFeatures, rows: np.ndarray | None) -> dict[str, np.ndarray]:
        sel = slice(None) if rows is None else rows
        target_ego = to_ego(self.target[sel] - f.root_xpos, f.root_xmat)
        return {
            "proprio": self.proprioception(f, rows),
            "target": target_ego.astype(self.obs_dtype),
        }


def build(options: GoToTargetConfig, num_envs: int, learner_groups: bool = False) -> GoToTargetTask:
    """The go-to-target task of a run, with `num_envs` environments."""
    return GoToTargetTask(dataclasses.replace(options, num_envs=num_envs))


registry.register(registry.TaskEntry("go_to_target", GoToTargetConfig, build))  # type: ignore[arg-type]
