"""dm_control's mocap HDF5 format: import (read with h5py directly) and export.

The reader never goes through dm_control's protobuf loader (which breaks with protobuf 7). The
exporter writes files that dm_control's own `HDF5TrajectoryLoader` and `MultiClipMocapTracking` read,
so peers can be benchmarked on our clips.

Layout (per clip group `<id>`): attrs `dt`, `num_steps`; `walkers/walker_0/<feature>` datasets of shape
[feature_dim, T] ; `props/` (empty here).
"""

from __future__ import annotations

import datetime
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from comic.body import Body
from comic.errors import ClipError
from comic.mocap.clip import Clip, Source, atomic_write, clip_from_states
from comic.mocap.library import ClipLibrary

SUBSETS = ("walk_tiny", "run_jump_tiny", "locomotion_small", "all", "get_up")
"""dm_control's CMU clip subsets by name (the paper's data regimes: 2 min, 2 min, 40 min, 3.5 h; get-up)."""

_WALKER = "walkers/walker_0"
_FIELDS = {
    "position": 3,
    "quaternion": 4,
    "velocity": 3,
    "angular_velocity": 3,
    "joints": 56,
    "joints_velocity": 56,
}


def subset(name: str):
    """dm_control's `ClipCollection` for a subset name (ids and optional start/end steps)."""
    from dm_control.locomotion.tasks.reference_pose import cmu_subsets

    if name not in SUBSETS:
        raise ClipError(name, f"unknown clip subset; known subsets: {', '.join(SUBSETS)}")
    return cmu_subsets.CMU_SUBSETS_DICT[name]


def _open(path: Path):
    import h5py

    if not path.is_file():
        raise ClipError(path, "no such file")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise ClipError(path, f"not a readable HDF5 file ({e})") from None


def clip_ids(path: str | Path) -> tuple[str, ...]:
    """Clip ids stored in a dm_control HDF5 file."""
    with _open(Path(path)) as f:
        return tuple(sorted(f.keys()))


def import_h5(
    path: str | Path,
    body: Body,
    ids: Sequence[str] | str | None = None,
) -> ClipLibrary:
    """Read clips from a dm_control HDF5 file.

    `ids`: a subset name (see `SUBSETS`), a list of clip ids, or None for every clip in the file. For
    subsets, dm_control's start/end steps are applied. Ids missing from the file are all listed in one
    error. Features are recomputed by forward kinematics on `body`.
    """
    path = Path(path)
    starts: Sequence[int | None]
    ends: Sequence[int | None]
    with _open(path) as f:
        if ids is None:
            names = tuple(sorted(f.keys()))
            starts, ends = [0] * len(names), [None] * len(names)
        elif isinstance(ids, str):
            coll = subset(ids)
            names = tuple(coll.ids)
            starts = list(coll.start_steps)
            ends = list(coll.end_steps) if coll.end_steps is not None else [None] * len(names)
        else:
            names = tuple(ids)
            starts, ends = [0] * len(names), [None] * len(names)
        missing = [n for n in dict.fromkeys(names) if n not in f]
        if missing:
            raise ClipError(path, f"{len(missing)} clip ids not in file: {', '.join(missing)}")
        clips = []
        seen: dict[str, int] = {}
        for name, start, end in zip(names, starts, ends, strict=True):
            clip = _read_clip(f, path, name, body)
            if start or end is not None:
                clip = clip.slice(start or 0, end if end is not None else clip.num_frames)
            # A subset may list the same clip twice with different windows.
            k = seen.get(name, 0)
            seen[name] = k + 1
            if k:
                clip = _renamed(clip, f"{name}_{k}")
            clips.append(clip)
    return ClipLibrary(tuple(clips))


def _renamed(clip: Clip, name: str) -> Clip:
    import dataclasses

    return dataclasses.replace(clip, name=name)


