"""DeepMimic humanoid3d motion files → `SourceMotion` (the offline default data).

The pybullet wheel ships DeepMimic's humanoid3d clips (`pybullet_data/data/motions/humanoid3d_*.txt`)
and their skeleton (`pybullet_data/humanoid/humanoid.urdf`). A motion file is JSON with `"Loop"`
(`"wrap"` or `"none"`) and `"Frames"`: each frame is 44 numbers, its duration in seconds, the root
position (3), then joint rotations in the skeleton's link order, quaternions as (w, x, y, z), knees and
elbows as one hinge angle (`FRAME_LAYOUT`). The world is y up, the character faces +x with its right
side towards +z, and pybullet loads the URDF at 0.25 scale, which makes the skeleton metres.

We run the skeleton's forward kinematics from the URDF joint offsets ourselves and hand the retargeter
(paper section 4 trains on CMU-body clips; `comic.mocap.retarget` maps these onto that body) keypoints
and pelvis / foot orientations in our z-up world.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from comic.errors import ClipError
from comic.mocap import rotations as rot
from comic.mocap.cleanup import Cleanup, rest_pose_frames
from comic.mocap.clip import FRAME_TIME, Source
from comic.mocap.limits import ANGLE_LIMIT_DEG, POSITION_LIMIT_M, check_values
from comic.mocap.source import SourceMotion

SKELETON_SCALE = 0.25
"""pybullet loads `humanoid.urdf` with `globalScaling=0.25`; the motions' root positions use it."""

FRAME_LAYOUT = (
    ("root", 3), ("root", 4), ("chest", 4), ("neck", 4),
    ("right_hip", 4), ("right_knee", 1), ("right_ankle", 4), ("right_shoulder", 4), ("right_elbow", 1),
    ("left_hip", 4), ("left_knee", 1), ("left_ankle", 4), ("left_shoulder", 4), ("left_elbow", 1),
)  # fmt: skip
"""Fields of a frame after its duration: (URDF joint, size); the first is the root position, the
second the root orientation; size 4 is a (w, x, y, z) quaternion, size 1 a hinge angle."""
FRAME_SIZE = 1 + sum(n for _, n in FRAME_LAYOUT)

Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
"""Rotation taking DeepMimic world coordinates (x forward, y up, z right) to ours (x, y left, z up).
The skeleton's link frames have the same axes at rest, so C R Cᵀ turns a link orientation into our
(x forward, y left, z up) convention."""

KEYPOINT_LINKS = {
    "pelvis": "root", "chest": "neck",
    "lhip": "left_hip", "rhip": "right_hip", "lknee": "left_knee", "rknee": "right_knee",
    "lankle": "left_ankle", "rankle": "right_ankle",
    "lshoulder": "left_shoulder", "rshoulder": "right_shoulder",
    "lelbow": "left_elbow", "relbow": "right_elbow", "lwrist": "left_wrist", "rwrist": "right_wrist",
}  # fmt: skip
"""Keypoints at URDF link origins (= joint centres). 'chest' is the neck joint: the top of the spine,
at shoulder height, which is what the retargeter means by 'chest'."""

TOE_FRACTION = (0.75, 0.25)
"""The toe keypoint (ball of the foot) on the foot box: this fraction of its length from the heel,
and of its height above the sole."""

ANGLE_LIMIT_RAD = math.radians(ANGLE_LIMIT_DEG)

LICENCE = "DeepMimic motion data (Peng et al. 2018) as shipped in the pybullet wheel (zlib licence)"


@dataclass(frozen=True)
class Skeleton:
    """The DeepMimic humanoid's kinematic tree, read from its URDF and scaled to metres."""

    links: tuple[str, ...]
    """Link names, parents before children; links[0] is the base."""
    parent: tuple[int, ...]
    """Index into `links` of each link's parent (-1 for the base)."""
    offset: np.ndarray
    """[L, 3] joint origin of each link in its parent link's frame, metres."""
    joint_type: tuple[str, ...]
    """URDF joint type of each link's joint ('fixed', 'spherical', 'revolute'; base: 'floating')."""
    axis: np.ndarray
    """[L, 3] hinge axis of revolute joints (in the link frame)."""
    head_centre: np.ndarray
    """[3] centre of the head sphere in the 'neck' link frame."""
    foot_box: tuple[np.ndarray, np.ndarray]
    """(centre [3], full size [3]) of the foot box in each ankle link frame."""

    def index(self, link: str) -> int:
        return self.links.index(link)


def motions_dir() -> Path:
    """The installed pybullet wheel's DeepMimic motion folder."""
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "data" / "motions"


