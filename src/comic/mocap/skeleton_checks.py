"""Checks that a skeleton's keypoints are the joints they are named after.

The retargeting report measures a clip against the keypoints it was given, so a joint map that
sends a keypoint to the wrong joint (`lknee` to `Hips`) imports with every figure in bounds and a
leg that bends nowhere like the source's. What a wrong map cannot hide is the skeleton itself:

- the kinematic chain: each limb's joints follow each other down the hierarchy (a knee hangs
  below its hip, an ankle below its knee), and the two legs, the two arms, a leg and an arm, the
  spine and a leg lie on separate branches (`CHAIN`, `APART`);
- the rest pose, which stands upright: legs point down, toes forward, the head up, the left arm
  on the side of the left hip, elbows and knees nearly straight (`check_rest_pose`);
- the bone lengths in the rest pose against the CMU body's (`BODY_BONES`), at the skeleton's own
  scale: a limb bone within a factor `LIMB_FACTOR` of the body's proportion, the others within
  `OTHER_FACTOR` (where 'chest' sits differs between skeletons; feet differ most).

Every bound holds with room for the real CMU files of the tests (a BVH run, an ASF/AMC
backflip), for skeletons made from the body itself, and for a hand-written ASF with legs spread
20 degrees; each failure is a `ClipError` naming the file and the keypoint.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from comic.errors import ClipError

CHAIN = (
    ("pelvis", "lhip"), ("lhip", "lknee"), ("lknee", "lankle"), ("lankle", "ltoe"),
    ("pelvis", "rhip"), ("rhip", "rknee"), ("rknee", "rankle"), ("rankle", "rtoe"),
    ("pelvis", "chest"), ("chest", "head"),
    ("pelvis", "lshoulder"), ("lshoulder", "lelbow"), ("lelbow", "lwrist"),
    ("pelvis", "rshoulder"), ("rshoulder", "relbow"), ("relbow", "rwrist"),
)  # fmt: skip
"""(upper, lower): the joint of `lower` lies below that of `upper` in the hierarchy."""

APART = (
    ("lhip", "rhip"), ("lshoulder", "rshoulder"), ("chest", "lhip"), ("chest", "rhip"),
    ("lhip", "lshoulder"), ("lhip", "rshoulder"), ("rhip", "lshoulder"), ("rhip", "rshoulder"),
)  # fmt: skip
"""Keypoints on separate branches: neither joint lies below the other."""

BODY_BONES = {
    ("hipmid", "lhip"): 0.122, ("hipmid", "rhip"): 0.122, ("hipmid", "chest"): 0.630,
    ("lhip", "lknee"): 0.486, ("rhip", "rknee"): 0.486,
    ("lknee", "lankle"): 0.499, ("rknee", "rankle"): 0.499,
    ("lankle", "ltoe"): 0.190, ("rankle", "rtoe"): 0.190, ("chest", "head"): 0.215,
    ("chest", "lshoulder"): 0.220, ("chest", "rshoulder"): 0.212,
    ("lshoulder", "lelbow"): 0.332, ("rshoulder", "relbow"): 0.332,
    ("lelbow", "lwrist"): 0.218, ("relbow", "rwrist"): 0.218,
}  # fmt: skip
"""(parent, child) -> the bone's length on the CMU body (2020) at its neutral pose, metres
(`rig.make_rig(body).bone_length`, which a test compares these with)."""

LIMBS = (
    ("lhip", "lknee"), ("rhip", "rknee"), ("lknee", "lankle"), ("rknee", "rankle"),
    ("lshoulder", "lelbow"), ("rshoulder", "relbow"), ("lelbow", "lwrist"), ("relbow", "rwrist"),
)  # fmt: skip
"""The bones whose lengths set a skeleton's scale (the median of their ratios to the body's)."""

LIMB_FACTOR = 2.0
"""A limb bone's length over the body's, at the skeleton's scale, lies within 1/2..2 (the real
files: 0.84..1.1; a knee mapped to the ankle makes a thigh 2.0 and a shin 0.4)."""
OTHER_FACTOR = 3.0
"""... and any other bone's within 1/3..3 (real files: toes 0.6, a chest at the thorax 0.7)."""

