"""DeepMimic humanoid3d import: the real files in the pybullet wheel, the skeleton's proportions and
axis conventions against hand-worked frames, and bad files."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from comic.errors import ClipError
from comic.mocap import deepmimic as D
from comic.mocap import rotations as R

EXPECTED = {
    # file stem: (frames, keyframe duration, loops); counted from the files shipped in pybullet 3.2
    "walk": (39, 0.033332, True),
    "run": (25, 0.033332, True),
    "jump": (107, 0.016666, True),
    "kick": (47, 0.0333333, False),
    "getup_faceup": (227, 0.016666, False),
}


def _path(stem: str):
    return D.motions_dir() / f"humanoid3d_{stem}.txt"


def test_ships_fifteen_motions():
    names = [D.clip_name(p) for p in D.motion_files()]
    assert len(names) == 15 and "deepmimic_walk" in names and "deepmimic_getup_facedown" in names


@pytest.mark.parametrize("stem", sorted(EXPECTED))
def test_real_files_frames_dt_loop(stem):
    frames, dt, loop = EXPECTED[stem]
    raw = D.read_motion_file(_path(stem))
    assert raw.frames.shape == (frames, D.FRAME_SIZE - 1) and raw.loop is loop
    motion = D.load_motion(_path(stem))
    assert motion.name == f"deepmimic_{stem}" and motion.loop is loop
    assert motion.num_frames == frames and motion.dt == pytest.approx(dt, abs=1e-6)
    assert motion.source.format == "deepmimic" and motion.source.file == f"humanoid3d_{stem}.txt"


def test_mixed_durations_resampled_to_the_shortest():
    # humanoid3d_roll.txt has one keyframe of 0.032666 s among 0.016666 s ones.
    raw = D.read_motion_file(_path("roll"))
    assert len(np.unique(raw.durations[:-1])) == 2
    motion = D.load_motion(_path("roll"))
    total = raw.durations[:-1].sum()
    assert motion.dt == pytest.approx(0.016666)
    assert (motion.num_frames - 1) * motion.dt == pytest.approx(total, abs=motion.dt)


def test_proportions_at_pybullet_scale():
    kp = D.load_motion(_path("walk")).keypoints

    def length(a, b):
        return np.linalg.norm(kp[a] - kp[b], axis=1)

    # The task statement's figures: thigh 0.42, shin 0.41, upper arm 0.27, forearm 0.26, hips 0.17.
    for (a, b), want in {
        ("lhip", "lknee"): 0.42,
        ("rknee", "rankle"): 0.41,
        ("lshoulder", "lelbow"): 0.27,
        ("relbow", "rwrist"): 0.26,
        ("lhip", "rhip"): 0.17,
    }.items():
        got = length(a, b)
        assert np.ptp(got) < 1e-9 and got[0] == pytest.approx(want, abs=0.01)


def _frame(root=(0.0, 0.9, 0.0), root_rot=(1.0, 0.0, 0.0, 0.0), **joints) -> np.ndarray:
    """One [1, 43] frame: identity rotations except those given (quaternion wxyz or hinge angle)."""
    values = []
    for i, (link, size) in enumerate(D.FRAME_LAYOUT):
        if i == 0:
            values += list(root)
        elif i == 1:
            values += list(root_rot)
        elif link in joints:
            v = joints[link]
            values += list(v) if size == 4 else [v]
        else:
            values += [1.0, 0.0, 0.0, 0.0] if size == 4 else [0.0]
    return np.array([values])


def _source(frame: np.ndarray):
    src = D.Source(format="deepmimic", file="hand.txt", clip_id="hand")
    return D.source_motion(D.load_skeleton(), 0.1, np.repeat(frame, 2, axis=0), "hand", src, False)


def test_rest_pose_is_upright_facing_x_left_is_y():
    m = _source(_frame())
    kp = {k: v[0] for k, v in m.keypoints.items()}
    assert kp["pelvis"] == pytest.approx([0.0, 0.0, 0.9])
    # left hip at +y: 0.339548 * 0.25 from the URDF
    assert kp["lhip"] == pytest.approx([0.0, 0.339548 * 0.25, 0.9])
    # leg straight down: hip, knee (1.686184 below), ankle (1.63948 below), all * 0.25
    assert kp["lankle"] == pytest.approx([0.0, 0.0849, 0.9 - (1.686184 + 1.63948) * 0.25], abs=1e-4)
    assert kp["head"][2] > kp["chest"][2] > kp["pelvis"][2]
    assert kp["ltoe"][0] > kp["lankle"][0]  # toes point forward (+x)
    for q in m.orientations.values():
        assert q[0] == pytest.approx([1.0, 0.0, 0.0, 0.0])


def test_yaw_and_knee_conventions():
    # +90 degrees about DeepMimic's up axis (y) turns the character to face our +y (a left turn).
    yaw = R.axis_angle_quat(np.array([0.0, 1.0, 0.0]), math.pi / 2)
    m = _source(_frame(root_rot=tuple(yaw)))
    assert R.yaw_of(R.quat_to_mat(m.orientations["pelvis"]))[0] == pytest.approx(math.pi / 2)
    assert m.keypoints["ltoe"][0, 1] > m.keypoints["lankle"][0, 1]
    # Knee angles are negative when bent (URDF limit [-3.14, 0]); the shin swings backwards.
    bent = _source(_frame(left_knee=-1.0)).keypoints
    shin = bent["lankle"][0] - bent["lknee"][0]
    assert shin[0] == pytest.approx(-math.sin(1.0) * 1.63948 * 0.25, abs=1e-6)
    assert shin[2] == pytest.approx(-math.cos(1.0) * 1.63948 * 0.25, abs=1e-6)


# --- bad input -----------------------------------------------------------------------------------


@pytest.fixture()
def walk_json() -> dict:
    return json.loads(_path("walk").read_text())


def _write(tmp_path, data, name="bad.txt"):
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else json.dumps(data))
    return p


def _raises(path, match):
    return pytest.raises(ClipError, match=rf"{path.name}.*{match}")


def test_missing_file(tmp_path):
    with _raises(tmp_path / "none.txt", "cannot read"):
        D.load_motion(tmp_path / "none.txt")


def test_truncated_file(tmp_path):
    p = _write(tmp_path, _path("walk").read_text()[:5000])
    with _raises(p, "truncated or corrupt"):
        D.load_motion(p)


def test_nan_frame(tmp_path, walk_json):
    walk_json["Frames"][7][12] = float("nan")
    p = _write(tmp_path, walk_json)  # json writes NaN, which Python's reader accepts
    with _raises(p, r"NaN/inf in frames \[7\]"):
        D.load_motion(p)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda d: d.pop("Frames"), "no 'Frames'"),
        (lambda d: d.update(Loop="sometimes"), "'Loop' must be"),
        (lambda d: d.update(Frames=d["Frames"][:1]), "at least 2 frames"),
        (lambda d: d["Frames"][3].pop(), r"frames \[3\] do not have 44"),
        (lambda d: d["Frames"][2].__setitem__(0, 0.0), "non-positive frame durations"),
        (lambda d: d["Frames"][5].__setitem__(slice(8, 12), [0, 0, 0, 0]), "zero quaternion"),
        (lambda d: d["Frames"][1].__setitem__(3, "x"), "not numbers"),
    ],
)
def test_bad_content(tmp_path, walk_json, edit, match):
    edit(walk_json)
    p = _write(tmp_path, walk_json)
    with _raises(p, match):
        D.load_motion(p)


def test_rest_pose_frame_found_and_dropped(tmp_path, walk_json):
    """A walk whose first frame has every joint at rest (identity quaternions, straight knees):
    marked as the rest pose, and dropped before retargeting."""
    from comic.mocap.cleanup import clean_source

    data = walk_json
    rest = data["Frames"][0][:8]  # duration, root position and orientation kept
    for _, size in D.FRAME_LAYOUT[2:]:
        rest += [1.0, 0.0, 0.0, 0.0] if size == 4 else [0.0]
    data["Frames"][0] = rest
    motion = D.load_motion(_write(tmp_path, data, "rest_walk.txt"))
    assert motion.rest_pose[0] and not motion.rest_pose[1:].any()
    cleaned, figures = clean_source(motion)
    assert figures["rest_frames_dropped"] == 1 and cleaned.num_frames == motion.num_frames - 1
    assert not D.load_motion(D.motions_dir() / "humanoid3d_walk.txt").rest_pose.any()
