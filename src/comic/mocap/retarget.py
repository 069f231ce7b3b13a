"""Retargeting any `SourceMotion` onto the CMU humanoid by inverse kinematics (DESIGN component 2).

The paper trains on clips of the CMU humanoid (section 4); DeepMimic, ASF/AMC and BVH motions come
from skeletons with other proportions, so we match *bone directions* and orientations, not raw
positions:

1. the source is tiled (looping clips, `repeat`) and resampled to the target frame time;
2. its keypoints are scaled onto the CMU body's bone lengths from the hips outward (`scale_keypoints`):
   the hip midpoint's trajectory by the leg-length ratio, every other keypoint as its parent plus the
   source bone's direction times the CMU bone's length;
3. pass 1 solves each frame by damped least squares (`mj_jac*`), warm-started from the previous one:
   hip-midpoint position, pelvis and foot orientations, bone directions, a floor penalty on every
   geom, weak pulls towards a neutral pose, an evenly bent spine and the previous frame; joints
   stay inside `model.jnt_range` (active set); a badly matched arm is restarted from a joint grid
   and branch switches are bridged backwards (`_bridge_arm_jumps`);
4. every frame is then moved vertically so the body's lowest point is as high above the floor as
   the source's support (`support_clearance`: 0 while standing, lying or crawling, > 0 in flight);
5. pass 2 solves again from pass 1 with swing feet kept clear of the floor (`foot_clearance`) and
   planted feet held where they touched down (`foot_planted`), so they do not slide;
6. the root is lifted wherever a geom still dips below the floor, and `report_figures` measures the
   result against the scaled source.

Keypoint meanings (what an importer must supply; see `comic.mocap.source.KEYPOINTS`): hips, knees,
ankles, shoulders, elbows, wrists are joint centres; 'chest' is the top of the spine at shoulder
height (base of the neck); 'head' the centre of the head; 'ltoe'/'rtoe' the ball of the foot. The body
is placed by the midpoint of the hips, so the source's 'pelvis' point is not used for position.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from comic.body import PREFIX, Body
from comic.errors import ClipError
from comic.mocap import rotations as rot
from comic.mocap.cleanup import Cleanup, clean_source
from comic.mocap.clip import Clip, clip_from_states
from comic.mocap.source import SourceMotion

RETARGET_VERSION = "2"
"""Bumped whenever retargeting output changes; part of the cache key of retargeted data sets."""

TARGET_DT = 0.03
"""Frame time of the paper's CMU clips (and of the control step), seconds."""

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

REPORT_BONES = (
    (HIPMID, "chest"), ("chest", "head"),
    ("lhip", "lknee"), ("lknee", "lankle"), ("rhip", "rknee"), ("rknee", "rankle"),
    ("lshoulder", "lelbow"), ("lelbow", "lwrist"), ("rshoulder", "relbow"), ("relbow", "rwrist"),
    ("rhip", "lhip"), ("rshoulder", "lshoulder"),
)  # fmt: skip
"""Bones whose direction error is reported: spine, neck, legs, arms, hip and shoulder lines. The
feet are judged by orientation when the source has foot orientations, else by ankle→toe."""
FOOT_BONES = (("lankle", "ltoe"), ("rankle", "rtoe"))
CLAVICLE_BONES = (("chest", "lshoulder"), ("chest", "rshoulder"))
"""Also solved for, so the shoulders stay level with the chest, but not reported: where a source's
'chest' sits relative to its shoulders varies more between skeletons than the limbs do."""

NO_SOURCE_JOINTS = ("wrist", "hand", "fingers", "thumb", "toes")
"""Joints no keypoint constrains (forearm twist, hands, toes): held near the neutral pose."""

FEET = ("lfoot", "rfoot")

SPINE = ("lowerback", "upperback", "thorax", "lowerneck", "upperneck", "head")
"""The CMU spine from pelvis to head: only a few keypoints constrain its six 3-axis joints, so each
axis is kept close to its neighbours' (the bend spreads evenly instead of zig-zagging)."""

ARM_RESTART = math.radians(15.0)
"""An arm bone this far off its source direction after a frame's solve triggers a restart."""

CONTACT_HEIGHT = 0.02
"""A foot is in contact while its lowest point is below this height, metres."""
PIN_RELEASE = 0.04
"""A foot in contact stays pinned until the scaled source lifts it this far, metres."""
PIN_SPEED = 0.1
"""... or moves it this far horizontally in one frame, metres (touching down, pivoting)."""


@dataclass(frozen=True)
class IKWeights:
    """Weights of the least-squares terms (residual units: metres, radians, unit-vector difference)."""

    root: float = 10.0
    """Hip-midpoint position."""
    pelvis: float = 2.0
    """Pelvis orientation (when the source has it)."""
    bone: float = 3.0
    """Each bone direction of `REPORT_BONES` (and the feet when they have no orientation)."""
    foot_bone: float = 1.0
    clavicle: float = 1.0
    """Each of `CLAVICLE_BONES` (weaker: the CMU clavicles barely move, and sources differ in where
    their 'chest' sits relative to the shoulders)."""
    foot: float = 2.0
    """Foot orientation (when the source has it)."""
    floor: float = 30.0
    """Depth of any geom below the floor."""
    pin: float = 30.0
    """Horizontal slip of a foot's contact point while it stays in contact."""
    neutral: float = 0.03
    """Pull of constrained joints towards the neutral pose (resolves spine / twist redundancy)."""
    neutral_free: float = 1.0
    """Pull of `NO_SOURCE_JOINTS` towards the neutral pose."""
    spine: float = 1.0
    """Difference between neighbouring `SPINE` joints about the same axis."""
    temporal: float = 0.1
    """Change of each joint angle from the previous frame."""
    temporal_free: float = 3.0
    """... of `NO_SOURCE_JOINTS` (hands and toes move only to keep off the floor: smoothly)."""
    damping: float = 1e-3
    """Levenberg–Marquardt damping of each step."""


