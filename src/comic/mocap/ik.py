"""Per-frame inverse kinematics of the CMU body towards a source motion's targets.

Each frame is solved by damped Gauss–Newton on MuJoCo Jacobians (`Solver`): hip-midpoint position,
pelvis and foot orientations, bone directions, a floor penalty on every geom, pins that keep planted
feet from sliding, weak pulls towards a neutral pose, an evenly bent spine and the previous frame;
joints stay inside their limits (active set). `solve_frames` runs it over a clip, warm-started frame
to frame, restarts badly matched arms from a joint grid and bridges IK branch switches of the arms
and feet (`_bridge_arm_jumps`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from comic.mocap import rotations as rot
from comic.mocap.rig import (
    CONTACT_HEIGHT,
    FEET,
    HIPMID,
    Rig,
    angle,
    hipmid,
    lowest_points,
    orthonormal,
)
from comic.mocap.rotations import unit
from comic.mocap.source import SourceMotion

REPORT_BONES = (
    (HIPMID, "chest"), ("chest", "head"),
    ("lhip", "lknee"), ("lknee", "lankle"), ("rhip", "rknee"), ("rknee", "rankle"),
    ("lshoulder", "lelbow"), ("lelbow", "lwrist"), ("rshoulder", "relbow"), ("relbow", "rwrist"),
    ("rhip", "lhip"), ("rshoulder", "lshoulder"),
)  # fmt: skip
"""Bones whose direction error is reported: spine, neck, legs, arms, hip and shoulder lines. The
feet are judged by orientation when the source has foot orientations, else by ankle→toe."""


FOOT_BONES = (("lankle", "ltoe"), ("rankle", "rtoe"))


CLAVICLE_BONES = (("chest", "lshoulder"), ("chest", "rshoulder"))
"""Also solved for, so the shoulders stay level with the chest, but not reported: where a source's
'chest' sits relative to its shoulders varies more between skeletons than the limbs do."""


ARM_RESTART = math.radians(15.0)
"""An arm bone this far off its source direction after a frame's solve triggers a restart."""


@dataclass(frozen=True)
class IKWeights:
    """Weights of the least-squares terms (residual units: metres, radians, unit-vector difference)."""

    root: float = 10.0
    """Hip-midpoint position."""
    pelvis: float = 2.0
    """Pelvis orientation (when the source has it)."""
    bone: float = 3.0
    """Each bone direction of `REPORT_BONES`."""
    foot_bone: float = 1.0
    """Each of `FOOT_BONES`, for sources without foot orientations (weaker: a foot direction beyond
    the ankle's reach would otherwise twist the hip and straighten the knee to point the foot)."""
    clavicle: float = 1.0
    """Each of `CLAVICLE_BONES` (weaker: the CMU clavicles barely move, and sources differ in where
    their 'chest' sits relative to the shoulders)."""
    foot: float = 2.0
    """Foot orientation (when the source has it)."""
    floor: float = 30.0
    """Depth of any geom below the floor."""
    pin: float = 30.0
    """Horizontal slip of a foot's contact point while it stays in contact."""
    neutral: float = 0.03
    """Pull of constrained joints towards the neutral pose (resolves spine / twist redundancy)."""
    neutral_free: float = 1.0
    """Pull of `NO_SOURCE_JOINTS` towards the neutral pose."""
    spine: float = 1.0
    """Difference between neighbouring `SPINE` joints about the same axis."""
    temporal: float = 0.1
    """Change of each joint angle from the previous frame."""
    temporal_free: float = 3.0
    """... of `NO_SOURCE_JOINTS` (hands and toes move only to keep off the floor: smoothly)."""
    damping: float = 1e-3
    """Levenberg–Marquardt damping of each step."""


@dataclass(frozen=True)
class IKConfig:
    """How each frame is solved."""

    weights: IKWeights = IKWeights()
    first_iterations: int = 80
    """Gauss–Newton iterations for the first frame (solved from the neutral pose)."""
    iterations: int = 12
    """At most this many iterations per later frame (warm-started from the previous frame)."""
    tolerance: float = 1e-3
    """Stop when the largest step component is below this (radians / metres)."""

    def __post_init__(self):
        if self.first_iterations < 1 or self.iterations < 1 or self.tolerance <= 0:
            raise ValueError(f"iterations must be >= 1 and tolerance > 0, got {self}")