def _read_clip(f, path: Path, name: str, body: Body) -> Clip:
    where = f"{path}:{name}"
    try:
        grp = f[name]
        dt = float(grp.attrs["dt"])
        w = grp[_WALKER]
        data = {k: np.asarray(w[k], dtype=np.float64) for k in _FIELDS}
    except KeyError as e:
        raise ClipError(where, f"missing field {e}") from None
    except OSError as e:
        raise ClipError(where, f"truncated or corrupt data ({e})") from None
    _check_body_version(w.attrs.get("name"), body, where)
    n = None
    for k, dim in _FIELDS.items():
        a = data[k]
        if a.ndim != 2 or a.shape[0] != dim or (n is not None and a.shape[1] != n):
            raise ClipError(where, f"field {k!r} has shape {a.shape}, expected ({dim}, T)")
        n = a.shape[1]
        bad = ~np.isfinite(a).all(axis=0)
        if bad.any():
            raise ClipError(
                where, f"field {k!r} has NaN/inf in frames {np.flatnonzero(bad)[:10].tolist()}"
            )
    qpos = np.concatenate([data["position"], data["quaternion"], data["joints"]]).T
    qvel = np.concatenate([data["velocity"], data["angular_velocity"], data["joints_velocity"]]).T
    src = Source(
        "dm_control", path.name, name, "CMU Graphics Lab Motion Capture Database (free use)"
    )
    return clip_from_states(body, name, dt, qpos, qvel, src)


def _check_body_version(walker_name, body: Body, where: str) -> None:
    """Refuse a clip whose walker name ('cmuv2019_CMU', as dm_control writes it) is for another body
    version than `body`: the two bodies share joint names, so nothing else would tell."""
    if isinstance(walker_name, bytes):
        walker_name = walker_name.decode("utf-8", "replace")
    match = re.match(r"cmuv(\d{4})", str(walker_name or ""))
    if match and match.group(1) != body.version:
        raise ClipError(
            where,
            f"clip is for the {match.group(1)} body (walker {walker_name!r}), reading it for the "
            f"{body.version} body; pass --body {match.group(1)}",
        )


def export_h5(library: ClipLibrary | Sequence[Clip], path: str | Path, body: Body) -> Path:
    """Write clips as a dm_control mocap HDF5 file (atomically) that dm_control's loader reads."""
    import h5py

    path = Path(path)
    clips = library.clips if isinstance(library, ClipLibrary) else tuple(library)
    today = datetime.date.today()

    def write(fileobj):
        with h5py.File(fileobj, "w") as f:
            for c in clips:
                g = f.create_group(c.name)
                g.attrs.update(
                    dt=c.dt,
                    num_steps=c.num_frames,
                    year=today.year,
                    month=today.month,
                    day=today.day,
                )
                g.create_group("props")
                w = g.create_group(_WALKER)
                w.attrs.update(
                    name=np.bytes_(f"cmuv{body.version}_CMU"),
                    model=1,
                    mass=0.0,
                    appendage_names=np.array([], dtype="S1"),
                    end_effector_names=np.array([], dtype="S1"),
                )
                w.create_group("markers")
                w.create_group("scaling")
                cols = {
                    "position": c.qpos[:, :3],
                    "quaternion": c.qpos[:, 3:7],
                    "joints": c.joints,
                    "velocity": c.qvel[:, :3],
                    "angular_velocity": c.qvel[:, 3:6],
                    "joints_velocity": c.joints_vel,
                    "body_positions": c.body_pos_world.reshape(c.num_frames, -1),
                    "body_quaternions": c.body_quat_world.reshape(c.num_frames, -1),
                    "center_of_mass": c.com_world,
                    "appendages": c.appendages_ego.reshape(c.num_frames, -1),
                    "end_effectors": c.end_effectors_ego.reshape(c.num_frames, -1),
                }
                for k, v in cols.items():
                    w.create_dataset(k, data=np.ascontiguousarray(v.T))

    atomic_write(path, write)
    return path