@dataclass(frozen=True)
class IKConfig:
    """How each frame is solved."""

    weights: IKWeights = IKWeights()
    first_iterations: int = 80
    """Gauss–Newton iterations for the first frame (solved from the neutral pose)."""
    iterations: int = 12
    """At most this many iterations per later frame (warm-started from the previous frame)."""
    tolerance: float = 1e-3
    """Stop when the largest step component is below this (radians / metres)."""

    def __post_init__(self):
        if self.first_iterations < 1 or self.iterations < 1 or self.tolerance <= 0:
            raise ValueError(f"iterations must be >= 1 and tolerance > 0, got {self}")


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


def _orthonormal(forward: np.ndarray, left: np.ndarray) -> np.ndarray:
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
    pelvis_world = _orthonormal(fwd, left)
    pelvis_offset = root_mat.T @ pelvis_world

    foot_offset, foot_body, foot_geoms = {}, {}, {}
    down = -up / np.linalg.norm(up)
    for side in "lr":
        fb, tb = _body_id(body, f"{side}foot"), _body_id(body, f"{side}toes")
        geoms = np.flatnonzero(np.isin(m.geom_bodyid, [fb, tb]))
        # The zero pose spreads each leg ~20° sideways and the foot with it; the sole frame is
        # taken with that tilt undone, i.e. as it is when the shin is vertical.
        tilt = _rotation_between(down, pts[f"{side}ankle"] - pts[f"{side}knee"])
        sole = _sole_points(m, d, geoms, tilt @ down) @ tilt
        heel = sole[np.argmin(sole @ fwd)]
        toes = sole[np.repeat(m.geom_bodyid[geoms] == tb, 2)].mean(axis=0)
        frame = tilt @ _orthonormal(toes - heel, left)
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


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[3, 3] smallest rotation taking the direction of a [3] onto that of b [3] (not opposite)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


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


# ----------------------------------------------------------------------------------------------
# Source preparation: tiling, resampling, scaling.


def _hipmid(kp: dict[str, np.ndarray]) -> np.ndarray:
    return (kp["lhip"] + kp["rhip"]) / 2


def heading(motion: SourceMotion) -> np.ndarray:
    """[T] yaw of the pelvis: from its orientation when given, else from the hip line."""
    if "pelvis" in motion.orientations:
        return rot.yaw_of(rot.quat_to_mat(motion.orientations["pelvis"]))
    left = motion.keypoints["lhip"] - motion.keypoints["rhip"]
    return np.arctan2(left[:, 1], left[:, 0]) - np.pi / 2


def tile(motion: SourceMotion, repeat: int) -> SourceMotion:
    """A looping motion repeated `repeat` times, each cycle carried on from where the last ended.

    Cycle i+1 is cycle i moved rigidly (yaw about z, horizontal shift) so that its first frame's
    hip midpoint and heading land on cycle i's last frame; its first frame (a duplicate of that last
    frame in a wrapping clip) is dropped. [T, 3] keypoints become [(T - 1) * repeat + 1, 3].
    """
    if repeat < 1:
        raise ValueError(f"repeat must be >= 1, got {repeat}")
    if repeat == 1:
        return motion
    if not motion.loop:
        raise ClipError(motion.source.file, f"{motion.name} does not loop; cannot repeat it")
    yaw = heading(motion)
    dyaw = yaw[-1] - yaw[0]
    hm = _hipmid(motion.keypoints)
    c0 = hm[0] * [1, 1, 0]
    c1 = hm[-1] * [1, 1, 0]
    rz = rot.rot_z(dyaw)
    qz = rot.axis_angle_quat(np.array([0.0, 0.0, 1.0]), dyaw)
    kp = {k: [v] for k, v in motion.keypoints.items()}
    ori = {k: [v] for k, v in motion.orientations.items()}
    cur_k, cur_o = dict(motion.keypoints), dict(motion.orientations)
    for _ in range(repeat - 1):
        cur_k = {k: (v - c0) @ rz.T + c1 for k, v in cur_k.items()}
        cur_o = {k: rot.quat_mul(qz, v) for k, v in cur_o.items()}
        for k, v in cur_k.items():
            kp[k].append(v[1:])
        for k, v in cur_o.items():
            ori[k].append(v[1:])
    return dataclasses.replace(
        motion,
        keypoints={k: np.concatenate(v) for k, v in kp.items()},
        orientations={k: np.concatenate(v) for k, v in ori.items()},
        rest_pose=None,
    )


def resample(motion: SourceMotion, dt: float) -> SourceMotion:
    """The motion at frame time `dt` (linear keypoints, slerped orientations), same start and end."""
    n = motion.num_frames
    t_src = np.arange(n) * motion.dt
    t_new = np.arange(int(math.floor(t_src[-1] / dt + 1e-6)) + 1) * dt
    if len(t_new) < 2:
        raise ClipError(motion.source.file, f"{motion.name} is shorter than two {dt} s frames")
    idx, frac = rot.resample_times(t_src, t_new)
    return dataclasses.replace(
        motion,
        dt=dt,
        keypoints={k: rot.interp_positions(v, idx, frac) for k, v in motion.keypoints.items()},
        orientations={k: rot.interp_quats(v, idx, frac) for k, v in motion.orientations.items()},
        rest_pose=None,
    )


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def leg_scale(motion: SourceMotion, rig: Rig) -> float:
    """CMU leg length (thigh + shin) over the source's median leg length."""
    kp = motion.keypoints
    src = np.median(
        np.linalg.norm(kp["lknee"] - kp["lhip"], axis=1)
        + np.linalg.norm(kp["lankle"] - kp["lknee"], axis=1)
    )
    cmu = rig.bone_length[("lhip", "lknee")] + rig.bone_length[("lknee", "lankle")]
    return float(cmu / src)


