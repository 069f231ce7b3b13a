"""Cleaning a source motion before retargeting: what real capture files hold and ours do not.

Real files (the CMU database's BVH conversions, ASF/AMC captures) carry frames that are not part of
the motion, and retargeting them as they are gives a clip that snaps from one pose to another and a
ground placed by a pose nobody stood in. The importers refuse values no capture holds (a coordinate
1000 m from the origin, ten turns of a joint: `limits.check_values`) with an error naming the
file, the frame and the field, and mark their skeleton's rest pose (T-pose, all rotations zero:
`rest_pose_frames`). Then `clean_source` runs on the `SourceMotion` at its own frame rate:

1. the frame range the user chose (`--frames A:B`, file frames counted from 0) is cut out;
2. rest-pose frames at either end are dropped unless kept on request; ones inside are counted;
3. discontinuities, steps whose whole-pose speed is far beyond the clip's own neighbouring steps
   (`jumps`), are trimmed where they lie within `END_FRAMES` of an end and counted elsewhere;
4. foot directions (ankle to toe) that turn faster than any body segment does (`BONE_SPEED_MAX`:
   marker drop-outs fold a foot onto its shin from one frame to the next) are rebuilt over those
   frames (`repair_bones`);
5. a hip midpoint that travels faster than any body does (`limits.ROOT_SPEED_MAX`) is an error.

Each step's findings go into the clip's report (`CLEANUP_FIGURES`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from comic.errors import ClipError
from comic.mocap.limits import check_frame_count, check_root_speed
from comic.mocap.rotations import unit
from comic.mocap.source import SourceMotion

ZERO = 1e-9
"""A rotation channel value this small counts as exactly zero."""

REST_ZERO_FRACTION = 0.5
"""A frame is a rest pose when at least this fraction of the rotation channels that are non-zero
in most frames is exactly zero in it (the CMU BVH conversions' first line zeroes 66 of 73 and sets
the other seven to round numbers: a T-pose with the legs and arms straightened by a few degrees)."""

BONE_SPEED_MAX = 40.0
"""No end segment's direction turns faster, rad/s (a kicking shank or a pitching forearm: 30-40)."""

REPAIR_GAP = 0.1
"""Frames between two too-fast steps of a bone this close in time (seconds) are repaired too."""

JUMP_FACTOR = 5.0
"""A step is a discontinuity when its pose speed exceeds this many times the median of its
neighbouring steps' ..."""
JUMP_FLOOR = 10.0
"""... and this many rad/s (small moves of a clip that hardly moves are no discontinuity)."""
JUMP_WINDOW = 10
"""Neighbouring steps on each side that a step is compared with."""
END_FRAMES = 5
"""A discontinuity within this many steps of an end is trimmed with the frames beyond it."""

POSE_BONES = (
    ("hipmid", "chest"), ("chest", "head"),
    ("lhip", "lknee"), ("lknee", "lankle"), ("rhip", "rknee"), ("rknee", "rankle"),
    ("lankle", "ltoe"), ("rankle", "rtoe"),
    ("lshoulder", "lelbow"), ("lelbow", "lwrist"), ("rshoulder", "relbow"), ("relbow", "rwrist"),
)  # fmt: skip
"""Bones whose directions make the pose speed of a step (the mean of their angular speeds)."""

REPAIR_BONES = {("lankle", "ltoe"): ("lknee", "lankle"), ("rankle", "rtoe"): ("rknee", "rankle")}
"""Bones repaired where they turn too fast -> the bone they hang from (a repaired direction turns
with it). Only the feet: they end in a keypoint no other bone starts from, and their markers drop
out most (the CMU backflip folds a foot onto its shin for a frame); a hand or head repaired alone
would leave the arm or neck it hangs from as it is."""

CLEANUP_FIGURES = (
    "rest_frames_dropped",
    "rest_frames_inside",
    "frames_trimmed",
    "discontinuities",
    "repaired_bone_frames",
)
"""Report figures of `clean_source`; 'discontinuity_frame' (the file frame of the first interior
one) is added where there is one."""