@dataclass(frozen=True)
class FrameTargets:
    """What one frame is solved towards (all world frame)."""

    hipmid: np.ndarray
    """[3] hip-midpoint position (scaled)."""
    directions: dict[tuple[str, str], np.ndarray]
    """(parent, child) → [3] unit source bone direction."""
    pelvis: np.ndarray | None
    """[3, 3] canonical pelvis frame, or None."""
    feet: dict[str, np.ndarray]
    """'lfoot' / 'rfoot' → [3, 3] canonical sole frame (absent when the source has none)."""
    clearance: tuple[float, float] = (0.0, 0.0)
    """Least height of the lowest point of the left / right foot (the scaled source's swing height:
    the CMU foot is longer, so without this its toes skim the floor where the source's clear it)."""
    pins: tuple[tuple[int, np.ndarray, np.ndarray], ...] = ()
    """(body id, point [3] in that body's frame, world [2] x-y it must stay at): contact points of
    feet that stay in contact from the previous frame (no sliding)."""
    previous: np.ndarray | None = None
    """[56] the previous frame's joint angles: kept close, so the pose never jumps between IK
    branches (an arm restart is taken only where the better fit outweighs the jump)."""


def report_bones(motion: SourceMotion) -> tuple[tuple[str, str], ...]:
    """`REPORT_BONES`, plus the foot bones where the source has no foot orientation."""
    bones = list(REPORT_BONES)
    for (p, c), foot in zip(FOOT_BONES, FEET, strict=True):
        if foot not in motion.orientations and c in motion.keypoints:
            bones.append((p, c))
    return tuple((p, c) for p, c in bones if c in motion.keypoints or c == HIPMID)


def frame_targets(
    motion: SourceMotion, scaled: dict[str, np.ndarray], clearance: np.ndarray | None = None
) -> list[FrameTargets]:
    """Per-frame IK targets of a resampled source, its scaled keypoints and foot clearance [T, 2]."""
    clearance = np.zeros((motion.num_frames, 2)) if clearance is None else clearance
    kp = dict(motion.keypoints)
    kp[HIPMID] = hipmid(kp)
    bones = [b for b in report_bones(motion) + CLAVICLE_BONES if b[0] in kp and b[1] in kp]
    dirs = {b: unit(kp[b[1]] - kp[b[0]]) for b in bones}
    pelvis = motion.orientations.get("pelvis")
    pelvis_m = rot.quat_to_mat(pelvis) if pelvis is not None else None
    feet = {
        f: rot.quat_to_mat(q) for f, q in motion.orientations.items() if f in ("lfoot", "rfoot")
    }
    return [
        FrameTargets(
            hipmid=scaled[HIPMID][t],
            directions={b: d[t] for b, d in dirs.items()},
            pelvis=None if pelvis_m is None else pelvis_m[t],
            feet={f: m[t] for f, m in feet.items()},
            clearance=(float(clearance[t, 0]), float(clearance[t, 1])),
        )
        for t in range(motion.num_frames)
    ]