def scale_keypoints(motion: SourceMotion, rig: Rig) -> dict[str, np.ndarray]:
    """Source keypoints mapped onto CMU proportions: name → [T, 3] (plus 'hipmid').

    The hip midpoint's height and its horizontal travel (from the first frame) are scaled by the
    leg-length ratio; every other keypoint is its `SCALE_TREE` parent plus the source bone's unit
    direction times the CMU bone's length. Keypoints the source lacks are left out.
    """
    kp = dict(motion.keypoints)
    kp[HIPMID] = _hipmid(kp)
    s = leg_scale(motion, rig)
    hm = kp[HIPMID]
    start = hm[0] * [1, 1, 0]
    out = {HIPMID: start + s * (hm - start)}
    for child, parent in SCALE_TREE:
        if child in kp and parent in out:
            u = _unit(kp[child] - kp[parent])
            out[child] = out[parent] + u * rig.bone_length[(parent, child)]
    return out


SUPPORT_RANGE = 0.15
"""Keypoints whose lowest height in a clip is within this of the lowest keypoint's can carry the
body (feet when walking; also pelvis, knees, hands, head when crawling or lying), metres."""


CLEARANCE_MAX = 0.05
"""Swing feet are kept at least as high as the scaled source's, up to this height, metres: the
clearance keeps the longer CMU toes off the floor; higher up it would only fight the bone directions
(a foot overhead in a backflip pulled the knee straight to reach a height the placement did not give)."""

GROUND_SPEED = 0.5
"""A keypoint moving slower than this may be resting on the floor, m/s."""
GROUND_QUANTILE = 0.1
"""Where a keypoint rests on the floor: this quantile of its heights over its slow frames (a low
one, so frames where it pauses in the air do not count, and not the least, so one stray frame does
not set the floor)."""


def contact_heights(motion: SourceMotion) -> dict[str, float]:
    """Keypoint -> the height it has when it rests on the floor: the `GROUND_QUANTILE` of its
    heights over the frames where it moves slower than `GROUND_SPEED` (all frames if it never does).

    These place the ground: a foot that touches down is low and still, so the ground is found from
    the stance frames of the whole clip rather than from the single lowest pose.
    """
    out = {}
    for k, p in motion.keypoints.items():
        speed = np.linalg.norm(np.gradient(p, motion.dt, axis=0), axis=1)
        slow = speed < GROUND_SPEED
        z = p[slow, 2] if slow.any() else p[:, 2]
        out[k] = float(np.quantile(z, GROUND_QUANTILE))
    return out


def foot_clearance(motion: SourceMotion, tolerance: float = CONTACT_HEIGHT) -> np.ndarray:
    """[T, 2] how far each source foot (left, right) is lifted: the least rise of its ankle / toe
    above their `contact_heights`, less `tolerance` (so a foot near the floor is free)."""
    ground = contact_heights(motion)
    out = []
    for side in "lr":
        names = [k for k in (f"{side}ankle", f"{side}toe") if k in motion.keypoints]
        rise = np.stack([motion.keypoints[k][:, 2] - ground[k] for k in names], axis=1)
        out.append(rise.min(axis=1))
    return np.maximum(np.stack(out, axis=1) - tolerance, 0.0)


def foot_planted(motion: SourceMotion, scale: float) -> np.ndarray:
    """[T, 2] whether each source foot (left, right) is planted in frame t: lifted less than
    `PIN_RELEASE` and its lower keypoint (ankle or toe) moved less than `PIN_SPEED` since t-1,
    both after scaling by `scale`. Frame 0 counts as moving."""
    rise = scale * foot_clearance(motion, tolerance=0.0)
    out = np.zeros(rise.shape, bool)
    for i, side in enumerate("lr"):
        pts = np.stack(
            [motion.keypoints[k] for k in (f"{side}ankle", f"{side}toe") if k in motion.keypoints],
            axis=1,
        )  # [T, k, 3]
        low = pts[np.arange(len(pts)), np.argmin(pts[..., 2], axis=1)]
        step = np.linalg.norm(np.diff(low[:, :2], axis=0), axis=1) * scale
        out[1:, i] = (rise[1:, i] < PIN_RELEASE) & (step < PIN_SPEED)
    return out


SUPPORT_DEADZONE = 0.03
"""Rises of the source's support below this count as resting on the floor (source clips wobble by
a few centimetres from stance to stance), metres."""


def support_clearance(motion: SourceMotion) -> np.ndarray:
    """[T] how high the source is off the floor: the least rise of a supporting keypoint above its
    `contact_heights`, and no more than the height of its lowest keypoint over the floor (upside
    down in a backflip, the head is nearer the floor than the feet), less `SUPPORT_DEADZONE` (0
    while something rests on the floor, > 0 in flight)."""
    z = np.stack([v[:, 2] for v in motion.keypoints.values()], axis=1)
    ground = contact_heights(motion)
    low = np.array([ground[k] for k in motion.keypoints])
    support = low <= low.min() + SUPPORT_RANGE
    rise = (z[:, support] - low[support]).min(axis=1)
    rise = np.minimum(rise, (z - low.min()).min(axis=1))
    return np.maximum(rise - SUPPORT_DEADZONE, 0.0)


# ----------------------------------------------------------------------------------------------
# Per-frame inverse kinematics.


