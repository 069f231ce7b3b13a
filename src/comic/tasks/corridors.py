"""Run through a corridor of gaps or walls (paper section 5, transfer): reward
`max(0, 1 - |v_x - 3| / 3)` on the walker's centre-of-mass velocity along the corridor.

Equal to dm_control's `locomotion.tasks.corridors.RunThroughCorridor` over
`arenas.corridors.GapsCorridor` / `WallsCorridor` with the settings of dm_control's
`examples/basic_cmu_2019.py` (walker CMU humanoid 2020, position controlled):

- gaps: a 6 m start platform, then platforms of length U(0.3, 2.5) m separated by gaps of
  U(0.5, 1.25) m up to 100 m, 10 m wide; the ground plane lies 10 m below;
- walls: walls 0.16 m thick, of width U(1, 7) m and height 3 m, every 4 m from x = 2 m, on
  alternating sides of the 10 m wide corridor;
- the walker starts upright at rest at (0.5, 0); an episode fails when a non-foot geom touches the
  ground (the ground plane, and the platforms of gaps) or an end effector falls below -0.5 m, and
  ends at 30 s. Each environment draws its own corridor at every episode start.

Control step 0.03 s, physics step 0.005 s. tests/tasks/test_corridors_oracle.py compares it with
dm_control's on the same states. The high level also sees a first-person view (`vision`): a
ray-cast depth image (default) or dm_control's 64 x 64 RGB egocentric camera image
(`comic.sim.vision`).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass

import mujoco
import numpy as np

from comic.errors import OptionError
from comic.sim.model import PARKED, Arena, Corridor
from comic.sim.vision import CameraRenderer, bind_camera, ray_depth
from comic.tasks import registry
from comic.tasks.go_to_target import nonfoot_ground_contacts, upright_qpos
from comic.tasks.types import HIGH, LOW, VALUE, ObsGroup
from comic.tasks.walker import (
    CONTROL_TIMESTEP,
    Transition,
    WalkerConfig,
    WalkerFeatures,
    WalkerTask,
)

X_PADDING = 2.0
"""dm_control's `_CORRIDOR_X_PADDING` (m)."""
WALL_THICKNESS = 0.16
"""dm_control's `_WALL_THICKNESS` (m): platforms' half height, walls' thickness."""
END_EFFECTORS = ("rradius", "lradius", "rfoot", "lfoot")
"""dm_control's `CMUHumanoid.end_effectors`, whose height ends an episode."""


def gaps_layout(rng: np.random.Generator, width: float, length: float) -> np.ndarray:
    """[n, 6] platforms (centre xyz, half sizes) of a gaps corridor, as `GapsCorridor.regenerate`
    lays them: a 3 * X_PADDING start platform, then U(0.3, 2.5) m platforms after U(0.5, 1.25) m
    gaps while x < length."""
    start = 3.0 * X_PADDING
    boxes = [(start / 2, 0.0, -WALL_THICKNESS, start / 2, width / 2, WALL_THICKNESS)]
    x = start
    while x < length:
        size = rng.uniform(0.3, 2.5)
        boxes.append((x + size / 2, 0.0, -WALL_THICKNESS, size / 2, width / 2, WALL_THICKNESS))
        x += size + rng.uniform(0.5, 1.25)
    return np.asarray(boxes)


def walls_layout(rng: np.random.Generator, width: float, length: float) -> np.ndarray:
    """[n, 6] walls (centre xyz, half sizes) of a walls corridor, as `WallsCorridor.regenerate`
    lays them with dm_control's example settings: every 4 m from x = 4 - X_PADDING, width
    U(1, 7) m, height 3 m, sides alternating (the first on +y)."""
    boxes = []
    x, side, height = 4.0 - X_PADDING, 0, 3.0
    while x < length:
        w = rng.uniform(1.0, 7.0)
        side = 1 - side
        y = (2 * side - 1) * (width - w) / 2
        boxes.append((x, y, height / 2, WALL_THICKNESS / 2, w / 2, height / 2))
        x += 4.0
    return np.asarray(boxes)


LAYOUTS = {"gaps": gaps_layout, "walls": walls_layout}
VISION = ("none", "depth", "rgb")
RGB_SIZE = 64
"""Side of dm_control's egocentric camera image (pixels)."""


