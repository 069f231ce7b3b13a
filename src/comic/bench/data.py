"""`comic bench data`: import and retarget the whole bundled `deepmimic` data set, no cache.

Times the DeepMimic parse + skeleton FK of all 15 files (in-process), then the full build the way
`load_dataset` does it (`retarget_files`, two worker processes, process start-up included), and
prints per clip: frames, seconds, the retarget report, and the source's own foot sliding on the
DeepMimic foot box (same measure as ours: slip per frame of the lowest sole corner while it is
below 2 cm in both frames), so the target's figure can be read against what the data starts with.
Columns: bone direction error (deg), keypoint error after scaling (cm), foot orientation error
(deg), max foot penetration (cm), foot sliding in contact (cm per 0.03 s frame), the source's own
sliding, fraction of frames with a joint at a limit, fastest joint change (rad/s), foot contact
(fraction of foot-steps in contact). The last printed line is a JSON object of named figures.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from typing import Any

import numpy as np

from comic.bench.common import print_figures

os.environ.setdefault("MUJOCO_GL", "egl")


def source_foot_sliding(motion, dt: float = 0.03) -> float:
    """cm per frame of the DeepMimic foot box's lowest sole corner while it touches the floor.

    motion: a `SourceMotion` from `comic.mocap.deepmimic.load_motion`, resampled to `dt` here.
    """
    from comic.mocap import deepmimic as D
    from comic.mocap import retarget as RT
    from comic.mocap import rotations as R
    from comic.mocap.rig import CONTACT_HEIGHT

    m = RT.resample(motion, dt)
    centre, size = D.load_skeleton().foot_box
    corners = np.array(
        [
            D.Y_UP_TO_Z_UP @ (centre + [sx * size[0], -0.5 * size[1], sz * size[2]])
            for sx in (-0.5, 0.5)
            for sz in (-0.5, 0.5)
        ]
    )  # [4, 3] in the ankle frame, our axes
    slips = []
    for side in "lr":
        rot = R.quat_to_mat(m.orientations[f"{side}foot"])
        pts = m.keypoints[f"{side}ankle"][:, None] + np.einsum("tij,kj->tki", rot, corners)
        z = pts[..., 2]
        for t in range(len(pts) - 1):
            k = int(np.argmin(z[t]))
            if z[t, k] < CONTACT_HEIGHT and z[t + 1].min() < CONTACT_HEIGHT:
                slips.append(np.linalg.norm(pts[t + 1, k, :2] - pts[t, k, :2]))
    return 100 * float(np.mean(slips)) if slips else 0.0


def bench_data(workers: int = 2) -> dict[str, Any]:
    """Import + retarget all DeepMimic clips from scratch; print per-clip lines; return figures."""
    from comic.body import load_body
    from comic.mocap import datasets as DS
    from comic.mocap import deepmimic as D
    from comic.mocap.report import out_of_bounds

    body = load_body("2020")
    files = DS.deepmimic_inputs()[:-1]
    start = time.perf_counter()
    motions = [D.load_motion(f) for f in files]
    import_s = time.perf_counter() - start

    start = time.perf_counter()
    built = DS.retarget_files(files, body, workers=workers)
    total_s = time.perf_counter() - start

    keys = (
        "bone_direction_error_deg",
        "keypoint_error_cm",
        "foot_orientation_error_deg",
        "foot_penetration_max_cm",
        "foot_sliding_cm_per_step",
        "joint_limit_frames",
    )
    print(
        f"{'clip':26s} {'frames':>6s} {'sec':>5s} {'bone°':>6s} {'kp cm':>6s} {'foot°':>6s} "
        f"{'pen cm':>6s} {'slide':>6s} {'src sl':>6s} {'limits':>6s} {'jspeed':>6s} {'contact':>7s}"
    )
    source_slide = []
    for motion, (clip, sec) in zip(motions, built, strict=True):
        r = clip.report
        source_slide.append(source_foot_sliding(motion))
        print(
            f"{clip.name:26s} {clip.num_frames:6d} {sec:5.2f} "
            + " ".join(f"{r.get(k, float('nan')):6.2f}" for k in keys[:5])
            + f" {source_slide[-1]:6.2f} {r['joint_limit_frames']:6.2f}"
            + f" {r['joint_speed_max_rad_s']:6.1f} {r['foot_contact_fraction']:7.2f}",
            flush=True,
        )
    frames = sum(c.num_frames for c, _ in built)
    reports = [c.report for c, _ in built]
    figures: dict[str, Any] = {
        "clips": len(built),
        "frames": frames,
        "workers": workers,
        "cpus": os.cpu_count(),
        "machine": platform.processor() or platform.machine(),
        "import_seconds": import_s,
        "total_seconds": total_s,
        "per_clip_seconds_median": statistics.median(s for _, s in built),
        "frames_per_second": frames / total_s,
    }
    for k in keys:
        figures[f"mean_{k}"] = float(np.mean([r[k] for r in reports if k in r]))
    figures["max_foot_penetration_max_cm"] = max(r["foot_penetration_max_cm"] for r in reports)
    figures["max_foot_sliding_cm_per_step"] = max(r["foot_sliding_cm_per_step"] for r in reports)
    figures["max_bone_direction_error_deg"] = max(r["bone_direction_error_deg"] for r in reports)
    figures["max_joint_speed_max_rad_s"] = max(r["joint_speed_max_rad_s"] for r in reports)
    figures["mean_source_foot_sliding_cm_per_step"] = float(np.mean(source_slide))
    figures["min_foot_contact_fraction"] = min(r["foot_contact_fraction"] for r in reports)
    figures["clips_out_of_bounds"] = sum(bool(out_of_bounds(r)) for r in reports)
    print(
        f"{len(built)} clips, {frames} frames: import {import_s:.2f} s, import + retarget "
        f"{total_s:.1f} s on {workers} workers ({frames / total_s:.0f} frames/s)",
        flush=True,
    )
    return figures


def main() -> None:
    """Entry point of `comic bench data`: print the figures, last line JSON."""
    import argparse

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--workers", type=int, default=2, help="processes retargeting side by side")
    print_figures(bench_data(p.parse_args().workers))


if __name__ == "__main__":
    main()