@dataclass(frozen=True)
class FrameTargets:
    """What one frame is solved towards (all world frame)."""

    hipmid: np.ndarray
    """[3] hip-midpoint position (scaled)."""
    directions: dict[tuple[str, str], np.ndarray]
    """(parent, child) → [3] unit source bone direction."""
    pelvis: np.ndarray | None
    """[3, 3] canonical pelvis frame, or None."""
    feet: dict[str, np.ndarray]
    """'lfoot' / 'rfoot' → [3, 3] canonical sole frame (absent when the source has none)."""
    clearance: tuple[float, float] = (0.0, 0.0)
    """Least height of the lowest point of the left / right foot (the scaled source's swing height:
    the CMU foot is longer, so without this its toes skim the floor where the source's clear it)."""
    pins: tuple[tuple[int, np.ndarray, np.ndarray], ...] = ()
    """(body id, point [3] in that body's frame, world [2] x-y it must stay at): contact points of
    feet that stay in contact from the previous frame (no sliding)."""
    previous: np.ndarray | None = None
    """[56] the previous frame's joint angles: kept close, so the pose never jumps between IK
    branches (an arm restart is taken only where the better fit outweighs the jump)."""


def _report_bones(motion: SourceMotion) -> tuple[tuple[str, str], ...]:
    """`REPORT_BONES`, plus the foot bones where the source has no foot orientation."""
    bones = list(REPORT_BONES)
    for (p, c), foot in zip(FOOT_BONES, FEET, strict=True):
        if foot not in motion.orientations and c in motion.keypoints:
            bones.append((p, c))
    return tuple((p, c) for p, c in bones if c in motion.keypoints or c == HIPMID)


def frame_targets(
    motion: SourceMotion, scaled: dict[str, np.ndarray], clearance: np.ndarray | None = None
) -> list[FrameTargets]:
    """Per-frame IK targets of a resampled source, its scaled keypoints and foot clearance [T, 2]."""
    clearance = np.zeros((motion.num_frames, 2)) if clearance is None else clearance
    kp = dict(motion.keypoints)
    kp[HIPMID] = _hipmid(kp)
    bones = [b for b in _report_bones(motion) + CLAVICLE_BONES if b[0] in kp and b[1] in kp]
    dirs = {b: _unit(kp[b[1]] - kp[b[0]]) for b in bones}
    pelvis = motion.orientations.get("pelvis")
    pelvis_m = rot.quat_to_mat(pelvis) if pelvis is not None else None
    feet = {
        f: rot.quat_to_mat(q) for f, q in motion.orientations.items() if f in ("lfoot", "rfoot")
    }
    return [
        FrameTargets(
            hipmid=scaled[HIPMID][t],
            directions={b: d[t] for b, d in dirs.items()},
            pelvis=None if pelvis_m is None else pelvis_m[t],
            feet={f: m[t] for f, m in feet.items()},
            clearance=(float(clearance[t, 0]), float(clearance[t, 1])),
        )
        for t in range(motion.num_frames)
    ]


