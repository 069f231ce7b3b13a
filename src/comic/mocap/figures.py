"""The figures of a retargeted clip against its scaled source: keypoint and bone
direction errors, foot penetration, sliding and contact, joint-limit time, joint speeds.

`comic.mocap.report` holds the bounds these figures are checked against.
"""

from __future__ import annotations

import mujoco
import numpy as np

from comic.mocap import rotations as rot
from comic.mocap.ik import FrameTargets, IKConfig, Solver, report_bones
from comic.mocap.rig import CONTACT_HEIGHT, HIPMID, Rig, angle, hipmid, lowest_points
from comic.mocap.source import SourceMotion


def limit_pressure(
    rig: Rig, targets: list[FrameTargets], qpos: np.ndarray, cfg: IKConfig
) -> np.ndarray:
    """[T, 56] joints held at a limit in each frame of qpos [T, nq]: at a bound of `jnt_range`
    while the unconstrained Gauss–Newton step towards `targets` points beyond it (the source asks
    for more than the joint allows). A joint merely resting at a bound (the clavicles' rest angle
    is one) does not count."""
    solver = Solver(rig, cfg)
    lo, hi = rig.joint_range.T
    reg = cfg.weights.damping * np.eye(solver.nv)
    out = np.zeros((len(qpos), len(lo)), bool)
    for t, (q, tgt) in enumerate(zip(qpos, targets, strict=True)):
        solver.forward(q)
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
    it has); foot_penetration_{max,mean}_cm, foot_sliding_cm_per_step, foot_contact_fraction: see
    `foot_figures`; joint_limit_frames: fraction of frames with a joint held at a limit (`pressed`
    [T, 56], from `limit_pressure`; default: any joint at a bound); joint_limit_fraction: of (frame,
    joint) pairs; joint_at_bound_frames: frames with any joint at a bound, pressed or resting;
    joint_speed_max_rad_s: fastest joint change between frames (a jump shows here).
    """
    m, d = rig.body.model, mujoco.MjData(rig.body.model)
    kp = dict(motion.keypoints)
    kp[HIPMID] = hipmid(kp)
    bones = [b for b in report_bones(motion) if b[0] in kp and b[1] in kp]
    n = len(qpos)
    kerr: list[list[float]] = []
    berr: list[list[float]] = []
    ferr: list[float] = []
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
        berr.append([angle(pos[c] - pos[p], kp[c][t] - kp[p][t]) for p, c in bones])
        for f in rig.foot_offset:
            if f in motion.orientations:
                cur = d.xmat[rig.foot_body[f]].reshape(3, 3) @ rig.foot_offset[f]
                tgt = rot.quat_to_mat(motion.orientations[f][t])
                ferr.append(float(np.linalg.norm(rot.rotvec_from_mat(cur @ tgt.T))))
    at_limit = (np.abs(qpos[:, 7:] - lo) < 1e-6) | (np.abs(qpos[:, 7:] - hi) < 1e-6)
    pressed = at_limit if pressed is None else pressed
    out = {
        "frames": float(n),
        "keypoint_error_cm": 100 * float(np.mean(np.concatenate(kerr))),
        "bone_direction_error_deg": float(np.degrees(np.mean(np.concatenate(berr)))),
        **foot_figures(rig, qpos),
        "joint_limit_frames": float(np.mean(pressed.any(axis=1))),
        "joint_limit_fraction": float(np.mean(pressed)),
        "joint_at_bound_frames": float(np.mean(at_limit.any(axis=1))),
        "joint_speed_max_rad_s": float(np.abs(np.diff(qpos[:, 7:], axis=0)).max() / motion.dt),
    }
    if ferr:
        out["foot_orientation_error_deg"] = float(np.degrees(np.mean(ferr)))
    return out


def foot_figures(rig: Rig, qpos: np.ndarray) -> dict[str, float]:
    """Foot penetration (deepest and mean depth of each foot's lowest point below the floor), foot
    sliding (mean horizontal slip per frame of that point while the foot is below `CONTACT_HEIGHT`
    in both frames) and foot contact (the fraction of (foot, step) pairs that are) of qpos [T, nq]."""
    m, d = rig.body.model, mujoco.MjData(rig.body.model)
    n = len(qpos)
    lows: dict[str, list[tuple[float, int, np.ndarray, np.ndarray]]] = {
        f: [] for f in rig.foot_geoms
    }
    for t in range(n):
        d.qpos[:] = qpos[t]
        mujoco.mj_kinematics(m, d)
        for f, geoms in rig.foot_geoms.items():
            p, z = lowest_points(m, d, geoms)
            g = int(np.argmin(z))
            b = m.geom_bodyid[geoms[g]]
            local = d.xmat[b].reshape(3, 3).T @ (p[g] - d.xpos[b])
            lows[f].append((z[g], b, local, p[g]))
    slide, pen = [], []
    for rows in lows.values():
        pen += [max(0.0, -z) for z, *_ in rows]
        for t in range(n - 1):
            z0, b, local, p0 = rows[t]
            if z0 < CONTACT_HEIGHT and rows[t + 1][0] < CONTACT_HEIGHT:
                # the same material point one frame later
                d.qpos[:] = qpos[t + 1]
                mujoco.mj_kinematics(m, d)
                p1 = d.xpos[b] + d.xmat[b].reshape(3, 3) @ local
                slide.append(np.linalg.norm((p1 - p0)[:2]))
    return {
        "foot_penetration_max_cm": 100 * float(np.max(pen)),
        "foot_penetration_mean_cm": 100 * float(np.mean(pen)),
        "foot_sliding_cm_per_step": 100 * float(np.mean(slide)) if slide else 0.0,
        "foot_contact_fraction": len(slide) / (2 * max(n - 1, 1)),
    }