def skeleton_file() -> Path:
    """The installed pybullet wheel's DeepMimic humanoid URDF."""
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "humanoid" / "humanoid.urdf"


def motion_files() -> list[Path]:
    """The humanoid3d motion files shipped in the pybullet wheel, sorted by name."""
    return sorted(motions_dir().glob("humanoid3d_*.txt"))


def clip_name(path: str | Path) -> str:
    """'humanoid3d_walk.txt' → 'deepmimic_walk'."""
    stem = Path(path).stem
    return "deepmimic_" + stem.removeprefix("humanoid3d_")


def _floats(text: str | None, where: Path, what: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in (text or "").split()])
    except ValueError:
        raise ClipError(where, f"bad numbers in {what}: {text!r}") from None
    if v.shape != (3,):
        raise ClipError(where, f"{what} needs 3 numbers, got {text!r}")
    return v


def _attr(el: ET.Element, child: str, name: str, where: Path) -> str:
    """Attribute `name` of `el`'s sub-element `child` ('.' for `el` itself), or a ClipError."""
    sub = el.find(child)
    value = sub.get(name) if sub is not None else None
    if value is None:
        raise ClipError(where, f"<{el.tag} {el.attrib}> lacks {child}/@{name}")
    return value


def _collision(link: ET.Element, shape: str, where: Path) -> tuple[np.ndarray, np.ndarray]:
    """(origin xyz [3], shape element attributes as numbers) of a link's first `shape` collision."""
    for col in link.iter("collision"):
        geom = col.find(f"geometry/{shape}")
        if geom is not None:
            org = col.find("origin")
            xyz = _floats(org.get("xyz") if org is not None else "0 0 0", where, "origin")
            size = geom.get("size") or geom.get("radius") or ""
            return xyz, np.array([float(x) for x in size.split()])
    raise ClipError(where, f"link {link.get('name')!r} has no {shape} collision shape")


@functools.lru_cache(maxsize=4)
def load_skeleton(path: str | Path | None = None, scale: float = SKELETON_SCALE) -> Skeleton:
    """Parse the humanoid URDF (default: the installed pybullet one) into a `Skeleton`."""
    path = Path(path) if path is not None else skeleton_file()
    try:
        # The wheel's URDF ends in a NUL byte, which XML parsers reject.
        root = ET.fromstring(path.read_bytes().rstrip(b"\0 \t\r\n"))
    except (OSError, ET.ParseError) as e:
        raise ClipError(path, f"cannot read skeleton URDF ({e})") from None
    link_el = {_attr(el, ".", "name", path): el for el in root.findall("link")}
    joints: dict[str, tuple[str, str, np.ndarray, np.ndarray]] = {}
    for j in root.findall("joint"):
        org = j.find("origin")
        ax = j.find("axis")
        joints[_attr(j, "child", "link", path)] = (
            _attr(j, "parent", "link", path),
            _attr(j, ".", "type", path),
            _floats(org.get("xyz") if org is not None else "0 0 0", path, "joint origin"),
            _floats(ax.get("xyz") if ax is not None else "0 0 1", path, "joint axis"),
        )
    base = [n for n in link_el if n not in joints]
    if len(base) != 1:
        raise ClipError(path, f"expected one base link, found {base}")
    order = [base[0]]
    for name in order:  # breadth first: parents before children
        order += [c for c, (p, *_rest) in joints.items() if p == name]
    needed = {link for link, _ in FRAME_LAYOUT} | set(KEYPOINT_LINKS.values())
    missing = sorted(needed - set(order))
    if missing:
        raise ClipError(path, f"skeleton lacks links {missing}")
    parent = [-1] + [order.index(joints[n][0]) for n in order[1:]]
    offset = np.array([np.zeros(3)] + [joints[n][2] for n in order[1:]]) * scale
    axis = np.array([np.array([0.0, 0.0, 1.0])] + [joints[n][3] for n in order[1:]])
    head_xyz, _ = _collision(link_el["neck"], "sphere", path)
    box_xyz, box_size = _collision(link_el["left_ankle"], "box", path)
    return Skeleton(
        links=tuple(order),
        parent=tuple(parent),
        offset=offset,
        joint_type=("floating", *(joints[n][1] for n in order[1:])),
        axis=axis,
        head_centre=head_xyz * scale,
        foot_box=(box_xyz * scale, box_size * scale),
    )


@dataclass(frozen=True, eq=False)
class MotionFile:
    """The raw content of a DeepMimic motion file."""

    path: Path
    loop: bool
    durations: np.ndarray
    """[T] duration of each keyframe, seconds (the last one's is unused)."""
    frames: np.ndarray
    """[T, 43] the frame values after the duration."""