class _Solver:
    """Damped Gauss–Newton on one MjData; holds scratch buffers (the only stateful piece here)."""

    def __init__(self, rig: Rig, cfg: IKConfig):
        self.rig, self.cfg = rig, cfg
        self.m = rig.body.model
        self.d = mujoco.MjData(self.m)
        self.nv = self.m.nv
        self.jacp = np.zeros((3, self.nv))
        self.jacr = np.zeros((3, self.nv))
        self.foot_rows = {f: np.searchsorted(rig.geom_ids, g) for f, g in rig.foot_geoms.items()}
        """Foot → positions of its geoms in `Rig.geom_ids`."""
        self.stuck = {"l": False, "r": False}
        """Per arm: a restart failed and the arm has not matched its source since."""
        w = cfg.weights
        wn = np.where(rig.neutral_weight > 0, w.neutral_free, w.neutral)
        self.neutral_w = np.sqrt(wn)
        self.temporal_w = np.sqrt(np.where(rig.neutral_weight > 0, w.temporal_free, w.temporal))

    def _forward(self, q: np.ndarray) -> None:
        self.d.qpos[:] = q
        mujoco.mj_kinematics(self.m, self.d)
        mujoco.mj_comPos(self.m, self.d)

    def _point_jac(self, point: np.ndarray, body: int) -> np.ndarray:
        mujoco.mj_jac(self.m, self.d, self.jacp, None, point, body)
        return self.jacp.copy()

    def _rot_jac(self, body: int) -> np.ndarray:
        mujoco.mj_jacBody(self.m, self.d, None, self.jacr, body)
        return self.jacr.copy()

    def keypoints(self) -> dict[str, tuple[np.ndarray, int]]:
        """Current world keypoints: name → (position [3], body id)."""
        rig, d = self.rig, self.d
        out = {}
        for i, k in enumerate(rig.keypoint_names):
            b = rig.keypoint_body[i]
            out[k] = (d.xpos[b] + d.xmat[b].reshape(3, 3) @ rig.keypoint_local[i], b)
        return out

    def residuals(self, tgt: FrameTargets) -> tuple[np.ndarray, np.ndarray]:
        """Stacked weighted residuals [R] and their Jacobian [R, nv] at the current state."""
        w, rig, d = self.cfg.weights, self.rig, self.d
        res, jac = [], []
        kps = self.keypoints()
        pj = {k: self._point_jac(p, b) for k, (p, b) in kps.items()}
        pos = {k: p for k, (p, _) in kps.items()}
        pos[HIPMID] = (pos["lhip"] + pos["rhip"]) / 2
        pj[HIPMID] = (pj["lhip"] + pj["rhip"]) / 2
        res.append(w.root * (pos[HIPMID] - tgt.hipmid))
        jac.append(w.root * pj[HIPMID])
        for (p, c), u_src in tgt.directions.items():
            v = pos[c] - pos[p]
            n = np.linalg.norm(v)
            u = v / n
            wb = (
                w.clavicle
                if (p, c) in CLAVICLE_BONES
                else w.foot_bone
                if (p, c) in FOOT_BONES
                else w.bone
            )
            res.append(wb * (u - u_src))
            jac.append(wb * ((np.eye(3) - np.outer(u, u)) / n) @ (pj[c] - pj[p]))
        frames = []
        if tgt.pelvis is not None:
            frames.append((rig.body.root_id, rig.pelvis_offset, tgt.pelvis, w.pelvis))
        for f, target in tgt.feet.items():
            frames.append((rig.foot_body[f], rig.foot_offset[f], target, w.foot))
        for b, offset, target, wt in frames:
            cur = d.xmat[b].reshape(3, 3) @ offset
            res.append(wt * rot.rotvec_from_mat(cur @ target.T))
            jac.append(wt * self._rot_jac(b))
        for b, local, xy in tgt.pins:
            p = d.xpos[b] + d.xmat[b].reshape(3, 3) @ local
            res.append(w.pin * (p[:2] - xy))
            jac.append(w.pin * self._point_jac(p, b)[:2])
        low, z = lowest_points(self.m, d, rig.geom_ids)
        for g in np.flatnonzero(z < 0):
            res.append(w.floor * z[g : g + 1])
            jac.append(w.floor * self._point_jac(low[g], self.m.geom_bodyid[rig.geom_ids[g]])[2:])
        for f, height in zip(FEET, tgt.clearance, strict=True):
            if height > 0:
                on = self.foot_rows[f]
                g = on[int(np.argmin(z[on]))]
                if z[g] < height:
                    body = self.m.geom_bodyid[rig.geom_ids[g]]
                    res.append(w.floor * (z[g : g + 1] - height))
                    jac.append(w.floor * self._point_jac(low[g], body)[2:])
        q = d.qpos[7:]
        res.append(self.neutral_w * (q - rig.neutral[7:]))
        jn = np.zeros((len(q), self.nv))
        jn[np.arange(len(q)), 6 + np.arange(len(q))] = self.neutral_w
        jac.append(jn)
        a, b = rig.spine_pairs.T
        ws = np.sqrt(w.spine)
        res.append(ws * (q[a] - q[b]))
        js = np.zeros((len(a), self.nv))
        js[np.arange(len(a)), 6 + a] = ws
        js[np.arange(len(a)), 6 + b] = -ws
        jac.append(js)
        if tgt.previous is not None:
            wq = self.temporal_w
            res.append(wq * (q - tgt.previous))
            jt = np.zeros((len(q), self.nv))
            jt[np.arange(len(q)), 6 + np.arange(len(q))] = wq
            jac.append(jt)
        return np.concatenate(res), np.concatenate(jac)

    def cost(self, q: np.ndarray, tgt: FrameTargets) -> float:
        """Weighted sum of squared residuals at q."""
        self._forward(q)
        r, _ = self.residuals(tgt)
        return float(r @ r)

    def arm_errors(self, q: np.ndarray, tgt: FrameTargets) -> dict[str, float]:
        """'l' / 'r' → largest angle (radians) between a CMU and a target arm bone direction at q."""
        self._forward(q)
        pos = {k: p for k, (p, _) in self.keypoints().items()}
        out = {}
        for side in "lr":
            bones = [(f"{side}shoulder", f"{side}elbow"), (f"{side}elbow", f"{side}wrist")]
            out[side] = max(
                (_angle(pos[c] - pos[p], tgt.directions[(p, c)]) for p, c in bones if (p, c) in
                 tgt.directions),
                default=0.0,
            )  # fmt: skip
        return out

    def restart_arms(self, q: np.ndarray, tgt: FrameTargets, iterations: int) -> np.ndarray:
        """q, or a re-solve with a badly matched arm restarted from the best point of its grid.

        An arm a restart could not fix (its pose is out of the joints' reach) is not restarted
        again until it has once matched its source, which keeps reachability limits cheap.
        """
        errors = self.arm_errors(q, tgt)
        for side, e in errors.items():
            self.stuck[side] &= e > ARM_RESTART
        bad = [s for s, e in errors.items() if e > ARM_RESTART and not self.stuck[s]]
        best, best_cost = q, None
        for side in bad:
            bones = [(f"{side}shoulder", f"{side}elbow"), (f"{side}elbow", f"{side}wrist")]
            if not all(b in tgt.directions for b in bones):
                continue
            joints, grid = self.rig.arm_seeds[side]
            trial = best.copy()
            trial[7 + joints] = grid[self._best_arm_point(trial, joints, grid, tgt, bones)]
            trial = self.solve(trial, tgt, 2 * iterations)
            best_cost = self.cost(best, tgt) if best_cost is None else best_cost
            c = self.cost(trial, tgt)
            if c < best_cost:
                best, best_cost = trial, c
            self.stuck[side] = self.arm_errors(best, tgt)[side] > ARM_RESTART
        return best

    def _best_arm_point(self, q, joints, grid, tgt, bones) -> int:
        """Index of the grid point whose worst arm bone direction error is least (others held)."""
        rig, d = self.rig, self.d
        ids = [rig.index(k) for k in (bones[0][0], bones[0][1], bones[1][1])]
        worst = np.empty(len(grid))
        d.qpos[:] = q
        for i, angles in enumerate(grid):
            d.qpos[7 + joints] = angles
            mujoco.mj_kinematics(self.m, d)
            p = [d.xpos[rig.keypoint_body[k]] + d.xmat[rig.keypoint_body[k]].reshape(3, 3)
                 @ rig.keypoint_local[k] for k in ids]  # fmt: skip
            upper, fore = p[1] - p[0], p[2] - p[1]
            worst[i] = min(
                upper @ tgt.directions[bones[0]] / math.sqrt(upper @ upper),
                fore @ tgt.directions[bones[1]] / math.sqrt(fore @ fore),
            )
        return int(np.argmax(worst))

    def solve(self, q0: np.ndarray, tgt: FrameTargets, iterations: int) -> np.ndarray:
        """qpos [nq] after at most `iterations` damped Gauss–Newton steps from q0, inside limits."""
        q = q0.copy()
        lo, hi = self.rig.joint_range.T
        reg = self.cfg.weights.damping * np.eye(self.nv)
        for _ in range(iterations):
            self._forward(q)
            r, j = self.residuals(tgt)
            h, g = j.T @ j + reg, -j.T @ r
            free = np.ones(self.nv, bool)
            # Active set: a joint at a limit whose step points outward is held there and the step
            # re-solved without it; clamping alone lets the other joints stall in a poor pose.
            for _ in range(4):
                dq = np.zeros(self.nv)
                dq[free] = np.linalg.solve(h[np.ix_(free, free)], g[free])
                out = ((q[7:] <= lo + 1e-9) & (dq[6:] < 0)) | ((q[7:] >= hi - 1e-9) & (dq[6:] > 0))
                if not (out & free[6:]).any():
                    break
                free[6:] &= ~out
            mujoco.mj_integratePos(self.m, q, dq, 1.0)
            q[7:] = np.clip(q[7:], lo, hi)
            if np.abs(dq).max() < self.cfg.tolerance:
                break
        return q


