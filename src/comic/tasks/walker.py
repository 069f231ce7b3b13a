"""The walker's tasks: one table of its observables, and what every task of it shares.

- `WalkerFeatures` reads the walker's state and sensors for a set of environments (float64);
- `PROPRIOCEPTION` names each observable with its size and the function that computes it from the
  features and the previous control step's root pose and joint angles (`PreviousStep`), in
  dm_control's definitions (`cmu_humanoid` observables, with its corruptors for touch and torque);
- `WalkerTask` is B environments of the walker in an arena (`comic.sim.model`): batched physics,
  automatic resets, environments whose physics fails reset and counted, and state snapshots for
  exact resume. A task says how episodes start, what a transition is worth and what it observes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, NamedTuple

import mujoco
import numpy as np
from tyro.conf import Suppress

from comic.arrays import namespace
from comic.body import DEFAULT_VERSION, PHYSICS_TIMESTEP
from comic.errors import OptionError
from comic.mocap.rotations import quat_to_mat
from comic.sim.batched import BatchedSim
from comic.sim.model import FLOOR, Arena, WalkerModel, build_model
from comic.tasks.rewards import quat_diff, quat_to_axisangle
from comic.tasks.types import TimeStep

CONTROL_TIMESTEP = 0.03
"""Seconds per control step of the walker tasks whose step is not a clip's frame time (tracking
steps at its clips' frame time): dm_control's `basic_cmu_2019.py` setting."""
TOUCH_THRESHOLD = 1e-3
"""A touch sensor reads 1 above this force (N), else 0 (dm_control's corruptor)."""
TORQUE_SCALE = 60.0
"""Torque sensors are observed as tanh(2 τ / TORQUE_SCALE) (dm_control's corruptor)."""


class WalkerFeatures:
    """The walker's state and sensors for a set of environments (rows), float64.

    root_pos [n, 3], root_quat [n, 4] (free joint), joints / joints_vel [n, 56] (mocap order),
    act [n, na], body_pos_world [n, nb, 3], body_quat_world [n, nb, 4], com_world [n, 3],
    appendages_ego [n, 5, 3], end_effectors_ego [n, 4, 3], root_xpos [n, 3], root_xmat [n, 3, 3],
    gyro / velocimeter / accelerometer [n, 3], touch [n, nt], torque [n, ntq].
    """

    def __init__(self, sim: BatchedSim, wm: WalkerModel, rows: np.ndarray | None = None):
        sel = slice(None) if rows is None else rows
        nq, nv = wm.body.nq, wm.body.nv
        qpos, qvel = sim.qpos[sel, :nq], sim.qvel[sel, :nv]
        sd = sim.sensordata[sel]
        s = wm.sensors
        self.root_pos = qpos[:, 0:3]
        self.root_quat = qpos[:, 3:7]
        self.joints = qpos[:, 7:]
        self.joints_vel = qvel[:, 6:]
        self.act = sim.act[sel]
        self.body_pos_world = s["body_pos_world"].take(sd)
        self.body_quat_world = s["body_quat_world"].take(sd)
        self.com_world = s["com_world"].take(sd)
        self.appendages_ego = s["appendages_ego"].take(sd)
        self.end_effectors_ego = s["end_effectors_ego"].take(sd)
        self.root_xpos = s["root_pos_world"].take(sd)
        self.root_xmat = s["root_axes"].take(sd).swapaxes(1, 2)
        self.gyro = s["gyro"].take(sd)
        self.velocimeter = s["velocimeter"].take(sd)
        self.accelerometer = s["accelerometer"].take(sd)
        self.touch = s["touch"].take(sd)
        self.torque = s["torque"].take(sd)


@dataclass
class PreviousStep:
    """The root pose and joint angles at the previous control step, [B, ...] (the `*_control`
    observables difference against them)."""

    root_pos: np.ndarray
    root_quat: np.ndarray
    joints: np.ndarray

    @classmethod
    def zeros(cls, num_envs: int, nu: int) -> PreviousStep:
        return cls(np.zeros((num_envs, 3)), np.zeros((num_envs, 4)), np.zeros((num_envs, nu)))

    def set(self, f: WalkerFeatures, rows: np.ndarray | slice = slice(None)) -> None:
        """Remember the features `f` of `rows` as the previous step's."""
        self.root_pos[rows] = f.root_pos
        self.root_quat[rows] = f.root_quat
        self.joints[rows] = f.joints


def to_ego(vec_world: np.ndarray, xmat: np.ndarray) -> np.ndarray:
    """[n, ..., 3] world vectors expressed in the frames xmat [n, 3, 3] (v @ R)."""
    n = vec_world.shape[0]
    flat = vec_world.reshape(n, -1, 3)
    return namespace(flat).einsum("nki,nij->nkj", flat, xmat).reshape(vec_world.shape)


def velocimeter_control(
    root_pos: np.ndarray, prev_root_pos: np.ndarray, prev_root_quat: np.ndarray, dt: float
) -> np.ndarray:
    """[n, 3] root velocity over the last control step, in the previous root frame."""
    vel_world = (root_pos - prev_root_pos) / dt
    return namespace(vel_world).einsum("ni,nij->nj", vel_world, quat_to_mat(prev_root_quat))


def gyro_control(root_quat: np.ndarray, prev_root_quat: np.ndarray, dt: float) -> np.ndarray:
    """[n, 3] root angular velocity over the last control step (axis-angle / dt)."""
    d = quat_diff(prev_root_quat, root_quat)
    d = d / namespace(d).linalg.norm(d, axis=-1, keepdims=True)
    return quat_to_axisangle(d) / dt


@dataclass(frozen=True)
class Inputs:
    """What a proprioceptive observable is computed from."""

    f: WalkerFeatures
    prev: PreviousStep
    """The previous step's values, for the same rows as `f`."""
    order: np.ndarray
    """dm_control's observation order of the actuated joints (indices into mocap order)."""
    dt: float
    """Control timestep, seconds."""


@dataclass(frozen=True)
class Observable:
    """One proprioceptive observable: its size given the walker model, and its values [n, size]."""

    size: Callable[[WalkerModel], int]
    value: Callable[[Inputs], np.ndarray]


def _nu(wm: WalkerModel) -> int:
    return wm.body.nu


PROPRIOCEPTION: dict[str, Observable] = {
    "joints_pos": Observable(_nu, lambda x: x.f.joints[:, x.order]),
    "joints_vel": Observable(_nu, lambda x: x.f.joints_vel[:, x.order]),
    "actuator_activation": Observable(lambda wm: wm.model.na, lambda x: x.f.act),
    "body_height": Observable(lambda wm: 1, lambda x: x.f.root_xpos[:, 2:3]),
    "end_effectors_pos": Observable(lambda wm: 12, lambda x: x.f.end_effectors_ego),
    "appendages_pos": Observable(lambda wm: 15, lambda x: x.f.appendages_ego),
    "world_zaxis": Observable(lambda wm: 3, lambda x: x.f.root_xmat[:, 2, :]),
    "sensors_gyro": Observable(lambda wm: 3, lambda x: x.f.gyro),
    "sensors_accelerometer": Observable(lambda wm: 3, lambda x: x.f.accelerometer),
    "sensors_velocimeter": Observable(lambda wm: 3, lambda x: x.f.velocimeter),
    "sensors_touch": Observable(
        lambda wm: wm.sensors["touch"].index.size,
        lambda x: (x.f.touch > TOUCH_THRESHOLD) * 1.0,
    ),
    "sensors_torque": Observable(
        lambda wm: wm.sensors["torque"].index.size,
        lambda x: namespace(x.f.torque).tanh(2 * x.f.torque / TORQUE_SCALE),
    ),
    "velocimeter_control": Observable(
        lambda wm: 3,
        lambda x: velocimeter_control(x.f.root_pos, x.prev.root_pos, x.prev.root_quat, x.dt),
    ),
    "gyro_control": Observable(
        lambda wm: 3, lambda x: gyro_control(x.f.root_quat, x.prev.root_quat, x.dt)
    ),
    "joints_vel_control": Observable(
        _nu, lambda x: (x.f.joints - x.prev.joints)[:, x.order] / x.dt
    ),
}
"""dm_control's walker observables (names without 'walker/'), in the order of the 'proprio' group."""

PROPRIO = tuple(PROPRIOCEPTION)
"""The default 'proprio' group: every walker observable, in dm_control's order."""


def proprioception(x: Inputs, names: tuple[str, ...], dtype: Any) -> Any:
    """The 'proprio' group [n, size]: the observables `names` of `PROPRIOCEPTION` concatenated
    (numpy or JAX, as the features are)."""
    n = len(x.f.joints)
    parts = [PROPRIOCEPTION[name].value(x).reshape(n, -1) for name in names]
    return namespace(x.f.joints).concatenate(parts, axis=1, dtype=dtype)


def walker_model(
    config: WalkerConfig, body_version: str = DEFAULT_VERSION, arena: Arena = FLOOR
) -> WalkerModel:
    """The walker in `arena`, compiled with the options of `config` (warm-start, noslip)."""
    tm = build_model(body_version, config.physics_timestep, arena)
    if not config.solver_warmstart:
        tm.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_WARMSTART)
    if not config.noslip:
        tm.model.opt.noslip_iterations = 0
    return tm


