"""Retargeting: known motions of our own body come back, the acceptance figures on DeepMimic walk,
run and jump, the report's measures against hand-made faults, tiling, resampling, geometry."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest

from comic.errors import ClipError
from comic.mocap import deepmimic as D
from comic.mocap import ik as IK
from comic.mocap import retarget as RT
from comic.mocap import rig as RIG
from comic.mocap import rotations as R
from comic.mocap.clip import FRAME_TIME, Source, finite_difference_qvel
from comic.mocap.figures import report_figures
from comic.mocap.source import SourceMotion


def _body_motion(body, qpos, dt, rig_keypoints, rig_pelvis_frames, feet=True) -> SourceMotion:
    """A SourceMotion of `body` doing qpos [T, nq]: its own keypoints and canonical frames."""
    rig = RIG.make_rig(body)
    ori = {"pelvis": R.mat_to_quat(rig_pelvis_frames(body, qpos))}
    if feet:
        data = body.make_data()
        frames = {f: [] for f in RIG.FEET}
        for q in qpos:
            data.qpos[:] = q
            mujoco.mj_kinematics(body.model, data)
            for f in RIG.FEET:
                frames[f].append(data.xmat[rig.foot_body[f]].reshape(3, 3) @ rig.foot_offset[f])
        ori |= {f: R.mat_to_quat(np.array(v)) for f, v in frames.items()}
    src = Source(format="comic", file="own_body", clip_id="own_body")
    return SourceMotion(
        name="own", dt=dt, keypoints=rig_keypoints(body, qpos), source=src, orientations=ori
    )


@pytest.mark.parametrize("feet", [True, False])
@pytest.mark.parametrize("name", ["cmuv2019_001", "cmuv2019_002"])
def test_own_body_motion_comes_back(cmu_motions, rig_keypoints, rig_pelvis_frames, name, feet):
    m = cmu_motions[name]
    source = _body_motion(m.body, m.qpos, m.dt, rig_keypoints, rig_pelvis_frames, feet)
    clip = RT.retarget(source, m.body, dt=m.dt)
    assert clip.num_frames == len(m.qpos) and clip.dt == m.dt
    got, want = rig_keypoints(m.body, clip.qpos), source.keypoints
    dist = np.stack([np.linalg.norm(got[k] - want[k], axis=1) for k in want])
    horizontal = np.stack([np.linalg.norm((got[k] - want[k])[:, :2], axis=1) for k in want])
    # Measured: mean 0.9-1.3 cm, horizontal 0.3-1.1 cm, max 8.5 cm (a foot of cmuv2019_002, a clip
    # of lying on the floor, held where it touched down), bone directions 0.2-0.5 degrees.
    assert dist.mean() < 0.02 and horizontal.mean() < 0.015 and dist.max() < 0.10
    assert clip.report["bone_direction_error_deg"] < 1.0
    pelvis = np.einsum(
        "tij,tik->tjk", rig_pelvis_frames(m.body, clip.qpos), rig_pelvis_frames(m.body, m.qpos)
    )
    # Measured: mean 0.9 degrees, max 3.3 (the frame after a fast start, held back by the
    # frame-to-frame smoothness term).
    angle = np.degrees(np.linalg.norm(R.rotvec_from_mat(pelvis), axis=1))
    assert angle.mean() < 1.5 and angle.max() < 4.0


@pytest.fixture(scope="module")
def deepmimic_clips(body2020):
    return {s: RT.retarget(D.load_motion(D.motions_dir() / f"humanoid3d_{s}.txt"), body2020)
            for s in ("walk", "run", "jump")}  # fmt: skip


@pytest.mark.parametrize("stem", ["walk", "run", "jump"])
def test_acceptance_on_deepmimic(deepmimic_clips, body2020, stem):
    clip = deepmimic_clips[stem]
    r = clip.report
    # Measured: bone direction 2.1-2.7 degrees, penetration 0, sliding 0.02-0.9 cm per step.
    assert r["bone_direction_error_deg"] <= 5.0
    assert r["foot_penetration_max_cm"] <= 1.0
    assert r["foot_sliding_cm_per_step"] <= 2.0
    assert r["foot_contact_fraction"] > 0.05  # the feet do touch the floor
    lo, hi = body2020.model.jnt_range[1:].T
    assert ((clip.joints >= lo - 1e-9) & (clip.joints <= hi + 1e-9)).all()
    assert clip.qvel == pytest.approx(finite_difference_qvel(body2020, clip.qpos, clip.dt))
    assert clip.name == f"deepmimic_{stem}" and clip.dt == FRAME_TIME


def test_walk_travels_like_the_source(deepmimic_clips, body2020):
    clip = deepmimic_clips["walk"]
    source = RT.resample(D.load_motion(D.motions_dir() / "humanoid3d_walk.txt"), clip.dt)
    travel = clip.qpos[-1, :2] - clip.qpos[0, :2]
    src = source.keypoints["pelvis"][-1, :2] - source.keypoints["pelvis"][0, :2]
    scale = RT.leg_scale(source, RIG.make_rig(body2020))
    # Same direction, longer by the leg-length ratio.
    assert np.linalg.norm(travel - scale * src) < 0.05 * np.linalg.norm(scale * src)


# --- the report measures what it says --------------------------------------------------------------


def _report(body, clip, qpos):
    source = D.load_motion(D.motions_dir() / "humanoid3d_walk.txt")
    src = RT.resample(source, clip.dt)
    rig = RIG.make_rig(body)
    scaled = RT.scale_keypoints(src, rig)
    return report_figures(rig, src, scaled, qpos)


def test_report_sees_sinking_and_sliding(deepmimic_clips, body2020):
    clip = deepmimic_clips["walk"]
    base = _report(body2020, clip, clip.qpos)
    sunk = clip.qpos.copy()
    sunk[:, 2] -= 0.05
    r = _report(body2020, clip, sunk)
    assert r["foot_penetration_max_cm"] == pytest.approx(
        base["foot_penetration_max_cm"] + 5, abs=0.5
    )
    slid = clip.qpos.copy()
    slid[:, 0] += 0.03 * np.arange(len(slid))  # 3 cm more per frame, feet included
    r = _report(body2020, clip, slid)
    assert r["foot_sliding_cm_per_step"] > base["foot_sliding_cm_per_step"] + 1.5


def test_report_sees_a_bent_knee(deepmimic_clips, body2020):
    clip = deepmimic_clips["walk"]
    base = _report(body2020, clip, clip.qpos)
    bent = clip.qpos.copy()
    bent[:, 7 + body2020.joint_index("ltibiarx")] += 0.5
    r = _report(body2020, clip, bent)
    # One of 12 bones off by up to 0.5 rad (less where the knee limit clamps): mean rises ~1-2.4 deg.
    assert r["bone_direction_error_deg"] > base["bone_direction_error_deg"] + 0.8


# --- source preparation ---------------------------------------------------------------------------


def test_tile_carries_travel_and_heading():
    walk = D.load_motion(D.motions_dir() / "humanoid3d_walk.txt")
    two = RT.tile(walk, 2)
    n = walk.num_frames
    assert two.num_frames == 2 * n - 1
    hm = RIG.hipmid(walk.keypoints)
    hm2 = RIG.hipmid(two.keypoints)
    # the second cycle starts where the first ended...
    assert hm2[n - 1] == pytest.approx(hm[-1])
    # ...and travels as far again, turned by the cycle's change of heading
    yaw = RT.heading(walk)
    turn = R.rot_z(yaw[-1] - yaw[0])[:2, :2]
    step = (hm[-1] - hm[0])[:2]
    assert (hm2[-1] - hm2[n - 1])[:2] == pytest.approx(turn @ step, abs=1e-9)
    h2 = RT.heading(two)
    assert h2[-1] - h2[n - 1] == pytest.approx(yaw[-1] - yaw[0], abs=1e-6)


def test_repeat_needs_a_loop(body2020):
    kick = D.load_motion(D.motions_dir() / "humanoid3d_kick.txt")
    with pytest.raises(ClipError, match="does not loop"):
        RT.retarget(kick, body2020, repeat=2)


def test_resample_keeps_span_and_is_linear():
    walk = D.load_motion(D.motions_dir() / "humanoid3d_walk.txt")
    ramp = np.linspace(0.0, 1.0, walk.num_frames)[:, None] * np.ones(3)
    motion = dataclasses.replace(walk, keypoints={**walk.keypoints, "head": ramp})
    out = RT.resample(motion, 0.03)
    span = (walk.num_frames - 1) * walk.dt
    assert out.num_frames == math.floor(span / 0.03 + 1e-6) + 1 and out.dt == 0.03
    t = np.arange(out.num_frames) * 0.03
    assert out.keypoints["head"][:, 0] == pytest.approx(t / span)
    assert np.linalg.norm(out.orientations["pelvis"], axis=1) == pytest.approx(1.0)


def test_scaled_bones_have_cmu_lengths(body2020):
    rig = RIG.make_rig(body2020)
    walk = RT.resample(D.load_motion(D.motions_dir() / "humanoid3d_walk.txt"), 0.03)
    scaled = RT.scale_keypoints(walk, rig)
    for child, parent in RIG.SCALE_TREE:
        got = np.linalg.norm(scaled[child] - scaled[parent], axis=1)
        assert got == pytest.approx(rig.bone_length[(parent, child)])
    assert RT.leg_scale(walk, rig) == pytest.approx((0.486 + 0.499) / (0.4215 + 0.4099), abs=0.01)


# --- geometry -------------------------------------------------------------------------------------


def test_lowest_points_by_hand():
    xml = """<mujoco><worldbody>
      <geom type="sphere" size="0.1" pos="0 0 1"/>
      <geom type="capsule" size="0.05 0.2" pos="0 0 1" euler="0 90 0"/>
      <geom type="capsule" size="0.05 0.2" pos="0 0 1"/>
      <geom type="box" size="0.1 0.2 0.3" pos="0 0 1" euler="90 0 0"/>
      <geom type="ellipsoid" size="0.1 0.2 0.3" pos="0 0 1" euler="0 90 0"/>
    </worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    _, z = RIG.lowest_points(m, d, np.arange(m.ngeom))
    # sphere r 0.1; lying capsule r 0.05; standing capsule half 0.2 + r; box turned so its
    # half-size 0.2 is vertical; ellipsoid turned so its 0.1 semi-axis is vertical.
    assert z == pytest.approx([0.9, 0.95, 0.75, 0.8, 0.9])


