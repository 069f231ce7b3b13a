"""BVH (Biovision hierarchy) import, retargeted onto our body.

A BVH file is a HIERARCHY of joints (each an OFFSET from its parent, a list of CHANNELS, children,
and 'End Site' leaves) followed by MOTION: a frame count, a frame time and one line of channel
values per frame. Conventions, as in the common CMU conversions and most exporters:
- offsets are in the parent's frame, which is aligned with the world axes in the rest pose;
- a joint's rotation channels multiply in the order listed, the first outermost: channels
  'Zrotation Xrotation Yrotation' give Rz @ Rx @ Ry; angles in degrees;
- position channels are added to the joint's offset (the root's usually is zero);
- y is up unless told otherwise; lengths are in an unknown unit (cm, inches, the CMU database's
  inches / 0.45, ...), guessed from the rest-pose height when no scale is given.

Keypoints are joint positions; `KEYPOINT_JOINTS` names the joints of CMU-style conversions (and
the same names with a namespace prefix, as Mixamo writes them). `write_bvh` and `bvh_from_body`
write our own body's motion, so the reader can be tested on files of known motion.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from comic.body import Body
from comic.errors import ClipError
from comic.mocap.cleanup import Cleanup, rest_pose_frames
from comic.mocap.clip import FRAME_TIME, Clip, Source, atomic_write
from comic.mocap.kinematic_tree import (
    UP_AXES,
    Y_UP_TO_Z_UP,
    JointTree,
    euler_angles,
    forward_kinematics,
    guess_unit,
    parse_floats,
    resolve_keypoints,
    rest_positions,
    rotation_product,
    to_source_motion,
)
from comic.mocap.limits import (
    ANGLE_LIMIT_DEG,
    POSITION_LIMIT_M,
    check_frame_count,
    check_values,
    fps_problem,
)
from comic.mocap.mirror import body_mirror, mirror_pose
from comic.mocap.source import SourceMotion

KEYPOINT_JOINTS: dict[str, tuple[str, ...]] = {
    "pelvis": ("Hips", "Hip", "Pelvis"),
    "chest": ("Neck1", "Neck", "Spine2", "Spine1", "Chest"),
    "head": ("Head",),
    "lhip": ("LeftUpLeg", "LeftHip", "LHip"),
    "rhip": ("RightUpLeg", "RightHip", "RHip"),
    "lknee": ("LeftLeg", "LeftKnee", "LKnee"),
    "rknee": ("RightLeg", "RightKnee", "RKnee"),
    "lankle": ("LeftFoot", "LeftAnkle", "LAnkle"),
    "rankle": ("RightFoot", "RightAnkle", "RAnkle"),
    "ltoe": ("LeftToeBase", "LeftToe"),
    "rtoe": ("RightToeBase", "RightToe"),
    "lshoulder": ("LeftArm", "LeftUpperArm", "LShoulder"),
    "rshoulder": ("RightArm", "RightUpperArm", "RShoulder"),
    "lelbow": ("LeftForeArm", "LeftLowerArm", "LeftElbow", "LElbow"),
    "relbow": ("RightForeArm", "RightLowerArm", "RightElbow", "RElbow"),
    "lwrist": ("LeftHand", "LeftWrist", "LWrist"),
    "rwrist": ("RightHand", "RightWrist", "RWrist"),
}
"""Keypoint -> candidate joint names, first present wins (compared case-insensitively, after any
'namespace:' prefix). Candidates first are those of the CMU BVH conversions. 'chest' is the top of
the spine at shoulder height (CMU 'Neck1', elsewhere the base of the neck); 'head' is taken at the
middle of the head bone (see `kinematic_tree.to_source_motion`)."""

CMU_BVH_NAMES = {
    "root": "Hips",
    "lhipjoint": "LHipJoint", "lfemur": "LeftUpLeg", "ltibia": "LeftLeg", "lfoot": "LeftFoot",
    "ltoes": "LeftToeBase",
    "rhipjoint": "RHipJoint", "rfemur": "RightUpLeg", "rtibia": "RightLeg", "rfoot": "RightFoot",
    "rtoes": "RightToeBase",
    "lowerback": "LowerBack", "upperback": "Spine", "thorax": "Spine1", "lowerneck": "Neck",
    "upperneck": "Neck1", "head": "Head",
    "lclavicle": "LeftShoulder", "lhumerus": "LeftArm", "lradius": "LeftForeArm",
    "lwrist": "LeftHand", "lhand": "LeftFingerBase", "lfingers": "LeftHandIndex1",
    "lthumb": "LThumb",
    "rclavicle": "RightShoulder", "rhumerus": "RightArm", "rradius": "RightForeArm",
    "rwrist": "RightHand", "rhand": "RightFingerBase", "rfingers": "RightHandIndex1",
    "rthumb": "RThumb",
}  # fmt: skip
"""CMU bone -> joint name in the CMU BVH conversions (a joint sits at its bone's start)."""

POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")


@dataclass(frozen=True, eq=False)
class BvhJoint:
    """One joint (or End Site) of a BVH hierarchy."""

    name: str
    parent: int
    """Index of the parent joint, -1 for the root."""
    offset: np.ndarray
    """[3] rest offset from the parent, parent frame (world-aligned at rest), file units."""
    channels: tuple[str, ...] = ()
    """Channel names in file order; empty for End Sites."""
    end_site: bool = False


@dataclass(frozen=True, eq=False)
class Bvh:
    """A parsed BVH file: joints (parents first, End Sites included) and raw frame values."""

    joints: tuple[BvhJoint, ...]
    frame_time: float
    """Seconds per frame."""
    frames: np.ndarray
    """[T, C] channel values in file order (degrees, file units)."""
    path: str = "<bvh>"

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def num_channels(self) -> int:
        return sum(len(j.channels) for j in self.joints)

    def tree(self) -> JointTree:
        """The hierarchy as a joint tree (offsets in file units)."""
        return JointTree(
            self.names,
            np.array([j.parent for j in self.joints]),
            np.array([j.offset for j in self.joints], dtype=np.float64).reshape(-1, 3),
        )


# --- reading -----------------------------------------------------------------------------------


def _text_lines(path: Path) -> list[str]:
    if not path.is_file():
        raise ClipError(path, "no such file")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ClipError(path, f"cannot read file ({e})") from None
    return data.removeprefix(UTF8_BOM).decode("latin-1").splitlines()


UTF8_BOM = b"\xef\xbb\xbf"
"""The byte-order mark some editors put at the start of a UTF-8 text file."""


def parse_bvh(path: str | Path) -> Bvh:
    """Parse a BVH file; any problem raises `ClipError` naming the file and what is wrong."""
    path = Path(path)
    lines = _text_lines(path)
    motion_at = next((i for i, ln in enumerate(lines) if ln.strip().upper() == "MOTION"), None)
    if motion_at is None:
        raise ClipError(path, "no MOTION section (not a BVH file, or truncated)")
    joints = _parse_hierarchy(lines[:motion_at], path)
    frame_time, frames = _parse_motion(lines, motion_at, path, sum(len(j.channels) for j in joints))
    return Bvh(joints=joints, frame_time=frame_time, frames=frames, path=str(path))


def _parse_hierarchy(lines: Sequence[str], path: Path) -> tuple[BvhJoint, ...]:
    tokens = [(n, tok) for n, ln in enumerate(lines, start=1) for tok in ln.split()]
    if not tokens or tokens[0][1].upper() != "HIERARCHY":
        raise ClipError(path, "does not start with HIERARCHY; not a BVH file")
    joints: list[dict] = []
    stack: list[int] = []  # open joints
    i = 1

    def take(count: int) -> list[str]:
        nonlocal i
        if i + count > len(tokens):
            raise ClipError(path, "hierarchy ends in the middle of a joint (truncated file?)")
        out = [t for _, t in tokens[i : i + count]]
        i += count
        return out

    while i < len(tokens):
        line, word = tokens[i]
        i += 1
        key = word.upper()
        if key in ("ROOT", "JOINT", "END"):
            if key == "ROOT" and (joints or stack):
                raise ClipError(
                    path, f"line {line}: a second ROOT (only one skeleton is supported)"
                )
            if key != "ROOT" and not stack:
                raise ClipError(path, f"line {line}: {word} outside the root joint")
            name = take(1)[0]
            if key == "END":
                name = f"{joints[stack[-1]]['name']}_end"
            if take(1) != ["{"]:
                raise ClipError(path, f"line {line}: expected '{{' after {word} {name}")
            parent = stack[-1] if stack else -1
            joints.append(
                dict(name=name, parent=parent, offset=None, channels=(), end_site=key == "END")
            )
            stack.append(len(joints) - 1)
        elif key == "OFFSET" and stack:
            joints[stack[-1]]["offset"] = _numbers(take(3), path, line, "OFFSET")
        elif key == "CHANNELS" and stack:
            count = take(1)[0]
            if not count.isdigit():
                raise ClipError(path, f"line {line}: CHANNELS count {count!r} is not a number")
            channels = tuple(take(int(count)))
            bad = [c for c in channels if c not in POSITION_CHANNELS + ROTATION_CHANNELS]
            if bad or len(set(channels)) != len(channels):
                raise ClipError(path, f"line {line}: bad channels {' '.join(channels)}")
            joints[stack[-1]]["channels"] = channels
        elif key == "}" and stack:
            stack.pop()
        else:
            raise ClipError(path, f"line {line}: unexpected {word!r} in the hierarchy")
    if stack or not joints:
        raise ClipError(path, "hierarchy braces do not close (truncated file?)")
    names = [j["name"] for j in joints]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ClipError(path, f"joint names used twice: {dup}")
    for j in joints:
        if j["offset"] is None:
            raise ClipError(path, f"joint {j['name']!r} has no OFFSET")
    return tuple(BvhJoint(**j) for j in joints)


def _numbers(tokens: Sequence[str], path: Path, line: int, what: str) -> np.ndarray:
    return parse_floats(tokens, path, f"line {line}: {what}")


def _parse_motion(
    lines: Sequence[str], start: int, path: Path, num_channels: int
) -> tuple[float, np.ndarray]:
    body = [
        (n, ln.strip()) for n, ln in enumerate(lines[start + 1 :], start=start + 2) if ln.strip()
    ]
    if len(body) < 2:
        raise ClipError(
            path, "MOTION lacks its 'Frames:' and 'Frame Time:' lines (truncated file?)"
        )
    (n_line, frames_line), (t_line, time_line) = body[0], body[1]
    if not frames_line.lower().startswith("frames:"):
        raise ClipError(path, f"line {n_line}: expected 'Frames: N', got {frames_line!r}")
    if not time_line.lower().startswith("frame time:"):
        raise ClipError(path, f"line {t_line}: expected 'Frame Time: dt', got {time_line!r}")
    count = frames_line.split(":", 1)[1].strip()
    if not count.isdigit():
        raise ClipError(path, f"line {n_line}: frame count {count!r} is not a whole number")
    check_frame_count(path, int(count), "frames in its header")
    frame_time = float(_numbers(time_line.split(":", 1)[1].split(), path, t_line, "Frame Time")[0])
    if not frame_time > 0:
        raise ClipError(path, f"line {t_line}: frame time must be positive, got {frame_time}")
    if fps_problem(1.0 / frame_time):
        raise ClipError(
            path, f"line {t_line}: frame time {frame_time:g} s is {1.0 / frame_time:.4g} frames "
            f"per second; a capture's rate {fps_problem(1.0 / frame_time)}"
        )  # fmt: skip
    rows = body[2:]
    if len(rows) != int(count):
        hint = " (truncated file?)" if len(rows) < int(count) else ""
        raise ClipError(path, f"header says {count} frames, file has {len(rows)}{hint}")
    if not rows:
        raise ClipError(path, "no frames")
    frames = np.empty((len(rows), num_channels))
    for t, (n, row) in enumerate(rows):
        values = row.split()
        if len(values) != num_channels:
            raise ClipError(
                path, f"frame {t} (line {n}) has {len(values)} values, expected {num_channels}"
            )
        try:
            frames[t] = [float(v) for v in values]
        except ValueError:
            raise ClipError(path, f"frame {t} (line {n}) has values that are not numbers") from None
        if not np.isfinite(frames[t]).all():
            raise ClipError(path, f"frame {t} (line {n}) has NaN/inf values")
    return frame_time, frames


def local_motion(bvh: Bvh) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint translations [T, J, 3] (file units) and local rotations [T, J, 3, 3] of a BVH."""
    n = bvh.frames.shape[0]
    trans = np.zeros((n, len(bvh.joints), 3))
    rot = np.broadcast_to(np.eye(3), (n, len(bvh.joints), 3, 3)).copy()
    col = 0
    for j, joint in enumerate(bvh.joints):
        values = bvh.frames[:, col : col + len(joint.channels)]
        col += len(joint.channels)
        axes, angles = "", []
        for c, name in enumerate(joint.channels):
            axis = name[0].lower()
            if name in POSITION_CHANNELS:
                trans[:, j, "xyz".index(axis)] = values[:, c]
            else:
                axes += axis
                angles.append(np.deg2rad(values[:, c]))
        if axes:
            rot[:, j] = rotation_product(axes, np.stack(angles, axis=-1))
    return trans, rot


def rest_height(bvh: Bvh, up: str = "y") -> float:
    """Extent of the rest pose along the up axis (End Sites included), file units."""
    heights = rest_positions(bvh.tree()) @ UP_AXES[up].T
    return float(np.ptp(heights[:, 2]))


def _normalise(name: str) -> str:
    return name.rsplit(":", 1)[-1].lower()


def read_bvh(
    path: str | Path,
    joint_map: Mapping[str, str] | None = None,
    scale: float | None = None,
    up: str = "y",
) -> SourceMotion:
    """The motion of a BVH file as keypoints (z up, metres) and pelvis/foot orientations.

    joint_map: keypoint -> joint name (all must exist; default `KEYPOINT_JOINTS`). scale: metres
    per file unit (default: guessed from the rest-pose height, see `kinematic_tree.guess_unit`).
    up: the file's up axis, 'y' (BVH's usual) or 'z'.
    """
    path = Path(path)
    if up not in UP_AXES:
        raise ClipError(path, f"up axis must be one of {sorted(UP_AXES)}, got {up!r}")
    bvh = parse_bvh(path)
    tree = bvh.tree()
    keypoints = resolve_keypoints(tree.names, joint_map, KEYPOINT_JOINTS, path, _normalise)
    if scale is None:
        height = rest_height(bvh, up)
        if not height > 0:
            raise ClipError(path, "the rest pose is flat along the up axis: pass scale")
        scale = guess_unit(height)
    elif not (scale > 0 and np.isfinite(scale)):
        raise ClipError(path, f"scale must be positive, got {scale}")
    rest = _check_channels(bvh, path, scale)
    trans, local = local_motion(bvh)
    pos, rot = forward_kinematics(tree, trans, local)
    source = Source("bvh", path.name, path.stem)
    motion = to_source_motion(
        path.stem, bvh.frame_time, tree, pos, rot, keypoints, scale, up, source, path
    )
    return dataclasses.replace(motion, rest_pose=rest)


def channel_names(bvh: Bvh) -> list[str]:
    """'<joint> <channel>' for each column of `bvh.frames`."""
    return [f"{j.name} {c}" for j in bvh.joints for c in j.channels]


def _check_channels(bvh: Bvh, path: Path, scale: float) -> np.ndarray:
    """Refuse values far out of range (`limits.check_values`); the rest-pose frames [T]."""
    names = channel_names(bvh)
    rot = [i for i, n in enumerate(names) if n.endswith("rotation")]
    pos = [i for i, n in enumerate(names) if n.endswith("position")]
    check_values(path, bvh.frames[:, pos] * scale, [names[i] for i in pos], POSITION_LIMIT_M, "m")
    angles = bvh.frames[:, rot]
    check_values(path, angles, [names[i] for i in rot], ANGLE_LIMIT_DEG, "degrees")
    return rest_pose_frames(angles)


def import_bvh(
    path: str | Path,
    body: Body,
    joint_map: Mapping[str, str] | None = None,
    scale: float | None = None,
    up: str = "y",
    dt: float = FRAME_TIME,
    repeat: int = 1,
    cleanup: Cleanup | None = None,
) -> Clip:
    """Read a BVH file and retarget it onto `body` at frame time `dt` (`cleanup`: see
    `cleanup.clean_source`)."""
    from comic.mocap.retarget import retarget

    motion = read_bvh(path, joint_map, scale, up)
    return retarget(motion, body, dt=dt, repeat=repeat, cleanup=cleanup)


# --- writing -----------------------------------------------------------------------------------


def _nums(xs) -> str:
    return " ".join(repr(float(x)) for x in np.asarray(xs, dtype=np.float64).ravel())


def write_bvh(path: str | Path, bvh: Bvh) -> Path:
    """Write `bvh` as a BVH file (atomically); `parse_bvh` gives back the same values.

    The joints must be in depth-first order (as `parse_bvh` returns them), since frame values are
    in joint order and a file lists joints depth-first.
    """
    path = Path(path)
    children: dict[int, list[int]] = {}
    for j, joint in enumerate(bvh.joints):
        children.setdefault(joint.parent, []).append(j)
    lines = ["HIERARCHY"]
    emitted: list[int] = []

    def emit(j: int, depth: int) -> None:
        joint, pad = bvh.joints[j], "  " * depth
        emitted.append(j)
        head = "ROOT" if joint.parent < 0 else "JOINT"
        lines.append(f"{pad}End Site" if joint.end_site else f"{pad}{head} {joint.name}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {_nums(joint.offset)}")
        if not joint.end_site:
            lines.append(f"{pad}  CHANNELS {len(joint.channels)} {' '.join(joint.channels)}")
        for c in children.get(j, []):
            emit(c, depth + 1)
        lines.append(pad + "}")

    emit(0, 0)
    if emitted != list(range(len(bvh.joints))):
        raise ValueError("BVH joints must be in depth-first order, root first")
    if bvh.frames.ndim != 2 or bvh.frames.shape[1] != bvh.num_channels:
        raise ValueError(f"frames must be [T, {bvh.num_channels}], got {bvh.frames.shape}")
    lines += [
        "MOTION",
        f"Frames: {bvh.frames.shape[0]}",
        f"Frame Time: {repr(float(bvh.frame_time))}",
    ]
    lines += [_nums(row) for row in bvh.frames]
    lines.append("")
    text = "\n".join(lines)
    atomic_write(path, lambda f: f.write(text.encode()))
    return path


def bvh_from_body(
    body: Body,
    qpos: np.ndarray,
    frame_time: float,
    unit: float = 0.01,
    order: str = "ZYX",
    names: Mapping[str, str] = CMU_BVH_NAMES,
    up: str = "y",
) -> Bvh:
    """Our body's motion qpos [T, nq] as a CMU-style BVH: one joint per walker body (at its hinge
    anchor), End Sites at the leaves' tips, lengths in `unit` metres, rotation channels in `order`
    (e.g. 'ZYX': channels Zrotation Yrotation Xrotation), joint names from `names` (bodies not in
    it keep their own name), `up` the file's up axis ('y' as CMU, or 'z')."""
    m = body_mirror(body)
    pos, rel, _ = mirror_pose(body, m, qpos)
    # The mirror is in CMU's y-up axes; a z-up file sees them through the y-up -> z-up map.
    to_file = UP_AXES[up].T @ Y_UP_TO_Z_UP
    pos = pos @ to_file.T
    rel = to_file @ rel @ to_file.T
    rest_pos, tips = m.rest_pos @ to_file.T, m.tips @ to_file.T
    n = pos.shape[0]
    rot_channels = tuple(f"{a.upper()}rotation" for a in order)
    joints: list[BvhJoint] = []
    columns: list[np.ndarray] = []
    index: dict[int, int] = {}
    for j, name in enumerate(m.names):
        parent = int(m.parents[j])
        local = rel[:, j] if parent < 0 else np.swapaxes(rel[:, parent], -1, -2) @ rel[:, j]
        angles = np.rad2deg(euler_angles(local, order.lower()))
        if parent < 0:
            offset = rest_pos[j] / unit
            channels = POSITION_CHANNELS + rot_channels
            columns.append(np.concatenate([(pos[:, j] - rest_pos[j]) / unit, angles], axis=1))
        else:
            offset = (rest_pos[j] - rest_pos[parent]) / unit
            channels = rot_channels
            columns.append(angles)
        index[j] = len(joints)
        joints.append(BvhJoint(names.get(name, name), index.get(parent, -1), offset, channels))
        if not m.children(j):
            tip = (tips[j] - rest_pos[j]) / unit
            joints.append(BvhJoint(f"{joints[-1].name}_end", index[j], tip, (), end_site=True))
    frames = np.concatenate(columns, axis=1).reshape(n, -1)
    return Bvh(joints=tuple(joints), frame_time=float(frame_time), frames=frames)