class Solver:
    """Damped Gauss–Newton on one MjData; holds scratch buffers (the only stateful piece here)."""

    def __init__(self, rig: Rig, cfg: IKConfig):
        self.rig, self.cfg = rig, cfg
        self.m = rig.body.model
        self.d = mujoco.MjData(self.m)
        self.nv = self.m.nv
        self.jacp = np.zeros((3, self.nv))
        self.jacr = np.zeros((3, self.nv))
        self.foot_rows = {f: np.searchsorted(rig.geom_ids, g) for f, g in rig.foot_geoms.items()}
        """Foot → positions of its geoms in `Rig.geom_ids`."""
        self.stuck = {"l": False, "r": False}
        """Per arm: a restart failed and the arm has not matched its source since."""
        w = cfg.weights
        wn = np.where(rig.neutral_weight > 0, w.neutral_free, w.neutral)
        self.neutral_w = np.sqrt(wn)
        self.temporal_w = np.sqrt(np.where(rig.neutral_weight > 0, w.temporal_free, w.temporal))

    def forward(self, q: np.ndarray) -> None:
        self.d.qpos[:] = q
        mujoco.mj_kinematics(self.m, self.d)
        mujoco.mj_comPos(self.m, self.d)

    def _point_jac(self, point: np.ndarray, body: int) -> np.ndarray:
        mujoco.mj_jac(self.m, self.d, self.jacp, None, point, body)
        return self.jacp.copy()

    def _rot_jac(self, body: int) -> np.ndarray:
        mujoco.mj_jacBody(self.m, self.d, None, self.jacr, body)
        return self.jacr.copy()

    def keypoints(self) -> dict[str, tuple[np.ndarray, int]]:
        """Current world keypoints: name → (position [3], body id)."""
        rig, d = self.rig, self.d
        out = {}
        for i, k in enumerate(rig.keypoint_names):
            b = rig.keypoint_body[i]
            out[k] = (d.xpos[b] + d.xmat[b].reshape(3, 3) @ rig.keypoint_local[i], b)
        return out

    def residuals(self, tgt: FrameTargets) -> tuple[np.ndarray, np.ndarray]:
        """Stacked weighted residuals [R] and their Jacobian [R, nv] at the current state."""
        w, rig, d = self.cfg.weights, self.rig, self.d
        res, jac = [], []
        kps = self.keypoints()
        pj = {k: self._point_jac(p, b) for k, (p, b) in kps.items()}
        pos = {k: p for k, (p, _) in kps.items()}
        pos[HIPMID] = (pos["lhip"] + pos["rhip"]) / 2
        pj[HIPMID] = (pj["lhip"] + pj["rhip"]) / 2
        res.append(w.root * (pos[HIPMID] - tgt.hipmid))
        jac.append(w.root * pj[HIPMID])
        for (p, c), u_src in tgt.directions.items():
            v = pos[c] - pos[p]
            n = np.linalg.norm(v)
            u = v / n
            wb = (
                w.clavicle
                if (p, c) in CLAVICLE_BONES
                else w.foot_bone
                if (p, c) in FOOT_BONES
                else w.bone
            )
            res.append(wb * (u - u_src))
            jac.append(wb * ((np.eye(3) - np.outer(u, u)) / n) @ (pj[c] - pj[p]))
        frames = []
        if tgt.pelvis is not None:
            frames.append((rig.body.root_id, rig.pelvis_offset, tgt.pelvis, w.pelvis))
        for f, target in tgt.feet.items():
            frames.append((rig.foot_body[f], rig.foot_offset[f], target, w.foot))
        for b, offset, target, wt in frames:
            cur = d.xmat[b].reshape(3, 3) @ offset
            res.append(wt * rot.rotvec_from_mat(cur @ target.T))
            jac.append(wt * self._rot_jac(b))
        for b, local, xy in tgt.pins:
            p = d.xpos[b] + d.xmat[b].reshape(3, 3) @ local
            res.append(w.pin * (p[:2] - xy))
            jac.append(w.pin * self._point_jac(p, b)[:2])
        low, z = lowest_points(self.m, d, rig.geom_ids)
        for g in np.flatnonzero(z < 0):
            res.append(w.floor * z[g : g + 1])
            jac.append(w.floor * self._point_jac(low[g], self.m.geom_bodyid[rig.geom_ids[g]])[2:])
        for f, height in zip(FEET, tgt.clearance, strict=True):
            if height > 0:
                on = self.foot_rows[f]
                g = on[int(np.argmin(z[on]))]
                if z[g] < height:
                    body = self.m.geom_bodyid[rig.geom_ids[g]]
                    res.append(w.floor * (z[g : g + 1] - height))
                    jac.append(w.floor * self._point_jac(low[g], body)[2:])
        q = d.qpos[7:]
        res.append(self.neutral_w * (q - rig.neutral[7:]))
        jn = np.zeros((len(q), self.nv))
        jn[np.arange(len(q)), 6 + np.arange(len(q))] = self.neutral_w
        jac.append(jn)
        a, b = rig.spine_pairs.T
        ws = np.sqrt(w.spine)
        res.append(ws * (q[a] - q[b]))
        js = np.zeros((len(a), self.nv))
        js[np.arange(len(a)), 6 + a] = ws
        js[np.arange(len(a)), 6 + b] = -ws
        jac.append(js)
        if tgt.previous is not None:
            wq = self.temporal_w
            res.append(wq * (q - tgt.previous))
            jt = np.zeros((len(q), self.nv))
            jt[np.arange(len(q)), 6 + np.arange(len(q))] = wq
            jac.append(jt)
        return np.concatenate(res), np.concatenate(jac)

    def cost(self, q: np.ndarray, tgt: FrameTargets) -> float:
        """Weighted sum of squared residuals at q."""
        self.forward(q)
        r, _ = self.residuals(tgt)
        return float(r @ r)

    def arm_errors(self, q: np.ndarray, tgt: FrameTargets) -> dict[str, float]:
        """'l' / 'r' → largest angle (radians) between a CMU and a target arm bone direction at q."""
        self.forward(q)
        pos = {k: p for k, (p, _) in self.keypoints().items()}
        out = {}
        for side in "lr":
            bones = [(f"{side}shoulder", f"{side}elbow"), (f"{side}elbow", f"{side}wrist")]
            out[side] = max(
                (angle(pos[c] - pos[p], tgt.directions[(p, c)]) for p, c in bones if (p, c) in
                 tgt.directions),
                default=0.0,
            )  # fmt: skip
        return out

    def restart_arms(self, q: np.ndarray, tgt: FrameTargets, iterations: int) -> np.ndarray:
        """q, or a re-solve with a badly matched arm restarted from the best point of its grid.

        An arm a restart could not fix (its pose is out of the joints' reach) is not restarted
        again until it has once matched its source, which keeps reachability limits cheap.
        """
        errors = self.arm_errors(q, tgt)
        for side, e in errors.items():
            self.stuck[side] &= e > ARM_RESTART
        bad = [s for s, e in errors.items() if e > ARM_RESTART and not self.stuck[s]]
        best, best_cost = q, None
        for side in bad:
            bones = [(f"{side}shoulder", f"{side}elbow"), (f"{side}elbow", f"{side}wrist")]
            if not all(b in tgt.directions for b in bones):
                continue
            joints, grid = self.rig.arm_seeds[side]
            trial = best.copy()
            trial[7 + joints] = grid[self._best_arm_point(trial, joints, grid, tgt, bones)]
            trial = self.solve(trial, tgt, 2 * iterations)
            best_cost = self.cost(best, tgt) if best_cost is None else best_cost
            c = self.cost(trial, tgt)
            if c < best_cost:
                best, best_cost = trial, c
            self.stuck[side] = self.arm_errors(best, tgt)[side] > ARM_RESTART
        return best

    def _best_arm_point(self, q, joints, grid, tgt, bones) -> int:
        """Index of the grid point whose worst arm bone direction error is least (others held)."""
        rig, d = self.rig, self.d
        ids = [rig.index(k) for k in (bones[0][0], bones[0][1], bones[1][1])]
        worst = np.empty(len(grid))
        d.qpos[:] = q
        for i, angles in enumerate(grid):
            d.qpos[7 + joints] = angles
            mujoco.mj_kinematics(self.m, d)
            p = [d.xpos[rig.keypoint_body[k]] + d.xmat[rig.keypoint_body[k]].reshape(3, 3)
                 @ rig.keypoint_local[k] for k in ids]  # fmt: skip
            upper, fore = p[1] - p[0], p[2] - p[1]
            worst[i] = min(
                upper @ tgt.directions[bones[0]] / math.sqrt(upper @ upper),
                fore @ tgt.directions[bones[1]] / math.sqrt(fore @ fore),
            )
        return int(np.argmax(worst))

    def solve(self, q0: np.ndarray, tgt: FrameTargets, iterations: int) -> np.ndarray:
        """qpos [nq] after at most `iterations` damped Gauss–Newton steps from q0, inside limits."""
        q = q0.copy()
        lo, hi = self.rig.joint_range.T
        reg = self.cfg.weights.damping * np.eye(self.nv)
        for _ in range(iterations):
            self.forward(q)
            r, j = self.residuals(tgt)
            h, g = j.T @ j + reg, -j.T @ r
            free = np.ones(self.nv, bool)
            # Active set: a joint at a limit whose step points outward is held there and the step
            # re-solved without it; clamping alone lets the other joints stall in a poor pose.
            for _ in range(4):
                dq = np.zeros(self.nv)
                dq[free] = np.linalg.solve(h[np.ix_(free, free)], g[free])
                out = ((q[7:] <= lo + 1e-9) & (dq[6:] < 0)) | ((q[7:] >= hi - 1e-9) & (dq[6:] > 0))
                if not (out & free[6:]).any():
                    break
                free[6:] &= ~out
            mujoco.mj_integratePos(self.m, q, dq, 1.0)
            q[7:] = np.clip(q[7:], lo, hi)
            if np.abs(dq).max() < self.cfg.tolerance:
                break
        return q


