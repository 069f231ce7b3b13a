"""Multi-clip motion-capture tracking, batched (paper section 4, "Tracking task").

The semantics are those of dm_control's `MultiClipMocapTracking(reward_type='comic')`, our oracle
(tests/tasks/test_tracking_oracle.py checks equality to 1e-6):

- an episode starts at a random frame of a random clip, uniform over all frames that leave
  `max(ref_steps) + min_steps` frames before the clip's end (by default: never in its last 10), with
  the body set to that frame's pose and velocity;
- observations: 'proprio' (the walker's proprioception and sensors), 'reference' (frames t+1..t+5
  relative to the body), 'clip_id', 'time_in_clip';
- reward: `comic_reward_terms` (named); the episode terminates (failure, no bootstrap) when the
  tracking error exceeds τ, and is truncated (bootstrap) when the reference runs out;
- finished environments reset automatically (`comic.tasks.types.TimeStep`).

Environments whose physics goes unstable are reset and counted (`info['faults']`); the others are
untouched and no NaN reaches an observation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated

import mujoco
import numpy as np
from tyro.conf import Suppress

from comic.body import PHYSICS_TIMESTEP
from comic.mocap.data import DEFAULT_DATA, open_library
from comic.mocap.library import ClipLibrary
from comic.mocap.rotations import quat_to_mat
from comic.sim.batched import BatchedSim, TrackingModel, build_tracking_model
from comic.tasks import registry, rewards
from comic.tasks.rewards import quat_diff, quat_to_axisangle
from comic.tasks.types import HIGH, LEARNER, LOW, VALUE, ObsGroup, TimeStep

PROPRIO = (
    "joints_pos",
    "joints_vel",
    "actuator_activation",
    "body_height",
    "end_effectors_pos",
    "appendages_pos",
    "world_zaxis",
    "sensors_gyro",
    "sensors_accelerometer",
    "sensors_velocimeter",
    "sensors_touch",
    "sensors_torque",
    "velocimeter_control",
    "gyro_control",
    "joints_vel_control",
)
"""dm_control's walker observables (names without 'walker/'), in the order of the 'proprio' group."""

REFERENCE = (
    "reference_rel_joints",
    "reference_rel_bodies_pos_global",
    "reference_rel_bodies_quats",
    "reference_rel_bodies_pos_local",
    "reference_ego_bodies_quats",
    "reference_rel_root_quat",
    "reference_rel_root_pos_local",
    "reference_appendages_pos",
)
"""dm_control's reference observables, in the order of the 'reference' group."""

TOUCH_THRESHOLD = 1e-3
"""A touch sensor reads 1 above this force (N), else 0 (dm_control's corruptor)."""
TORQUE_SCALE = 60.0
"""Torque sensors are observed as tanh(2 τ / TORQUE_SCALE) (dm_control's corruptor)."""


