"""The CMU body as the retargeter sees it: keypoints, canonical frames, bone
lengths, joint limits, the geoms that must stay above the floor, and the geometry of lowest points.

`make_rig` computes all of it once per body; `comic.mocap.ik` solves poses on it, `comic.mocap.figures`
measures them, and `comic.mocap.retarget` runs the whole pipeline.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import mujoco
import numpy as np

from comic.body import PREFIX, Body
from comic.mocap.rotations import rotation_between

CMU_KEYPOINTS = {
    "lhip": "lfemur", "rhip": "rfemur", "lknee": "ltibia", "rknee": "rtibia",
    "lankle": "lfoot", "rankle": "rfoot", "ltoe": "ltoes", "rtoe": "rtoes",
    "chest": "upperneck", "head": "head",
    "lshoulder": "lhumerus", "rshoulder": "rhumerus", "lelbow": "lradius", "relbow": "rradius",
    "lwrist": "lwrist", "rwrist": "rwrist",
}  # fmt: skip
"""Keypoint → CMU body whose frame origin it is ('head' is the centre of the head geom instead)."""


HIPMID = "hipmid"
"""Virtual keypoint: midpoint of 'lhip' and 'rhip' (the placement point of the body)."""


SCALE_TREE = (
    ("lhip", HIPMID), ("rhip", HIPMID), ("chest", HIPMID),
    ("lknee", "lhip"), ("rknee", "rhip"), ("lankle", "lknee"), ("rankle", "rknee"),
    ("ltoe", "lankle"), ("rtoe", "rankle"), ("head", "chest"),
    ("lshoulder", "chest"), ("rshoulder", "chest"), ("lelbow", "lshoulder"), ("relbow", "rshoulder"),
    ("lwrist", "lelbow"), ("rwrist", "relbow"),
)  # fmt: skip
"""(keypoint, parent) from the hips outward: the order in which source keypoints are scaled."""


NO_SOURCE_JOINTS = ("wrist", "hand", "fingers", "thumb", "toes")
"""Joints no keypoint constrains (forearm twist, hands, toes): held near the neutral pose."""


FEET = ("lfoot", "rfoot")


SPINE = ("lowerback", "upperback", "thorax", "lowerneck", "upperneck", "head")
"""The CMU spine from pelvis to head: only a few keypoints constrain its six 3-axis joints, so each
axis is kept close to its neighbours' (the bend spreads evenly instead of zig-zagging)."""


CONTACT_HEIGHT = 0.02
"""A foot is in contact while its lowest point is below this height, metres."""


@dataclass(frozen=True, eq=False)
class Rig:
    """What retargeting needs to know about the CMU body, precomputed once per body."""

    body: Body
    keypoint_names: tuple[str, ...]
    """Keypoints of the CMU body, in `CMU_KEYPOINTS` order."""
    keypoint_body: np.ndarray
    """[K] model body id each keypoint is fixed to."""
    keypoint_local: np.ndarray
    """[K, 3] keypoint position in that body's frame."""
    pelvis_offset: np.ndarray
    """[3, 3] canonical pelvis frame (x forward, y left, z up) in the root body's frame."""
    foot_offset: dict[str, np.ndarray]
    """'lfoot' / 'rfoot' → [3, 3] canonical sole frame in the foot body's frame."""
    foot_body: dict[str, int]
    bone_length: dict[tuple[str, str], float]
    """(parent, child) of `SCALE_TREE` → CMU bone length at the neutral pose, metres."""
    neutral: np.ndarray
    """[nq] neutral pose (root at the origin, upright, facing +x; joints 0 clamped into range)."""
    joint_range: np.ndarray
    """[56, 2] joint limits, qpos order."""
    neutral_weight: np.ndarray
    """[56] weight of each joint's pull towards neutral (multiplied by `IKWeights.neutral*`)."""
    geom_ids: np.ndarray
    """[G] walker geoms that must stay above the floor."""
    foot_geoms: dict[str, np.ndarray]
    """'lfoot' / 'rfoot' → geom ids of that foot and its toes."""
    spine_pairs: np.ndarray
    """[P, 2] joint indices (into the 56) of neighbouring `SPINE` joints about the same axis."""
    arm_seeds: dict[str, tuple[np.ndarray, np.ndarray]]
    """'l' / 'r' → (arm joint indices [4], angle grid [G, 4]) searched by arm restarts."""

    def index(self, name: str) -> int:
        return self.keypoint_names.index(name)


def _body_id(body: Body, name: str) -> int:
    i = mujoco.mj_name2id(body.model, mujoco.mjtObj.mjOBJ_BODY, PREFIX + name)
    if i < 0:
        raise KeyError(f"body {name!r} not in the model")
    return i