@dataclass(frozen=True)
class Cleanup:
    """How `clean_source` treats a source motion."""

    frames: tuple[int | None, int | None] | None = None
    """File frames [start, stop) to keep, counted from 0 (None: all; either end None: open)."""
    keep_rest_pose: bool = False
    """Keep rest-pose frames at the ends instead of dropping them."""


def parse_frame_range(text: str) -> tuple[int | None, int | None]:
    """'A:B', 'A:' or ':B' as (start, stop); `ValueError` with a readable message otherwise."""
    parts = text.split(":")
    if len(parts) != 2:
        raise ValueError(f"a frame range is START:STOP (e.g. 10:200), got {text!r}")
    try:
        start, stop = (int(p) if p.strip() else None for p in parts)
    except ValueError:
        raise ValueError(
            f"frame range {text!r} holds something that is not a whole number"
        ) from None
    if (start is not None and start < 0) or (stop is not None and stop < 0):
        raise ValueError(f"frame range {text!r}: frames are counted from 0, no negative numbers")
    if start is not None and stop is not None and stop - start < 2:
        raise ValueError(f"frame range {text!r} holds fewer than 2 frames")
    return start, stop


def rest_pose_frames(rotations: np.ndarray) -> np.ndarray:
    """[T] True for frames that hold a rest pose, from rotation channel values [T, C] (any unit).

    Only channels that are non-zero in at least half the frames count: many files keep joints that
    never move (fingers, clavicles) at exactly zero, which says nothing about a frame.
    """
    values = np.asarray(rotations, dtype=np.float64)
    n = values.shape[0]
    if values.ndim != 2 or values.shape[1] == 0:
        return np.zeros(n, bool)
    active = (np.abs(values) > ZERO).mean(axis=0) >= 0.5
    if not active.any():
        return np.zeros(n, bool)
    return (np.abs(values[:, active]) <= ZERO).mean(axis=1) >= REST_ZERO_FRACTION


def select_frames(motion: SourceMotion, start: int, stop: int) -> SourceMotion:
    """Frames [start, stop) of `motion` (indices into it), `first_frame` carried on."""
    keypoints = {k: v[start:stop] for k, v in motion.keypoints.items()}
    orientations = {k: v[start:stop] for k, v in motion.orientations.items()}
    rest = None if motion.rest_pose is None else motion.rest_pose[start:stop]
    return dataclasses.replace(
        motion,
        keypoints=keypoints,
        orientations=orientations,
        rest_pose=rest,
        first_frame=motion.first_frame + start,
        loop=motion.loop and start == 0 and stop >= motion.num_frames,
    )


def _frame_range(motion: SourceMotion, frames: tuple[int | None, int | None]) -> SourceMotion:
    n = motion.num_frames
    start = 0 if frames[0] is None else frames[0]
    stop = n if frames[1] is None else min(frames[1], n)
    if stop - start < 2:
        raise ClipError(
            motion.source.file,
            f"frame range {frames[0] or ''}:{frames[1] or ''} keeps {max(stop - start, 0)} of its "
            f"{n} frames; a clip needs at least 2",
        )
    return select_frames(motion, start, stop)


def _with_hipmid(motion: SourceMotion) -> dict[str, np.ndarray]:
    kp = dict(motion.keypoints)
    kp["hipmid"] = (kp["lhip"] + kp["rhip"]) / 2
    return kp


def _bone_speeds(kp: dict[str, np.ndarray], bones, dt: float) -> np.ndarray:
    """[T-1, B] angular speed of each bone's direction (rad/s) over each step."""
    u = unit(np.stack([kp[c] - kp[p] for p, c in bones], axis=1))
    cos = np.clip((u[1:] * u[:-1]).sum(axis=2), -1.0, 1.0)
    return np.arccos(cos) / dt


