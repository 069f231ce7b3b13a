"""Skeleton forward kinematics shared by the ASF/AMC and BVH importers.

Both formats reduce to one model: a tree of joints, each at a fixed rest offset from its parent
(expressed in axes aligned with the file's world frame when the skeleton is in its rest pose), each
turning by a local rotation per frame. This module holds that tree, its forward kinematics, the
rotation conventions both formats need, and the step from joint trajectories to a `SourceMotion`
(keypoints in a z-up world in metres, pelvis and foot orientations) that `retarget` consumes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from comic.errors import ClipError
from comic.mocap.clip import Source
from comic.mocap.rotations import quat_from_matrix, rotation_between
from comic.mocap.source import KEYPOINTS, REQUIRED_KEYPOINTS, SourceMotion


def parse_floats(
    tokens: Sequence[str], path: object, where: str, n: int | None = None
) -> np.ndarray:
    """[len(tokens)] floats of a text file's tokens; `ClipError` naming `path` and `where` (e.g.
    'line 12: OFFSET') if there are not `n` of them, one is not a number, or one is NaN/inf."""
    if n is not None and len(tokens) != n:
        raise ClipError(path, f"{where} needs {n} numbers, got {len(tokens)}")
    try:
        values = np.array([float(t) for t in tokens])
    except ValueError:
        raise ClipError(path, f"{where} is not all numbers: {' '.join(tokens)}") from None
    if not np.isfinite(values).all():
        raise ClipError(path, f"{where} has NaN/inf values: {' '.join(tokens)}")
    return values


Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
"""Rotation taking y-up file coordinates (CMU, BVH) to our z-up world: 90 degrees about x, the
same map dm_control's `parse_amc` applies to CMU root positions, (x, y, z) -> (x, -z, y)."""

UP_AXES = {"y": Y_UP_TO_Z_UP, "z": np.eye(3)}
"""A file's up axis -> rotation into our z-up world."""

UNIT_GUESSES = {
    "m": 1.0,
    "cm": 0.01,
    "mm": 0.001,
    "inch": 0.0254,
    "cmu_asf": 0.0254 / 0.45,
}
"""Length units a skeleton may be written in, metres per unit (`cmu_asf` is the CMU database's
own unit, inches / 0.45, which its BVH conversions keep)."""

TYPICAL_HEIGHT_M = 1.7
"""Rest-pose height the unit guess aims for, metres."""

_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}


# --- rotations ---------------------------------------------------------------------------------