def substeps(control_timestep: float, physics_timestep: float) -> int:
    """Physics steps per control step; raises ValueError unless a whole number >= 1."""
    n_sub = control_timestep / physics_timestep
    if abs(n_sub - round(n_sub)) > 1e-6 or round(n_sub) < 1:
        raise ValueError(
            f"control step {control_timestep} s is not a whole multiple of the physics step "
            f"{physics_timestep} s"
        )
    return int(round(n_sub))


def position_actions(model: mujoco.MjModel, target: np.ndarray) -> np.ndarray:
    """Actions [n, nu] whose position targets are the angles `target` [n, nu] of the actuated
    joints, clipped to [-1, 1]: the inverse of the position actuators' force law
    gain * u + b0 - kp * q = 0."""
    gain, bias0 = model.actuator_gainprm[:, 0], model.actuator_biasprm[:, 0]
    kp = -model.actuator_biasprm[:, 1]
    return namespace(target).clip((kp * target - bias0) / gain, -1.0, 1.0)


def holding_actions(model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
    """Actions [n, nu] that hold the pose `qpos` [n, nq]: position targets at its actuated joints'
    angles (`position_actions`)."""
    return position_actions(model, qpos[:, model.jnt_qposadr[model.actuator_trnid[:, 0]]])


# ---------------------------------------------------------------------------------------------
# The shared task machinery.
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WalkerConfig:
    """What every walker task is configured by: its batch, physics and proprioception."""

    num_envs: Annotated[int, Suppress] = 64
    """Environments stepped together (a training run sets it: not a run option)."""
    physics_timestep: float = PHYSICS_TIMESTEP
    """Seconds per physics step; the control step is a whole multiple of it."""
    proprio: tuple[str, ...] = PROPRIO
    """Observables concatenated into 'proprio', from `PROPRIOCEPTION`."""
    obs_dtype: str = "float32"
    """dtype of the observation groups ('float32' or 'float64')."""
    nthread: int = 0
    """Physics threads; 0 uses every CPU this process may run on."""
    persistent: bool = False
    """Keep one MjData per environment (more memory) rather than one per thread."""
    max_abs_qvel: float = 1e4
    """A joint speed above this (rad/s or m/s) counts as unstable physics: the env is reset."""
    solver_warmstart: bool = True
    """Start the constraint solver from the last step's accelerations (MuJoCo's default, and
    dm_control's: trajectories stay bit-identical to its); False sets mjDSBL_WARMSTART, a little
    faster on falling humanoids and about equal on tracking ones (`comic bench env`)."""
    noslip: bool = True
    """Run MuJoCo's noslip solver after the main one (dm_control's arenas: 5 iterations); False
    sets `noslip_iterations` 0, a cheaper physics (the `warp` backend's reference, see
    BENCHMARKS.md)."""
    acc_sensors_at_new_state: bool = True
    """Accelerometer, touch and torque read at the new state under the applied control (one
    `mj_forward` per control step, as dm_control); False: from the last substep (~8% faster)."""
    hold_start_pose: bool = False
    """Start each episode with the actuators' activations holding the pose the body is placed in
    (their position targets at its joint angles). False leaves them at MuJoCo's reset value, 0, as
    dm_control does: every position actuator then pulls toward the middle of its joint's range for
    the first steps (the stance knee flexes at its full 160 Nm), a jolt each episode starts with."""

    def __post_init__(self) -> None:
        if self.num_envs < 1:
            raise OptionError("num_envs", self.num_envs, "must be >= 1")
        if not self.physics_timestep > 0:
            raise OptionError("physics_timestep", self.physics_timestep, "must be > 0")
        bad = [n for n in self.proprio if n not in PROPRIOCEPTION]
        if bad or len(set(self.proprio)) != len(self.proprio):
            raise OptionError(
                "proprio",
                bad or self.proprio,
                f"holds unknown or repeated observables; known: {PROPRIO}",
            )
        if self.obs_dtype not in ("float32", "float64"):
            raise OptionError("obs_dtype", self.obs_dtype, "must be 'float32' or 'float64'")
        if self.nthread < 0:
            raise OptionError("nthread", self.nthread, "must be >= 0")
        if not self.max_abs_qvel > 0:
            raise OptionError("max_abs_qvel", self.max_abs_qvel, "must be > 0")


class Transition(NamedTuple):
    """What a task makes of one control step, before faults and resets."""

    reward_terms: dict[str, np.ndarray]
    """Term -> [B] weighted contribution."""
    terminated: np.ndarray
    truncated: np.ndarray
    info: dict[str, np.ndarray]


class WalkerTask:
    """B environments of the walker in an arena (a `BatchedTask` once a subclass gives `obs_spec`).

    A subclass implements `_start(envs)` (choose the start states and call `_place`),
    `_transition(f, faults)` (reward terms, termination, info at the new state) and
    `_observe(f, rows)` (its observation groups; `proprioception` gives 'proprio'), and lists in
    `_state_arrays` the arrays it keeps (per environment, or its own state), which snapshots then include.
    """

    name = "walker"
    reward_terms: tuple[str, ...] = ()
    _state_arrays: tuple[str, ...] = ()

    def __init__(
        self,
        config: WalkerConfig,
        control_timestep: float,
        body_version: str = DEFAULT_VERSION,
        arena: Arena = FLOOR,
    ):
        self.config = config
        self.tm = walker_model(config, body_version, arena)
        self.body = self.tm.body
        self.n_substeps = substeps(control_timestep, config.physics_timestep)
        self._stage = int(
            mujoco.mjtStage.mjSTAGE_ACC
            if config.acc_sensors_at_new_state
            else mujoco.mjtStage.mjSTAGE_VEL
        )
        self.control_timestep = float(control_timestep)
        self.num_envs = config.num_envs
        self.action_size = self.body.nu
        self.obs_dtype = np.dtype(config.obs_dtype)
        self.sim = BatchedSim(
            self.tm.model, config.num_envs, config.nthread, config.persistent, config.max_abs_qvel
        )
        self.faults_total = 0
        """Environments reset because their physics went unstable, since construction."""
        self.prev = PreviousStep.zeros(config.num_envs, self.body.nu)
        self.proprio_size = sum(PROPRIOCEPTION[n].size(self.tm) for n in config.proprio)
        self._obs: dict[str, np.ndarray] | None = None
        self._rng = np.random.default_rng(0)

    # -------------------------------------------------------------------------------- the hooks

    def _start(self, envs: np.ndarray) -> None:
        """Start environments `envs` [n] (sorted) on new episodes (call `_place`)."""
        raise NotImplementedError

    def _start_all(self) -> None:
        """Start every environment, after `reset` seeded the generator (default: `_start`)."""
        self._start(np.arange(self.num_envs))

    def _transition(self, f: WalkerFeatures, faults: np.ndarray) -> Transition:
        """The step that led to features `f` [B] (faults [B]: environments whose physics failed)."""
        raise NotImplementedError

    def _observe(self, f: WalkerFeatures, rows: np.ndarray | None) -> dict[str, np.ndarray]:
        """The observation groups of `rows` (None: all) from their features `f`."""
        raise NotImplementedError

    def _step_info(self, info: dict[str, np.ndarray], faults: np.ndarray) -> dict[str, np.ndarray]:
        """The info of a step, after the automatic resets."""
        return {**info, "faults": faults}

    def _reset_info(self) -> dict[str, np.ndarray]:
        """The transition info of `reset`'s TimeStep (before `_step_info`)."""
        return {}

    # ------------------------------------------------------------------------------- episodes

    def proprioception(self, f: WalkerFeatures, rows: np.ndarray | None) -> np.ndarray:
        """The 'proprio' group [n, proprio_size] of `rows` (None: all) from their features."""
        sel = slice(None) if rows is None else rows
        p = self.prev
        x = Inputs(
            f,
            PreviousStep(p.root_pos[sel], p.root_quat[sel], p.joints[sel]),
            self.body.actuator_joint_ids,
            self.control_timestep,
        )
        return proprioception(x, self.config.proprio, self.obs_dtype)

    def _place(
        self, envs: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, act: np.ndarray | None = None
    ) -> None:
        """Set environments `envs` [n] (sorted) to qpos [n, nq] and qvel [n, nv] (and activations
        `act` [n, na] where given) and observe them."""
        self.sim.reset_to(envs, qpos, qvel)
        if act is not None:
            self.sim.act[envs] = act
        elif self.config.hold_start_pose:
            self.sim.act[envs] = holding_actions(self.tm.model, qpos)
        f = WalkerFeatures(self.sim, self.tm, envs)
        self.prev.set(f, envs)
        obs = self._observe(f, envs)
        if self._obs is None:
            self._obs = {
                k: np.zeros((self.num_envs, *v.shape[1:]), v.dtype) for k, v in obs.items()
            }
        for k, v in obs.items():
            self._obs[k][envs] = v

    def reset(self, seed: int) -> TimeStep:
        """Start every environment afresh (seeded)."""
        self._rng = np.random.default_rng(seed)
        self._start_all()
        b = self.num_envs
        zeros = np.zeros(b)
        obs = self.obs
        return TimeStep(
            obs=obs,
            reward=zeros,
            reward_terms={k: zeros.copy() for k in self.reward_terms},
            terminated=np.zeros(b, bool),
            truncated=np.zeros(b, bool),
            final_obs=obs,
            info=self._step_info(self._reset_info(), np.zeros(b, bool)),
        )

    def step(self, action: np.ndarray) -> TimeStep:
        """Apply `action` [B, nu] (position targets in [-1, 1]) for one control step."""
        if self._obs is None:
            raise RuntimeError("call reset(seed) before step()")
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (self.num_envs, self.action_size):
            raise ValueError(
                f"action must be [{self.num_envs}, {self.action_size}], got {action.shape}"
            )
        faults = self.sim.step(action, self.n_substeps, self._stage)
        f = WalkerFeatures(self.sim, self.tm)
        terms, terminated, truncated, info = self._transition(f, faults)
        obs = self._observe(f, None)
        self.prev.set(f)
        if faults.any():
            # as dm_control on a physics error: no reward, episode over without bootstrap; the
            # last finite observation stands in for the unusable final one.
            for v in terms.values():
                v[faults] = 0.0
            terminated = terminated | faults
            truncated = truncated & ~faults
            for k, v in obs.items():
                v[faults] = self._obs[k][faults]
            self.faults_total += int(faults.sum())
        reward = np.sum(list(terms.values()), axis=0)
        done = terminated | truncated
        final_obs = obs
        if done.any():
            self._obs = {k: v.copy() for k, v in obs.items()}
            self._start(np.flatnonzero(done))
        else:
            self._obs = obs
        return TimeStep(
            obs=self._obs,
            reward=reward,
            reward_terms=terms,
            terminated=terminated,
            truncated=truncated,
            final_obs=final_obs,
            info=self._step_info(info, faults),
        )

    @property
    def obs_shapes(self) -> dict[str, tuple[int, ...]]:
        """Group -> per-environment shape, from the subclass's `obs_spec`."""
        return {g: spec.shape for g, spec in self.obs_spec.items()}  # type: ignore[attr-defined]

    @property
    def obs(self) -> dict[str, np.ndarray]:
        """The current observation groups [B, ...] (after the last reset or step)."""
        if self._obs is None:
            raise RuntimeError("call reset(seed) first")
        return self._obs

    # ------------------------------------------------------------------------------ snapshots

    def get_state(self) -> dict:
        """Everything the next steps depend on, as plain arrays (picklable): physics state rows,
        the task's per-environment arrays, previous-step features, current observations and the
        random generator. `set_state` on a task built from the same config continues exactly."""
        if self._obs is None:
            raise RuntimeError("call reset(seed) first")
        return {
            "physics": self.sim.state.copy(),
            **{name: getattr(self, name).copy() for name in self._state_arrays},
            "prev_root_pos": self.prev.root_pos.copy(),
            "prev_root_quat": self.prev.root_quat.copy(),
            "prev_joints": self.prev.joints.copy(),
            "obs": {k: v.copy() for k, v in self._obs.items()},
            "rng": self._rng.bit_generator.state,
            "faults_total": self.faults_total,
        }

    def set_state(self, state: dict) -> None:
        """Continue from a `get_state` snapshot."""
        if state["physics"].shape != self.sim.state.shape:
            raise ValueError(
                f"snapshot holds {state['physics'].shape[0]} environments of state size "
                f"{state['physics'].shape[1]}; this task has {self.sim.state.shape}"
            )
        self.sim.state[:] = state["physics"]
        # recompute derived fields (a persistent batch would otherwise continue from stale stages)
        self.sim.batch.forward()
        for name in self._state_arrays:
            getattr(self, name)[:] = state[name]
        self.prev.root_pos[:] = state["prev_root_pos"]
        self.prev.root_quat[:] = state["prev_root_quat"]
        self.prev.joints[:] = state["prev_joints"]
        self._obs = {k: v.copy() for k, v in state["obs"].items()}
        self._rng = np.random.default_rng()
        self._rng.bit_generator.state = state["rng"]
        self.faults_total = int(state["faults_total"])
