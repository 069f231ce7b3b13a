"""Retargeting any `SourceMotion` onto the CMU humanoid by inverse kinematics.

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
   and branch switches are bridged backwards (`comic.mocap.ik`, on the body of `comic.mocap.rig`);
4. every frame is then moved vertically so the body's lowest point is as high above the floor as
   the source's support (`support_clearance`: 0 while standing, lying or crawling, > 0 in flight);
5. pass 2 solves again from pass 1 with swing feet kept clear of the floor (`foot_clearance`) and
   planted feet held where they touched down (`foot_planted`), so they do not slide;
6. the root is lifted wherever a geom still dips below the floor, and `figures.report_figures`
   measures the result against the scaled source.

Before all this, `cleanup.clean_source` removes what real capture files hold that is not motion
(rest poses, discontinuities at the ends, foot marker drop-outs). The ground is placed from the frames
where each keypoint is low and slow (`contact_heights`), not from the single lowest pose.

Keypoint meanings (what an importer must supply; see `comic.mocap.source.KEYPOINTS`): hips, knees,
ankles, shoulders, elbows, wrists are joint centres; 'chest' is the top of the spine at shoulder
height (base of the neck); 'head' the centre of the head; 'ltoe'/'rtoe' the ball of the foot. The body
is placed by the midpoint of the hips, so the source's 'pelvis' point is not used for position.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from comic.body import Body
from comic.errors import ClipError
from comic.mocap import rotations as rot
from comic.mocap.cleanup import Cleanup, clean_source
from comic.mocap.clip import FRAME_TIME, Clip, clip_from_states
from comic.mocap.figures import limit_pressure, report_figures
from comic.mocap.ik import IKConfig, frame_targets, solve_frames
from comic.mocap.limits import check_frame_count
from comic.mocap.rig import (
    CONTACT_HEIGHT,
    HIPMID,
    SCALE_TREE,
    Rig,
    hipmid,
    lift_out_of_floor,
    lowest_heights,
    make_rig,
)
from comic.mocap.rotations import unit
from comic.mocap.source import SourceMotion

RETARGET_VERSION = "2"
"""Bumped whenever retargeting output changes; part of the cache key of retargeted data sets."""


PIN_RELEASE = 0.04
"""A foot in contact stays pinned until the scaled source lifts it this far, metres."""


PIN_SPEED = 0.1
"""... or moves it this far horizontally in one frame, metres (touching down, pivoting)."""


def heading(motion: SourceMotion) -> np.ndarray:
    """[T] yaw of the pelvis: from its orientation when given, else from the hip line."""
    if "pelvis" in motion.orientations:
        return rot.yaw_of(rot.quat_to_mat(motion.orientations["pelvis"]))
    left = motion.keypoints["lhip"] - motion.keypoints["rhip"]
    return np.arctan2(left[:, 1], left[:, 0]) - np.pi / 2


def loop_repeats(motion: SourceMotion, seconds: float) -> int:
    """The cycles of a looping motion that last at least `seconds`."""
    if not (seconds > 0 and math.isfinite(seconds)):
        raise ValueError(f"loop seconds must be positive, got {seconds}")
    cycle = (motion.num_frames - 1) * motion.dt
    return max(1, math.ceil(seconds / cycle - 1e-9))


SEAM_BLEND_SECONDS = 0.2
"""Over this long after each seam of a tiled loop, the next cycle is blended into the last one."""


def tile(
    motion: SourceMotion, repeat: int, blend_seconds: float = SEAM_BLEND_SECONDS
) -> SourceMotion:
    """A looping motion repeated `repeat` times, each cycle carried on from where the last ended.

    Cycle i+1 is cycle i moved rigidly (yaw about z, horizontal shift) so that its first frame's
    hip midpoint and heading land on cycle i's last frame; its first frame (a duplicate of that last
    frame in a wrapping clip) is dropped. [T, 3] keypoints become [(T - 1) * repeat + 1, 3]. Where
    the file's last pose differs from its first, the seam is blended: the difference (per keypoint,
    and per orientation as a relative rotation) is added to the new cycle's first frames, fading
    linearly to nothing over `blend_seconds`, so the motion is continuous across the seam.
    """
    if repeat < 1:
        raise ValueError(f"repeat must be >= 1, got {repeat}")
    if repeat == 1:
        return motion
    if not motion.loop:
        raise ClipError(motion.source.file, f"{motion.name} does not loop; cannot repeat it")
    yaw = heading(motion)
    dyaw = yaw[-1] - yaw[0]
    hm = hipmid(motion.keypoints)
    c0 = hm[0] * [1, 1, 0]
    c1 = hm[-1] * [1, 1, 0]
    rz = rot.rot_z(dyaw)
    qz = rot.axis_angle_quat(np.array([0.0, 0.0, 1.0]), dyaw)
    n = motion.num_frames
    fade = np.clip(1.0 - np.arange(n) / max(blend_seconds / motion.dt, 1.0), 0.0, 1.0)
    kp = {k: [v] for k, v in motion.keypoints.items()}
    ori = {k: [v] for k, v in motion.orientations.items()}
    cur_k, cur_o = dict(motion.keypoints), dict(motion.orientations)
    for _ in range(repeat - 1):
        last_k, last_o = {k: v[-1] for k, v in cur_k.items()}, {k: v[-1] for k, v in cur_o.items()}
        cur_k = {k: (v - c0) @ rz.T + c1 for k, v in cur_k.items()}
        cur_o = {k: rot.quat_mul(qz, v) for k, v in cur_o.items()}
        for k, v in cur_k.items():
            kp[k].append((v + fade[:, None] * (last_k[k] - v[0]))[1:])
        for k, v in cur_o.items():
            delta = rot.quat_mul(last_o[k], rot.quat_conj(v[0]))
            ident = np.broadcast_to([1.0, 0.0, 0.0, 0.0], (n, 4))
            blend = rot.slerp(ident, np.broadcast_to(delta, (n, 4)), fade)
            ori[k].append(rot.quat_mul(blend, v)[1:])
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
    frames = int(math.floor(t_src[-1] / dt + 1e-6)) + 1
    check_frame_count(motion.source.file, frames, f"frames at {dt:g} s per frame")
    t_new = np.arange(frames) * dt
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
    kp[HIPMID] = hipmid(kp)
    s = leg_scale(motion, rig)
    hm = kp[HIPMID]
    start = hm[0] * [1, 1, 0]
    out = {HIPMID: start + s * (hm - start)}
    for child, parent in SCALE_TREE:
        if child in kp and parent in out:
            u = unit(kp[child] - kp[parent])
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


def retarget(
    motion: SourceMotion,
    body: Body,
    dt: float = FRAME_TIME,
    repeat: int = 1,
    config: IKConfig | None = None,
    cleanup: Cleanup | None = None,
    loop_seconds: float | None = None,
) -> Clip:
    """A clip of `body` that performs `motion`, at frame time `dt`, with `report` figures.

    The motion is first cleaned (`cleanup.clean_source`: frame range, rest poses, discontinuities,
    end bones; default `Cleanup()`). Looping motions may be repeated `repeat` times, or as many
    times as last `loop_seconds` (root travel and heading carried on, the seams blended: `tile`);
    the report then covers the seams. qvel comes from finite differences of the result.
    """
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt must be positive, got {dt}")
    cfg = config or IKConfig()
    rig = make_rig(body)
    source_frames = motion.num_frames
    motion, cleaned = clean_source(motion, cleanup)
    if loop_seconds is not None:
        repeat = loop_repeats(motion, loop_seconds)
    src = resample(tile(motion, repeat), dt)
    scaled = scale_keypoints(src, rig)
    # Pass 1 follows the scaled source. Scaling by leg length puts the body's lowest point at the
    # wrong height wherever something other than the legs carries it (lying, kneeling), so each
    # frame is then moved vertically to the source's clearance above the floor.
    q1 = solve_frames(rig, frame_targets(src, scaled), cfg, desc=f"{motion.name}: IK pass 1 of 2")
    body_low, _ = lowest_heights(rig, q1)
    drop = body_low - leg_scale(src, rig) * support_clearance(src)
    q1[:, 2] -= drop
    scaled = {k: v - drop[:, None] * [0.0, 0.0, 1.0] for k, v in scaled.items()}
    # Pass 2 solves again with contact points held where the feet touch the floor.
    scale = leg_scale(src, rig)
    clearance = np.minimum(scale * foot_clearance(src), CLEARANCE_MAX)
    targets = frame_targets(src, scaled, clearance)
    planted = foot_planted(src, scale)
    q2 = solve_frames(
        rig, targets, cfg, init=q1, planted=planted, desc=f"{motion.name}: IK pass 2 of 2"
    )
    pressed = limit_pressure(rig, targets, q2, cfg)
    qpos = lift_out_of_floor(rig, q2)
    report = report_figures(rig, src, scaled, qpos, pressed)
    report["source_frames"] = float(source_frames)
    report["loop_cycles"] = float(repeat)
    report.update(cleaned)
    return clip_from_states(body, motion.name, dt, qpos, None, motion.source, report)