def read_motion_file(path: str | Path) -> MotionFile:
    """Parse and check a DeepMimic motion file; any problem raises `ClipError` naming the file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as e:
        raise ClipError(path, f"cannot read motion file ({e.strerror or e})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ClipError(path, f"not a JSON motion file, truncated or corrupt ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("Frames"), list):
        raise ClipError(path, "motion file has no 'Frames' list")
    loop = data.get("Loop", "none")
    if loop not in ("wrap", "none"):
        raise ClipError(path, f"'Loop' must be 'wrap' or 'none', got {loop!r}")
    rows = data["Frames"]
    if len(rows) < 2:
        raise ClipError(path, f"a motion needs at least 2 frames, got {len(rows)}")
    bad = [i for i, r in enumerate(rows) if not isinstance(r, list) or len(r) != FRAME_SIZE]
    if bad:
        raise ClipError(path, f"frames {bad[:10]} do not have {FRAME_SIZE} numbers")
    try:
        arr = np.array(rows, dtype=np.float64)
    except (TypeError, ValueError):
        raise ClipError(path, "frames hold values that are not numbers") from None
    nonfinite = np.flatnonzero(~np.isfinite(arr).all(axis=1))
    if nonfinite.size:
        raise ClipError(path, f"NaN/inf in frames {nonfinite[:10].tolist()}")
    durations = arr[:, 0]
    if (durations[:-1] <= 0).any():
        raise ClipError(path, f"non-positive frame durations in frames "
                        f"{np.flatnonzero(durations[:-1] <= 0)[:10].tolist()}")  # fmt: skip
    frames = arr[:, 1:]
    for start, size in _quat_columns():
        norms = np.linalg.norm(frames[:, start : start + size], axis=1)
        if (norms < 1e-6).any():
            raise ClipError(
                path, f"zero quaternion in frames {np.flatnonzero(norms < 1e-6)[:10].tolist()}"
            )
    _check_ranges(frames, path)
    return MotionFile(path=path, loop=loop == "wrap", durations=durations, frames=frames)


QUATERNION_LIMIT = 10.0
"""No stored quaternion component is this large (they are unit quaternions, up to rounding)."""


def field_names() -> list[str]:
    """Name of each column of a frame after its duration, e.g. 'root position x', 'chest w'."""
    axes = {3: "xyz", 4: "wxyz", 1: ("angle",)}
    names, seen_root = [], False
    for link, size in FRAME_LAYOUT:
        kind = "position " if link == "root" and not seen_root else ""
        seen_root |= link == "root"
        names += [f"{link} {kind}{a}" for a in axes[size]]
    return names


def _check_ranges(frames: np.ndarray, path: Path) -> None:
    """Refuse root positions, hinge angles and quaternion values far out of range."""
    names = field_names()
    limits = [
        POSITION_LIMIT_M if "position" in n else ANGLE_LIMIT_RAD if n.endswith("angle")
        else QUATERNION_LIMIT
        for n in names
    ]  # fmt: skip
    check_values(path, frames, names, limits)


def _quat_columns() -> list[tuple[int, int]]:
    """(start, 4) column spans of the quaternion fields inside a frame (after its duration)."""
    spans, col = [], 0
    for _, size in FRAME_LAYOUT:
        if size == 4:
            spans.append((col, 4))
        col += size
    return spans


def resample_uniform(motion: MotionFile) -> tuple[float, np.ndarray]:
    """Frames on a uniform time grid: (dt, frames [N, 43]).

    Most files have one keyframe duration; some (roll) mix two, so the grid step is the shortest
    duration and values in between are interpolated as pybullet does (lerp positions and angles,
    slerp quaternions).
    """
    t_src = np.concatenate([[0.0], np.cumsum(motion.durations[:-1])])
    dt = float(np.min(motion.durations[:-1]))
    if np.allclose(motion.durations[:-1], dt, rtol=1e-4):
        return dt, motion.frames
    n = int(math.floor(t_src[-1] / dt + 1e-6)) + 1
    idx, frac = rot.resample_times(t_src, np.arange(n) * dt)
    out = rot.interp_positions(motion.frames, idx, frac)
    for start, _ in _quat_columns():
        out[:, start : start + 4] = rot.interp_quats(motion.frames[:, start : start + 4], idx, frac)
    return dt, out


def forward_kinematics(skel: Skeleton, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Link frames of the skeleton for each frame, in DeepMimic's y-up world.

    frames: [T, 43] as in `FRAME_LAYOUT`. Returns positions [T, L, 3] and rotations [T, L, 3, 3]
    (columns are the link axes in world coordinates), links in `skel.links` order.
    """
    t = frames.shape[0]
    local = np.broadcast_to(np.eye(3), (t, len(skel.links), 3, 3)).copy()
    col = 0
    base_pos = None
    for link, size in FRAME_LAYOUT:
        v = frames[:, col : col + size]
        col += size
        if link == "root" and size == 3:
            base_pos = v
            continue
        i = 0 if link == "root" else skel.index(link)
        if size == 4:
            local[:, i] = rot.quat_to_mat(v)
        else:
            local[:, i] = rot.quat_to_mat(rot.axis_angle_quat(skel.axis[i], v[:, 0]))
    pos = np.empty((t, len(skel.links), 3))
    mat = np.empty((t, len(skel.links), 3, 3))
    # The motion's root orientation is that of the base link (the 'root' link is fixed to it).
    pos[:, 0], mat[:, 0] = base_pos, local[:, 0]
    for i in range(1, len(skel.links)):
        p = skel.parent[i]
        pos[:, i] = pos[:, p] + np.einsum("tij,j->ti", mat[:, p], skel.offset[i])
        mat[:, i] = mat[:, p] @ local[:, i]
    return pos, mat


