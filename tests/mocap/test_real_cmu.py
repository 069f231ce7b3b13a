"""The importers on real CMU files (tests/data/cmu: a BVH run, an ASF/AMC backflip): rest-pose frames,
the ground, joint speeds and the error report, against what the files are known to hold."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from comic.errors import ClipError
from comic.mocap import bvh as B
from comic.mocap import rig as RIG
from comic.mocap.asf_amc import import_asf_amc, read_amc, read_asf
from comic.mocap.cleanup import Cleanup, clean_source, rest_pose_frames
from comic.mocap.report import BOUNDS, out_of_bounds

CMU = Path(__file__).parents[1] / "data" / "cmu"
RUN = CMU / "09_01.bvh"
FLIP = (CMU / "backflip.asf", CMU / "backflip.amc")
JOINT_SPEED_BOUND = next(b.high for b in BOUNDS if b.key == "joint_speed_max_rad_s")


@pytest.fixture(scope="module")
def run(body2020):
    return B.import_bvh(RUN, body2020)


@pytest.fixture(scope="module")
def flip(body2020):
    return import_asf_amc(*FLIP, body2020)


def _keypoints(body, qpos: np.ndarray) -> dict[str, np.ndarray]:
    """The retargeter's keypoints of `body` at one pose qpos [nq]."""
    rig = RIG.make_rig(body)
    d = body.make_data()
    d.qpos[:] = qpos
    mujoco.mj_kinematics(body.model, d)
    return {
        k: d.xpos[b] + d.xmat[b].reshape(3, 3) @ rig.keypoint_local[i]
        for i, (k, b) in enumerate(zip(rig.keypoint_names, rig.keypoint_body, strict=True))
    }


def _bend(kp, a: str, b: str, c: str) -> float:
    """Degrees a joint at b is bent from straight (a-b-c in line: 0)."""
    u, v = kp[a] - kp[b], kp[c] - kp[b]
    return 180.0 - float(np.degrees(np.arccos(u @ v / np.linalg.norm(u) / np.linalg.norm(v))))


def test_bvh_first_line_is_the_only_rest_pose():
    bvh = B.parse_bvh(RUN)
    rot = [i for i, n in enumerate(B.channel_names(bvh)) if n.endswith("rotation")]
    rest = rest_pose_frames(bvh.frames[:, rot])
    assert rest[0] and not rest[1:].any()
    assert B.read_bvh(RUN).rest_pose.tolist() == rest.tolist()


def test_tpose_dropped_and_first_frame_runs(run, body2020):
    r = run.report
    assert r["source_frames"] == 149 and r["rest_frames_dropped"] == 1
    # 148 frames at 120 Hz span 1.225 s: 41 frames of 0.03 s.
    assert run.num_frames == 41
    kp = _keypoints(body2020, run.qpos[0])
    # A running pose, not a T-pose: knees and elbows bent, hands hanging well below the shoulders.
    assert max(_bend(kp, s + "hip", s + "knee", s + "ankle") for s in "lr") > 30
    assert min(_bend(kp, s + "shoulder", s + "elbow", s + "wrist") for s in "lr") > 45
    assert min(kp[s + "shoulder"][2] - kp[s + "wrist"][2] for s in "lr") > 0.25


def test_kept_tpose_snaps_and_is_out_of_bounds(body2020):
    kept = B.import_bvh(RUN, body2020, cleanup=Cleanup(keep_rest_pose=True))
    assert kept.num_frames == 42 and kept.report["rest_frames_dropped"] == 0
    kp = _keypoints(body2020, kept.qpos[0])
    assert max(_bend(kp, s + "hip", s + "knee", s + "ankle") for s in "lr") < 5  # straight legs
    # The snap from the T-pose into the run (the issue saw 61 rad/s): flagged.
    assert kept.report["joint_speed_max_rad_s"] > JOINT_SPEED_BOUND
    assert "joint_speed_max_rad_s" in [b.key for b in out_of_bounds(kept.report)]


@pytest.mark.parametrize("name", ["run", "flip"])
def test_soles_touch_the_floor(request, body2020, name):
    clip = request.getfixturevalue(name)
    _, feet = RIG.lowest_heights(RIG.make_rig(body2020), clip.qpos)  # [T, 2] lowest point per foot
    low = feet.min(axis=1)
    # Before: the T-pose set the ground and the soles never came closer than 4.3 cm to the floor.
    assert low.min() < 0.005 and feet.min(axis=0).max() < 0.005  # both feet touch down
    in_contact = float(np.mean(low < RIG.CONTACT_HEIGHT))
    # A run: one foot down about a third to two thirds of the time; the backflip stands, takes off,
    # turns in the air for ~0.6 s and lands.
    assert 0.3 < in_contact < 0.8, in_contact
    assert 0.15 < clip.report["foot_contact_fraction"] < 0.6