LEG_ANGLE_DEG = 45.0
"""In the rest pose thighs and shins point down within this (the CMU files: 21 degrees)."""
SPINE_ANGLE_DEG = 45.0
"""... the spine (hip midpoint -> chest) points up within this ..."""
HEAD_ANGLE_DEG = 60.0
"""... the neck and head (chest -> head) point up within this ..."""
BEND_DEG = 100.0
"""... and no knee or elbow is bent more than this (a reversed forearm is bent 180)."""


def _ancestors(parents: np.ndarray, j: int) -> set[int]:
    out = set()
    while parents[j] >= 0:
        j = int(parents[j])
        out.add(j)
    return out


def check_chain(
    names: Sequence[str], parents: np.ndarray, keypoints: Mapping[str, int], where: object
) -> None:
    """`ClipError` naming `where` and the keypoint whose joint (keypoint -> index into `names`,
    whose parents [J] are `parents`) is out of the order of `CHAIN` and `APART`."""
    up = {k: _ancestors(parents, j) for k, j in keypoints.items()}
    for upper, lower in CHAIN:
        if upper in keypoints and lower in keypoints and keypoints[upper] not in up[lower]:
            raise ClipError(
                where,
                f"joint map: keypoint {lower!r} is joint {names[keypoints[lower]]!r}, which is not "
                f"below {upper!r} ({names[keypoints[upper]]!r}) in the skeleton's hierarchy: is "
                f"{lower!r} (or {upper!r}) mapped to the wrong joint?",
            )
    for a, b in APART:
        if a in keypoints and b in keypoints:
            ja, jb = keypoints[a], keypoints[b]
            if ja == jb or ja in up[b] or jb in up[a]:
                raise ClipError(
                    where,
                    f"joint map: keypoints {a!r} ({names[ja]!r}) and {b!r} ({names[jb]!r}) lie "
                    f"on one branch of the skeleton's hierarchy, where a body has two: is {b!r} "
                    f"(or {a!r}) mapped to the wrong joint?",
                )


def _angle(u: np.ndarray, v: np.ndarray) -> float:
    c = u @ v / max(float(np.linalg.norm(u) * np.linalg.norm(v)), 1e-12)
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def check_rest_pose(
    rest: Mapping[str, np.ndarray], pelvis: np.ndarray, where: object, up_axis: str
) -> None:
    """`ClipError` naming `where` and a keypoint whose place in the rest pose no body's is in:
    rest = keypoint -> [3] rest position (z-up world, metres), `pelvis` the rest pose's pelvis
    frame [3, 3] (columns forward, left, up; `kinematic_tree.rest_frames`), `up_axis` the
    file's up axis (for the message)."""
    forward, left, up = pelvis.T
    kp = {**rest, "hipmid": (rest["lhip"] + rest["rhip"]) / 2}

    def bad(k: str, problem: str, upright: bool = False) -> ClipError:
        axis = f" (or is the file's up axis not {up_axis})" if upright else ""
        return ClipError(
            where,
            f"joint map: in the rest pose {problem}: is {k!r} mapped to the wrong joint{axis}?",
        )

    if (
        "chest" in kp
        and _angle(kp["chest"] - kp["hipmid"], np.array([0.0, 0, 1])) > SPINE_ANGLE_DEG
    ):
        angle = _angle(kp["chest"] - kp["hipmid"], np.array([0.0, 0, 1]))
        raise bad("chest", f"the spine (hip midpoint -> 'chest') leans {angle:.0f} degrees "
                  f"from upright (at most {SPINE_ANGLE_DEG:g})", True)  # fmt: skip
    for s in "lr":
        for a, b in ((f"{s}hip", f"{s}knee"), (f"{s}knee", f"{s}ankle")):
            angle = _angle(kp[b] - kp[a], -up)
            if angle > LEG_ANGLE_DEG:
                raise bad(b, f"{a!r} -> {b!r} points {angle:.0f} degrees from straight down (a "
                          f"leg's bones point down within {LEG_ANGLE_DEG:g})", True)  # fmt: skip
        toe = f"{s}toe"
        if toe in kp and (kp[toe] - kp[f"{s}ankle"]) @ forward <= 0:
            raise bad(toe, f"'{s}ankle' -> {toe!r} points backwards, away from where the hips "
                      "face (are left and right swapped?)")  # fmt: skip
    if "chest" in kp and "head" in kp and _angle(kp["head"] - kp["chest"], up) > HEAD_ANGLE_DEG:
        angle = _angle(kp["head"] - kp["chest"], up)
        raise bad("head", f"'chest' -> 'head' points {angle:.0f} degrees from up (at most "
                  f"{HEAD_ANGLE_DEG:g})")  # fmt: skip
    if "lshoulder" in kp and "rshoulder" in kp and (kp["lshoulder"] - kp["rshoulder"]) @ left <= 0:
        raise bad("lshoulder", "'lshoulder' is on the right of 'rshoulder', where the hips "
                  "have their left (are the arms' left and right swapped?)")  # fmt: skip
    for s in "lr":
        for a, b, c in ((f"{s}hip", f"{s}knee", f"{s}ankle"),
                        (f"{s}shoulder", f"{s}elbow", f"{s}wrist")):  # fmt: skip
            if all(k in kp for k in (a, b, c)):
                bend = _angle(kp[b] - kp[a], kp[c] - kp[b])
                if bend > BEND_DEG:
                    raise bad(c, f"{b!r} is bent {bend:.0f} degrees ({a!r} -> {b!r} -> {c!r}; "
                              f"a rest pose bends it at most {BEND_DEG:g})")  # fmt: skip