def orthonormal(forward: np.ndarray, left: np.ndarray) -> np.ndarray:
    """[3, 3] frame with columns (x forward, y left, z up) from rough forward and left vectors [3]."""
    f = forward / np.linalg.norm(forward)
    left = left - f * (left @ f)
    left = left / np.linalg.norm(left)
    return np.stack([f, left, np.cross(f, left)], axis=1)


@functools.lru_cache(maxsize=4)
def make_rig(body: Body) -> Rig:
    """Precompute keypoints, canonical frames, bone lengths and limits of the CMU body."""
    m = body.model
    d = mujoco.MjData(m)
    d.qpos[3] = 1.0
    mujoco.mj_kinematics(m, d)
    names = tuple(CMU_KEYPOINTS)
    kb = np.array([_body_id(body, CMU_KEYPOINTS[k]) for k in names])
    kl = np.zeros((len(names), 3))
    head = _body_id(body, "head")
    head_geoms = np.flatnonzero(m.geom_bodyid == head)
    kl[names.index("head")] = m.geom_pos[head_geoms[0]]
    pts = {
        k: d.xpos[b] + d.xmat[b].reshape(3, 3) @ kl[i]
        for i, (k, b) in enumerate(zip(names, kb, strict=True))
    }
    pts[HIPMID] = (pts["lhip"] + pts["rhip"]) / 2
    # In the model's zero pose the body lies along world y; its own up / left / forward axes:
    up = pts["chest"] - pts[HIPMID]
    left = pts["lhip"] - pts["rhip"]
    fwd = np.cross(left, up)
    root_mat = d.xmat[body.root_id].reshape(3, 3)
    pelvis_world = orthonormal(fwd, left)
    pelvis_offset = root_mat.T @ pelvis_world

    foot_offset, foot_body, foot_geoms = {}, {}, {}
    down = -up / np.linalg.norm(up)
    for side in "lr":
        fb, tb = _body_id(body, f"{side}foot"), _body_id(body, f"{side}toes")
        geoms = np.flatnonzero(np.isin(m.geom_bodyid, [fb, tb]))
        # The zero pose spreads each leg ~20° sideways and the foot with it; the sole frame is
        # taken with that tilt undone, i.e. as it is when the shin is vertical.
        tilt = rotation_between(down, pts[f"{side}ankle"] - pts[f"{side}knee"])
        sole = _sole_points(m, d, geoms, tilt @ down) @ tilt
        heel = sole[np.argmin(sole @ fwd)]
        toes = sole[np.repeat(m.geom_bodyid[geoms] == tb, 2)].mean(axis=0)
        frame = tilt @ orthonormal(toes - heel, left)
        foot_offset[f"{side}foot"] = d.xmat[fb].reshape(3, 3).T @ frame
        foot_body[f"{side}foot"] = fb
        foot_geoms[f"{side}foot"] = geoms

    lengths = {(p, c): float(np.linalg.norm(pts[c] - pts[p])) for c, p in SCALE_TREE}
    lo, hi = m.jnt_range[_joint_ids(body)].T
    margin = 0.05 * (hi - lo)
    neutral = np.zeros(m.nq)
    neutral[3] = 1.0
    neutral[7:] = np.clip(0.0, lo + margin, hi - margin)
    free = np.array([any(s in n for s in NO_SOURCE_JOINTS) for n in body.joint_names])
    walker_geoms = np.flatnonzero(
        np.isin(m.geom_bodyid, np.flatnonzero(_in_subtree(m, body.free_body_id)))
    )
    return Rig(
        body=body,
        keypoint_names=names,
        keypoint_body=kb,
        keypoint_local=kl,
        pelvis_offset=pelvis_offset,
        foot_offset=foot_offset,
        foot_body=foot_body,
        bone_length=lengths,
        neutral=neutral,
        joint_range=np.stack([lo, hi], axis=1),
        neutral_weight=np.where(free, 1.0, 0.0),
        geom_ids=walker_geoms,
        foot_geoms=foot_geoms,
        arm_seeds={side: _arm_seeds(body, side) for side in "lr"},
        spine_pairs=np.array(
            [
                (body.joint_index(a + ax), body.joint_index(b + ax))
                for a, b in zip(SPINE[:-1], SPINE[1:], strict=True)
                for ax in ("rx", "ry", "rz")
            ]
        ),
    )


ARM_GRID = 7
"""Points per joint of the grid an arm restart searches (humerus rz, ry, rx and elbow)."""