@dataclass(frozen=True)
class CorridorConfig(WalkerConfig):
    """Options of a corridor task (dm_control's example settings)."""

    corridor_width: float = 10.0
    """Width of the corridor (m)."""
    corridor_length: float = 100.0
    """Length of the corridor (m)."""
    target_velocity: float = 3.0
    """The rewarded speed along the corridor (m/s)."""
    terminate_at_height: float = -0.5
    """An end effector below this height (m) ends the episode."""
    control_timestep: float = CONTROL_TIMESTEP
    """Seconds per control step."""
    time_limit: float = 30.0
    """Episodes end (truncated) once the physics time reaches this (s)."""
    vision: str = "depth"
    """First-person observation of the high level: 'none', 'depth' (ray-cast z-depth on a
    `depth_size` x `depth_size` grid over the egocentric camera's 80 degrees, group 'depth') or
    'rgb' (the 64 x 64 egocentric camera rendered offscreen, dm_control's, group 'rgb' in [0, 1])."""
    rgb_shadows: bool = False
    """With 'rgb': draw shadows, as dm_control does (then pixel-identical to its images, but ~40x
    slower on a software renderer)."""
    depth_size: int = 16
    """Rays per side of the depth image."""
    max_depth: float = 10.0
    """Depth reported for misses and anything farther (m)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.vision not in VISION:
            raise OptionError("vision", self.vision, f"must be one of {VISION}")
        if self.depth_size < 1:
            raise OptionError("depth_size", self.depth_size, "must be >= 1")
        for name in ("max_depth", "corridor_width", "corridor_length"):
            if not getattr(self, name) > 0:
                raise OptionError(name, getattr(self, name), "must be > 0")
        if not self.target_velocity > 0:
            raise OptionError("target_velocity", self.target_velocity, "must be > 0")
        if not self.time_limit > 0:
            raise OptionError("time_limit", self.time_limit, "must be > 0")


@dataclass(frozen=True)
class GapsConfig(CorridorConfig):
    """Options of the gaps corridor."""


@dataclass(frozen=True)
class WallsConfig(CorridorConfig):
    """Options of the walls corridor."""


def velocity_reward(vx: np.ndarray, target: float) -> np.ndarray:
    """[B] dm_control's `tolerance(vx, (target, target), margin=target, sigmoid='linear')`."""
    return np.maximum(0.0, 1.0 - np.abs(vx - target) / target)


def slot_count(kind: str, length: float) -> int:
    """Boxes a corridor of `kind` and `length` needs at most."""
    if kind == "gaps":
        return 1 + int(np.ceil((length - 3 * X_PADDING) / 0.8)) + 1
    return int(np.ceil(length / 4.0)) + 1