def source_motion(
    skel: Skeleton, dt: float, frames: np.ndarray, name: str, source: Source, loop: bool
) -> SourceMotion:
    """Keypoints and orientations of uniformly spaced `frames` [T, 43], converted to our z-up world."""
    pos, mat = forward_kinematics(skel, frames)
    c = Y_UP_TO_Z_UP
    pos_z = pos @ c.T
    mat_z = c @ mat @ c.T
    keypoints = {k: pos_z[:, skel.index(link)] for k, link in KEYPOINT_LINKS.items()}
    neck = skel.index("neck")
    keypoints["head"] = pos_z[:, neck] + np.einsum(
        "tij,j->ti", mat_z[:, neck], c @ skel.head_centre
    )
    centre, size = skel.foot_box
    heel_x = centre[0] - size[0] / 2
    sole_y = centre[1] - size[1] / 2
    toe_local = np.array(
        [heel_x + TOE_FRACTION[0] * size[0], sole_y + TOE_FRACTION[1] * size[1], 0.0]
    )
    orientations = {"pelvis": rot.mat_to_quat(mat_z[:, skel.index("root")])}
    for side, link in (("l", "left_ankle"), ("r", "right_ankle")):
        i = skel.index(link)
        keypoints[f"{side}toe"] = pos_z[:, i] + np.einsum("tij,j->ti", mat_z[:, i], c @ toe_local)
        orientations[f"{side}foot"] = rot.mat_to_quat(mat_z[:, i])
    return SourceMotion(
        name=name, dt=dt, keypoints=keypoints, source=source, orientations=orientations, loop=loop
    )


def load_motion(path: str | Path, skeleton: str | Path | None = None) -> SourceMotion:
    """Read one humanoid3d motion file into a `SourceMotion` named like 'deepmimic_walk'."""
    path = Path(path)
    motion = read_motion_file(path)
    skel = load_skeleton(skeleton)
    dt, frames = resample_uniform(motion)
    src = Source(format="deepmimic", file=path.name, clip_id=path.stem, licence=LICENCE)
    out = source_motion(skel, dt, frames, clip_name(path), src, motion.loop)
    return dataclasses.replace(out, rest_pose=rest_pose_frames(frames[:, _rotation_columns()]))


def _rotation_columns() -> list[int]:
    """Columns of a frame (after its duration) that are zero in the rest pose: the vector parts of
    the joint quaternions and the hinge angles (the root's orientation excluded)."""
    names = field_names()
    return [
        i for i, n in enumerate(names)
        if not n.startswith("root") and (n[-2:] in (" x", " y", " z") or n.endswith("angle"))
    ]  # fmt: skip


def files_digest(paths: list[Path]) -> str:
    """Hex sha256 over the names and bytes of `paths` (the motion files and the skeleton)."""
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def import_deepmimic(
    path: str | Path,
    body,
    dt: float = FRAME_TIME,
    repeat: int = 1,
    cleanup: Cleanup | None = None,
    loop_seconds: float | None = None,
):
    """Read a humanoid3d motion file and retarget it onto `body` (a `comic.body.Body`) as a `Clip`
    (`cleanup`: see `cleanup.clean_source`; a looping motion repeated `repeat` times, or for
    `loop_seconds`, is named '<name>_loop')."""
    from comic.mocap.retarget import retarget

    motion = load_motion(path)
    clip = retarget(motion, body, dt=dt, repeat=repeat, cleanup=cleanup, loop_seconds=loop_seconds)
    if clip.report.get("loop_cycles", 1.0) > 1:
        clip = dataclasses.replace(clip, name=f"{clip.name}_loop")
    return clip