def initial_pose(rig: Rig, tgt: FrameTargets) -> np.ndarray:
    """Neutral joints, root turned to the target pelvis frame (or its heading) and placed on it."""
    q = rig.neutral.copy()
    if tgt.pelvis is not None:
        pelvis = tgt.pelvis
    else:
        left = tgt.directions[("rhip", "lhip")]
        pelvis = orthonormal(np.cross(left, [0.0, 0.0, 1.0]), left)
    root = pelvis @ rig.pelvis_offset.T
    q[3:7] = rot.mat_to_quat(root)
    m, d = rig.body.model, mujoco.MjData(rig.body.model)
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    hip = [rig.keypoint_body[rig.index(k)] for k in ("lhip", "rhip")]
    q[:3] += tgt.hipmid - d.xpos[hip].mean(axis=0)
    return q


PROGRESS_FRAMES = 1000
"""Frames from which `solve_frames` shows its progress (several seconds of work a pass)."""


def solve_frames(
    rig: Rig,
    targets: list[FrameTargets],
    cfg: IKConfig,
    init: np.ndarray | None = None,
    planted: np.ndarray | None = None,
    desc: str | None = None,
) -> np.ndarray:
    """qpos [T, nq] of all frames (with `desc`, a progress bar of that name on a terminal's stderr
    for clips of `PROGRESS_FRAMES` or more).

    Without `init` each frame is warm-started from the one before (the first from `initial_pose`);
    with `init` [T, nq] from that. With `planted` [T, 2] (`foot_planted` of the source), a foot
    whose lowest point ended frame t-1 below `CONTACT_HEIGHT` and that the source keeps planted in
    frame t has that point held in place horizontally, so it does not slide on the floor.
    """
    solver = Solver(rig, cfg)
    out = np.empty((len(targets), rig.body.nq))
    q = init[0] if init is not None else initial_pose(rig, targets[0])
    q = solver.solve(q, targets[0], cfg.iterations if init is not None else cfg.first_iterations)
    out[0] = q = solver.restart_arms(q, targets[0], cfg.iterations)
    used = [targets[0]]
    from tqdm import tqdm

    shown = desc is not None and len(targets) >= PROGRESS_FRAMES
    for t in tqdm(
        range(1, len(targets)), desc, unit="frame", leave=False, disable=None if shown else True
    ):
        tgt = targets[t]
        if init is not None:
            q = init[t].copy()
        else:
            q = q.copy()
            q[:3] += tgt.hipmid - targets[t - 1].hipmid
        if planted is not None:
            points = [_contact_point(rig, solver.d, out[t - 1], f) for f in FEET]
            pins = tuple(
                (b, local, p[:2])
                for i, (b, local, p) in enumerate(points)
                if p[2] < CONTACT_HEIGHT and planted[t, i]
            )
            tgt = dataclasses.replace(tgt, pins=pins)
        tgt = dataclasses.replace(tgt, previous=out[t - 1, 7:])
        q = solver.solve(q, tgt, cfg.iterations)
        out[t] = q = solver.restart_arms(q, tgt, cfg.iterations)
        used.append(tgt)
    return _bridge_arm_jumps(solver, out, used, cfg)