@dataclass(frozen=True)
class TrackingConfig:
    """Configuration of the batched tracking task; validated on construction."""

    num_envs: Annotated[int, Suppress] = 64
    """Environments stepped together (a training run sets it: not a run option)."""
    ref_steps: tuple[int, ...] = (1, 2, 3, 4, 5)
    """Future frames the reference observation shows, relative to the current one."""
    termination_threshold: float = 0.3
    """τ: the episode terminates when the tracking error exceeds it."""
    min_steps: int = 5
    """Episodes start at least `max(ref_steps) + min_steps` frames before a clip's end (dm_control's
    `min_steps`). The default excludes exactly each clip's last 10 frames, as the paper says and as
    `ClipLibrary.sample_starts` does; dm_control's own default, 10, excludes the last 15."""
    start_at_clip_start: Annotated[bool, Suppress] = False
    """Every episode starts at a clip's first frame (dm_control's `always_init_at_clip_start`), so
    the normalised episode length is the fraction of the whole clip tracked. `reset` gives
    environment i the i-th usable clip (cycling), so an evaluation with as many environments as
    clips tracks each clip once; auto-resets pick a usable clip uniformly."""
    body_error_multiplier: float = 1.0
    """Weight of the body-position part of the tracking error (dm_control's default)."""
    physics_timestep: float = PHYSICS_TIMESTEP
    """Seconds per physics step; the control step is the clip frame time, a whole multiple of it."""
    proprio: tuple[str, ...] = PROPRIO
    """Observables concatenated into 'proprio', from `PROPRIO`."""
    reference: tuple[str, ...] = REFERENCE
    """Observables concatenated into 'reference', from `REFERENCE`."""
    obs_dtype: str = "float32"
    """dtype of the 'proprio', 'reference' and 'time_in_clip' groups ('float32' or 'float64')."""
    nthread: int = 0
    """Physics threads; 0 uses every CPU this process may run on."""
    persistent: bool = False
    """Keep one MjData per environment (more memory) rather than one per thread."""
    max_abs_qvel: float = 1e4
    """A joint speed above this (rad/s or m/s) counts as unstable physics: the env is reset."""
    solver_warmstart: bool = True
    """Start the constraint solver from the last step's accelerations (MuJoCo's default, and
    dm_control's: trajectories stay bit-identical to its); False sets mjDSBL_WARMSTART, which was
    up to ~10-20% faster on falling humanoids, about equal on tracking ones (BENCHMARKS.md)."""
    reference_action: Annotated[bool, Suppress] = False
    """Add the observation group 'reference_action' [B, nu], the teacher of the learner's
    imitation loss (`VMPOConfig`; the policy does not see it): the action whose position targets
    are `teacher_actions` of the reference frame `teacher_lookahead` ahead, with feedback on the
    current joint angles and speeds (`teacher_kp`, `teacher_kd`)."""
    teacher_lookahead: int = 2
    """The teacher targets the reference frame this many control steps ahead (1: the frame the
    step leads to)."""
    teacher_kp: float = 1.0
    """The teacher's targets overshoot the reference angle by this times the joint's current
    error (0: open loop)."""
    teacher_kd: float = 1.0
    """... and by this times the joint speed error times the control timestep."""
    acc_sensors_at_new_state: bool = True
    """Accelerometer, touch and torque read at the new state under the applied control (one
    `mj_forward` per control step, as dm_control); False: from the last substep (~8% faster)."""

    def __post_init__(self):
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {self.num_envs}")
        if not self.ref_steps or any(int(s) != s or s < 1 for s in self.ref_steps):
            raise ValueError(f"ref_steps must be positive integers, got {self.ref_steps}")
        if list(self.ref_steps) != sorted(set(self.ref_steps)):
            raise ValueError(f"ref_steps must be increasing and unique, got {self.ref_steps}")
        if not self.termination_threshold > 0:
            raise ValueError(f"termination_threshold must be > 0, got {self.termination_threshold}")
        if self.min_steps < 1:
            raise ValueError(f"min_steps must be >= 1, got {self.min_steps}")
        if self.teacher_lookahead < 1:
            raise ValueError(f"teacher_lookahead must be >= 1, got {self.teacher_lookahead}")
        if not (self.teacher_kp >= 0 and self.teacher_kd >= 0):
            raise ValueError(
                f"teacher_kp and teacher_kd must be >= 0, got {self.teacher_kp}, {self.teacher_kd}"
            )
        if not self.physics_timestep > 0:
            raise ValueError(f"physics_timestep must be > 0, got {self.physics_timestep}")
        for group, names, known in (
            ("proprio", self.proprio, PROPRIO),
            ("reference", self.reference, REFERENCE),
        ):
            bad = [n for n in names if n not in known]
            if bad or len(set(names)) != len(names):
                raise ValueError(
                    f"{group}: unknown or repeated observables {bad or names}; known: {known}"
                )
        if self.obs_dtype not in ("float32", "float64"):
            raise ValueError(f"obs_dtype must be 'float32' or 'float64', got {self.obs_dtype!r}")
        if self.nthread < 0:
            raise ValueError(f"nthread must be >= 0, got {self.nthread}")
        if not self.max_abs_qvel > 0:
            raise ValueError(f"max_abs_qvel must be > 0, got {self.max_abs_qvel}")


@dataclass(frozen=True, eq=False)
class Reference:
    """All frames of all clips of a library as flat arrays; frame t of clip c is row `offset[c] + t`."""

    offset: np.ndarray
    """[C] first row of each clip."""
    num_frames: np.ndarray
    """[C] frames per clip."""
    duration: np.ndarray
    """[C] seconds from first to last frame."""
    qpos: np.ndarray
    """[F, nq]"""
    qvel: np.ndarray
    """[F, nv]"""
    body_pos_world: np.ndarray
    """[F, nb, 3]"""
    body_quat_world: np.ndarray
    """[F, nb, 4]"""
    com_world: np.ndarray
    """[F, 3]"""
    appendages_ego: np.ndarray
    """[F, 5, 3]"""
    ego_bodies_quats: np.ndarray = field(repr=False)
    """[F, nb, 4] body orientations relative to the root orientation of the same frame."""

    @classmethod
    def from_library(cls, library: ClipLibrary) -> Reference:
        n = library.num_frames
        cat = lambda f: np.concatenate([getattr(c, f) for c in library.clips])  # noqa: E731
        qpos = cat("qpos")
        body_quat = cat("body_quat_world")
        return cls(
            offset=np.cumsum(n) - n,
            num_frames=n,
            duration=np.array([c.duration for c in library.clips]),
            qpos=qpos,
            qvel=cat("qvel"),
            body_pos_world=cat("body_pos_world"),
            body_quat_world=body_quat,
            com_world=cat("com_world"),
            appendages_ego=cat("appendages_ego"),
            ego_bodies_quats=quat_diff(qpos[:, None, 3:7], body_quat),
        )


