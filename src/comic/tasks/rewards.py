"""Tracking reward and termination error (paper section 4, "Tracking task").

    r = 0.5 r_trunc + 0.5 (0.1 r_com + r_vel + 0.15 r_app + 0.65 r_quat)

with the terms and kernels of `comic_reward_fn` in dm_control's
`locomotion/tasks/reference_pose/rewards.py`, which is our oracle. The paper writes the error as L1
norms; dm_control (and we) use means: ε = 0.5 mean|b - b_ref| + 0.5 mean|q - q_ref|.

Everything here is a pure function over a leading batch dimension B; nothing normalises its inputs
in place. Quaternions are wxyz. Each runs on numpy or JAX arrays (`comic.arrays.namespace`): the CPU
task and the `warp` backend call the same functions.
"""

from __future__ import annotations

import numpy as np

from comic.arrays import namespace
from comic.mocap.rotations import quat_conj, quat_mul

REWARD_TERMS = (
    "termination",
    "center_of_mass",
    "joints_velocity",
    "appendages",
    "body_quaternions",
)
"""Named reward terms (dm_control's channel names; paper: r_trunc, r_com, r_vel, r_app, r_quat).

Each term is returned already weighted (0.5 * 1 for the termination term, 0.5 * 0.1, 0.5 * 1,
0.5 * 0.15 and 0.5 * 0.65 for the others), so the reward is their plain sum, as dm_control's
`reward_terms` are.
"""

_AXISANGLE_TOL = 1e-10
"""Below this rotation angle an axis-angle is zero (dm_control's `transformations._TOL`)."""


FALL_HEIGHT = 0.25
"""Metres the root may be below the reference's before the body counts as down (`upright_steps`)."""
FALL_STEPS = 10
"""Control steps (0.3 s) the root must stay that low for the body to count as fallen: a runner
behind its reference in a flight phase is that low for a step or two, a body on the floor for
good."""


def upright_steps(drop: np.ndarray) -> int:
    """Steps of an episode before its body fell, from `drop` [n], the reference's root height less
    the body's after each of its n steps (info['root_drop']): the body fell at the first step of
    the first stretch of steps more than `FALL_HEIGHT` low that lasts `FALL_STEPS` or runs to the
    episode's end (n where there is none). The upright figure of the evaluations: a body on the
    floor can keep the tracking error, a mean over joints and bodies, under its threshold for
    seconds."""
    low = np.asarray(drop) > FALL_HEIGHT
    run = 0
    for t, is_low in enumerate(low):
        run = run + 1 if is_low else 0
        if run >= FALL_STEPS:
            return t + 1 - run
    return len(low) - run


def quat_diff(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """[..., 4] rotation from `source` to `target`: conj(source) * target."""
    return quat_mul(quat_conj(source), target)


def quat_to_axisangle(q: np.ndarray) -> np.ndarray:
    """[..., 3] axis * angle of unit quaternions [..., 4], the angle wrapped into [-pi, pi)."""
    xp = namespace(q)
    angle = 2 * xp.arccos(xp.clip(q[..., 0], -1.0, 1.0))
    small = angle < _AXISANGLE_TOL
    half_sin = xp.where(small, 1.0, xp.sin(angle / 2))
    wrapped = (angle + np.pi) % (2 * np.pi) - np.pi
    out = q[..., 1:4] / half_sin[..., None] * wrapped[..., None]
    return xp.where(small[..., None], 0.0, out)


def bounded_quat_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[...] rotation distance in [0, pi/2] between quaternions [..., 4] (sign-invariant)."""
    xp = namespace(a, b)
    a = a / xp.linalg.norm(a, axis=-1, keepdims=True)
    b = b / xp.linalg.norm(b, axis=-1, keepdims=True)
    dot = xp.sum(a * b, axis=-1)
    return 0.5 * xp.arccos(xp.minimum(1.0, 2 * dot**2 - 1))


def termination_error(
    joints: np.ndarray,
    joints_ref: np.ndarray,
    body_pos_world: np.ndarray,
    body_pos_ref_world: np.ndarray,
    body_error_multiplier: float = 1.0,
) -> np.ndarray:
    """[B] ε = 0.5 k mean|b - b_ref| + 0.5 mean|q - q_ref|.

    joints, joints_ref: [B, nj] joint angles; body_pos_world, body_pos_ref_world: [B, nb, 3].
    """
    xp = namespace(joints, body_pos_world)
    err_joints = xp.mean(xp.abs(joints_ref - joints), axis=-1)
    err_bodies = xp.mean(xp.abs(body_pos_ref_world - body_pos_world), axis=(-2, -1))
    return 0.5 * body_error_multiplier * err_bodies + 0.5 * err_joints


def body_position_error(body_pos_world: np.ndarray, body_pos_ref_world: np.ndarray) -> np.ndarray:
    """[B] mean over bodies of the distance |b - b_ref| in metres (an evaluation figure, not a
    reward term); inputs [B, nb, 3]."""
    xp = namespace(body_pos_world)
    return xp.mean(xp.linalg.norm(body_pos_world - body_pos_ref_world, axis=-1), axis=-1)


def _sq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[B] sum of squared differences over all but the batch axis."""
    d = (a - b).reshape(a.shape[0], -1)
    return namespace(d).sum(d * d, axis=1)


def comic_reward_terms(
    termination_error: np.ndarray,
    threshold: float,
    com_world: np.ndarray,
    com_ref_world: np.ndarray,
    joints_vel: np.ndarray,
    joints_vel_ref: np.ndarray,
    appendages_ego: np.ndarray,
    appendages_ref_ego: np.ndarray,
    body_quat_world: np.ndarray,
    body_quat_ref_world: np.ndarray,
) -> dict[str, np.ndarray]:
    """The weighted CoMic reward terms, name → [B] (see `REWARD_TERMS`); the reward is their sum.

    termination_error [B]; com [B, 3]; joints_vel [B, nj]; appendages [B, 5, 3] (root frame);
    body quaternions [B, nb, 4].
    """
    xp = namespace(com_world, body_quat_world)
    quat_dist = bounded_quat_dist(body_quat_world, body_quat_ref_world)
    return {
        "termination": 0.5 * (1.0 - termination_error / threshold),
        "center_of_mass": 0.5 * 0.1 * xp.exp(-10.0 * _sq(com_world, com_ref_world)),
        "joints_velocity": 0.5 * 1.0 * xp.exp(-0.1 * _sq(joints_vel, joints_vel_ref)),
        "appendages": 0.5 * 0.15 * xp.exp(-40.0 * _sq(appendages_ego, appendages_ref_ego)),
        "body_quaternions": 0.5 * 0.65 * xp.exp(-2.0 * xp.sum(quat_dist**2, axis=-1)),
    }