def initial_pose(rig: Rig, tgt: FrameTargets) -> np.ndarray:
    """Neutral joints, root turned to the target pelvis frame (or its heading) and placed on it."""
    q = rig.neutral.copy()
    if tgt.pelvis is not None:
        pelvis = tgt.pelvis
    else:
        left = tgt.directions[("rhip", "lhip")]
        pelvis = _orthonormal(np.cross(left, [0.0, 0.0, 1.0]), left)
    root = pelvis @ rig.pelvis_offset.T
    q[3:7] = rot.mat_to_quat(root)
    m, d = rig.body.model, mujoco.MjData(rig.body.model)
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    hip = [rig.keypoint_body[rig.index(k)] for k in ("lhip", "rhip")]
    q[:3] += tgt.hipmid - d.xpos[hip].mean(axis=0)
    return q


def solve_frames(
    rig: Rig,
    targets: list[FrameTargets],
    cfg: IKConfig,
    init: np.ndarray | None = None,
    planted: np.ndarray | None = None,
) -> np.ndarray:
    """qpos [T, nq] of all frames.

    Without `init` each frame is warm-started from the one before (the first from `initial_pose`);
    with `init` [T, nq] from that. With `planted` [T, 2] (`foot_planted` of the source), a foot
    whose lowest point ended frame t-1 below `CONTACT_HEIGHT` and that the source keeps planted in
    frame t has that point held in place horizontally, so it does not slide on the floor.
    """
    solver = _Solver(rig, cfg)
    out = np.empty((len(targets), rig.body.nq))
    q = init[0] if init is not None else initial_pose(rig, targets[0])
    q = solver.solve(q, targets[0], cfg.iterations if init is not None else cfg.first_iterations)
    out[0] = q = solver.restart_arms(q, targets[0], cfg.iterations)
    used = [targets[0]]
    for t in range(1, len(targets)):
        tgt = targets[t]
        if init is not None:
            q = init[t].copy()
        else:
            q = q.copy()
            q[:3] += tgt.hipmid - targets[t - 1].hipmid
        if planted is not None:
            points = [_contact_point(rig, solver.d, out[t - 1], f) for f in FEET]
            pins = tuple(
                (b, local, p[:2])
                for i, (b, local, p) in enumerate(points)
                if p[2] < CONTACT_HEIGHT and planted[t, i]
            )
            tgt = dataclasses.replace(tgt, pins=pins)
        tgt = dataclasses.replace(tgt, previous=out[t - 1, 7:])
        q = solver.solve(q, tgt, cfg.iterations)
        out[t] = q = solver.restart_arms(q, tgt, cfg.iterations)
        used.append(tgt)
    return _bridge_arm_jumps(solver, out, used, cfg)


BRANCH_JUMP = 0.5
"""An arm joint changing by more than this from one frame to the next (radians), and by more than
`BRANCH_RATIO` times the turn of the source's arm bones, has switched IK branch."""
BRANCH_RATIO = 3.0
BRANCH_MERGE = 0.2
"""Re-solving backwards stops once the arm's joints are this close to the old solution's."""


def _bridge_arm_jumps(
    solver: _Solver, out: np.ndarray, targets: list[FrameTargets], cfg: IKConfig
) -> np.ndarray:
    """qpos [T, nq] with arm branch switches moved back to where the branches meet, if they do.

    Where an arm jumps at frame k, frames k-1, k-2, ... are solved again from the new branch,
    backwards, until it meets the old one; that segment is kept if its fit (temporal term left out)
    is no more than 20% worse, so the arm moves continuously instead of flipping in one frame;
    where the branches do not meet (or the old one is much better) the switch is `_blend`ed.
    """
    out = out.copy()
    for joints, bones in _limbs(solver.rig, targets[0]):
        for k in range(1, len(out)):
            if not _is_jump(out, targets, k, joints, bones):
                continue
            new = {k: out[k]}
            for u in range(k - 1, -1, -1):
                q = out[u].copy()
                q[joints] = new[u + 1][joints]
                tgt = dataclasses.replace(targets[u], previous=new[u + 1][7:])
                new[u] = solver.solve(q, tgt, 2 * cfg.iterations)
                if np.abs(new[u][joints] - out[u, joints]).max() < BRANCH_MERGE:
                    break
            frames = [u for u in new if u < k]
            fit = [dataclasses.replace(targets[u], previous=None) for u in frames]
            old = sum(solver.cost(out[u], f) for u, f in zip(frames, fit, strict=True))
            cand = sum(solver.cost(new[u], f) for u, f in zip(frames, fit, strict=True))
            if cand <= 1.2 * old:
                for u in frames:
                    out[u] = new[u]
            else:
                _blend(out, k, joints)
        for k in range(1, len(out)):  # a switch moved back to where the branches do not meet
            if _is_jump(out, targets, k, joints, bones):
                _blend(out, k, joints)
    return out


