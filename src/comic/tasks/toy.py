"""A tiny batched tracking task with the shape of the humanoid one (paper section 4), in numpy.

B point masses in the plane track reference "clips": circles of clip-specific radius, speed and
direction. Like mocap tracking, an episode starts at a random frame of a random clip (never in its
last `min_frames_left` frames) with the body on the reference; the policy sees its own state
('proprio') and the next `reference_steps` reference positions relative to itself ('reference');
the episode terminates when the position error exceeds `termination_error` and is truncated at
the clip's end. The reward is two named terms, weighted by `REWARD_WEIGHTS`.

It exists to develop and test the agent fast (the learning test), and obeys `BatchedTask`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from comic.errors import OptionError
from comic.tasks import registry
from comic.tasks.types import HIGH, LOW, VALUE, ObsGroup, TimeStep

REWARD_WEIGHTS = {"position": 0.7, "velocity": 0.3}
"""Each reward term is its weight times its kernel; the reward is their sum."""


@dataclass(frozen=True)
class ToyTaskConfig:
    """Parameters of the point-mass tracking task."""

    num_clips: int = 4
    """Number of reference circles."""
    clip_length: int = 60
    """Frames per clip."""
    reference_steps: int = 3
    """Future reference frames observed (t+1 .. t+reference_steps)."""
    dt: float = 0.1
    """Seconds per control step."""
    max_speed: float = 1.0
    """Speed (units/s) commanded by an action of norm 1 per axis."""
    termination_error: float = 0.25
    """Position error (units) beyond which an episode fails."""
    min_frames_left: int = 10
    """Episodes never start in a clip's last `min_frames_left` frames."""

    def __post_init__(self) -> None:
        for name in ("num_clips", "reference_steps", "dt", "max_speed"):
            if not getattr(self, name) > 0:
                raise OptionError(name, getattr(self, name), "must be > 0")
        if self.clip_length <= self.min_frames_left + self.reference_steps:
            raise OptionError(
                "clip_length", self.clip_length, "must exceed min_frames_left + reference_steps"
            )
        if self.termination_error <= 0:
            raise OptionError("termination_error", self.termination_error, "must be > 0")


def position_reward(err: np.ndarray) -> np.ndarray:
    """exp(-(err / 0.1)^2) of the position error [B] (units)."""
    return np.exp(-((err / 0.1) ** 2))


def velocity_reward(vel_err: np.ndarray) -> np.ndarray:
    """exp(-(err / 0.5)^2) of the velocity error [B] (units/s)."""
    return np.exp(-((vel_err / 0.5) ** 2))


