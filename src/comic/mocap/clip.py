"""The canonical clip: one type for every source format.

A `Clip` holds, per frame at a fixed frame time, the body's qpos and qvel and the forward-kinematics
features rewards and observations need (see `features.FEATURE_SHAPES`). Clips are stored one per
`.npz` file, written atomically (temporary file, then rename), so a crash never leaves half a file.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from comic.body import DEFAULT_VERSION, Body
from comic.errors import ClipError
from comic.mocap.features import FEATURE_SHAPES, forward_kinematics
from comic.mocap.limits import ANGLE_LIMIT_DEG, POSITION_LIMIT_M, check_root_speed, check_values

FORMAT_VERSION = 1
CLIP_SUFFIX = ".npz"
FRAME_TIME = 0.03
"""Frame time of the clips comic makes, seconds (dm_control's cmu_2020 clips'): the importers
resample the retargeted formats to it unless told otherwise."""


@dataclass(frozen=True)
class Source:
    """Where a clip came from."""

    format: str
    """Importer name: 'dm_control', 'deepmimic', 'asf_amc', 'bvh', 'comic'."""
    file: str
    """File name it was read from (no directory)."""
    clip_id: str
    """Id of the clip inside that file (or the file stem)."""
    licence: str = ""
    """Licence note of the source data."""


@dataclass(frozen=True, eq=False)
class Clip:
    """One reference motion of the CMU humanoid.

    Arrays are float64 with T frames, `dt` seconds apart. Joint angles are `qpos[:, 7:]` and joint
    velocities `qvel[:, 6:]` (the mocap joint order is the qpos order of the body).
    """

    name: str
    """Unique id in a library, e.g. 'CMU_016_22' or 'deepmimic_walk'."""
    dt: float
    """Frame time, seconds."""
    qpos: np.ndarray
    """[T, nq] root position (3), root quaternion wxyz (4), 56 joint angles."""
    qvel: np.ndarray
    """[T, nv] root linear velocity (world, 3), root angular velocity (local, 3), 56 joint velocities."""
    body_pos_world: np.ndarray
    """[T, nb, 3] positions of the tracked bodies."""
    body_quat_world: np.ndarray
    """[T, nb, 4] orientations (wxyz) of the tracked bodies."""
    com_world: np.ndarray
    """[T, 3] centre of mass of the walker."""
    appendages_ego: np.ndarray
    """[T, 5, 3] end effectors and head relative to the root, in the root frame."""
    end_effectors_ego: np.ndarray
    """[T, 4, 3] end effectors relative to the root, in the root frame."""
    source: Source
    body_version: str = DEFAULT_VERSION
    report: dict[str, float] = field(default_factory=dict)
    """Retargeting figures (keypoint error cm, bone direction error deg, penetration cm, ...)."""

    @property
    def num_frames(self) -> int:
        return int(self.qpos.shape[0])

    @property
    def duration(self) -> float:
        """Seconds from first to last frame."""
        return (self.num_frames - 1) * self.dt

    @property
    def joints(self) -> np.ndarray:
        """[T, 56] joint angles."""
        return self.qpos[:, 7:]

    @property
    def joints_vel(self) -> np.ndarray:
        """[T, 56] joint velocities."""
        return self.qvel[:, 6:]

    def slice(self, start: int, stop: int) -> Clip:
        """Frames [start, stop) as a new clip with the same name and source."""
        arrays = {f: getattr(self, f)[start:stop] for f in _ARRAY_FIELDS}
        return dataclasses.replace(self, **arrays)


_ARRAY_FIELDS = ("qpos", "qvel", *FEATURE_SHAPES)


def clip_from_states(
    body: Body,
    name: str,
    dt: float,
    qpos: np.ndarray,
    qvel: np.ndarray | None,
    source: Source,
    report: dict[str, float] | None = None,
) -> Clip:
    """A clip from qpos [T, nq] (and qvel [T, nv]; finite differences of qpos when None), features by FK."""
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != body.nq or qpos.shape[0] < 2:
        raise ClipError(name, f"qpos must be [T>=2, {body.nq}], got {qpos.shape}")
    qpos = qpos.copy()
    qpos[:, 3:7] /= np.linalg.norm(qpos[:, 3:7], axis=1, keepdims=True)
    qvel = finite_difference_qvel(body, qpos, dt) if qvel is None else np.asarray(qvel, np.float64)
    clip = Clip(
        name=name,
        dt=float(dt),
        qpos=qpos,
        qvel=qvel,
        source=source,
        body_version=body.version,
        report=dict(report or {}),
        **forward_kinematics(body, qpos),
    )
    validate(clip, body, name)
    return clip


def finite_difference_qvel(body: Body, qpos: np.ndarray, dt: float) -> np.ndarray:
    """[T, nv] velocities by central differences (`mj_differentiatePos`), one-sided at the ends."""
    import mujoco

    n = qpos.shape[0]
    qvel = np.zeros((n, body.nv))
    for t in range(n):
        a, b = max(t - 1, 0), min(t + 1, n - 1)
        mujoco.mj_differentiatePos(body.model, qvel[t], (b - a) * dt, qpos[a], qpos[b])
    return qvel


def validate(clip: Clip, body: Body, where: object) -> None:
    """Raise `ClipError` naming `where` if shapes disagree with `body` or any frame holds NaN/inf."""
    fields = ("qpos", "qvel", *FEATURE_SHAPES)
    rows = [getattr(clip, f).shape[0] if getattr(clip, f).ndim else -1 for f in fields]
    n = max(set(rows), key=rows.count)  # the frame count most fields agree on names the odd one
    expected: dict[str, tuple[int, ...]] = {"qpos": (n, body.nq), "qvel": (n, body.nv)}
    for f, shape in FEATURE_SHAPES.items():
        expected[f] = (n, *(len(body.body_ids) if s == "nb" else int(s) for s in shape))
    for f, shape in expected.items():
        arr = getattr(clip, f)
        if arr.shape != shape:
            raise ClipError(where, f"field {f!r} has shape {arr.shape}, expected {shape}")
        bad = ~np.isfinite(arr).reshape(n, -1).all(axis=1)
        if bad.any():
            frames = np.flatnonzero(bad)
            raise ClipError(where, f"field {f!r} has NaN/inf in frames {frames[:10].tolist()}")
    if not (clip.dt > 0 and np.isfinite(clip.dt)):
        raise ClipError(where, f"frame time dt must be positive, got {clip.dt}")
    if n < 2:
        raise ClipError(where, f"a clip needs at least 2 frames, got {n}")
    _check_plausible(clip, body, where)


ROOT_NAMES = ("qpos root x", "qpos root y", "qpos root z")


def _check_plausible(clip: Clip, body: Body, where: object) -> None:
    """Refuse a root far from the origin, joint angles of more than ten turns, or a root that moves
    faster than any body (`limits.ROOT_SPEED_MAX`), naming the frame and the field."""
    check_values(where, clip.qpos[:, :3], ROOT_NAMES, POSITION_LIMIT_M, "m")
    joints = [f"qpos joint {name}" for name in body.joint_names]
    check_values(where, clip.qpos[:, 7:], joints, np.radians(ANGLE_LIMIT_DEG), "rad")
    check_root_speed(where, clip.qpos[:, :3], clip.dt, "qpos root")


def save_clip(clip: Clip, path: str | Path) -> Path:
    """Write `clip` to `path` (.npz) atomically."""
    path = Path(path)
    meta = {
        "format_version": FORMAT_VERSION,
        "name": clip.name,
        "dt": clip.dt,
        "body_version": clip.body_version,
        "source": dataclasses.asdict(clip.source),
        "report": clip.report,
    }
    arrays = {f: getattr(clip, f) for f in _ARRAY_FIELDS}
    atomic_write(path, lambda f: np.savez_compressed(f, meta=np.array(json.dumps(meta)), **arrays))
    return path


def atomic_write(path: Path, write) -> None:
    """Call `write(file_object)` on a temporary file beside `path`, then rename it onto `path`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_clip(path: str | Path, body: Body) -> Clip:
    """Read a clip written by `save_clip`; any problem raises `ClipError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ClipError(path, "no such clip file")
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {f: np.asarray(z[f], dtype=np.float64) for f in _ARRAY_FIELDS}
    except KeyError as e:
        raise ClipError(path, f"not a comic clip file: missing {e}") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, json.JSONDecodeError) as e:
        # numpy reads a file that is no zip archive as a pickle and says so: not a hint to follow.
        detail = "not a .npz archive" if "pickle" in str(e) else str(e)
        raise ClipError(path, f"truncated or corrupt clip file ({detail})") from None
    if meta.get("format_version") != FORMAT_VERSION:
        raise ClipError(
            path, f"clip format version {meta.get('format_version')}, expected {FORMAT_VERSION}"
        )
    if meta["body_version"] != body.version:
        raise ClipError(
            path, f"clip is for body {meta['body_version']}, loading for {body.version}"
        )
    clip = Clip(
        name=meta["name"],
        dt=float(meta["dt"]),
        source=Source(**meta["source"]),
        body_version=meta["body_version"],
        report=meta.get("report", {}),
        **arrays,
    )
    validate(clip, body, path)
    return clip