def position_actions(model: mujoco.MjModel, target: np.ndarray) -> np.ndarray:
    """Actions [n, nu] whose position targets are the angles `target` [n, nu] of the actuated
    joints, clipped to [-1, 1]: the inverse of the position actuators' force law
    gain * u + b0 - kp * q = 0."""
    gain, bias0 = model.actuator_gainprm[:, 0], model.actuator_biasprm[:, 0]
    kp = -model.actuator_biasprm[:, 1]
    return np.clip((kp * target - bias0) / gain, -1.0, 1.0)


def teacher_actions(
    model: mujoco.MjModel,
    ref_qpos: np.ndarray,
    ref_qvel: np.ndarray,
    qpos: np.ndarray,
    qvel: np.ndarray,
    kp: float,
    kd: float,
    dt: float,
) -> np.ndarray:
    """Actions [n, nu] of a PD teacher: position targets at the reference joint angles
    (`ref_qpos` [n, nq]) plus kp times the current error of each actuated joint (`qpos` [n, nq])
    plus kd * dt times its speed error (`ref_qvel`, `qvel` [n, nv]); kp = kd = 0 is open loop."""
    joints = model.actuator_trnid[:, 0]
    q, v = model.jnt_qposadr[joints], model.jnt_dofadr[joints]
    target = ref_qpos[:, q]
    target = target + kp * (target - qpos[:, q]) + kd * dt * (ref_qvel[:, v] - qvel[:, v])
    return position_actions(model, target)


def start_counts(num_frames: np.ndarray, max_ref_step: int, min_steps: int) -> np.ndarray:
    """[C] number of valid start frames per clip: frames 0 .. T - max_ref_step - min_steps - 1."""
    return np.maximum(np.asarray(num_frames) - max_ref_step - min_steps, 0)