@pytest.mark.parametrize("name", ["run", "flip"])
def test_joint_speeds_and_report_within_bounds(request, name):
    clip = request.getfixturevalue(name)
    speed = np.abs(np.diff(clip.joints, axis=0)).max() / clip.dt
    assert speed == pytest.approx(clip.report["joint_speed_max_rad_s"])
    assert speed < JOINT_SPEED_BOUND
    assert out_of_bounds(clip.report) == [], clip.report
    assert clip.report["discontinuities"] == 0 and clip.report["rest_frames_inside"] == 0


def test_backflip_foot_dropouts_repaired(flip):
    motion = read_amc(FLIP[1], read_asf(FLIP[0]))

    def ankle_angles(m) -> np.ndarray:
        kp = m.keypoints
        out = []
        for s in "lr":
            u, v = kp[s + "knee"] - kp[s + "ankle"], kp[s + "toe"] - kp[s + "ankle"]
            cos = (u * v).sum(1) / np.linalg.norm(u, axis=1) / np.linalg.norm(v, axis=1)
            out.append(np.degrees(np.arccos(cos)))
        return np.stack(out, axis=1)

    before = ankle_angles(motion)
    # The file folds a foot onto its shin (under 30 degrees) or stretches it in line (over 165).
    assert before.min() < 30 and before.max() > 165
    cleaned, figures = clean_source(motion)
    after = ankle_angles(cleaned)
    assert figures["repaired_bone_frames"] > 0 and cleaned.num_frames == motion.num_frames
    assert np.mean((after < 45) | (after > 160)) < 0.01  # ankle angles a foot can take
    assert flip.report["repaired_bone_frames"] == figures["repaired_bone_frames"]


def _run_with(tmp_path: Path, edit) -> Path:
    """09_01.bvh with its frames changed by `edit(frames [T, C], rotation columns)`."""
    bvh = B.parse_bvh(RUN)
    rot = np.array([n.endswith("rotation") for n in B.channel_names(bvh)])
    frames = bvh.frames.copy()
    edit(frames, rot)
    path = tmp_path / "edited.bvh"
    B.write_bvh(path, B.Bvh(bvh.joints, bvh.frame_time, frames))
    return path


def test_tpose_in_the_middle_is_flagged(tmp_path, body2020):
    def tpose_at_75(frames, rot):
        frames[75, rot] = frames[0, rot]  # the file's own T-pose line, 0.6 s into the run

    clip = B.import_bvh(_run_with(tmp_path, tpose_at_75), body2020)
    r = clip.report
    assert r["rest_frames_dropped"] == 1 and r["rest_frames_inside"] == 1
    assert r["discontinuities"] == 2 and r["discontinuity_frame"] == 74  # into it and out of it
    flagged = {b.key for b in out_of_bounds(r)}
    assert {"rest_frames_inside", "discontinuities"} <= flagged


def test_jump_at_the_end_is_trimmed(tmp_path, body2020):
    def last_frame_elsewhere(frames, rot):
        frames[-1, rot] = frames[40, rot]  # the last line jumps back to a pose 0.9 s earlier

    clip = B.import_bvh(_run_with(tmp_path, last_frame_elsewhere), body2020)
    r = clip.report
    assert r["frames_trimmed"] == 1 and r["discontinuities"] == 0 and out_of_bounds(r) == []


def test_frame_range(body2020):
    clip = B.import_bvh(RUN, body2020, cleanup=Cleanup(frames=(30, 90)))
    # Frames 30..89: no T-pose among them; 60 frames at 120 Hz span 0.49 s: 17 frames of 0.03 s.
    assert clip.report["rest_frames_dropped"] == 0 and clip.num_frames == 17
    with pytest.raises(ClipError, match="keeps 1 of its 149 frames"):
        B.import_bvh(RUN, body2020, cleanup=Cleanup(frames=(148, None)))


def test_corrupt_value_names_file_frame_and_channel(tmp_path, body2020):
    def far_away(frames, rot):
        frames[5, 0] = 1e30  # Hips Xposition

    path = _run_with(tmp_path, far_away)
    # The file's unit is the CMU database's (1 / 0.45 inch): 1e30 of them is 5.6e28 m.
    with pytest.raises(ClipError, match=r"edited.bvh: frame 5: Hips Xposition = 5.64444e\+28 m is"):
        B.import_bvh(path, body2020)