def _is_jump(
    qpos: np.ndarray, targets: list[FrameTargets], k: int, joints: np.ndarray, bones
) -> bool:
    """Whether qpos [T, nq] `joints` change by more than `BRANCH_JUMP` from frame k-1 to k, and by
    more than `BRANCH_RATIO` times the turn of the source `bones`: an IK branch switch."""
    jump = np.abs(qpos[k, joints] - qpos[k - 1, joints]).max()
    turn = max(
        (_angle(targets[k].directions[b], targets[k - 1].directions[b]) for b in bones
         if b in targets[k].directions and b in targets[k - 1].directions),
        default=0.0,
    )  # fmt: skip
    return bool(jump > max(BRANCH_JUMP, BRANCH_RATIO * turn))


def _limbs(rig: Rig, tgt: FrameTargets) -> list[tuple[np.ndarray, list[tuple[str, str]]]]:
    """(qpos columns, the source bones they follow) of the limbs `_bridge_arm_jumps` watches: the
    arms, and the feet where they follow a bone (an ankle held at a limit by a foot direction beyond
    its reach can flip to the other limit in one frame)."""
    body = rig.body
    out = []
    for side in "lr":
        arm = [(f"{side}shoulder", f"{side}elbow"), (f"{side}elbow", f"{side}wrist")]
        out.append((7 + rig.arm_seeds[side][0], arm))
        foot = [(f"{side}knee", f"{side}ankle"), (f"{side}ankle", f"{side}toe")]
        if foot[1] in tgt.directions:
            cols = [7 + body.joint_index(f"{side}foot{ax}") for ax in ("rz", "rx")]
            out.append((np.array(cols), foot))
    return out


BLEND_FRAMES = 3
"""Frames on each side of an arm branch switch that cannot be bridged over which it is spread."""


def _blend(qpos: np.ndarray, k: int, columns: np.ndarray) -> None:
    """Spread the jump of `columns` between frames k-1 and k of qpos [T, nq] (in place) linearly
    over `BLEND_FRAMES` frames each side: the arm passes between branches at a bounded speed, at
    the cost of a few frames of larger direction error."""
    a, b = max(k - 1 - BLEND_FRAMES, 0), min(k + BLEND_FRAMES, len(qpos) - 1)
    u = ((np.arange(a, b + 1) - a) / max(b - a, 1))[:, None]
    qpos[a : b + 1, columns] = (1 - u) * qpos[a, columns] + u * qpos[b, columns]


def _contact_point(
    rig: Rig, d: mujoco.MjData, qpos: np.ndarray, foot: str
) -> tuple[int, np.ndarray, np.ndarray]:
    """Lowest point of a foot at `qpos`: (body id, point in the body frame [3], world point [3])."""
    m = rig.body.model
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    geoms = rig.foot_geoms[foot]
    p, z = lowest_points(m, d, geoms)
    g = int(np.argmin(z))
    b = int(m.geom_bodyid[geoms[g]])
    return b, d.xmat[b].reshape(3, 3).T @ (p[g] - d.xpos[b]), p[g]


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


# ----------------------------------------------------------------------------------------------
# Figures.


def limit_pressure(
    rig: Rig, targets: list[FrameTargets], qpos: np.ndarray, cfg: IKConfig
) -> np.ndarray:
    """[T, 56] joints held at a limit in each frame of qpos [T, nq]: at a bound of `jnt_range`
    while the unconstrained Gauss–Newton step towards `targets` points beyond it (the source asks
    for more than the joint allows). A joint merely resting at a bound (the clavicles' rest angle
    is one) does not count."""
    solver = _Solver(rig, cfg)
    lo, hi = rig.joint_range.T
    reg = cfg.weights.damping * np.eye(solver.nv)
    out = np.zeros((len(qpos), len(lo)), bool)
    for t, (q, tgt) in enumerate(zip(qpos, targets, strict=True)):
        solver._forward(q)
        r, j = solver.residuals(tgt)
        dq = np.linalg.solve(j.T @ j + reg, -j.T @ r)[6:]
        out[t] = ((q[7:] <= lo + 1e-6) & (dq < -1e-6)) | ((q[7:] >= hi - 1e-6) & (dq > 1e-6))
    return out


