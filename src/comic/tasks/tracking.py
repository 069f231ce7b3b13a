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
untouched and no NaN reaches an observation (`comic.tasks.walker.WalkerTask`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
from tyro.conf import Suppress

from comic.errors import ClipError, OptionError
from comic.mocap.data import DEFAULT_DATA
from comic.mocap.library import ClipLibrary
from comic.tasks import rewards
from comic.tasks.expert_plans import ExpertPath
from comic.tasks.reference import (
    Reference,
    reference_observables,
    root_drop,
    teacher_actions,
    tracking_terms,
)
from comic.tasks.starts import FailureStarts
from comic.tasks.types import HIGH, LEARNER, LOW, VALUE, ObsGroup, TimeStep
from comic.tasks.walker import (
    Transition,
    WalkerConfig,
    WalkerFeatures,
    WalkerTask,
)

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


@dataclass(frozen=True)
class TrackingConfig(WalkerConfig):
    """Configuration of the batched tracking task (and its walker: `WalkerConfig`); validated on
    construction."""

    ref_steps: tuple[int, ...] = (1, 2, 3, 4, 5)
    """Future frames the reference observation shows, relative to the current one."""
    termination_threshold: float = 0.3
    """τ: the episode terminates when the tracking error exceeds it."""
    fall_termination: bool = False
    """The episode also terminates where the body fell (`rewards.FALL_STEPS` steps on end with
    the root more than `rewards.FALL_HEIGHT` below the reference's; the evaluations' upright
    figure), where the tracking error alone can let a body lie on the floor for seconds: a
    stricter end than dm_control's, for an expert's search or a run that must stay up."""
    min_steps: int = 5
    """Episodes start at least `max(ref_steps) + min_steps` frames before a clip's end (dm_control's
    `min_steps`). The default excludes exactly each clip's last 10 frames, as the paper says and as
    `ClipLibrary.sample_starts` does; dm_control's own default, 10, excludes the last 15."""
    start_at_clip_start: Annotated[bool, Suppress] = False
    """Every episode starts at a clip's first frame (dm_control's `always_init_at_clip_start`), so
    the normalised episode length is the fraction of the whole clip tracked. `reset` gives
    environment i the i-th usable clip (cycling), so an evaluation with as many environments as
    clips tracks each clip once; auto-resets pick a usable clip uniformly."""
    start_priority: float = 0.0
    """Fraction of episode starts drawn where episodes fail (`comic.tasks.starts`): a 1 s segment
    of a clip in proportion to the terminations seen there, then a frame in it; the rest
    uniform over all valid frames, as dm_control (0, the default: all of them)."""
    body_error_multiplier: float = 1.0
    """Weight of the body-position part of the tracking error (dm_control's default)."""
    reference: tuple[str, ...] = REFERENCE
    """Observables concatenated into 'reference', from `REFERENCE`."""
    reference_action: Annotated[bool, Suppress] = False
    """Add the observation group 'reference_action' [B, nu], the teacher of the learner's
    imitation loss (`VMPOConfig`; the policy does not see it): the action whose position targets
    are `teacher_actions` of the reference frame `teacher_lookahead` ahead, with feedback on the
    current joint angles and speeds (`teacher_kp`, `teacher_kd`)."""
    value_clip_id: bool = True
    """The value sees the clip id (a one-hot; section 5.2); False: it does not (figure 5's
    comparison), the group still observed."""
    teacher_lookahead: int = 2
    """The teacher targets the reference frame this many control steps ahead (1: the frame the
    step leads to)."""
    teacher_kp: float = 1.0
    """The teacher's targets overshoot the reference angle by this times the joint's current
    error (0: open loop)."""
    teacher_kd: float = 1.0
    """... and by this times the joint speed error times the control timestep."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.ref_steps or any(int(s) != s or s < 1 for s in self.ref_steps):
            raise OptionError("ref_steps", self.ref_steps, "must be positive integers")
        if list(self.ref_steps) != sorted(set(self.ref_steps)):
            raise OptionError("ref_steps", self.ref_steps, "must be increasing and unique")
        if not self.termination_threshold > 0:
            raise OptionError("termination_threshold", self.termination_threshold, "must be > 0")
        if self.min_steps < 1:
            raise OptionError("min_steps", self.min_steps, "must be >= 1")
        if not 0 <= self.start_priority <= 1:
            raise OptionError("start_priority", self.start_priority, "must be in [0, 1]")
        if self.teacher_lookahead < 1:
            raise OptionError("teacher_lookahead", self.teacher_lookahead, "must be >= 1")
        for name in ("teacher_kp", "teacher_kd"):
            if not getattr(self, name) >= 0:
                raise OptionError(name, getattr(self, name), "must be >= 0")
        bad = [n for n in self.reference if n not in REFERENCE]
        if bad or len(set(self.reference)) != len(self.reference):
            raise OptionError(
                "reference",
                bad or self.reference,
                f"holds unknown or repeated observables; known: {REFERENCE}",
            )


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


class TrackingTask(WalkerTask):
    """B environments of multi-clip tracking (implements `comic.tasks.types.BatchedTask`).

    `step` returns a `TimeStep` whose `info` holds 'termination_error' [B] (inf for an env whose
    physics failed), 'body_pos_error' [B] (mean body position error, metres; inf there too),
    'root_drop' [B] (the reference's root height less the body's, metres; inf there too: what
    the evaluations' upright figure reads), 'max_episode_length' [B] (the most steps the episode
    of this transition could have lasted: from its start frame to the clip's last usable frame),
    'clip_index' [B] and 'time_step' [B] (after any reset) and 'faults' [B] bool.
    Observation groups: 'proprio' and 'reference' [B, n] (`obs_layout` names their parts),
    'clip_id' [B, 1] int32, 'time_in_clip' [B, 1]; with `TrackingConfig.reference_action`, also
    'reference_action' [B, nu], the teacher of the imitation loss (not a policy input).
    """

    name = "tracking"
    backend = "cpu"
    reward_terms: tuple[str, ...] = rewards.REWARD_TERMS
    _state_arrays: tuple[str, ...] = ("clip_index", "time_step", "start_step", "low_steps")

    def __init__(self, library: ClipLibrary, config: TrackingConfig = TrackingConfig()):
        super().__init__(config, float(library.dt), library.body_version)
        self.config: TrackingConfig = config
        self.library = library
        self.ref = Reference.from_library(library)
        self.ref_steps = np.asarray(config.ref_steps)
        self.max_ref_step = int(self.ref_steps[-1])
        self._start_counts = start_counts(self.ref.num_frames, self.max_ref_step, config.min_steps)
        if self._start_counts.sum() == 0:
            raise ClipError(
                "the clips",
                f"no clip has more than max(ref_steps) + min_steps = "
                f"{self.max_ref_step + config.min_steps} frames: nowhere to start an episode",
            )
        self._last_step = self.ref.num_frames - self.max_ref_step - 1
        self.failure_starts = FailureStarts(self._start_counts)
        if config.start_priority > 0:  # then snapshots keep where episodes failed
            self.start_visits = self.failure_starts.visits
            self.start_failures = self.failure_starts.failures
            self._state_arrays = (*self._state_arrays, "start_visits", "start_failures")
        self._obs_order = self.body.actuator_joint_ids
        B = config.num_envs
        self.clip_index = np.zeros(B, dtype=np.int64)
        """[B] clip each environment tracks."""
        self.time_step = np.zeros(B, dtype=np.int64)
        """[B] current frame of the clip (the reference the reward compares with)."""
        self.start_step = np.zeros(B, dtype=np.int64)
        """[B] frame the episode started at."""
        self.low_steps = np.zeros(B, dtype=np.int64)
        """[B] steps on end the root has been `rewards.FALL_HEIGHT` below the reference's (counted
        with `fall_termination` only)."""
        self.expert_offsets: np.ndarray | None = None
        """[frames of all clips, nu] the expert's offsets added to the teacher frame by frame
        (`comic.tasks.expert_plans.frame_offsets`), or None: the teacher alone."""
        self.residual = 0.0
        """> 0: `step` applies clip(expert + residual * action) (`TrackingTaskConfig.residual`)."""
        self.expert_path: ExpertPath | None = None
        """States of the expert's own episodes that `expert_starts` of the starts are drawn from."""
        self.expert_starts = 0.0
        self.obs_layout = self._layout()
        """Group → ((observable, slice into the group's last axis), ...)."""
        self.obs_spec = {
            "proprio": ObsGroup(
                (self.obs_layout["proprio"][-1][1].stop,), (HIGH, LOW, VALUE), normalize=True
            ),
            "reference": ObsGroup(
                (self.obs_layout["reference"][-1][1].stop,), (HIGH, VALUE), normalize=True
            ),
            "clip_id": ObsGroup(
                (1,), (VALUE,) if config.value_clip_id else (), onehot=len(library)
            ),
            "time_in_clip": ObsGroup((1,), (VALUE,)),
        }
        """The groups' roles: the reference encoder (high level) sees proprio and reference, the
        low level proprio, the value all four (section 5.2); the teacher is the learner's."""
        if config.reference_action:
            self.obs_spec["reference_action"] = ObsGroup((self.action_size,), (LEARNER,))

    # ----------------------------------------------------------------------------------- episodes

    def _start_all(self) -> None:
        B = self.num_envs
        if self.config.start_at_clip_start:
            usable = self.usable_clips
            clip, frame = usable[np.arange(B) % usable.size], np.zeros(B, np.int64)
        elif self.expert_path is not None and self.expert_starts:
            self._start(np.arange(B))
            return
        else:
            clip, frame = sample_starts(self._rng, self._start_counts, B)
        self.reset_to(np.arange(B), clip, frame)

    def _start(self, envs: np.ndarray) -> None:
        clip, frame = self._sample_starts(envs.size)
        if self.expert_path is None or not self.expert_starts:
            self.reset_to(envs, clip, frame)
            return
        on = self._rng.random(envs.size) < self.expert_starts
        self.reset_to(envs[~on], clip[~on], frame[~on])
        p = self.expert_path
        rows = self._rng.integers(len(p.frame), size=int(on.sum()))
        self.reset_to(envs[on], p.clip[rows], p.frame[rows], p.qpos[rows], p.qvel[rows],
                      p.act[rows])  # fmt: skip

    def step(self, action: np.ndarray) -> TimeStep:
        """One control step (`WalkerTask.step`); with `residual`, `action` corrects the expert's."""
        if self.residual:
            expert = self._teacher(None, exact=True)
            action = np.clip(expert + self.residual * np.asarray(action, np.float64), -1.0, 1.0)
        return super().step(action)

    def _reset_info(self) -> dict[str, np.ndarray]:
        zeros = np.zeros(self.num_envs)
        return {
            "termination_error": zeros,
            "body_pos_error": zeros,
            "root_drop": zeros,
            "max_episode_length": self._last_step[self.clip_index] - self.start_step,
        }

    def _step_info(self, info: dict[str, np.ndarray], faults: np.ndarray) -> dict[str, np.ndarray]:
        return {
            **info,
            "clip_index": self.clip_index.copy(),
            "time_step": self.time_step.copy(),
            "faults": faults,
        }

    @property
    def usable_clips(self) -> np.ndarray:
        """Indices of the clips long enough to start an episode in (see `min_steps`)."""
        return np.flatnonzero(self._start_counts)

    def _sample_starts(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """`n` random episode starts (clip index [n], frame [n]) under the configured start rule."""
        if self.config.start_at_clip_start:
            clip = self._rng.choice(self.usable_clips, size=n)
            return clip, np.zeros(n, np.int64)
        clip, frame = sample_starts(self._rng, self._start_counts, n)
        if self.config.start_priority > 0 and self.failure_starts.failures.any():
            hard = self._rng.random(n) < self.config.start_priority
            clip[hard], frame[hard] = self.failure_starts.sample(self._rng, int(hard.sum()))
        return clip, frame

    def reset_to(
        self,
        envs: np.ndarray,
        clip: np.ndarray,
        frame: np.ndarray,
        qpos: np.ndarray | None = None,
        qvel: np.ndarray | None = None,
        act: np.ndarray | None = None,
    ) -> None:
        """Start environments `envs` [n] at frame `frame` [n] of clip `clip` [n].

        The body takes the reference pose and velocity of that frame, or `qpos` [n, nq] / `qvel`
        [n, nv] when given (e.g. perturbed copies), and `act` [n, na] as its activations when
        given. The current observation rows are updated.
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
        self.clip_index[envs] = clip
        self.time_step[envs] = frame
        self.start_step[envs] = frame
        self.low_steps[envs] = 0
        self._place(envs, qpos, qvel, None if act is None else np.asarray(act)[order])

    def _transition(self, f: WalkerFeatures, faults: np.ndarray) -> Transition:
        self.time_step += 1
        terms, err, body_err = tracking_terms(
            self.ref, f, self.clip_index, self.time_step, self.config
        )
        # read before the automatic reset replaces the finished episodes' starts
        max_len = self._last_step[self.clip_index] - self.start_step
        drop = root_drop(self.ref, f, self.clip_index, self.time_step)
        terminated = err > self.config.termination_threshold
        if self.config.fall_termination:
            self.low_steps = np.where(drop > rewards.FALL_HEIGHT, self.low_steps + 1, 0)
            terminated |= self.low_steps >= rewards.FALL_STEPS
        truncated = (self.time_step >= self._last_step[self.clip_index]) & ~terminated
        if self.config.start_priority > 0 and not self.config.start_at_clip_start:
            self.failure_starts.record(self.clip_index, self.time_step, terminated & ~faults)
        info = {
            "termination_error": np.where(faults, np.inf, err),
            "body_pos_error": np.where(faults, np.inf, body_err),
            "root_drop": np.where(faults, np.inf, drop),
            "max_episode_length": max_len,
        }
        return Transition(terms, terminated, truncated, info)

    # ------------------------------------------------------------------------------ observations

    def _layout(self) -> dict[str, tuple[tuple[str, slice], ...]]:
        from comic.tasks.walker import PROPRIOCEPTION

        nb, nj = len(self.body.body_names), self.body.nu
        k = len(self.ref_steps)
        sizes = {name: PROPRIOCEPTION[name].size(self.tm) for name in self.config.proprio}
        sizes |= {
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
        named = self.reference_observations(f, rows)
        n = len(f.joints)
        out = {
            "proprio": self.proprioception(f, rows),
            "reference": np.concatenate(
                [named[name].reshape(n, -1) for name, _ in self.obs_layout["reference"]],
                axis=1,
                dtype=self.obs_dtype,
            ),
        }
        sel = slice(None) if rows is None else rows
        clip = self.clip_index[sel]
        out["clip_id"] = clip[:, None].astype(np.int32)
        start_time = self.start_step[sel] * self.control_timestep
        time_in_clip = (start_time + self.sim.time[sel]) / self.ref.duration[clip]
        out["time_in_clip"] = time_in_clip[:, None].astype(self.obs_dtype)
        if self.config.reference_action:
            out["reference_action"] = self._teacher(rows)
        return out

    def _teacher(self, rows: np.ndarray | None, exact: bool = False) -> np.ndarray:
        """'reference_action' for `rows` (None: all): `teacher_actions` toward the reference
        frame `teacher_lookahead` ahead (at most the clip's last), from the current state.
        `exact`: the expert's action as its plan executed it (float64: `planner.expert_action`
        on the observed teacher), not the observation's float32."""
        c = self.config
        sel = slice(None) if rows is None else rows
        clip = self.clip_index[sel]
        frame = np.minimum(self.time_step[sel] + c.teacher_lookahead, self.ref.num_frames[clip] - 1)
        g = self.ref.offset[clip] + frame
        sim, nq, nv = self.sim, self.body.nq, self.body.nv
        action = teacher_actions(
            self.tm.model, self.ref.qpos[g], self.ref.qvel[g], sim.qpos[sel, :nq],
            sim.qvel[sel, :nv], c.teacher_kp, c.teacher_kd, self.control_timestep,
        ).astype(self.obs_dtype)  # fmt: skip
        if self.expert_offsets is not None:  # the expert's action: as `planner.expert_action`
            now = self.ref.offset[clip] + self.time_step[sel]
            action = np.clip(action + self.expert_offsets[now], -1.0, 1.0)
        return action if exact else action.astype(self.obs_dtype)

    def reference_observations(
        self, f: WalkerFeatures, rows: np.ndarray | None
    ) -> dict[str, np.ndarray]:
        """Every reference observable enabled (dm_control's names), float64 [n, dim]: the clip's
        frames t + ref_steps relative to the body (`reference_observables`)."""
        sel = slice(None) if rows is None else rows
        return reference_observables(
            self.ref, f, self.clip_index[sel], self.time_step[sel], self.ref_steps,
            self._obs_order, self.config.reference,
        )  # fmt: skip


# ---------------------------------------------------------------------------------------------
# The task as a training run names it (built and registered by `comic.tasks.tracking_entry`).
# ---------------------------------------------------------------------------------------------


BACKENDS = ("cpu", "warp")
"""Where a tracking run's environments run (`TrackingTaskConfig.backend`)."""


@dataclass(frozen=True)
class TrackingTaskConfig:
    """Options of a tracking run: its clips and the task (`TrackingConfig`, whose environment count
    the run sets)."""

    data: str = DEFAULT_DATA
    """A bundled data set name ('deepmimic') or a path to clips (a directory of .npz, a .npz, or
    dm_control's cmu_2020 HDF5)."""
    subset: str | None = None
    """Clip subset of the data: a subset of dm_control's file (e.g. 'walk_tiny',
    'locomotion_small') or clip ids joined by commas; None takes all clips."""
    tracking: TrackingConfig = TrackingConfig()
    """The tracking task: termination, reference frames, the imitation teacher, physics."""
    backend: str = "cpu"
    """'cpu': MuJoCo's C code on the CPU cores (the exact task); 'warp': MuJoCo Warp on a GPU (or
    warp's CPU device where there is none), the observations, rewards and resets in JAX on the
    same device, float32 (README, "GPU backend"; needs mujoco-warp)."""
    experts: str | None = None
    """An expert set of `comic plan` whose experts are the imitation teacher: on a planned clip the
    'reference_action' is the teacher plus the plan's offset at that frame (the expert's action
    there), elsewhere the teacher alone. For fine-tuning a distilled policy toward its experts."""
    residual: float = 0.0
    """> 0: the policy's action is a correction to the expert's (`experts`): every environment of
    the run applies clip(expert + residual * action, -1, 1), the expert being the teacher alone
    on clips the set did not plan. RL of a closed-loop correction to an open-loop plan, so that
    the expert holds its path under noise (train it with --imitation-weight 0: the imitation
    target is the expert itself). 0: the policy acts alone."""
    expert_starts: float = 0.0
    """Fraction of the training episodes that start at a state of the expert's own path (`experts`:
    its episode from each planned clip's first frame, replayed, at a frame drawn uniformly), the
    body's activations included; the rest as `tracking` says."""

    def __post_init__(self) -> None:
        if not self.data:
            raise ValueError("data must name a bundled data set or a file")
        if self.backend not in BACKENDS:
            raise OptionError("backend", self.backend, f"must be one of {', '.join(BACKENDS)}")
        if self.experts is not None and self.backend != "cpu":
            raise OptionError("experts", self.experts, "the expert teacher runs on the cpu backend")
        if not self.residual >= 0:
            raise OptionError("residual", self.residual, "must be >= 0")
        if not 0 <= self.expert_starts <= 1:
            raise OptionError("expert_starts", self.expert_starts, "must be in [0, 1]")
        if (self.residual or self.expert_starts) and self.experts is None:
            raise OptionError(
                "residual/expert_starts", (self.residual, self.expert_starts), "need --experts"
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
    terms: dict[str, np.ndarray] = field(default_factory=dict)
    """Reward term name -> [n] its weighted share of each step's reward."""
    root_drop: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """[n] info['root_drop'] of each step (metres)."""

    @property
    def tracked(self) -> float:
        """The fraction of the clip tracked: the normalised episode length."""
        return min(len(self.reward) / max(self.max_length, 1), 1.0)

    @property
    def upright(self) -> float:
        """The fraction of the clip tracked before the body fell (`rewards.upright_steps`: the
        evaluations' upright figure)."""
        return min(rewards.upright_steps(self.root_drop) / max(self.max_length, 1), 1.0)


Policy = Callable[[dict[str, np.ndarray], np.ndarray], np.ndarray]
"""`act(obs, first) -> action [B, A]`: observation groups as the task gives them (flattened to
[B, size]) and first [B], the observation starts an episode."""


def rollout_clip(
    task: TrackingTask, c: int, act: Policy, max_steps: int | None = None
) -> ClipRollout:
    """`act` (a fresh policy) on clip `c` of `task` from its first frame, for at most `max_steps`
    steps (default: to the episode's end); environment 0 counts."""
    task.reset(0)
    n = task.num_envs
    task.reset_to(np.arange(n), np.full(n, c), np.zeros(n, np.int64))
    ref_row = task.ref.offset[c]
    qpos, ref_qpos, reward = [task.sim.qpos[0].copy()], [task.ref.qpos[ref_row]], []
    terms: dict[str, list[float]] = {}
    drops: list[float] = []
    obs, first = task.obs, np.ones(n, bool)
    while True:
        flat = {g: v.reshape(n, -1) for g, v in obs.items()}
        step = task.step(np.clip(act(flat, first), -1.0, 1.0))
        reward.append(float(step.reward[0]))
        for k, v in step.reward_terms.items():
            terms.setdefault(k, []).append(float(v[0]))
        drops.append(float(step.info["root_drop"][0]))
        first = np.asarray(step.terminated) | np.asarray(step.truncated)
        if first[0] or len(reward) == max_steps:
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
        terms={k: np.array(v) for k, v in terms.items()},
        root_drop=np.array(drops),
    )