class ToyTrackingTask:
    """`BatchedTask` of B point masses tracking circles; deterministic given `reset(seed)`."""

    name = "toy"
    reward_terms: tuple[str, ...] = tuple(REWARD_WEIGHTS)

    def __init__(self, num_envs: int, config: ToyTaskConfig | None = None):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.config = config or ToyTaskConfig()
        self.num_envs = num_envs
        self.num_clips = self.config.num_clips
        self.action_size = 2
        c = self.config
        self.obs_spec = {
            "proprio": ObsGroup((4,), (HIGH, LOW, VALUE), normalize=True),
            "reference": ObsGroup((c.reference_steps, 2), (HIGH, VALUE), normalize=True),
            "clip_id": ObsGroup((c.num_clips,), (VALUE,)),
            "time_in_clip": ObsGroup((), (VALUE,)),
        }
        self.obs_shapes = {g: spec.shape for g, spec in self.obs_spec.items()}
        # Clip c: a circle of radius r_c traversed at angular speed w_c (sign = direction).
        k = np.arange(c.num_clips)
        radius = 0.4 + 0.2 * (k % 2)
        omega = (0.5 + 0.25 * (k // 2)) * np.where(k % 3 == 0, 1.0, -1.0)
        t = np.arange(c.clip_length) * c.dt
        phase = omega[:, None] * t[None, :] + k[:, None]
        self._ref_pos = np.stack(
            [radius[:, None] * np.cos(phase), radius[:, None] * np.sin(phase)], -1
        )
        self._ref_vel = np.gradient(self._ref_pos, c.dt, axis=1)
        self._rng = np.random.default_rng(0)
        self._pos = np.zeros((num_envs, 2))
        self._vel = np.zeros((num_envs, 2))
        self._clip = np.zeros(num_envs, np.int64)
        self._frame = np.zeros(num_envs, np.int64)
        self._start = np.zeros(num_envs, np.int64)

    _STATE = ("_pos", "_vel", "_clip", "_frame", "_start")

    def get_state(self) -> dict:
        """Everything the next steps depend on, as plain arrays and the random generator's state;
        `set_state` on a task of the same config continues exactly."""
        return {
            **{name: getattr(self, name).copy() for name in self._STATE},
            "rng": self._rng.bit_generator.state,
        }

    def set_state(self, state: dict) -> None:
        """Continue from a `get_state` snapshot."""
        for name in self._STATE:
            want = getattr(self, name)
            got = np.asarray(state[name])
            if got.shape != want.shape:
                raise ValueError(f"snapshot's {name} is {got.shape}, this task's {want.shape}")
            setattr(self, name, got.astype(want.dtype, copy=True))
        self._rng = np.random.default_rng()
        self._rng.bit_generator.state = state["rng"]

    # ---------------------------------------------------------------------------------------------
    def _start_episodes(self, mask: np.ndarray) -> None:
        n = int(mask.sum())
        if n == 0:
            return
        c = self.config
        clip = self._rng.integers(0, c.num_clips, size=n)
        frame = self._rng.integers(0, c.clip_length - c.min_frames_left, size=n)
        self._clip[mask], self._frame[mask], self._start[mask] = clip, frame, frame
        self._pos[mask] = self._ref_pos[clip, frame]
        self._vel[mask] = self._ref_vel[clip, frame]

    def _obs(self) -> dict[str, np.ndarray]:
        c = self.config
        idx = np.minimum(
            self._frame[:, None] + np.arange(1, c.reference_steps + 1), c.clip_length - 1
        )
        ref = self._ref_pos[self._clip[:, None], idx] - self._pos[:, None, :]
        return {
            "proprio": np.concatenate([self._pos, self._vel], -1).astype(np.float32),
            "reference": ref.astype(np.float32),
            "clip_id": np.eye(c.num_clips, dtype=np.float32)[self._clip],
            "time_in_clip": (self._frame / (c.clip_length - 1)).astype(np.float32),
        }

    def reset(self, seed: int) -> TimeStep:
        """Start every environment at a random frame of a random clip, drawn from `seed`."""
        self._rng = np.random.default_rng(seed)
        self._start_episodes(np.ones(self.num_envs, bool))
        obs = self._obs()
        zeros = np.zeros(self.num_envs, np.float32)
        false = np.zeros(self.num_envs, bool)
        return TimeStep(
            obs, zeros, {k: zeros for k in self.reward_terms}, false, false, obs, self._info(zeros)
        )

    def _info(self, err: np.ndarray) -> dict[str, np.ndarray]:
        c = self.config
        return {
            "termination_error": err.astype(np.float32),
            "body_pos_error": err.astype(np.float32),
            "clip_index": self._clip.copy(),
            "max_episode_length": (c.clip_length - 1 - self._start).astype(np.float32),
        }

    def step(self, action: np.ndarray) -> TimeStep:
        """Move each point by dt * max_speed * clip(action); `action` [B, 2]."""
        c = self.config
        action = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        if action.shape != (self.num_envs, 2):
            raise ValueError(f"action must have shape {(self.num_envs, 2)}, got {action.shape}")
        self._vel = c.max_speed * action
        self._pos = self._pos + c.dt * self._vel
        self._frame = self._frame + 1
        target = self._ref_pos[self._clip, self._frame]
        err = np.linalg.norm(self._pos - target, axis=-1)
        vel_err = np.linalg.norm(self._vel - self._ref_vel[self._clip, self._frame], axis=-1)
        w = REWARD_WEIGHTS
        terms = {
            "position": w["position"] * position_reward(err),
            "velocity": w["velocity"] * velocity_reward(vel_err),
        }
        reward = terms["position"] + terms["velocity"]
        terminated = err > c.termination_error
        truncated = ~terminated & (self._frame >= c.clip_length - 1)
        info = self._info(err)
        final_obs = self._obs()
        done = terminated | truncated
        self._start_episodes(done)
        obs = self._obs()
        return TimeStep(
            obs=obs,
            reward=reward.astype(np.float32),
            reward_terms={k: v.astype(np.float32) for k, v in terms.items()},
            terminated=terminated,
            truncated=truncated,
            final_obs=final_obs,
            info=info,
        )


def build(options: ToyTaskConfig, num_envs: int, learner_groups: bool = False) -> ToyTrackingTask:
    """The toy task of a run (it has no learner-only groups)."""
    return ToyTrackingTask(num_envs, options)


registry.register(registry.TaskEntry("toy", ToyTaskConfig, build))
