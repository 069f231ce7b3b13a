"""Batched rotation helpers for importers and the retargeter (quaternions are w, x, y, z).

Every function takes arrays with any leading batch shape `[...]` and never modifies its inputs.
"""

from __future__ import annotations

import numpy as np

from comic.arrays import as_float, namespace


def normalize(q: np.ndarray) -> np.ndarray:
    """[..., 4] unit quaternions (w, x, y, z); raises ValueError on a zero quaternion."""
    xp = namespace(q)
    q = as_float(q)
    n = xp.linalg.norm(q, axis=-1, keepdims=True)
    if xp is np and (n < 1e-12).any():  # (JAX arrays: no check, it may be traced)
        raise ValueError("zero-norm quaternion")
    return q / n


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """[..., 4] quaternions (w, x, y, z, need not be unit) → [..., 3, 3] rotation matrices."""
    xp = namespace(q)
    w, x, y, z = xp.moveaxis(normalize(q), -1, 0)
    return xp.stack(
        [
            xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def mat_to_quat(m: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotation matrices → [..., 4] unit quaternions (w, x, y, z) with w >= 0."""
    m = np.asarray(m, dtype=np.float64)
    batch = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    q = np.empty((m.shape[0], 4))
    for i, r in enumerate(m):
        # Shepperd's method: branch on the largest diagonal term for numerical stability.
        tr = np.trace(r)
        k = int(np.argmax([tr, r[0, 0], r[1, 1], r[2, 2]]))
        if k == 0:
            s = 2.0 * np.sqrt(max(1.0 + tr, 1e-300))
            q[i] = [
                0.25 * s,
                (r[2, 1] - r[1, 2]) / s,
                (r[0, 2] - r[2, 0]) / s,
                (r[1, 0] - r[0, 1]) / s,
            ]
        else:
            a = k - 1
            b, c = (a + 1) % 3, (a + 2) % 3
            s = 2.0 * np.sqrt(max(1.0 + r[a, a] - r[b, b] - r[c, c], 1e-300))
            v = np.empty(3)
            v[a] = 0.25 * s
            v[b] = (r[b, a] + r[a, b]) / s
            v[c] = (r[c, a] + r[a, c]) / s
            q[i] = [(r[c, b] - r[b, c]) / s, *v]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(*batch, 4)


def quat_from_matrix(rot: np.ndarray) -> np.ndarray:
    """Unit quaternions [..., 4] (w, x, y, z; w >= 0) of rotation matrices [..., 3, 3].

    The contract of `mat_to_quat`, computed by MuJoCo's `mju_mat2Quat` instead (other branch
    thresholds, a final normalisation): the two differ in the last bit for about a third of all
    rotations, so the skeleton importers (`kinematic_tree.to_source_motion`) keep this one and
    DeepMimic and the retargeter `mat_to_quat`, each giving the numbers it always gave.
    """
    import mujoco

    rot = np.asarray(rot, dtype=np.float64)
    flat = rot.reshape(-1, 9)
    out = np.empty((flat.shape[0], 4))
    for n in range(flat.shape[0]):
        mujoco.mju_mat2Quat(out[n], flat[n])
    out *= np.where(out[:, :1] < 0, -1.0, 1.0)
    return out.reshape(rot.shape[:-2] + (4,))


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b of [..., 4] quaternions (rotation b first, then a)."""
    xp = namespace(a, b)
    aw, ax, ay, az = xp.moveaxis(as_float(a), -1, 0)
    bw, bx, by, bz = xp.moveaxis(as_float(b), -1, 0)
    return xp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """[..., 4] conjugate (the inverse of a unit quaternion)."""
    q = as_float(q)
    return q * namespace(q).asarray([1.0, -1.0, -1.0, -1.0], q.dtype)


def axis_angle_quat(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Quaternions [..., 4] rotating by `angle` [...] radians about unit `axis` [..., 3]."""
    angle = np.asarray(angle, np.float64)[..., None]
    return np.concatenate([np.cos(angle / 2), np.sin(angle / 2) * np.asarray(axis)], axis=-1)


def rotvec_from_mat(m: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotation matrices → [..., 3] rotation vectors (axis × angle, angle in [0, π])."""
    q = mat_to_quat(m)
    return quat_to_rotvec(q)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """[..., 4] quaternions → [..., 3] rotation vectors of the shorter rotation."""
    q = normalize(q)
    q = q * np.where(q[..., :1] < 0, -1.0, 1.0)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    # angle / sin(angle / 2) → 2 as the angle goes to zero.
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 2.0)
    return v * scale


def quat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[...] angle in radians of the rotation between unit quaternions a and b [..., 4]."""
    d = np.abs(np.sum(normalize(a) * normalize(b), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def slerp(a: np.ndarray, b: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Spherical interpolation between [..., 4] quaternions at fractions u [...] in [0, 1]."""
    a, b = normalize(a), normalize(b)
    u = np.asarray(u, np.float64)[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0, -b, b)  # take the short way round
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    near = sin < 1e-6
    safe = np.where(near, 1.0, sin)
    wa = np.where(near, 1.0 - u, np.sin((1.0 - u) * theta) / safe)
    wb = np.where(near, u, np.sin(u * theta) / safe)
    return normalize(wa * a + wb * b)


def resample_times(t_src: np.ndarray, t_new: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For sorted source times [T] and new times [N]: left frame index [N] and fraction [N] in [0, 1]."""
    idx = np.clip(np.searchsorted(t_src, t_new, side="right") - 1, 0, len(t_src) - 2)
    span = t_src[idx + 1] - t_src[idx]
    frac = np.clip((t_new - t_src[idx]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    return idx, frac


def interp_positions(x: np.ndarray, idx: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """Linear interpolation of [T, ...] at (left index [N], fraction [N]) → [N, ...]."""
    f = frac.reshape(-1, *([1] * (x.ndim - 1)))
    return (1.0 - f) * x[idx] + f * x[idx + 1]


def interp_quats(q: np.ndarray, idx: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """Slerp of quaternions [T, ..., 4] at (left index [N], fraction [N]) → [N, ..., 4]."""
    f = np.broadcast_to(frac.reshape(-1, *([1] * (q.ndim - 2))), q[idx].shape[:-1])
    return slerp(q[idx], q[idx + 1], f)


def yaw_of(mat: np.ndarray) -> np.ndarray:
    """[..., 3, 3] frames (x forward, z up) → [...] heading angle of their x axis about world z."""
    return np.arctan2(mat[..., 1, 0], mat[..., 0, 0])


def rot_z(angle: np.ndarray) -> np.ndarray:
    """[...] angles → [..., 3, 3] rotations about the world z axis."""
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.stack(
        [np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2
    )


def unit(v: np.ndarray) -> np.ndarray:
    """Unit vectors [..., 3] along the last axis of v [..., 3] (zero stays near zero)."""
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[3, 3] smallest rotation turning direction a [3] onto direction b [3] (not opposite)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)