def sample_starts(
    rng: np.random.Generator, counts: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """`n` starts uniform over all valid frames of all clips: (clip index [n], frame [n])."""
    cum = np.cumsum(counts)
    flat = rng.integers(0, cum[-1], size=n)
    clip = np.searchsorted(cum, flat, side="right")
    return clip, flat - (cum - counts)[clip]


class WalkerFeatures:
    """The walker's state and sensors for a set of environments (rows), float64.

    root_pos [n, 3], root_quat [n, 4] (free joint), joints / joints_vel [n, 56] (mocap order),
    act [n, na], body_pos_world [n, nb, 3], body_quat_world [n, nb, 4], com_world [n, 3],
    appendages_ego [n, 5, 3], end_effectors_ego [n, 4, 3], root_xpos [n, 3], root_xmat [n, 3, 3],
    gyro / velocimeter / accelerometer [n, 3], touch [n, nt], torque [n, ntq].
    """

    def __init__(self, sim: BatchedSim, tm: TrackingModel, rows: np.ndarray | None = None):
        sel = slice(None) if rows is None else rows
        qpos, qvel = sim.qpos[sel], sim.qvel[sel]
        sd = sim.sensordata[sel]
        s = tm.sensors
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
        self.root_xmat = np.swapaxes(s["root_axes"].take(sd), 1, 2)
        self.gyro = s["gyro"].take(sd)
        self.velocimeter = s["velocimeter"].take(sd)
        self.accelerometer = s["accelerometer"].take(sd)
        self.touch = s["touch"].take(sd)
        self.torque = s["torque"].take(sd)


def to_ego(vec_world: np.ndarray, xmat: np.ndarray) -> np.ndarray:
    """[n, ..., 3] world vectors expressed in the frames xmat [n, 3, 3] (v @ R)."""
    n = vec_world.shape[0]
    flat = vec_world.reshape(n, -1, 3)
    return np.einsum("nki,nij->nkj", flat, xmat).reshape(vec_world.shape)


class TrackingTask:
    """B environments of multi-clip tracking (implements `comic.tasks.types.BatchedTask`).

    `step` returns a `TimeStep` whose `info` holds 'termination_error' [B] (inf for an env whose
    physics failed), 'body_pos_error' [B] (mean body position error, metres; inf there too), 'max_episode_length'
    [B] (the most steps the episode of this transition could have lasted: from its start frame to
    the clip's last usable frame), 'clip_index' [B] and 'time_step' [B] (after any reset) and
    'faults' [B] bool.
    Observation groups: 'proprio' and 'reference' [B, n] (`obs_layout` names their parts),
    'clip_id' [B, 1] int32, 'time_in_clip' [B, 1]; with `TrackingConfig.reference_action`, also
    'reference_action' [B, nu], the teacher of the imitation loss (not a policy input).
    """

    name = "tracking"
    reward_terms: tuple[str, ...] = rewards.REWARD_TERMS

    def __init__(self, library: ClipLibrary, config: TrackingConfig = TrackingConfig()):
        self.config = config
        self.library = library
        self.tm = build_tracking_model(library.body_version, config.physics_timestep)
        if not config.solver_warmstart:
            self.tm.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_WARMSTART)
        self.body = self.tm.body
        n_sub = library.dt / config.physics_timestep
        if abs(n_sub - round(n_sub)) > 1e-6 or round(n_sub) < 1:
            raise ValueError(
                f"clip frame time {library.dt} s is not a whole multiple of the physics step "
                f"{config.physics_timestep} s"
            )
        self.n_substeps = int(round(n_sub))
        self._stage = int(
            mujoco.mjtStage.mjSTAGE_ACC
            if config.acc_sensors_at_new_state
            else mujoco.mjtStage.mjSTAGE_VEL
        )
        self.control_timestep = float(library.dt)
        self.ref = Reference.from_library(library)
        self.ref_steps = np.asarray(config.ref_steps)
        self.max_ref_step = int(self.ref_steps[-1])
        self._start_counts = start_counts(self.ref.num_frames, self.max_ref_step, config.min_steps)
        if self._start_counts.sum() == 0:
            raise ValueError(
                f"no clip has more than max(ref_steps) + min_steps = "
                f"{self.max_ref_step + config.min_steps} frames: nowhere to start an episode"
            )
        self._last_step = self.ref.num_frames - self.max_ref_step - 1
        self.num_envs = config.num_envs
        self.action_size = self.body.nu
        self.obs_dtype = np.dtype(config.obs_dtype)
        self._obs_order = self.body.actuator_joint_ids
        self.sim = BatchedSim(
            self.tm.model, config.num_envs, config.nthread, config.persistent, config.max_abs_qvel
        )
        B = config.num_envs
        self.clip_index = np.zeros(B, dtype=np.int64)
        """[B] clip each environment tracks."""
        self.time_step = np.zeros(B, dtype=np.int64)
        """[B] current frame of the clip (the reference the reward compares with)."""
        self.start_step = np.zeros(B, dtype=np.int64)
        """[B] frame the episode started at."""
        self.faults_total = 0
        """Environments reset because their physics went unstable, since construction."""
        self._prev_root_pos = np.zeros((B, 3))
        self._prev_root_quat = np.zeros((B, 4))
        self._prev_joints = np.zeros((B, self.body.nu))
        self._obs: dict[str, np.ndarray] | None = None
        self._rng = np.random.default_rng(0)
        self.obs_layout = self._layout()
        """Group → ((observable, slice into the group's last axis), ...)."""
        self.obs_spec = {
            "proprio": ObsGroup(
                (self.obs_layout["proprio"][-1][1].stop,), (HIGH, LOW, VALUE), normalize=True
            ),
            "reference": ObsGroup(
                (self.obs_layout["reference"][-1][1].stop,), (HIGH, VALUE), normalize=True
            ),
            "clip_id": ObsGroup((1,), (VALUE,), onehot=len(library)),
            "time_in_clip": ObsGroup((1,), (VALUE,)),
        }
        """The groups' roles: the reference encoder (high level) sees proprio and reference, the
        low level proprio, the value all four (section 5.2); the teacher is the learner's."""
        if config.reference_action:
            self.obs_spec["reference_action"] = ObsGroup((self.action_size,), (LEARNER,))
        self.obs_shapes = {g: spec.shape for g, spec in self.obs_spec.items()}

    # ----------------------------------------------------------------------------------- episodes

    def reset(self, seed: int) -> TimeStep:
        """Start every environment afresh at a random start frame (seeded)."""
        self._rng = np.random.default_rng(seed)
        B = self.num_envs
        if self.config.start_at_clip_start:
            usable = self.usable_clips
            clip, frame = usable[np.arange(B) % usable.size], np.zeros(B, np.int64)
        else:
            clip, frame = sample_starts(self._rng, self._start_counts, B)
        self.reset_to(np.arange(B), clip, frame)
        zeros = np.zeros(B)
        obs = self._obs
        assert obs is not None
        return TimeStep(
            obs=obs,
            reward=zeros,
            reward_terms={k: zeros.copy() for k in self.reward_terms},
            terminated=np.zeros(B, bool),
            truncated=np.zeros(B, bool),
            final_obs=obs,
            info=self._info(
                zeros, np.zeros(B, bool), zeros, self._last_step[self.clip_index] - self.start_step
            ),
        )

    @property
    def usable_clips(self) -> np.ndarray:
        """Indices of the clips long enough to start an episode in (see `min_steps`)."""
        return np.flatnonzero(self._start_counts)

    def _sample_starts(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """`n` random episode starts (clip index [n], frame [n]) under the configured start rule."""
        if self.config.start_at_clip_start:
            clip = self._rng.choice(self.usable_clips, size=n)
            return clip, np.zeros(n, np.int64)
        return sample_starts(self._rng, self._start_counts, n)

    def reset_to(
        self,
        envs: np.ndarray,
        clip: np.ndarray,
        frame: np.ndarray,
        qpos: np.ndarray | None = None,
        qvel: np.ndarray | None = None,
    ) -> None:
        """Start environments `envs` [n] at frame `frame` [n] of clip `clip` [n].

        The body takes the reference pose and velocity of that frame, or `qpos` [n, nq] / `qvel`
        [n, nv] when given (e.g. perturbed copies). The current observation rows are updated.
        """
        envs = np.asarray(envs, dtype=np.intp)
        if envs.size == 0:
            return
        clip, frame = np.asarray(clip), np.asarray(frame)
        if np.any(frame < 0) or np.any(frame > self._last_step[clip] - 1):
            raise ValueError("start frame leaves no step before the reference runs out")
        order = np.argsort(envs)
        envs, clip, frame = envs[order], clip[order], frame[order]
        g = self.ref.offset[clip] + frame
        qpos = self.ref.qpos[g] if qpos is None else np.asarray(qpos)[order]
        qvel = self.ref.qvel[g] if qvel is None else np.asarray(qvel)[order]
        self.sim.reset_to(envs, qpos, qvel)
        self.clip_index[envs] = clip
        self.time_step[envs] = frame
        self.start_step[envs] = frame
        f = WalkerFeatures(self.sim, self.tm, envs)
        self._prev_root_pos[envs] = f.root_pos
        self._prev_root_quat[envs] = f.root_quat
        self._prev_joints[envs] = f.joints
        obs = self._observe(f, envs)
        if self._obs is None:
            self._obs = {
                k: np.zeros((self.num_envs, *v.shape[1:]), v.dtype) for k, v in obs.items()
            }
        for k, v in obs.items():
            self._obs[k][envs] = v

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
        self.time_step += 1
        f = WalkerFeatures(self.sim, self.tm)
        g = self.ref.offset[self.clip_index] + self.time_step
        r = self.ref
        err = rewards.termination_error(
            f.joints,
            r.qpos[g, 7:],
            f.body_pos_world,
            r.body_pos_world[g],
            self.config.body_error_multiplier,
        )
        terms = rewards.comic_reward_terms(
            err,
            self.config.termination_threshold,
            f.com_world,
            r.com_world[g],
            f.joints_vel,
            r.qvel[g, 6:],
            f.appendages_ego,
            r.appendages_ego[g],
            f.body_quat_world,
            r.body_quat_world[g],
        )
        obs = self._observe(f, None)
        self._prev_root_pos[:] = f.root_pos
        self._prev_root_quat[:] = f.root_quat
        self._prev_joints[:] = f.joints

        body_err = rewards.body_position_error(f.body_pos_world, r.body_pos_world[g])
        # read before the auto-reset below replaces the finished episodes' starts
        max_len = self._last_step[self.clip_index] - self.start_step
        terminated = err > self.config.termination_threshold
        truncated = (self.time_step >= self._last_step[self.clip_index]) & ~terminated
        if faults.any():
            # as dm_control on a physics error: no reward, episode over without bootstrap; the
            # last finite observation stands in for the unusable final one.
            for v in terms.values():
                v[faults] = 0.0
            err = np.where(faults, np.inf, err)
            body_err = np.where(faults, np.inf, body_err)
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
            ids = np.flatnonzero(done)
            clip, frame = self._sample_starts(ids.size)
            self.reset_to(ids, clip, frame)
        else:
            self._obs = obs
        return TimeStep(
            obs=self._obs,
            reward=reward,
            reward_terms=terms,
            terminated=terminated,
            truncated=truncated,
            final_obs=final_obs,
            info=self._info(err, faults, body_err, max_len),
        )

    # ------------------------------------------------------------------------------ checkpoints

    def get_state(self) -> dict:
        """Everything the next steps depend on, as plain arrays (picklable): physics state rows,
        episode counters, previous-step features, current observations and the start sampler.

        `set_state` on a task built from the same library and config continues exactly.
        """
        if self._obs is None:
            raise RuntimeError("call reset(seed) first")
        return {
            "physics": self.sim.state.copy(),
            "clip_index": self.clip_index.copy(),
            "time_step": self.time_step.copy(),
            "start_step": self.start_step.copy(),
            "prev_root_pos": self._prev_root_pos.copy(),
            "prev_root_quat": self._prev_root_quat.copy(),
            "prev_joints": self._prev_joints.copy(),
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
        self.clip_index[:] = state["clip_index"]
        self.time_step[:] = state["time_step"]
        self.start_step[:] = state["start_step"]
        self._prev_root_pos[:] = state["prev_root_pos"]
        self._prev_root_quat[:] = state["prev_root_quat"]
        self._prev_joints[:] = state["prev_joints"]
        self._obs = {k: v.copy() for k, v in state["obs"].items()}
        self._rng = np.random.default_rng()
        self._rng.bit_generator.state = state["rng"]
        self.faults_total = int(state["faults_total"])

    def _info(
        self, err: np.ndarray, faults: np.ndarray, body_err: np.ndarray, max_len: np.ndarray
    ) -> dict[str, np.ndarray]:
        return {
            "termination_error": err,
            "body_pos_error": body_err,
            "max_episode_length": max_len,
            "clip_index": self.clip_index.copy(),
            "time_step": self.time_step.copy(),
            "faults": faults,
        }

    # ------------------------------------------------------------------------------ observations

    def _layout(self) -> dict[str, tuple[tuple[str, slice], ...]]:
        nb, nj, na = len(self.body.body_names), self.body.nu, self.tm.model.na
        k = len(self.ref_steps)
        s = self.tm.sensors
        sizes = {
            "joints_pos": nj,
            "joints_vel": nj,
            "actuator_activation": na,
            "body_height": 1,
            "end_effectors_pos": 12,
            "appendages_pos": 15,
            "world_zaxis": 3,
            "sensors_gyro": 3,
            "sensors_accelerometer": 3,
            "sensors_velocimeter": 3,
            "sensors_touch": s["touch"].index.size,
            "sensors_torque": s["torque"].index.size,
            "velocimeter_control": 3,
            "gyro_control": 3,
            "joints_vel_control": nj,
            "reference_rel_joints": k * nj,
            "reference_rel_bodies_pos_global": k * nb * 3,
            "reference_rel_bodies_quats": k * nb * 4,
            "reference_rel_bodies_pos_local": k * nb * 3,
            "reference_ego_bodies_quats": k * nb * 4,
            "reference_rel_root_quat": k * 4,
            "reference_rel_root_pos_local": k * 3,
            "reference_appendages_pos": k * 15,
        }
        out = {}
        for group in ("proprio", "reference"):
            parts, at = [], 0
            for name in getattr(self.config, group):
                parts.append((name, slice(at, at + sizes[name])))
                at += sizes[name]
            out[group] = tuple(parts)
        return out

    def _observe(self, f: WalkerFeatures, rows: np.ndarray | None) -> dict[str, np.ndarray]:
        """Observation groups for `rows` (None: all) from their features `f`."""
        named = self.named_observations(f, rows)
        out = {
            group: np.concatenate(
                [named[name].reshape(len(f.joints), -1) for name, _ in self.obs_layout[group]],
                axis=1,
                dtype=self.obs_dtype,
            )
            for group in ("proprio", "reference")
        }
        out["clip_id"] = named["clip_id"].astype(np.int32)
        out["time_in_clip"] = named["time_in_clip"].astype(self.obs_dtype)
        if self.config.reference_action:
            out["reference_action"] = self._teacher(rows)
        return out

    def _teacher(self, rows: np.ndarray | None) -> np.ndarray:
        """'reference_action' for `rows` (None: all): `teacher_actions` toward the reference
        frame `teacher_lookahead` ahead (at most the clip's last), from the current state."""
        c = self.config
        sel = slice(None) if rows is None else rows
        clip = self.clip_index[sel]
        frame = np.minimum(self.time_step[sel] + c.teacher_lookahead, self.ref.num_frames[clip] - 1)
        g = self.ref.offset[clip] + frame
        sim = self.sim
        action = teacher_actions(
            self.tm.model, self.ref.qpos[g], self.ref.qvel[g], sim.qpos[sel], sim.qvel[sel],
            c.teacher_kp, c.teacher_kd, self.control_timestep,
        )  # fmt: skip
        return action.astype(self.obs_dtype)

    def named_observations(
        self, f: WalkerFeatures, rows: np.ndarray | None
    ) -> dict[str, np.ndarray]:
        """Every observable enabled in the groups (dm_control's names), float64 [n, dim]."""
        sel = slice(None) if rows is None else rows
        clip, t = self.clip_index[sel], self.time_step[sel]
        enabled = set(self.config.proprio) | set(self.config.reference)
        o: dict[str, np.ndarray] = {}
        obs_j = self._obs_order
        dt = self.control_timestep
        # proprioception
        o["joints_pos"] = f.joints[:, obs_j]
        o["joints_vel"] = f.joints_vel[:, obs_j]
        o["actuator_activation"] = f.act
        o["body_height"] = f.root_xpos[:, 2:3]
        o["end_effectors_pos"] = f.end_effectors_ego
        o["appendages_pos"] = f.appendages_ego
        o["world_zaxis"] = f.root_xmat[:, 2, :]
        o["sensors_gyro"] = f.gyro
        o["sensors_accelerometer"] = f.accelerometer
        o["sensors_velocimeter"] = f.velocimeter
        o["sensors_touch"] = (f.touch > TOUCH_THRESHOLD).astype(np.float64)
        o["sensors_torque"] = np.tanh(2 * f.torque / TORQUE_SCALE)
        prev_pos, prev_quat, prev_joints = (
            self._prev_root_pos[sel],
            self._prev_root_quat[sel],
            self._prev_joints[sel],
        )
        if "velocimeter_control" in enabled:
            o["velocimeter_control"] = velocimeter_control(f.root_pos, prev_pos, prev_quat, dt)
        if "gyro_control" in enabled:
            o["gyro_control"] = gyro_control(f.root_quat, prev_quat, dt)
        o["joints_vel_control"] = (f.joints - prev_joints)[:, obs_j] / dt
        # reference: frames t + ref_steps of the clip
        g = (self.ref.offset[clip] + t)[:, None] + self.ref_steps[None, :]
        r = self.ref
        rel_pos_world = r.body_pos_world[g] - f.body_pos_world[:, None]
        o["reference_rel_joints"] = (r.qpos[g, 7:] - f.joints[:, None])[..., obs_j]
        o["reference_rel_bodies_pos_global"] = rel_pos_world
        if "reference_rel_bodies_quats" in enabled:
            o["reference_rel_bodies_quats"] = quat_diff(
                f.body_quat_world[:, None], r.body_quat_world[g]
            )
        o["reference_rel_bodies_pos_local"] = to_ego(rel_pos_world, f.root_xmat)
        o["reference_ego_bodies_quats"] = r.ego_bodies_quats[g]
        o["reference_rel_root_quat"] = quat_diff(f.root_quat[:, None], r.qpos[g, 3:7])
        o["reference_rel_root_pos_local"] = to_ego(
            r.qpos[g, 0:3] - f.root_pos[:, None], f.root_xmat
        )
        o["reference_appendages_pos"] = r.appendages_ego[g]
        o["clip_id"] = clip[:, None]
        start_time = self.start_step[sel] * dt
        o["time_in_clip"] = ((start_time + self.sim.time[sel]) / r.duration[clip])[:, None]
        return o

    @property
    def obs(self) -> dict[str, np.ndarray]:
        """The current observation groups [B, ...] (after the last reset or step)."""
        if self._obs is None:
            raise RuntimeError("call reset(seed) first")
        return self._obs


def velocimeter_control(
    root_pos: np.ndarray, prev_root_pos: np.ndarray, prev_root_quat: np.ndarray, dt: float
) -> np.ndarray:
    """[n, 3] root velocity over the last control step, in the previous root frame."""
    vel_world = (root_pos - prev_root_pos) / dt
    return np.einsum("ni,nij->nj", vel_world, quat_to_mat(prev_root_quat))


def gyro_control(root_quat: np.ndarray, prev_root_quat: np.ndarray, dt: float) -> np.ndarray:
    """[n, 3] root angular velocity over the last control step (axis-angle / dt)."""
    d = quat_diff(prev_root_quat, root_quat)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return quat_to_axisangle(d) / dt


# ---------------------------------------------------------------------------------------------
# The task as a training run names it, and its evaluations.
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrackingTaskConfig:
    """Options of a tracking run: its clips and the task (`TrackingConfig`, whose environment count
    the run sets)."""

    data: str = DEFAULT_DATA
    """A bundled data set name ('deepmimic') or a path to clips (a directory of .npz, a .npz, or
    dm_control's cmu_2020 HDF5)."""
    subset: str | None = None
    """Clip subset of the data (e.g. 'walk_tiny', 'locomotion_small'); None takes all clips."""
    tracking: TrackingConfig = TrackingConfig()
    """The tracking task: termination, reference frames, the imitation teacher, physics."""

    def __post_init__(self) -> None:
        if not self.data:
            raise ValueError("data must name a bundled data set or a file")


def build(options: TrackingTaskConfig, num_envs: int, learner_groups: bool = False) -> TrackingTask:
    """The tracking task of a run: `num_envs` environments; `learner_groups` adds the teacher."""
    library = open_library(options.data, options.subset)
    config = dataclasses.replace(
        options.tracking, num_envs=num_envs, reference_action=learner_groups
    )
    return TrackingTask(library, config)


def whole_clip_task(task: TrackingTask) -> TrackingTask:
    """A copy of a tracking task whose episodes start at each clip's first frame, one environment
    per clip (`TrackingConfig.start_at_clip_start`)."""
    n = task.usable_clips.size
    config = dataclasses.replace(task.config, num_envs=n, start_at_clip_start=True)
    return TrackingTask(task.library, config)


def whole_clip_evaluation(task: TrackingTask) -> list[registry.Evaluation]:
    """Every clip once from its first frame ('clip/...'): there the normalised episode length is
    the fraction of the whole clip tracked (from random starts even an untrained policy scores
    about 0.5); environment i tracks the i-th usable clip."""
    names = tuple(task.library.names[c] for c in task.usable_clips)
    return [registry.Evaluation("clip/", whole_clip_task(task), names)]


registry.register(
    registry.TaskEntry(
        "tracking",
        TrackingTaskConfig,
        build,
        whole_clip_evaluation,
        teacher=True,  # type: ignore[arg-type]
    )
)


@dataclass(frozen=True)
class ClipRollout:
    """A policy tracking one clip from its first frame, until the episode ends."""

    clip: str
    qpos: np.ndarray
    """[n, nq] the simulated pose at the episode's first n frames (the pose at the step that ended
    the episode is not kept: the task has reset it)."""
    ref_qpos: np.ndarray
    """[n, nq] the reference pose at the same frames."""
    reward: np.ndarray
    """[n] the tracking reward of each step."""
    terminated: bool
    """The episode ended by a tracking failure (False: it reached the clip's end)."""
    max_length: int
    """Steps the episode could have lasted."""

    @property
    def tracked(self) -> float:
        """The fraction of the clip tracked: the normalised episode length."""
        return min(len(self.reward) / max(self.max_length, 1), 1.0)


Policy = Callable[[dict[str, np.ndarray], np.ndarray], np.ndarray]
"""`act(obs, first) -> action [B, A]`: observation groups as the task gives them (flattened to
[B, size]) and first [B], the observation starts an episode."""


def rollout_clip(task: TrackingTask, c: int, act: Policy) -> ClipRollout:
    """`act` (a fresh policy) on clip `c` of `task` from its first frame; environment 0 counts."""
    task.reset(0)
    n = task.num_envs
    task.reset_to(np.arange(n), np.full(n, c), np.zeros(n, np.int64))
    ref_row = task.ref.offset[c]
    qpos, ref_qpos, reward = [task.sim.qpos[0].copy()], [task.ref.qpos[ref_row]], []
    obs, first = task.obs, np.ones(n, bool)
    while True:
        flat = {g: v.reshape(n, -1) for g, v in obs.items()}
        step = task.step(np.clip(act(flat, first), -1.0, 1.0))
        reward.append(float(step.reward[0]))
        first = np.asarray(step.terminated) | np.asarray(step.truncated)
        if first[0]:
            break
        qpos.append(task.sim.qpos[0].copy())
        ref_qpos.append(task.ref.qpos[ref_row + task.time_step[0]])
        obs = step.obs
    return ClipRollout(
        clip=task.library.names[c],
        qpos=np.array(qpos),
        ref_qpos=np.array(ref_qpos),
        reward=np.array(reward),
        terminated=bool(step.terminated[0]),
        max_length=int(step.info["max_episode_length"][0]),
    )