def test_rig_frames_are_upright_at_a_standing_pose(body2020):
    rig = RIG.make_rig(body2020)
    source = RT.resample(D.load_motion(D.motions_dir() / "humanoid3d_walk.txt"), 0.03)
    first = IK.frame_targets(source, RT.scale_keypoints(source, rig))[0]
    q = IK.initial_pose(rig, first)
    data = body2020.make_data()
    data.qpos[:] = q
    mujoco.mj_kinematics(body2020.model, data)
    pelvis = data.xmat[body2020.root_id].reshape(3, 3) @ rig.pelvis_offset
    assert pelvis == pytest.approx(first.pelvis, abs=1e-9)
    up = data.xpos[rig.keypoint_body[rig.index("head")]] - data.xpos[body2020.root_id]
    assert up[2] > 0.5 * np.linalg.norm(up)


def test_repeated_walk_is_continuous(deepmimic_clips, body2020):
    one = deepmimic_clips["walk"]
    walk = D.load_motion(D.motions_dir() / "humanoid3d_walk.txt")
    two = RT.retarget(walk, body2020, repeat=2)
    span = 2 * (walk.num_frames - 1) * walk.dt
    assert two.num_frames == math.floor(span / FRAME_TIME + 1e-6) + 1
    travel_one = np.linalg.norm(one.qpos[-1, :2] - one.qpos[0, :2])
    travel_two = np.linalg.norm(two.qpos[-1, :2] - two.qpos[0, :2])
    assert travel_two == pytest.approx(2 * travel_one, rel=0.05)
    # Measured: at most 0.5 rad between frames (17 rad/s), where the source's own cycle wraps
    # with a 0.24 rad jump and a shoulder sits at its limit; no IK branch flips (those were 2.4 rad).
    assert two.report["joint_speed_max_rad_s"] < 20.0
    assert one.report["joint_speed_max_rad_s"] < 20.0


