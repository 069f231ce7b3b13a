"""Catching a ball (paper section 4, "complementary tasks"). No reference code exists for this
task; ours is defined here, and kept simple.

The body starts standing at rest (a standing frame of the clips, `comic.tasks.get_up`). A ball
(dm_control's soccer ball: radius 0.117 m, 0.45 kg) starts `throw_distance` away in a random
direction, 1-2 m high, and is thrown on the ballistic path that reaches, after a flight of
`flight_time`, a point within reach of the hands: `catch_height` above the ground and up to
`lateral` to the side of the body's root. Each control step is worth

    upright       0.1 * exp(-(h - h_stand)^2), h the head height, h_stand the standing one
    hand_contact  0.5 while the ball's centre is within its radius + 5 cm of a hand (the hand,
                  finger or thumb frame of either arm)
    ball_dropped  -1 on the step the ball touches the ground (its centre below radius + 1 cm)
    fall          -1 on the step the head drops below `fall_height`

and the episode ends when the ball lands or the body falls (terminated) or after `episode_steps`
(truncated): holding the ball off the ground, upright, to the end earns the most. The task sees
proprioception and the ball's position and velocity in the root's frame ('ball' [6]).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from comic.errors import OptionError
from comic.mocap.data import DEFAULT_DATA, open_library
from comic.sim.model import Arena, Ball
from comic.tasks import registry
from comic.tasks.get_up import stand_reward, standing_frames, standing_height
from comic.tasks.types import HIGH, LOW, VALUE, ObsGroup
from comic.tasks.walker import (
    CONTROL_TIMESTEP,
    Transition,
    WalkerConfig,
    WalkerFeatures,
    WalkerTask,
    to_ego,
)

GRAVITY = 9.81
HANDS = ("lhand", "lfingers", "lthumb", "rhand", "rfingers", "rthumb")


@dataclass(frozen=True)
class CatchConfig:
    """Options of the ball-catching task."""

    data: str = DEFAULT_DATA
    """The clips whose standing frames give the start poses and the standing head height."""
    throw_distance: tuple[float, float] = (2.0, 4.0)
    """Range of the ball's horizontal start distance from the root, metres."""
    flight_time: tuple[float, float] = (0.6, 1.0)
    """Range of the seconds the ball takes to reach the catch point."""
    catch_height: tuple[float, float] = (0.9, 1.5)
    """Range of the catch point's height, metres."""
    lateral: float = 0.3
    """The catch point lies up to this far to the side of the root, metres."""
    fall_height: float = 0.8
    """The body has fallen when its head is below this, metres."""
    episode_steps: int = 100
    """Control steps per episode at most (3 s at 0.03 s)."""
    walker: WalkerConfig = WalkerConfig()
    """The walker's physics and proprioception."""

    def __post_init__(self) -> None:
        for name in ("throw_distance", "flight_time", "catch_height"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise OptionError(name, (lo, hi), "must be a range 0 < low <= high")
        if not self.lateral >= 0:
            raise OptionError("lateral", self.lateral, "must be >= 0")
        if not self.fall_height > 0:
            raise OptionError("fall_height", self.fall_height, "must be > 0")
        if self.episode_steps < 1:
            raise OptionError("episode_steps", self.episode_steps, "must be >= 1")


def throw_velocity(start: np.ndarray, target: np.ndarray, seconds: np.ndarray) -> np.ndarray:
    """[n, 3] the initial velocity that carries a ball from `start` [n, 3] to `target` [n, 3] in
    `seconds` [n] under gravity: target = start + v t - g t^2 / 2 (z up)."""
    t = seconds[:, None]
    drop = np.zeros_like(start)
    drop[:, 2] = -0.5 * GRAVITY * seconds**2
    return (target - start - drop) / t


class CatchTask(WalkerTask):
    """B environments of catching a thrown ball (a `BatchedTask`; see the module docstring).

    `info` holds 'head_height' [B], 'ball_height' [B] and 'hand_contact' [B] bool."""

    name = "catch"
    reward_terms: tuple[str, ...] = ("upright", "hand_contact", "ball_dropped", "fall")
    _state_arrays = ("steps",)

    def __init__(
        self, num_envs: int, options: CatchConfig, standing: np.ndarray, stand_height: float
    ):
        config = dataclasses.replace(options.walker, num_envs=num_envs)
        super().__init__(config, control_timestep=CONTROL_TIMESTEP, arena=Arena(ball=Ball()))
        self.options, self.standing, self.stand_height = options, standing, float(stand_height)
        assert self.tm.arena.ball is not None and self.tm.ball_qpos and self.tm.ball_qvel
        self.radius = self.tm.arena.ball.radius
        self.head = self.body.body_names.index("head")
        self.hands = [self.body.body_names.index(n) for n in HANDS]
        self.steps = np.zeros(num_envs, np.int64)
        self.obs_spec = {
            "proprio": ObsGroup((self.proprio_size,), (HIGH, LOW, VALUE), normalize=True),
            "ball": ObsGroup((6,), (HIGH, VALUE), normalize=True),
        }

    def _start(self, envs: np.ndarray) -> None:
        n, o, rng = envs.size, self.options, self._rng
        walker = self.standing[rng.integers(0, len(self.standing), n)]
        root = walker[:, :3].copy()
        angle = rng.uniform(0, 2 * np.pi, n)
        away = np.stack([np.cos(angle), np.sin(angle), np.zeros(n)], axis=1)
        side = np.stack([-np.sin(angle), np.cos(angle), np.zeros(n)], axis=1)
        start = root + rng.uniform(*o.throw_distance, n)[:, None] * away
        start[:, 2] = rng.uniform(1.0, 2.0, n)
        target = root + rng.uniform(-o.lateral, o.lateral, n)[:, None] * side
        target[:, 2] = rng.uniform(*o.catch_height, n)
        velocity = throw_velocity(start, target, rng.uniform(*o.flight_time, n))
        nq, nv = self.tm.model.nq, self.tm.model.nv
        qpos, qvel = np.zeros((n, nq)), np.zeros((n, nv))
        qpos[:, : self.body.nq] = walker
        bq, bv = self.tm.ball_qpos, self.tm.ball_qvel
        assert bq is not None and bv is not None
        qpos[:, bq] = np.concatenate([start, np.tile([1.0, 0, 0, 0], (n, 1))], axis=1)
        qvel[:, bv.start : bv.start + 3] = velocity
        self.steps[envs] = 0
        self._place(envs, qpos, qvel)

    def _ball(self, rows: np.ndarray | slice = slice(None)) -> tuple[np.ndarray, np.ndarray]:
        sd = self.sim.sensordata[rows]
        s = self.tm.sensors
        return s["ball_pos_world"].take(sd), s["ball_vel_world"].take(sd)

    def _transition(self, f: WalkerFeatures, faults: np.ndarray) -> Transition:
        self.steps += 1
        head = f.body_pos_world[:, self.head, 2]
        ball, _ = self._ball()
        reach = np.linalg.norm(f.body_pos_world[:, self.hands] - ball[:, None], axis=-1)
        contact = (reach < self.radius + 0.05).any(axis=1)
        dropped = ball[:, 2] < self.radius + 0.01
        fell = head < self.options.fall_height
        terms = {
            "upright": 0.1 * stand_reward(head, self.stand_height),
            "hand_contact": 0.5 * contact,
            "ball_dropped": -1.0 * dropped,
            "fall": -1.0 * fell,
        }
        terminated = dropped | fell
        truncated = (self.steps >= self.options.episode_steps) & ~terminated
        info = {"head_height": head, "ball_height": ball[:, 2], "hand_contact": contact}
        return Transition(terms, terminated, truncated, info)

    def _observe(self, f: WalkerFeatures, rows: np.ndarray | None) -> dict[str, np.ndarray]:
        pos, vel = self._ball(slice(None) if rows is None else rows)
        ball = np.concatenate(
            [to_ego(pos - f.root_xpos, f.root_xmat), to_ego(vel, f.root_xmat)], axis=1
        )
        return {"proprio": self.proprioception(f, rows), "ball": ball.astype(self.obs_dtype)}


def build(options: CatchConfig, num_envs: int, learner_groups: bool = False) -> CatchTask:
    """The catching task of a run: standing poses and height from `options.data`'s clips."""
    from comic.body import load_body

    library = open_library(options.data)
    body = load_body(library.body_version)
    return CatchTask(
        num_envs, options, standing_frames(library, body), standing_height(library, body)
    )


registry.register(registry.TaskEntry("catch", CatchConfig, build))
