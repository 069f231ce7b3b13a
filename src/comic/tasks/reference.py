"""The reference clips on the device of a task, and the tracking math both backends share.

`Reference` holds every frame of a clip library as flat arrays (numpy for the CPU task; the `warp`
backend keeps a float32 JAX copy, `Reference.to_device`). `reference_observables`,
`tracking_terms` and `teacher_actions` are the tracking task's observation, reward and teacher
math written once over `comic.arrays.namespace`, so the CPU task (float64 numpy) and the `warp`
backend (float32 JAX under `jit`) call the same functions.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from comic.mocap.library import ClipLibrary
from comic.tasks import rewards
from comic.tasks.rewards import quat_diff
from comic.tasks.walker import WalkerFeatures, position_actions, to_ego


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

    def to_device(self) -> Reference:
        """A copy as JAX arrays: float32 frames, int32 indices."""
        import jax.numpy as jnp

        def put(a: np.ndarray) -> Any:
            return jnp.asarray(a, jnp.int32 if a.dtype.kind in "iu" else jnp.float32)

        return Reference(**{f.name: put(getattr(self, f.name)) for f in dataclasses.fields(self)})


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


def reference_observables(
    ref: Reference,
    f: WalkerFeatures,
    clip: Any,
    t: Any,
    ref_steps: Any,
    obs_order: Any,
    enabled: tuple[str, ...],
) -> dict[str, Any]:
    """Every reference observable (dm_control's names; those not `enabled` may be left out),
    [n, k, ...]: the frames t + ref_steps (k of them) of clips `clip` [n] relative to the body's
    features `f`; `obs_order` is dm_control's order of the actuated joints."""
    g = (ref.offset[clip] + t)[:, None] + ref_steps[None, :]
    o: dict[str, Any] = {}
    rel_pos_world = ref.body_pos_world[g] - f.body_pos_world[:, None]
    o["reference_rel_joints"] = (ref.qpos[g, 7:] - f.joints[:, None])[..., obs_order]
    o["reference_rel_bodies_pos_global"] = rel_pos_world
    if "reference_rel_bodies_quats" in enabled:
        o["reference_rel_bodies_quats"] = quat_diff(
            f.body_quat_world[:, None], ref.body_quat_world[g]
        )
    o["reference_rel_bodies_pos_local"] = to_ego(rel_pos_world, f.root_xmat)
    o["reference_ego_bodies_quats"] = ref.ego_bodies_quats[g]
    o["reference_rel_root_quat"] = quat_diff(f.root_quat[:, None], ref.qpos[g, 3:7])
    o["reference_rel_root_pos_local"] = to_ego(ref.qpos[g, 0:3] - f.root_pos[:, None], f.root_xmat)
    o["reference_appendages_pos"] = ref.appendages_ego[g]
    return o


def tracking_terms(
    ref: Reference, f: WalkerFeatures, clip: Any, t: Any, config: Any
) -> tuple[dict[str, Any], Any, Any]:
    """The step's weighted reward terms (name -> [n]), tracking error [n] and mean body position
    error [n] of features `f` against frame `t` [n] of clips `clip` [n]; `config` is the task's
    `TrackingConfig` (threshold, body error multiplier)."""
    g = ref.offset[clip] + t
    err = rewards.termination_error(
        f.joints, ref.qpos[g, 7:], f.body_pos_world, ref.body_pos_world[g],
        config.body_error_multiplier,
    )  # fmt: skip
    terms = rewards.comic_reward_terms(
        err, config.termination_threshold, f.com_world, ref.com_world[g], f.joints_vel,
        ref.qvel[g, 6:], f.appendages_ego, ref.appendages_ego[g], f.body_quat_world,
        ref.body_quat_world[g],
    )  # fmt: skip
    return terms, err, rewards.body_position_error(f.body_pos_world, ref.body_pos_world[g])


def root_drop(ref: Reference, f: WalkerFeatures, clip: Any, t: Any) -> Any:
    """[n] the reference's root height at frame `t` [n] of clips `clip` [n] less the body's
    (metres; negative where the body is higher): what tells a body that has fallen from one that
    tracks (`rewards.upright_steps`), where the tracking error (a mean over joints and bodies)
    can stay under its threshold with the body on the floor."""
    return ref.qpos[ref.offset[clip] + t, 2] - f.root_pos[:, 2]