def test_legs_only_source(body2020):
    # The least a SourceMotion may carry: pelvis, hips, knees, ankles; no orientations.
    from comic.mocap.source import REQUIRED_KEYPOINTS

    walk = D.load_motion(D.motions_dir() / "humanoid3d_walk.txt")
    legs = dataclasses.replace(
        walk,
        keypoints={k: v for k, v in walk.keypoints.items() if k in REQUIRED_KEYPOINTS},
        orientations={},
    )
    r = RT.retarget(legs, body2020).report
    # Measured: legs 0.2 degrees off, sliding 0.8 cm per step, no penetration.
    assert r["bone_direction_error_deg"] < 1.0 and r["foot_penetration_max_cm"] < 0.01
    assert r["foot_sliding_cm_per_step"] < 2.0 and "foot_orientation_error_deg" not in r


@pytest.mark.parametrize("name", ["walk", "run"])
def test_tiled_seams_are_blended(name):
    """At each seam of a tiled cycle the keypoints move no faster than beside it (the source's
    last pose differs from its first: unblended, the seam step is 1.7-2.1x its neighbours)."""
    motion = D.load_motion(D.motions_dir() / f"humanoid3d_{name}.txt")
    n = motion.num_frames

    def seam_ratio(tiled: SourceMotion) -> float:
        kp = np.stack(list(tiled.keypoints.values()), axis=1)
        speed = np.linalg.norm(np.diff(kp, axis=0), axis=-1).max(axis=1)
        beside = np.r_[speed[n - 4 : n - 1], speed[n : n + 3]]
        return float(speed[n - 1] / np.median(beside))

    blended = RT.tile(motion, 3)
    assert blended.num_frames == 3 * (n - 1) + 1
    assert seam_ratio(blended) < 1.3
    assert seam_ratio(RT.tile(motion, 3, blend_seconds=1e-9)) > 1.5
    assert RT.loop_repeats(motion, 10.0) * (n - 1) * motion.dt >= 10.0


class _Terminal:
    """A stderr that says it is a terminal, holding what is written to it."""

    def __init__(self):
        self.text = ""

    def isatty(self):
        return True

    def write(self, s):
        self.text += s

    def flush(self):
        pass


def test_a_long_retarget_shows_its_progress_on_a_terminal(body2020, monkeypatch):
    """Each IK pass of a clip of PROGRESS_FRAMES frames or more draws a progress bar on stderr
    when stderr is a terminal (here the bound is lowered to 10 frames); the clip is the
    same as without it."""
    walk = D.load_motion(D.motions_dir() / "humanoid3d_walk.txt")
    quiet = RT.retarget(walk, body2020)
    shown = _Terminal()
    monkeypatch.setattr(IK, "PROGRESS_FRAMES", 10)
    monkeypatch.setattr("sys.stderr", shown)
    loud = RT.retarget(walk, body2020)
    assert "IK pass 1 of 2" in shown.text and "IK pass 2 of 2" in shown.text
    assert "frame" in shown.text
    np.testing.assert_array_equal(loud.qpos, quiet.qpos)