def pose_speed(motion: SourceMotion) -> np.ndarray:
    """[T-1] mean angular speed of the `POSE_BONES` the motion has over each step, rad/s."""
    kp = _with_hipmid(motion)
    bones = [b for b in POSE_BONES if b[0] in kp and b[1] in kp]
    return _bone_speeds(kp, bones, motion.dt).mean(axis=1)


def jumps(motion: SourceMotion) -> np.ndarray:
    """Indices t of the steps t -> t+1 that are discontinuities: a pose speed above `JUMP_FLOOR`
    and `JUMP_FACTOR` times the median of the `JUMP_WINDOW` steps on each side."""
    speed = pose_speed(motion)
    out = []
    for t, s in enumerate(speed):
        if s <= JUMP_FLOOR:
            continue
        around = np.concatenate(
            [speed[max(t - JUMP_WINDOW, 0) : t], speed[t + 1 : t + 1 + JUMP_WINDOW]]
        )
        if around.size and s > JUMP_FACTOR * np.median(around):
            out.append(t)
    return np.array(out, dtype=int)


def _trim_jumps(motion: SourceMotion, steps: np.ndarray) -> tuple[SourceMotion, int]:
    """`motion` without its ends up to the steps t -> t+1 of `steps` that lie within `END_FRAMES`
    of them; returns the frames removed."""
    n = motion.num_frames
    start, stop = 0, n
    for t in steps:
        if t < END_FRAMES:
            start = max(start, t + 1)
        elif t + 1 >= n - END_FRAMES:
            stop = min(stop, t + 1)
    if stop - start < 2:
        raise ClipError(motion.source.file, "no motion left after trimming its discontinuities")
    return select_frames(motion, start, stop), n - (stop - start)


def rest_runs(rest: np.ndarray) -> tuple[int, int]:
    """Lengths of the leading and trailing runs of True in rest [T]."""
    if rest.all():
        return len(rest), 0
    return int(np.argmin(rest)), int(np.argmin(rest[::-1]))


def _drop_rest(motion: SourceMotion, keep: bool) -> tuple[SourceMotion, dict[str, float]]:
    """`motion` without the rest-pose runs at its ends (unless `keep`), and the figures."""
    rest = motion.rest_pose
    if rest is None:
        return motion, {}
    lead, trail = rest_runs(rest)
    n = motion.num_frames
    if lead == n:
        raise ClipError(motion.source.file, "every frame is a rest pose (T-pose); no motion")
    if not keep and lead + trail:
        motion = select_frames(motion, lead, n - trail)
    inside = int(rest.sum()) - lead - trail
    return motion, {
        "rest_frames_dropped": 0.0 if keep else float(lead + trail),
        "rest_frames_inside": float(inside),
    }


def repair_bones(motion: SourceMotion) -> tuple[SourceMotion, int]:
    """`motion` with each `REPAIR_BONES` direction rebuilt over the frames on either side of a step
    where it turns faster than `BONE_SPEED_MAX` (and between two such steps `REPAIR_GAP` apart or
    less); returns the frames repaired.

    A bad frame takes the direction of the good frames before and after it, each carried along with
    the bone it hangs from (turned by the smallest rotation that takes that bone's direction there
    onto its direction here), and slerped between the two by time; its length is interpolated.
    """
    kp = _with_hipmid(motion)
    out = dict(motion.keypoints)
    repaired = 0
    for (p, c), (pp, pc) in REPAIR_BONES.items():
        if not all(k in kp for k in (p, c, pp, pc)):
            continue
        fast = np.flatnonzero(_bone_speeds(kp, [(p, c)], motion.dt)[:, 0] > BONE_SPEED_MAX)
        bad = np.zeros(motion.num_frames, bool)
        bad[fast] = bad[fast + 1] = True
        gap = max(1, round(REPAIR_GAP / motion.dt))
        for f0, f1 in zip(fast[:-1], fast[1:], strict=True):
            if f1 - f0 <= gap:  # a drop-out that lasts a few frames: fast in, fast out
                bad[f0 : f1 + 1] = True
        good = np.flatnonzero(~bad)
        if not fast.size or good.size < 2:
            continue
        t = np.flatnonzero(bad)
        after = np.searchsorted(good, t).clip(1, good.size - 1)
        a, b = good[after - 1], good[after]
        frac = ((t - a) / (b - a)).clip(0.0, 1.0)
        vec, parent = kp[c] - kp[p], unit(kp[pc] - kp[pp])
        length = np.linalg.norm(vec, axis=1)
        u = vec / np.maximum(length, 1e-12)[:, None]
        from_a = _carry(u[a], parent[a], parent[t])
        from_b = _carry(u[b], parent[b], parent[t])
        direction = _slerp_directions(from_a, from_b, frac)
        out[c] = out[c].copy()
        out[c][t] = kp[p][t] + direction * ((1 - frac) * length[a] + frac * length[b])[:, None]
        repaired += t.size
    return dataclasses.replace(motion, keypoints=out), repaired


