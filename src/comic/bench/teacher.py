"""The imitation teacher alone, no learning, by its parameters (`comic bench teacher`).

Each teacher (`TrackingConfig` teacher_lookahead, teacher_kp, teacher_kd) drives the tracking task
on the bundled deepmimic clips: every clip once from its first frame (whole clips) and 32 episodes
from random starts, the figures of the learning benchmark (`comic.bench.learning.FIGURES`). The
open-loop teacher (1, 0, 0) is the baseline of the printed ratios.

    comic bench teacher                       # the default grid, about a minute on one core
    comic bench teacher --teachers 1,0,0 2,1,1
    comic bench teacher --trace deepmimic_walk_loop --data deepmimic_loops
    comic bench teacher --teachers 2,1,1 --hold-start-pose  # episodes start without the jolt

`--trace CLIP` follows the default teacher (2, 1, 1) on one clip from its first frame, step by
step until the episode ends: how far the root sags below the reference and how far it pitches and
rolls from it, the stance leg's knee (the lower foot's) against the reference, the force its
actuator gives and the most it could give at the reference angle (its gain times the angle's
distance from the joint's range limit, where the target saturates), and the body's contacts other
than the stance foot's with the floor.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from comic.bench.common import print_figures
from comic.bench.learning import FIGURES, teacher_figures
from comic.errors import UserError

GRID = ("1,0,0", "1,0.5,0", "2,0.5,0", "2,1,0", "2,0.5,1", "2,1,1", "2,1,2", "3,1,1")
"""lookahead,kp,kd of the default sweep; (2, 1, 1) is `TrackingConfig`'s default."""


def parse_teacher(text: str) -> dict[str, float]:
    """'lookahead,kp,kd' -> TrackingConfig fields; a clear error naming the bad value."""
    try:
        lookahead, kp, kd = text.split(",")
        fields = {
            "teacher_lookahead": int(lookahead),
            "teacher_kp": float(kp),
            "teacher_kd": float(kd),
        }
    except ValueError:
        raise UserError(f"--teachers {text!r}", "expected lookahead,kp,kd (e.g. 2,1,1)") from None
    return fields


def trace(clip: str, data: str, hold_start_pose: bool = False) -> dict[str, float]:
    """Print the teacher's episode on `clip` step by step (the module's docstring); returns the
    episode's length and the steps at which the stance knee gave more force than it could have
    given at the reference angle (so it could not have held that angle)."""
    import mujoco

    from comic.mocap.data import open_library
    from comic.mocap.rotations import quat_to_rotvec
    from comic.tasks.rewards import quat_diff
    from comic.tasks.tracking import TrackingConfig, TrackingTask
    from comic.tasks.tracking_entry import whole_clip_task

    config = TrackingConfig(
        num_envs=1, nthread=1, reference_action=True, hold_start_pose=hold_start_pose
    )
    task = whole_clip_task(TrackingTask(open_library(data, clip), config))
    m = task.tm.model
    d = mujoco.MjData(m)
    name = {m.actuator(k).name.split("/")[-1]: k for k in range(m.nu)}
    feet = [m.body(f"walker/{side}foot").id for side in "lr"]
    toes = [m.body(f"walker/{side}toes").id for side in "lr"]
    floor = {g for g in range(m.ngeom) if m.geom_bodyid[g] == 0}
    ts = task.reset(0)
    rows = []
    print(f"{clip}: step, root height - reference (cm), pitch and roll from the reference (deg), "
          "stance knee: angle / reference (deg), force (Nm), most at the reference angle (Nm); "
          "contacts besides the stance foot's")  # fmt: skip
    for step in range(task.ref.num_frames[task.clip_index[0]]):
        g = task.ref.offset[task.clip_index[0]] + task.time_step[0]
        ref = task.ref.qpos[g]
        d.qpos[:], d.qvel[:] = task.sim.qpos[0, : m.nq], task.sim.qvel[0, : m.nv]
        d.act[:] = task.sim.act[0]
        mujoco.mj_forward(m, d)
        err = np.degrees(quat_to_rotvec(quat_diff(ref[3:7], d.qpos[3:7])))
        leg = int(d.xpos[feet[1], 2] < d.xpos[feet[0], 2])  # the lower foot's
        side = "lr"[leg]
        k = name[f"{side}tibiarx"]
        j = m.actuator_trnid[k, 0]
        q, q_ref = d.qpos[m.jnt_qposadr[j]], ref[m.jnt_qposadr[j]]
        most = -m.actuator_biasprm[k, 1] * (q_ref - m.jnt_range[j, 0])
        stance = {feet[leg], toes[leg]}
        touching = set()
        for c in d.contact[: d.ncon]:
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            if {c.geom1, c.geom2} & floor and {b1, b2} & stance:
                continue
            touching.add("-".join(m.body(b).name.split("/")[-1] or "floor" for b in (b1, b2)))
        force = -d.actuator_force[k]
        rows.append((force, most))
        print(f"{step:4d} {100 * (d.qpos[2] - ref[2]):6.1f} {err[0]:6.1f} {err[2]:6.1f}   "
              f"{side} {np.degrees(q):5.1f} / {np.degrees(q_ref):5.1f} {force:6.0f} {most:6.0f}   "
              f"{' '.join(sorted(touching))}")  # fmt: skip
        ts = task.step(ts.obs["reference_action"])
        if ts.terminated[0] or ts.truncated[0]:
            break
    force, most = np.array(rows).T
    print(f"ended after {len(rows)} steps of {task.ref.num_frames[task.clip_index[0]]} frames")
    return {"steps": len(rows), "knee_beyond_reach_steps": int((force > most).sum())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--teachers", nargs="+", default=list(GRID), help="lookahead,kp,kd each")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--trace", metavar="CLIP", help="follow the default teacher on one clip")
    p.add_argument("--data", default="deepmimic", help="the data --trace takes its clip from")
    p.add_argument(
        "--hold-start-pose",
        action="store_true",
        help="start the episodes with the actuators holding the start pose (`WalkerConfig`)",
    )
    args = p.parse_args()
    if args.trace:
        print_figures(trace(args.trace, args.data, args.hold_start_pose))
        return
    held = {"hold_start_pose": True} if args.hold_start_pose else {}
    teachers: list[tuple[str, dict[str, Any]]] = [
        (t, parse_teacher(t) | held) for t in args.teachers
    ]
    print(f"{'teacher':>12} " + " ".join(f"{name:>24}" for name, _ in FIGURES))
    out: dict[str, float] = {}
    base = None
    for text, fields in teachers:
        figures = teacher_figures(args.seed, **fields)
        base = base or (figures if text == "1,0,0" else None)
        ratio = f"  x{figures[-1] / base[-1]:.2f} of open loop" if base else ""
        print(f"{text:>12} " + " ".join(f"{v:24.3f}" for v in figures) + ratio, flush=True)
        out |= {f"{text}/{name}": v for (name, _), v in zip(FIGURES, figures, strict=True)}
    print_figures(out)


if __name__ == "__main__":
    main()