def _arm_seeds(body: Body, side: str) -> tuple[np.ndarray, np.ndarray]:
    """(joint indices [4] of humerus rz, ry, rx and elbow, grid of their angles [G, 4]).

    The shoulder's three hinges have asymmetric limits (the right arm hangs down only on another
    branch than the mirror of the left), so Gauss–Newton from the previous frame can stall in a
    pose far from the source arm; a restart searches this grid for the best start.
    """
    m = body.model
    names = [f"{side}humerus{ax}" for ax in ("rz", "ry", "rx")] + [f"{side}radiusrx"]
    joints = np.array([body.joint_index(n) for n in names])
    lo, hi = m.jnt_range[_joint_ids(body)[joints]].T
    axes = [np.linspace(a, b, ARM_GRID) for a, b in zip(lo, hi, strict=True)]
    return joints, np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 4)


def _joint_ids(body: Body) -> np.ndarray:
    m = body.model
    return np.array(
        [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, PREFIX + n) for n in body.joint_names]
    )


def _in_subtree(m: mujoco.MjModel, root: int) -> np.ndarray:
    """[nbody] True for bodies in the subtree of `root` (including it)."""
    inside = np.zeros(m.nbody, bool)
    for b in range(m.nbody):  # parents come before children in MuJoCo's body order
        inside[b] = b == root or (b > 0 and inside[m.body_parentid[b]])
    return inside


def _sole_points(m: mujoco.MjModel, d: mujoco.MjData, geoms: np.ndarray, down: np.ndarray):
    """[2G, 3] the most `down`-ward points of both ends of each (capsule / sphere) geom."""
    out = []
    for g in geoms:
        c, r = d.geom_xpos[g], m.geom_size[g, 0]
        axis = d.geom_xmat[g].reshape(3, 3)[:, 2]
        half = m.geom_size[g, 1] if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE else 0.0
        out += [c + half * axis + r * down, c - half * axis + r * down]
    return np.array(out)


def lowest_points(
    m: mujoco.MjModel, d: mujoco.MjData, geoms: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Lowest world point of each geom: (points [G, 3], heights [G]).

    Spheres, capsules, ellipsoids and boxes are exact; other shapes use their centre.
    """
    c = d.geom_xpos[geoms]
    mat = d.geom_xmat[geoms].reshape(-1, 3, 3)
    size = m.geom_size[geoms]
    gt = m.geom_type[geoms]
    ez = np.array([0.0, 0.0, 1.0])
    p = c.copy()
    sph = gt == mujoco.mjtGeom.mjGEOM_SPHERE
    p[sph] -= size[sph, :1] * ez
    cap = gt == mujoco.mjtGeom.mjGEOM_CAPSULE
    axis = mat[cap, :, 2]
    p[cap] += -np.sign(axis[:, 2:3]) * size[cap, 1:2] * axis - size[cap, :1] * ez
    ell = gt == mujoco.mjtGeom.mjGEOM_ELLIPSOID
    if ell.any():
        # Lowest point of c + R S v over unit v: v ∝ -S Rᵀ e_z.
        srz = size[ell] * mat[ell, 2, :]
        v = -srz / np.linalg.norm(srz, axis=1, keepdims=True)
        p[ell] += (mat[ell] @ (size[ell] * v)[:, :, None])[:, :, 0]
    box = gt == mujoco.mjtGeom.mjGEOM_BOX
    if box.any():
        corner = -size[box] * np.sign(mat[box, 2, :])
        p[box] += (mat[box] @ corner[:, :, None])[:, :, 0]
    return p, p[:, 2]


def hipmid(kp: dict[str, np.ndarray]) -> np.ndarray:
    return (kp["lhip"] + kp["rhip"]) / 2


def lowest_heights(rig: Rig, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per frame of qpos [T, nq]: lowest height of any walker geom [T] and of each foot [T, 2]."""
    m, d = rig.body.model, mujoco.MjData(rig.body.model)
    body, feet = np.empty(len(qpos)), np.empty((len(qpos), len(FEET)))
    for t in range(len(qpos)):
        d.qpos[:] = qpos[t]
        mujoco.mj_kinematics(m, d)
        body[t] = lowest_points(m, d, rig.geom_ids)[1].min()
        for i, f in enumerate(FEET):
            feet[t, i] = lowest_points(m, d, rig.foot_geoms[f])[1].min()
    return body, feet


def lift_out_of_floor(rig: Rig, qpos: np.ndarray) -> np.ndarray:
    """qpos [T, nq] with the root raised, frame by frame, just enough that no geom is below z = 0."""
    out = qpos.copy()
    out[:, 2] += np.maximum(0.0, -lowest_heights(rig, qpos)[0])
    return out


def angle(a: np.ndarray, b: np.ndarray) -> float:
    c = a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12)
    return float(np.arccos(np.clip(c, -1.0, 1.0)))
