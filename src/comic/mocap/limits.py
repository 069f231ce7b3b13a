"""What no capture holds: the plausibility limits the importers and `clip.validate` refuse values
beyond, with an error naming the file, the frame and the field (a corrupt frame, a wrong unit).

They sit below every importer, `comic.mocap.cleanup` and `comic.mocap.clip`, and import nothing
of comic but its errors.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from comic.errors import ClipError

POSITION_LIMIT_M = 1000.0
"""No coordinate of a capture lies this far from the origin, metres."""

ANGLE_LIMIT_DEG = 3600.0
"""No joint angle channel of a capture reaches ten turns, degrees."""

ROOT_SPEED_MAX = 50.0
"""No body's hip midpoint travels faster, m/s (a sprinter reaches 12, a fall from 100 m 44)."""


def check_values(
    where: object, values: np.ndarray, names: Sequence[str], limit, unit: str = ""
) -> None:
    """`ClipError` naming `where`, the first frame and the field (one of `names`, a column of
    values [T, C]) whose magnitude exceeds `limit` (a number or [C]; `unit` is how it reads)."""
    values = np.asarray(values, dtype=np.float64)
    limits = np.broadcast_to(np.asarray(limit, dtype=np.float64), values.shape[1:])
    bad = np.abs(values) > limits
    if bad.any():
        t, c = np.argwhere(bad)[0]
        u = f" {unit}" if unit else ""
        raise ClipError(
            where,
            f"frame {t}: {names[c]} = {values[t, c]:.6g}{u} is far out of range (beyond "
            f"{limits[c]:g}{u}); a corrupt frame?",
        )


def check_root_speed(
    where: object, root: np.ndarray, dt: float, field: str, first: int = 0
) -> None:
    """`ClipError` naming `where` and the frame (counted from `first`) where the root positions
    root [T, 3] (`field`, as the message names them) move faster than `ROOT_SPEED_MAX`."""
    speed = np.linalg.norm(np.diff(root, axis=0), axis=1) / dt
    if (speed > ROOT_SPEED_MAX).any():
        t = int(np.argmax(speed > ROOT_SPEED_MAX))
        raise ClipError(
            where,
            f"frame {first + t + 1}: {field} moves at {speed[t]:.3g} m/s, faster than any body "
            f"({ROOT_SPEED_MAX:g} m/s); a corrupt frame?",
        )


MAX_FRAMES = 100_000
"""The most frames an import reads (or resamples to): 14 minutes at 120 fps, 55 at 30. A longer
file would take gigabytes and hours to retarget: it is refused as soon as its length is known
(a BVH file's header), to be split into shorter files."""

MIN_FPS, MAX_FPS = 1.0, 1000.0
"""The frame rates a capture is taken at, frames per second (motion capture: 30-480)."""


def check_frame_count(where: object, frames: int, what: str = "frames") -> None:
    """`ClipError` naming `where` if `frames` exceeds `MAX_FRAMES`."""
    if frames > MAX_FRAMES:
        raise ClipError(
            where,
            f"{frames} {what}, more than the {MAX_FRAMES} an import takes (it would take "
            "gigabytes and hours to retarget): split the file into shorter ones",
        )


def fps_problem(fps: float) -> str | None:
    """Why `fps` frames per second is no capture's rate (None if it is one)."""
    if MIN_FPS <= fps <= MAX_FPS:  # False for NaN
        return None
    return f"must be within {MIN_FPS:g}..{MAX_FPS:g} frames per second"
