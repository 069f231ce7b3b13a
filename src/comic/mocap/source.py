"""Source motions: what every retargeted importer (DeepMimic, ASF/AMC, BVH) hands the retargeter.

An importer parses its format, runs its own skeleton's forward kinematics and returns a `SourceMotion`:
named keypoint trajectories in a common world frame (z up, metres, subject's left = 'l'), plus the
orientations of the pelvis and feet where the source has them. `comic.mocap.retarget` turns that into a
`Clip` of the CMU body by inverse kinematics, so every format shares one retargeter and one error report.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from comic.mocap.clip import Source

KEYPOINTS = (
    "pelvis", "chest", "head",
    "lhip", "rhip", "lknee", "rknee", "lankle", "rankle", "ltoe", "rtoe",
    "lshoulder", "rshoulder", "lelbow", "relbow", "lwrist", "rwrist",
)  # fmt: skip
"""Keypoint names; a source may lack some (e.g. toes), never pelvis, hips, knees, ankles."""

REQUIRED_KEYPOINTS = ("pelvis", "lhip", "rhip", "lknee", "rknee", "lankle", "rankle")


@dataclass(frozen=True, eq=False)
class SourceMotion:
    """A motion of some skeleton, reduced to what retargeting needs."""

    name: str
    dt: float
    """Frame time of the source, seconds (the retargeter resamples to the target frame time)."""
    keypoints: dict[str, np.ndarray]
    """Keypoint name (from `KEYPOINTS`) → [T, 3] world position, z up, metres."""
    source: Source
    orientations: dict[str, np.ndarray] = field(default_factory=dict)
    """Optional 'pelvis' / 'lfoot' / 'rfoot' → [T, 4] world orientation quaternions (w, x, y, z) of a
    frame whose x axis points forward, y to the subject's left, z up, when the subject stands upright."""
    loop: bool = False
    """True for clips meant to repeat (DeepMimic `"Loop": "wrap"`): may be tiled into longer clips."""
    rest_pose: np.ndarray | None = None
    """[T] True for frames the importer recognised as its skeleton's rest pose (T-pose, all
    rotations zero; `cleanup.rest_pose_frames`), None where it cannot tell."""
    first_frame: int = 0
    """Index in the file (counted from 0) of frame 0 here, so that messages name file frames."""

    def __post_init__(self):
        from comic.errors import ClipError

        missing = [k for k in REQUIRED_KEYPOINTS if k not in self.keypoints]
        if missing:
            raise ClipError(self.source.file, f"source motion lacks keypoints {missing}")
        unknown = [k for k in self.keypoints if k not in KEYPOINTS]
        if unknown:
            raise ClipError(self.source.file, f"unknown keypoint names {unknown}")
        n = {v.shape[0] for v in self.keypoints.values()}
        shapes_ok = all(v.ndim == 2 and v.shape[1] == 3 for v in self.keypoints.values())
        if len(n) != 1 or not shapes_ok:
            raise ClipError(self.source.file, "keypoints must all be [T, 3] with the same T")
        if self.rest_pose is not None and np.shape(self.rest_pose) != (n.pop(),):
            raise ClipError(self.source.file, "rest_pose must be [T] like the keypoints")
        for k, v in {**self.keypoints, **self.orientations}.items():
            if not np.isfinite(v).all():
                bad = np.flatnonzero(~np.isfinite(v).reshape(v.shape[0], -1).all(1))
                raise ClipError(
                    self.source.file, f"{k!r} has NaN/inf in frames {bad[:10].tolist()}"
                )

    @property
    def num_frames(self) -> int:
        return int(next(iter(self.keypoints.values())).shape[0])