def axis_rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] by `angle` [...] radians about the x, y or z axis."""
    if axis not in _AXIS_INDEX:
        raise ValueError(f"rotation axis must be x, y or z, got {axis!r}")
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    i = _AXIS_INDEX[axis]
    j, k = (i + 1) % 3, (i + 2) % 3
    out = np.zeros(angle.shape + (3, 3))
    out[..., i, i] = 1.0
    out[..., j, j] = c
    out[..., k, k] = c
    out[..., j, k] = -s
    out[..., k, j] = s
    return out


def rotation_product(axes: str, angles: np.ndarray) -> np.ndarray:
    """R_axes[0](angles[..., 0]) @ R_axes[1](angles[..., 1]) @ ... as [..., 3, 3].

    The first factor is the outermost: a vector is turned about the last axis first. `axes` is a
    string over 'xyz' (any length, repeats allowed); `angles` [..., len(axes)] radians.
    """
    angles = np.asarray(angles, dtype=np.float64)
    if angles.shape[-1:] != (len(axes),):
        raise ValueError(f"need {len(axes)} angles for axes {axes!r}, got shape {angles.shape}")
    out = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    for n, a in enumerate(axes):
        out = out @ axis_rotation(a, angles[..., n])
    return out


def euler_angles(rot: np.ndarray, axes: str) -> np.ndarray:
    """Angles [..., 3] (radians) with `rotation_product(axes, angles) == rot` for rot [..., 3, 3].

    `axes` names three different axes (Tait-Bryan order, e.g. 'zyx'). The middle angle lies in
    [-pi/2, pi/2]; at gimbal lock (middle angle +-pi/2) the last angle is set to 0.
    """
    if len(axes) != 3 or len(set(axes)) != 3 or not set(axes) <= set(_AXIS_INDEX):
        raise ValueError(f"axes must be three different axes of 'xyz', got {axes!r}")
    rot = np.asarray(rot, dtype=np.float64)
    i, j, k = (_AXIS_INDEX[a] for a in axes)
    # For R = R_i(a) R_j(b) R_k(c), R[i, k] = sign * sin(b), sign +1 for cyclic orders (xyz, yzx, zxy).
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    sin_b = np.clip(sign * rot[..., i, k], -1.0, 1.0)
    b = np.arcsin(sin_b)
    a = np.arctan2(-sign * rot[..., j, k], rot[..., k, k])
    c = np.arctan2(-sign * rot[..., i, j], rot[..., i, i])
    locked = np.abs(sin_b) > 1.0 - 1e-12
    if np.any(locked):
        # Only a +- c is determined: put it all in a (with c = 0, column j of R is R_i(a) e_j).
        a_locked = np.arctan2(sign * rot[..., k, j], rot[..., j, j])
        a = np.where(locked, a_locked, a)
        c = np.where(locked, 0.0, c)
    return np.stack([a, b, c], axis=-1)


# --- the joint tree ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class JointTree:
    """A skeleton as joints in a tree, parents before children, root first.

    Rest offsets are in the file's world axes (y up for CMU and BVH), file length units, with every
    joint frame aligned with those axes in the rest pose.
    """

    names: tuple[str, ...]
    """[J] joint names, unique."""
    parents: np.ndarray
    """[J] index of each joint's parent, -1 for the root (index 0 only)."""
    offsets: np.ndarray
    """[J, 3] rest position of each joint relative to its parent (root: relative to the origin)."""

    def __post_init__(self):
        n = len(self.names)
        if len(set(self.names)) != n:
            raise ValueError("joint names must be unique")
        if self.parents.shape != (n,) or self.offsets.shape != (n, 3):
            raise ValueError(f"parents must be [{n}] and offsets [{n}, 3]")
        if n == 0 or self.parents[0] != -1 or np.any(self.parents[1:] >= np.arange(1, n)):
            raise ValueError("joints must be ordered parents first, root at index 0")
        if np.any(self.parents[1:] < 0):
            raise ValueError("only joint 0 may be a root")

    def index(self, name: str) -> int:
        return self.names.index(name)


def rest_positions(tree: JointTree) -> np.ndarray:
    """[J, 3] joint positions in the rest pose, file units."""
    pos = np.zeros((len(tree.names), 3))
    for j, p in enumerate(tree.parents):
        pos[j] = tree.offsets[j] + (pos[p] if p >= 0 else 0.0)
    return pos