SIDES = (
    ("pelvis", "lhip"), ("lhip", "lknee"), ("lknee", "lankle"), ("lankle", "ltoe"),
    ("chest", "lshoulder"), ("lshoulder", "lelbow"), ("lelbow", "lwrist"),
)  # fmt: skip
"""Left bones (parent, child), each as long as its mirror on the right ..."""
SIDE_FACTOR = 1.5
"""... within this factor (the real files: 1.1 at most; a hip mapped to the CMU hip joint,
at the pelvis, makes one 0)."""


def _mirror(k: str) -> str:
    return "r" + k[1:] if k.startswith("l") else k


def check_symmetry(rest: Mapping[str, np.ndarray], where: object) -> None:
    """`ClipError` naming `where` and the keypoints ending a left bone of `SIDES` and its mirror
    on the right whose rest-pose lengths differ by more than `SIDE_FACTOR`: rest = keypoint ->
    [3] rest position."""
    for a, b in SIDES:
        ra, rb = _mirror(a), _mirror(b)
        if not all(k in rest for k in (a, b, ra, rb)):
            continue
        left = float(np.linalg.norm(rest[b] - rest[a]))
        right = float(np.linalg.norm(rest[rb] - rest[ra]))
        if not min(left, right) * SIDE_FACTOR >= max(left, right):
            first, second = (b, rb) if left <= right else (rb, b)  # the shorter first
            raise ClipError(
                where,
                f"joint map: in the rest pose {a!r} -> {b!r} is {left:.3f} m long and {ra!r} -> "
                f"{rb!r} {right:.3f} m (a body's two sides are alike, within {SIDE_FACTOR:g} "
                f"times): is {first!r} (or {second!r}) mapped to the wrong joint?",
            )


def check_bone_lengths(rest: Mapping[str, np.ndarray], where: object) -> None:
    """`ClipError` naming `where` and the keypoint ending a rest-pose bone of no body's
    proportions: rest = keypoint -> [3] rest position (metres). Bones of `BODY_BONES` are
    compared with the body's at the skeleton's scale (the median ratio of its `LIMBS`)."""
    kp = {**rest, "hipmid": (rest["lhip"] + rest["rhip"]) / 2}
    length = {
        bone: float(np.linalg.norm(kp[bone[1]] - kp[bone[0]]))
        for bone in BODY_BONES
        if bone[0] in kp and bone[1] in kp
    }
    for (a, b), n in length.items():
        if n < 1e-6:
            raise ClipError(
                where,
                f"joint map: in the rest pose {b!r} lies where {a!r} does (a bone of length 0): "
                f"is {b!r} mapped to the wrong joint?",
            )
    check_symmetry(rest, where)
    scale = float(np.median([length[b] / BODY_BONES[b] for b in LIMBS if b in length]))
    for (a, b), n in length.items():
        ratio = n / BODY_BONES[(a, b)] / scale
        factor = LIMB_FACTOR if (a, b) in LIMBS else OTHER_FACTOR
        if not 1 / factor <= ratio <= factor:
            raise ClipError(
                where,
                f"joint map: in the rest pose {a!r} -> {b!r} is {ratio:.2f} times as long as a "
                f"body of the skeleton's size has it (at most {factor:g} times as long or "
                f"short): is {b!r} (or {a!r}) mapped to the wrong joint?",
            )