BRANCH_JUMP = 0.5
"""An arm joint changing by more than this from one frame to the next (radians), and by more than
`BRANCH_RATIO` times the turn of the source's arm bones, has switched IK branch."""


BRANCH_RATIO = 3.0


BRANCH_MERGE = 0.2
"""Re-solving backwards stops once the arm's joints are this close to the old solution's."""


def _bridge_arm_jumps(
    solver: Solver, out: np.ndarray, targets: list[FrameTargets], cfg: IKConfig
) -> np.ndarray:
    """qpos [T, nq] with arm branch switches moved back to where the branches meet, if they do.

    Where an arm jumps at frame k, frames k-1, k-2, ... are solved again from the new branch,
    backwards, until it meets the old one; that segment is kept if its fit (temporal term left out)
    is no more than 20% worse, so the arm moves continuously instead of flipping in one frame;
    where the branches do not meet (or the old one is much better) the switch is `_blend`ed.
    """
    out = out.copy()
    for joints, bones in _limbs(solver.rig, targets[0]):
        for k in range(1, len(out)):
            if not _is_jump(out, targets, k, joints, bones):
                continue
            new = {k: out[k]}
            for u in range(k - 1, -1, -1):
                q = out[u].copy()
                q[joints] = new[u + 1][joints]
                tgt = dataclasses.replace(targets[u], previous=new[u + 1][7:])
                new[u] = solver.solve(q, tgt, 2 * cfg.iterations)
                if np.abs(new[u][joints] - out[u, joints]).max() < BRANCH_MERGE:
                    break
            frames = [u for u in new if u < k]
            fit = [dataclasses.replace(targets[u], previous=None) for u in frames]
            old = sum(solver.cost(out[u], f) for u, f in zip(frames, fit, strict=True))
            cand = sum(solver.cost(new[u], f) for u, f in zip(frames, fit, strict=True))
            if cand <= 1.2 * old:
                for u in frames:
                    out[u] = new[u]
            else:
                _blend(out, k, joints)
        for k in range(1, len(out)):  # a switch moved back to where the branches do not meet
            if _is_jump(out, targets, k, joints, bones):
                _blend(out, k, joints)
    return out