def forward_kinematics(
    tree: JointTree, translations: np.ndarray, local_rotations: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World positions and rotations of every joint in every frame.

    translations [T, 3] (the root's) or [T, J, 3] (every joint's, in its parent's frame) are added
    to the rest offsets; local_rotations [T, J, 3, 3] turn each joint relative to its parent
    (identity everywhere = rest pose). Returns positions [T, J, 3] (file units and axes) and world
    rotations [T, J, 3, 3] relative to the rest pose.
    """
    n_t, n_j = local_rotations.shape[:2]
    translations = np.asarray(translations, dtype=np.float64)
    if translations.ndim == 2:
        root_only = np.zeros((n_t, n_j, 3))
        root_only[:, 0] = translations
        translations = root_only
    offsets = tree.offsets + translations
    pos = np.empty((n_t, n_j, 3))
    rot = np.empty((n_t, n_j, 3, 3))
    pos[:, 0] = offsets[:, 0]
    rot[:, 0] = local_rotations[:, 0]
    for j in range(1, n_j):
        p = tree.parents[j]
        pos[:, j] = pos[:, p] + np.einsum("tij,tj->ti", rot[:, p], offsets[:, j])
        rot[:, j] = rot[:, p] @ local_rotations[:, j]
    return pos, rot


def guess_unit(height: float) -> float:
    """Metres per file unit for a skeleton `height` file units tall at rest.

    Picks the unit of `UNIT_GUESSES` whose implied height is nearest (in ratio) to a typical adult's;
    neighbouring units differ by at least 2.2x, so adults of 1.2-2.2 m are never mistaken.
    """
    if not (height > 0 and np.isfinite(height)):
        raise ValueError(f"skeleton height must be positive, got {height}")
    units = np.array(list(UNIT_GUESSES.values()))
    return float(units[np.argmin(np.abs(np.log(height * units / TYPICAL_HEIGHT_M)))])


# --- keypoints and the source motion -----------------------------------------------------------


def resolve_keypoints(
    joint_names: Sequence[str],
    joint_map: Mapping[str, str] | None,
    defaults: Mapping[str, Sequence[str]],
    where: object,
    normalise=lambda name: name,
) -> dict[str, int]:
    """Keypoint name -> joint index.

    With a user `joint_map` (keypoint -> joint name) every name must exist, keypoints must be from
    `source.KEYPOINTS` and include `source.REQUIRED_KEYPOINTS`. Without one, each keypoint of `defaults` takes the first candidate
    joint present (compared after `normalise`); keypoints with none are left out, and a missing
    required keypoint (`source.REQUIRED_KEYPOINTS`) is an error naming the candidates tried.
    """
    if joint_map is not None:
        unknown_kp = [k for k in joint_map if k not in KEYPOINTS]
        if unknown_kp:
            raise ClipError(
                where, f"unknown keypoints {unknown_kp} in joint map; known: {KEYPOINTS}"
            )
        lacking = [k for k in REQUIRED_KEYPOINTS if k not in joint_map]
        if lacking:
            raise ClipError(where, f"joint map lacks the required keypoints {lacking}")
        missing = [n for n in joint_map.values() if n not in joint_names]
        if missing:
            raise ClipError(
                where,
                f"joint map names joints {missing} not in the skeleton ({', '.join(joint_names)})",
            )
        return {k: list(joint_names).index(n) for k, n in joint_map.items()}
    index = {normalise(n): i for i, n in enumerate(joint_names)}
    found: dict[str, int] = {}
    for kp, candidates in defaults.items():
        hit = next((index[normalise(c)] for c in candidates if normalise(c) in index), None)
        if hit is not None:
            found[kp] = hit
        elif kp in REQUIRED_KEYPOINTS:
            raise ClipError(
                where,
                f"no joint for keypoint {kp!r} (tried {list(candidates)}); pass a joint map",
            )
    return found


def frame_from(forward: np.ndarray, left: np.ndarray, where: object) -> np.ndarray:
    """[3, 3] right-handed frame, columns (forward, left, up), from rough forward and left [3]:
    forward is kept, left is made orthogonal to it (the retargeter's convention)."""
    f = np.asarray(forward, dtype=np.float64)
    if np.linalg.norm(f) < 1e-9:
        raise ClipError(where, "rest pose gives no forward direction (hips coincide?)")
    f = f / np.linalg.norm(f)
    left = left - f * (left @ f)
    if np.linalg.norm(left) < 1e-9:
        raise ClipError(where, "rest pose gives no left direction (hips coincide?)")
    left = left / np.linalg.norm(left)
    return np.stack([f, left, np.cross(f, left)], axis=1)


def rest_frames(rest_kp: Mapping[str, np.ndarray], where: object) -> dict[str, np.ndarray]:
    """Rest-pose frames [3, 3] (columns forward, left, up; z-up world) of 'pelvis', 'lfoot', 'rfoot'.

    rest_kp: keypoint -> [3] rest position, metres, z up. These are the frames the retargeter puts
    on the CMU body (`rig.make_rig`), defined from keypoints alone:
    - pelvis: left = right hip -> left hip, up = hip midpoint -> chest (world up without a chest),
      forward = left x up;
    - foot: the frame it has when the shin is turned vertical (by the smallest rotation), level and
      facing along the ankle -> toe line (the pelvis' forward without toes), turned back with the shin.
    """
    left = rest_kp["lhip"] - rest_kp["rhip"]
    hipmid = (rest_kp["lhip"] + rest_kp["rhip"]) / 2
    up = rest_kp["chest"] - hipmid if "chest" in rest_kp else np.array([0.0, 0.0, 1.0])
    pelvis = frame_from(np.cross(left, up), left, where)
    frames = {"pelvis": pelvis}
    down = np.array([0.0, 0.0, -1.0])
    for side in "lr":
        shin = rest_kp[f"{side}ankle"] - rest_kp[f"{side}knee"]
        tilt = rotation_between(down, shin)
        toe = rest_kp.get(f"{side}toe")
        forward = pelvis[:, 0] if toe is None else tilt.T @ (toe - rest_kp[f"{side}ankle"])
        forward = np.array([forward[0], forward[1], 0.0])
        flat_left = np.array([pelvis[0, 1], pelvis[1, 1], 0.0])
        frames[f"{side}foot"] = tilt @ frame_from(forward, flat_left, where)
    return frames


ORIENTATION_JOINTS = {"pelvis": "pelvis", "lfoot": "lankle", "rfoot": "rankle"}
"""Orientation name -> keypoint whose joint carries it (the ankle joint turns the foot)."""


def first_child(tree: JointTree, j: int) -> int | None:
    """Index of the first joint whose parent is `j` (the end of j's bone), None for a leaf."""
    kids = np.flatnonzero(tree.parents == j)
    return int(kids[0]) if len(kids) else None


def to_source_motion(
    name: str,
    dt: float,
    tree: JointTree,
    positions: np.ndarray,
    rotations: np.ndarray,
    keypoints: Mapping[str, int],
    unit: float,
    up: str,
    source: Source,
    where: object = None,
) -> SourceMotion:
    """A `SourceMotion` from joint trajectories in file axes and units.

    positions [T, J, 3] and rotations [T, J, 3, 3] as `forward_kinematics` returns them for `tree`;
    keypoints: keypoint -> joint index; `unit` metres per file unit; `up` the file's up axis ('y'
    or 'z'). The 'head' keypoint is the middle of the head bone (the head joint and its first
    child), the centre of the head as the retargeter reads it. Orientations are the pelvis joint's
    rotation applied to its rest frame (`rest_frames`; so the rest pose must stand upright, as CMU and
    BVH skeletons do), and likewise each foot's from its ankle joint, but only where the toe keypoint
    is missing.

    Before anything else the keypoints are checked for a wrong joint map (`skeleton_checks`:
    the hierarchy's order, the rest pose, the bone lengths); errors name `where` (default the
    source's file).
    """
    from comic.mocap import skeleton_checks

    where = source.file if where is None else where
    if up not in UP_AXES:
        raise ClipError(where, f"up axis must be one of {sorted(UP_AXES)}, got {up!r}")
    skeleton_checks.check_chain(tree.names, tree.parents, keypoints, where)
    to_world = UP_AXES[up]
    world_pos = unit * positions @ to_world.T
    world_rot = to_world @ rotations @ to_world.T
    rest_world = unit * rest_positions(tree) @ to_world.T

    def point(array: np.ndarray, k: str, j: int) -> np.ndarray:
        end = first_child(tree, j) if k == "head" else None
        return array[..., j, :] if end is None else (array[..., j, :] + array[..., end, :]) / 2

    kp_pos = {k: np.ascontiguousarray(point(world_pos, k, j)) for k, j in keypoints.items()}
    rest_kp = {k: point(rest_world, k, j) for k, j in keypoints.items()}
    skeleton_checks.check_bone_lengths(rest_kp, where)
    frames = rest_frames(rest_kp, where)
    skeleton_checks.check_rest_pose(rest_kp, frames["pelvis"], where, up)
    # With toes, the ankle -> toe bone fixes the foot's two hinges just as on the CMU body; a foot
    # frame built from bones alone would differ from the retargeter's sole frame by the sole's pitch
    # and toe-out (10-15 degrees on the CMU body), so feet get an orientation only without toes.
    names = ["pelvis"] + [f"{s}foot" for s in "lr" if f"{s}toe" not in keypoints]
    orientations = {
        o: quat_from_matrix(world_rot[:, keypoints[ORIENTATION_JOINTS[o]]] @ frames[o])
        for o in names
    }
    return SourceMotion(
        name=name, dt=float(dt), keypoints=kp_pos, source=source, orientations=orientations
    )