def _carry(u: np.ndarray, p_from: np.ndarray, p_to: np.ndarray) -> np.ndarray:
    """[N, 3] unit vectors u [N, 3] turned by the smallest rotation taking unit p_from onto p_to."""
    v = np.cross(p_from, p_to)
    c = (p_from * p_to).sum(axis=1, keepdims=True)
    turned = (
        u * c + np.cross(v, u) + v * (v * u).sum(axis=1, keepdims=True) / np.maximum(1 + c, 1e-9)
    )
    return unit(turned)


def _slerp_directions(a: np.ndarray, b: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """[N, 3] unit vectors between unit a and b [N, 3] at fractions frac [N] (constant speed)."""
    angle = np.arccos(np.clip((a * b).sum(axis=1), -1.0, 1.0))[:, None]
    f = frac[:, None]
    s = np.sin(angle)
    small = s < 1e-9
    wa = np.where(small, 1 - f, np.sin((1 - f) * angle) / np.where(small, 1.0, s))
    wb = np.where(small, f, np.sin(f * angle) / np.where(small, 1.0, s))
    return unit(wa * a + wb * b)


def clean_source(
    motion: SourceMotion, options: Cleanup | None = None
) -> tuple[SourceMotion, dict[str, float]]:
    """The motion with rest poses and discontinuities at its ends removed and end bones repaired
    (see the module docstring), and the report figures `CLEANUP_FIGURES` of what was found."""
    options = options or Cleanup()
    n = motion.num_frames
    if n < 2:
        raise ClipError(
            motion.source.file, f"has {n} frame{'' if n == 1 else 's'}; a clip needs at least 2"
        )
    check_frame_count(motion.source.file, n)
    if options.frames is not None:
        motion = _frame_range(motion, options.frames)
    figures = dict.fromkeys(CLEANUP_FIGURES, 0.0)
    motion, rest_figures = _drop_rest(motion, options.keep_rest_pose)
    figures.update(rest_figures)
    steps = jumps(motion)
    if options.keep_rest_pose and motion.rest_pose is not None:
        rest = motion.rest_pose  # kept: the jump into or out of a rest pose is not trimmed either
        steps = steps[~(rest[steps] | rest[steps + 1])]
    motion, trimmed = _trim_jumps(motion, steps)
    figures["frames_trimmed"] = float(trimmed)
    motion, repaired = repair_bones(motion)
    figures["repaired_bone_frames"] = float(repaired)
    inner = jumps(motion)
    figures["discontinuities"] = float(inner.size)
    if inner.size:
        figures["discontinuity_frame"] = float(motion.first_frame + inner[0])
    root = _with_hipmid(motion)["hipmid"]
    check_root_speed(motion.source.file, root, motion.dt, "the root", motion.first_frame)
    return dataclasses.replace(motion, rest_pose=None), figures