class CorridorTask(WalkerTask):
    """B environments of a corridor of `kind` ('gaps' or 'walls'), each with its own layout."""

    reward_terms = ("velocity",)
    _state_arrays = ("boxes",)

    def __init__(self, kind: str, config: CorridorConfig):
        slots = slot_count(kind, config.corridor_length)
        corridor = Corridor(kind, config.corridor_width, config.corridor_length, slots)
        arena = Arena(ground_contacts=True, corridor=corridor)
        super().__init__(config, config.control_timestep, arena=arena)
        self.name, self.kind, self.options = kind, kind, config
        b = self.sim.batch
        bind_camera(b)
        self._geom = {f: b.expand(f) for f in ("geom_pos", "geom_size", "geom_aabb", "geom_rbound")}
        assert self.tm.slot_geoms is not None
        self._slots = self.tm.slot_geoms
        self.boxes = np.zeros((config.num_envs, slots, 6))
        """[B, slots, 6] each environment's boxes (centre xyz, half sizes); unused ones parked."""
        self._qpos0 = self.tm.model.qpos0[: self.body.nq].copy()
        self._end_effectors = [self.body.body_names.index(n) for n in END_EFFECTORS]
        self.obs_spec = {
            "proprio": ObsGroup((self.proprio_size,), (HIGH, LOW, VALUE), normalize=True)
        }
        self._renderer: CameraRenderer | None = None
        if config.vision == "depth":
            k = config.depth_size
            self.obs_spec["depth"] = ObsGroup((k, k, 1), (HIGH,), normalize=True)
        elif config.vision == "rgb":
            self._renderer = CameraRenderer(
                self.tm.model, RGB_SIZE, RGB_SIZE, shadows=config.rgb_shadows
            )
            self.obs_spec["rgb"] = ObsGroup((RGB_SIZE, RGB_SIZE, 3), (HIGH,))

    def set_layout(self, envs: np.ndarray, boxes: list[np.ndarray]) -> None:
        """Give environments `envs` [n] the boxes boxes[i] [k_i, 6] (the rest parked)."""
        for e, bx in zip(envs, boxes, strict=True):
            if len(bx) > len(self._slots):
                raise ValueError(f"{len(bx)} boxes do not fit the {len(self._slots)} slots")
            self.boxes[e] = np.array([*PARKED, 0.01, 0.01, 0.01])
            self.boxes[e, : len(bx)] = bx
        self._write_geometry(envs)

    def _box_geometry(self, env: int) -> dict[str, np.ndarray]:
        """The slot geoms' fields for environment `env`'s boxes."""
        pos, size = self.boxes[env, :, :3], self.boxes[env, :, 3:]
        return {
            "geom_pos": pos,
            "geom_size": size,
            "geom_aabb": np.concatenate([np.zeros_like(size), size], axis=1),
            "geom_rbound": np.linalg.norm(size, axis=1),
        }

    def _write_geometry(self, envs: np.ndarray) -> None:
        for e in envs:
            for field, value in self._box_geometry(e).items():
                self._geom[field][e, self._slots] = value

    def course_model(self, env: int) -> mujoco.MjModel:
        """A copy of the model with environment `env`'s course in it (for rendering)."""
        model = copy.deepcopy(self.tm.model)
        for field, value in self._box_geometry(env).items():
            getattr(model, field)[self._slots] = value
        return model

    def _start(self, envs: np.ndarray) -> None:
        o = self.options
        layout = LAYOUTS[self.kind]
        self.set_layout(
            envs, [layout(self._rng, o.corridor_width, o.corridor_length) for _ in envs]
        )
        n = envs.size
        xy = np.repeat([[0.5, 0.0]], n, axis=0)
        self._place(envs, upright_qpos(self._qpos0, xy), np.zeros((n, self.body.nv)))

    def start_at(self, envs: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Start environments `envs` [n] at qpos [n, nq], qvel [n, nv] in their current layout."""
        self._place(envs, qpos, qvel)

    def set_state(self, state: dict) -> None:
        super().set_state(state)
        self._write_geometry(np.arange(self.num_envs))
        self.sim.batch.forward()

    def _transition(self, f: WalkerFeatures, faults: np.ndarray) -> Transition:
        o = self.options
        sd = self.sim.sensordata
        counts = self.tm.sensors["ground_contacts"].take(sd)
        low = f.body_pos_world[:, self._end_effectors, 2].min(axis=1) < o.terminate_at_height
        terminated = (nonfoot_ground_contacts(counts) > 0) | low
        vx = self.tm.sensors["com_vel_world"].take(sd)[:, 0]
        truncated = (self.sim.time >= o.time_limit) & ~terminated
        terms = {"velocity": velocity_reward(vx, o.target_velocity)}
        return Transition(terms, terminated, truncated, {"velocity_x": vx})

    def _observe(self, f: WalkerFeatures, rows: np.ndarray | None) -> dict[str, np.ndarray]:
        out = {"proprio": self.proprioception(f, rows)}
        o = self.options
        if o.vision == "depth":
            k = o.depth_size
            depth = ray_depth(self.sim.batch, self.tm.model, k, k, o.max_depth, ids=rows)
            out["depth"] = depth[..., None].astype(self.obs_dtype)
        elif self._renderer is not None:
            envs = np.arange(self.num_envs) if rows is None else rows
            images = [
                self._renderer.render(self.sim.qpos[e], self._slots, self.boxes[e]) for e in envs
            ]
            out["rgb"] = (np.asarray(images) / 255.0).astype(self.obs_dtype)
        return out


def _builder(kind: str):
    def build(options: CorridorConfig, num_envs: int, learner_groups: bool = False) -> CorridorTask:
        return CorridorTask(kind, dataclasses.replace(options, num_envs=num_envs))

    return build


registry.register(registry.TaskEntry("gaps", GapsConfig, _builder("gaps")))
registry.register(registry.TaskEntry("walls", WallsConfig, _builder("walls")))