def _is_jump(
    qpos: np.ndarray, targets: list[FrameTargets], k: int, joints: np.ndarray, bones
) -> bool:
    """Whether qpos [T, nq] `joints` change by more than `BRANCH_JUMP` from frame k-1 to k, and by
    more than `BRANCH_RATIO` times the turn of the source `bones`: an IK branch switch."""
    jump = np.abs(qpos[k, joints] - qpos[k - 1, joints]).max()
    turn = max(
        (angle(targets[k].directions[b], targets[k - 1].directions[b]) for b in bones
         if b in targets[k].directions and b in targets[k - 1].directions),
        default=0.0,
    )  # fmt: skip
    return bool(jump > max(BRANCH_JUMP, BRANCH_RATIO * turn))


def _limbs(rig: Rig, tgt: FrameTargets) -> list[tuple[np.ndarray, list[tuple[str, str]]]]:
    """(qpos columns, the source bones they follow) of the limbs `_bridge_arm_jumps` watches: the
    arms, and the feet where they follow a bone (an ankle held at a limit by a foot direction beyond
    its reach can flip to the other limit in one frame)."""
    body = rig.body
    out = []
    for side in "lr":
        arm = [(f"{side}shoulder", f"{side}elbow"), (f"{side}elbow", f"{side}wrist")]
        out.append((7 + rig.arm_seeds[side][0], arm))
        foot = [(f"{side}knee", f"{side}ankle"), (f"{side}ankle", f"{side}toe")]
        if foot[1] in tgt.directions:
            cols = [7 + body.joint_index(f"{side}foot{ax}") for ax in ("rz", "rx")]
            out.append((np.array(cols), foot))
    return out


BLEND_FRAMES = 3
"""Frames on each side of an arm branch switch that cannot be bridged over which it is spread."""


def _blend(qpos: np.ndarray, k: int, columns: np.ndarray) -> None:
    """Spread the jump of `columns` between frames k-1 and k of qpos [T, nq] (in place) linearly
    over `BLEND_FRAMES` frames each side: the arm passes between branches at a bounded speed, at
    the cost of a few frames of larger direction error."""
    a, b = max(k - 1 - BLEND_FRAMES, 0), min(k + BLEND_FRAMES, len(qpos) - 1)
    u = ((np.arange(a, b + 1) - a) / max(b - a, 1))[:, None]
    qpos[a : b + 1, columns] = (1 - u) * qpos[a, columns] + u * qpos[b, columns]


def _contact_point(
    rig: Rig, d: mujoco.MjData, qpos: np.ndarray, foot: str
) -> tuple[int, np.ndarray, np.ndarray]:
    """Lowest point of a foot at `qpos`: (body id, point in the body frame [3], world point [3])."""
    m = rig.body.model
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    geoms = rig.foot_geoms[foot]
    p, z = lowest_points(m, d, geoms)
    g = int(np.argmin(z))
    b = int(m.geom_bodyid[geoms[g]])
    return b, d.xmat[b].reshape(3, 3).T @ (p[g] - d.xpos[b]), p[g]