def report_figures(
    rig: Rig,
    motion: SourceMotion,
    scaled: dict[str, np.ndarray],
    qpos: np.ndarray,
    pressed: np.ndarray | None = None,
) -> dict[str, float]:
    """Retargeting quality of `qpos` [T, nq] against the resampled source `motion`.

    keypoint_error_cm: mean distance of CMU keypoints to the source keypoints `scaled` onto the body
    (name → [T, 3], from `scale_keypoints`, set on the floor);
    bone_direction_error_deg: mean angle between CMU and source `REPORT_BONES` (plus the foot bones
    when the source has no foot orientations); foot_orientation_error_deg: mean sole-frame angle (when
    it has); foot_penetration_{max,mean}_cm: depth of the lowest foot point below the floor (mean over
    all frames and feet); foot_sliding_cm_per_step: mean horizontal slip per frame of the lowest
    point of a foot that is in contact (below `CONTACT_HEIGHT`) in both frames; joint_limit_frames:
    fraction of frames with a joint held at a limit (`pressed` [T, 56], from `limit_pressure`;
    default: any joint at a bound); joint_limit_fraction: of (frame, joint) pairs;
    joint_at_bound_frames: frames with any joint at a bound, pressed or resting; joint_speed_max_rad_s: fastest joint change between frames (a jump shows here).
    """
    m, d = rig.body.model, mujoco.MjData(rig.body.model)
    kp = dict(motion.keypoints)
    kp[HIPMID] = _hipmid(kp)
    bones = [b for b in _report_bones(motion) if b[0] in kp and b[1] in kp]
    n = len(qpos)
    kerr: list[list[float]] = []
    berr: list[list[float]] = []
    ferr: list[float] = []
    foot_low: dict[str, list[tuple[float, int, np.ndarray, np.ndarray]]] = {
        f: [] for f in rig.foot_geoms
    }
    lo, hi = rig.joint_range.T
    for t in range(n):
        d.qpos[:] = qpos[t]
        mujoco.mj_kinematics(m, d)
        pos = {
            k: d.xpos[b] + d.xmat[b].reshape(3, 3) @ rig.keypoint_local[i]
            for i, (k, b) in enumerate(zip(rig.keypoint_names, rig.keypoint_body, strict=True))
        }
        pos[HIPMID] = (pos["lhip"] + pos["rhip"]) / 2
        kerr.append([float(np.linalg.norm(pos[k] - scaled[k][t])) for k in scaled if k in pos])
        berr.append([_angle(pos[c] - pos[p], kp[c][t] - kp[p][t]) for p, c in bones])
        for f in rig.foot_offset:
            if f in motion.orientations:
                cur = d.xmat[rig.foot_body[f]].reshape(3, 3) @ rig.foot_offset[f]
                tgt = rot.quat_to_mat(motion.orientations[f][t])
                ferr.append(float(np.linalg.norm(rot.rotvec_from_mat(cur @ tgt.T))))
        for f, geoms in rig.foot_geoms.items():
            p, z = lowest_points(m, d, geoms)
            g = int(np.argmin(z))
            b = m.geom_bodyid[geoms[g]]
            local = d.xmat[b].reshape(3, 3).T @ (p[g] - d.xpos[b])
            foot_low[f].append((z[g], b, local, p[g]))
    slide, pen = [], []
    for rows in foot_low.values():
        pen += [max(0.0, -z) for z, *_ in rows]
        for t in range(n - 1):
            z0, b, local, p0 = rows[t]
            if z0 < CONTACT_HEIGHT and rows[t + 1][0] < CONTACT_HEIGHT:
                # the same material point one frame later
                d.qpos[:] = qpos[t + 1]
                mujoco.mj_kinematics(m, d)
                p1 = d.xpos[b] + d.xmat[b].reshape(3, 3) @ local
                slide.append(np.linalg.norm((p1 - p0)[:2]))
    at_limit = (np.abs(qpos[:, 7:] - lo) < 1e-6) | (np.abs(qpos[:, 7:] - hi) < 1e-6)
    pressed = at_limit if pressed is None else pressed
    out = {
        "frames": float(n),
        "keypoint_error_cm": 100 * float(np.mean(np.concatenate(kerr))),
        "bone_direction_error_deg": float(np.degrees(np.mean(np.concatenate(berr)))),
        "foot_penetration_max_cm": 100 * float(np.max(pen)),
        "foot_penetration_mean_cm": 100 * float(np.mean(pen)),
        "foot_sliding_cm_per_step": 100 * float(np.mean(slide)) if slide else 0.0,
        "foot_contact_fraction": len(slide) / (2 * max(n - 1, 1)),
        "joint_limit_frames": float(np.mean(pressed.any(axis=1))),
        "joint_limit_fraction": float(np.mean(pressed)),
        "joint_at_bound_frames": float(np.mean(at_limit.any(axis=1))),
        "joint_speed_max_rad_s": float(np.abs(np.diff(qpos[:, 7:], axis=0)).max() / motion.dt),
    }
    if ferr:
        out["foot_orientation_error_deg"] = float(np.degrees(np.mean(ferr)))
    return out


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    c = a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12)
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


# ----------------------------------------------------------------------------------------------


def retarget(
    motion: SourceMotion,
    body: Body,
    dt: float = TARGET_DT,
    repeat: int = 1,
    config: IKConfig | None = None,
    cleanup: Cleanup | None = None,
) -> Clip:
    """A clip of `body` that performs `motion`, at frame time `dt`, with `report` figures.

    The motion is first cleaned (`cleanup.clean_source`: frame range, rest poses, discontinuities,
    end bones; default `Cleanup()`). Looping motions may be repeated `repeat` times (root travel and
    heading carried on). qvel comes from finite differences of the result.
    """
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt must be positive, got {dt}")
    cfg = config or IKConfig()
    rig = make_rig(body)
    source_frames = motion.num_frames
    motion, cleaned = clean_source(motion, cleanup)
    src = resample(tile(motion, repeat), dt)
    scaled = scale_keypoints(src, rig)
    # Pass 1 follows the scaled source. Scaling by leg length puts the body's lowest point at the
    # wrong height wherever something other than the legs carries it (lying, kneeling), so each
    # frame is then moved vertically to the source's clearance above the floor.
    q1 = solve_frames(rig, frame_targets(src, scaled), cfg)
    body_low, _ = lowest_heights(rig, q1)
    drop = body_low - leg_scale(src, rig) * support_clearance(src)
    q1[:, 2] -= drop
    scaled = {k: v - drop[:, None] * [0.0, 0.0, 1.0] for k, v in scaled.items()}
    # Pass 2 solves again with contact points held where the feet touch the floor.
    scale = leg_scale(src, rig)
    clearance = np.minimum(scale * foot_clearance(src), CLEARANCE_MAX)
    targets = frame_targets(src, scaled, clearance)
    planted = foot_planted(src, scale)
    q2 = solve_frames(rig, targets, cfg, init=q1, planted=planted)
    pressed = limit_pressure(rig, targets, q2, cfg)
    qpos = lift_out_of_floor(rig, q2)
    report = report_figures(rig, src, scaled, qpos, pressed)
    report["source_frames"] = float(source_frames)
    report.update(cleaned)
    return clip_from_states(body, motion.name, dt, qpos, None, motion.source, report)
