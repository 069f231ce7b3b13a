"""BVH import: files written from known motions of our body (several units and rotation orders),
read back and compared with MuJoCo's forward kinematics; channel conventions against hand-worked
values; joint maps, the unit guess, bad files."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from comic.errors import ClipError
from comic.mocap import bvh as B
from comic.mocap.features import forward_kinematics as body_fk
from comic.mocap.kinematic_tree import (
    UNIT_GUESSES,
    euler_angles,
    forward_kinematics,
    guess_unit,
    rotation_product,
)
from comic.mocap.rotations import quat_from_matrix
from comic.mocap.source import KEYPOINTS

CASES = [
    ("cmuv2019_001", 0.01, "ZYX"),  # centimetres, the order of the CMU conversions
    ("cmuv2019_002", UNIT_GUESSES["cmu_asf"], "ZXY"),
    ("synthetic2020", UNIT_GUESSES["inch"], "YXZ"),
    ("synthetic2020", 1.0, "XYZ"),
]


def _write(tmp_path, motion, unit=0.01, order="ZYX", name=None):
    data = B.bvh_from_body(motion.body, motion.qpos, motion.dt, unit=unit, order=order)
    return B.write_bvh(tmp_path / f"{name or motion.name}.bvh", data)


@pytest.mark.parametrize(("name", "unit", "order"), CASES)
def test_keypoints_equal_body_fk(
    tmp_path, cmu_motions, rig_keypoints, rig_pelvis_frames, name, unit, order
):
    motion = cmu_motions[name]
    path = _write(tmp_path, motion, unit, order)
    src = B.read_bvh(path)  # default joint map, unit guessed from the skeleton's height
    assert set(src.keypoints) == set(KEYPOINTS) and src.dt == pytest.approx(motion.dt)
    expected = rig_keypoints(motion.body, motion.qpos)
    err = max(np.abs(src.keypoints[k] - expected[k]).max() for k in KEYPOINTS)
    assert err < 1e-6, f"max keypoint error {err} m"
    pelvis = quat_from_matrix(rig_pelvis_frames(motion.body, motion.qpos))
    np.testing.assert_allclose(src.orientations["pelvis"], pelvis, atol=1e-6)


def test_z_up_file(tmp_path, cmu_motions):
    motion = cmu_motions["synthetic2020"]
    y_up = B.read_bvh(_write(tmp_path, motion))
    data = B.bvh_from_body(motion.body, motion.qpos, motion.dt, unit=0.01, up="z")
    path = B.write_bvh(tmp_path / "zup.bvh", data)
    z_up = B.read_bvh(path, up="z")
    for k in KEYPOINTS:
        np.testing.assert_allclose(z_up.keypoints[k], y_up.keypoints[k], atol=1e-9)
    assert B.rest_height(B.parse_bvh(path), up="z") == pytest.approx(
        B.rest_height(B.parse_bvh(tmp_path / f"{motion.name}.bvh"), up="y")
    )


def test_round_trip_of_file_values(tmp_path, cmu_motions):
    motion = cmu_motions["synthetic2020"]
    data = B.bvh_from_body(motion.body, motion.qpos, motion.dt)
    back = B.parse_bvh(B.write_bvh(tmp_path / "x.bvh", data))
    assert back.names == data.names and back.frame_time == data.frame_time
    assert [j.channels for j in back.joints] == [j.channels for j in data.joints]
    assert [j.parent for j in back.joints] == [j.parent for j in data.joints]
    np.testing.assert_array_equal(back.frames, data.frames)
    assert back.names[:3] == ("Hips", "LHipJoint", "LeftUpLeg") and "Head_end" in back.names


@pytest.mark.parametrize("axes", ["xyz", "xzy", "yxz", "yzx", "zxy", "zyx"])
def test_euler_angles_invert_rotation_product(axes):
    rng = np.random.default_rng(0)
    angles = rng.uniform(-np.pi, np.pi, (200, 3))
    angles[:, 1] /= 2.0
    angles[:3, 1] = [np.pi / 2, -np.pi / 2, 0.0]  # gimbal lock included
    rot = rotation_product(axes, angles)
    np.testing.assert_allclose(rotation_product(axes, euler_angles(rot, axes)), rot, atol=1e-9)


def _chain(tmp_path, channels: str, values: str):
    text = (
        "HIERARCHY\nROOT A\n{\n  OFFSET 0 0 0\n"
        f"  CHANNELS {len(channels.split())} {channels}\n"
        "  JOINT B\n  {\n    OFFSET 0 1 0\n    CHANNELS 0\n    End Site\n    {\n      OFFSET 0 1 0\n"
        f"    }}\n  }}\n}}\nMOTION\nFrames: 1\nFrame Time: 0.01\n{values}\n"
    )
    path = tmp_path / "chain.bvh"
    path.write_text(text)
    bvh = B.parse_bvh(path)
    trans, rot = B.local_motion(bvh)
    pos, _ = forward_kinematics(bvh.tree(), trans, rot)
    return pos[0]


def test_rotation_channels_multiply_in_listed_order(tmp_path):
    """'Zrotation Xrotation' is Rz @ Rx: +y turned 90 deg about x is +z, which Rz keeps; in the
    other order +y goes to -x about z, which Rx keeps."""
    np.testing.assert_allclose(
        _chain(tmp_path, "Zrotation Xrotation", "90 90")[1], [0, 0, 1], atol=1e-12
    )
    np.testing.assert_allclose(
        _chain(tmp_path, "Xrotation Zrotation", "90 90")[1], [-1, 0, 0], atol=1e-12
    )


def test_position_channels_add_to_offset(tmp_path):
    pos = _chain(tmp_path, "Xposition Yposition Zposition Yrotation", "1 2 3 90")
    np.testing.assert_allclose(pos, [[1, 2, 3], [1, 3, 3], [1, 4, 3]], atol=1e-12)


def test_unit_guess_and_explicit_scale(tmp_path, cmu_motions):
    motion = cmu_motions["cmuv2019_001"]
    path = _write(tmp_path, motion, unit=0.01)
    height = B.rest_height(B.parse_bvh(path))
    assert 140 < height < 200  # centimetres
    for metres in (1.2, 1.7, 2.2):  # adults, in every unit, get their unit back
        for unit in UNIT_GUESSES.values():
            assert guess_unit(metres / unit) == unit
    cm = B.read_bvh(path)
    half = B.read_bvh(path, scale=0.005)
    np.testing.assert_allclose(half.keypoints["head"], cm.keypoints["head"] / 2, atol=1e-12)


def test_custom_joint_map(tmp_path, cmu_motions, rig_keypoints):
    """Renamed joints (here with a Mixamo-like prefix and other names) read through a user map."""
    motion = cmu_motions["cmuv2019_001"]
    names = {k: f"rig:{v}" for k, v in B.CMU_BVH_NAMES.items()}
    names.update(lfemur="rig:L_Thigh", rfemur="rig:R_Thigh")
    data = B.bvh_from_body(motion.body, motion.qpos, motion.dt, names=names)
    path = B.write_bvh(tmp_path / "renamed.bvh", data)
    with pytest.raises(ClipError, match=r"renamed.bvh.*no joint for keypoint 'lhip'"):
        B.read_bvh(path)
    joint_map = {k: f"rig:{B.KEYPOINT_JOINTS[k][0]}" for k in KEYPOINTS}
    joint_map.update(lhip="rig:L_Thigh", rhip="rig:R_Thigh", chest="rig:Neck1")
    src = B.read_bvh(path, joint_map=joint_map)
    np.testing.assert_allclose(
        src.keypoints["lhip"], rig_keypoints(motion.body, motion.qpos)["lhip"], atol=1e-6
    )
    # Without the renamed hips the default candidates resolve the prefixed names.
    data = dataclasses.replace(data, joints=tuple(
        dataclasses.replace(j, name=j.name.replace("L_Thigh", "LeftUpLeg").replace("R_Thigh", "RightUpLeg"))
        for j in data.joints
    ))  # fmt: skip
    src = B.read_bvh(B.write_bvh(tmp_path / "prefixed.bvh", data))
    assert set(src.keypoints) == set(KEYPOINTS)


def _default_map() -> dict[str, str]:
    return {k: v[0] for k, v in B.KEYPOINT_JOINTS.items()}


def test_unknown_joint_in_map(tmp_path, cmu_motions):
    path = _write(tmp_path, cmu_motions["cmuv2019_001"])
    with pytest.raises(ClipError, match=r"cmuv2019_001.bvh.*\['LeftThigh'\] not in the skeleton"):
        B.read_bvh(path, joint_map={**_default_map(), "lhip": "LeftThigh"})
    with pytest.raises(ClipError, match=r"cmuv2019_001.bvh.*unknown keypoints \['tail'\]"):
        B.read_bvh(path, joint_map={"tail": "Hips"})
    with pytest.raises(ClipError, match=r"cmuv2019_001.bvh.*lacks the required keypoints"):
        B.read_bvh(path, joint_map={"pelvis": "Hips"})


def test_retargeted_clip_is_close(tmp_path, cmu_motions, body2019):
    motion = cmu_motions["cmuv2019_002"]
    clip = B.import_bvh(_write(tmp_path, motion), body2019, dt=motion.dt)
    assert clip.num_frames == len(motion.qpos) and clip.source.format == "bvh"
    want = body_fk(body2019, motion.qpos)["body_pos_world"]
    dist = np.linalg.norm(clip.body_pos_world - want, axis=-1)
    # Measured: mean 0.70 cm, max 5.5 cm (the right foot, in this clip of lying on the floor).
    assert dist.mean() < 0.02 and dist.max() < 0.10


# --- bad input -----------------------------------------------------------------------------------


@pytest.fixture()
def good(tmp_path, cmu_motions):
    return _write(tmp_path, cmu_motions["cmuv2019_001"])


def _raises(path, match):
    return pytest.raises(ClipError, match=rf"{path.name}.*{match}")


def test_missing_file(tmp_path):
    with _raises(tmp_path / "none.bvh", "no such file"):
        B.read_bvh(tmp_path / "none.bvh")


def test_truncated_file(good):
    text = good.read_text()
    good.write_text(text[: text.index("JOINT LeftLeg")])
    with _raises(good, "no MOTION section"):
        B.read_bvh(good)
    good.write_text(text[: text.index("MOTION")].rsplit("}", 2)[0] + "\nMOTION\n")
    with _raises(good, "braces do not close"):
        B.read_bvh(good)
    lines = text.splitlines()
    good.write_text("\n".join(lines[:-3]))
    with _raises(good, r"header says 10 frames, file has 7 \(truncated file\?\)"):
        B.read_bvh(good)


def test_wrong_number_of_values(good):
    n = B.parse_bvh(good).num_channels
    lines = good.read_text().splitlines()
    lines[-4] += " 0.5"
    good.write_text("\n".join(lines))
    with _raises(good, f"frame 6 .* has {n + 1} values, expected {n}"):
        B.read_bvh(good)


def test_nan_and_text_values(good):
    lines = good.read_text().splitlines()
    row = lines[-2].split()
    good.write_text("\n".join([*lines[:-2], " ".join(["nan", *row[1:]]), lines[-1]]))
    with _raises(good, r"frame 8 \(line \d+\) has NaN/inf values"):
        B.read_bvh(good)
    good.write_text("\n".join([*lines[:-2], " ".join(["x", *row[1:]]), lines[-1]]))
    with _raises(good, "frame 8 .* not numbers"):
        B.read_bvh(good)


def test_bad_channels_and_header(good):
    text = good.read_text()
    good.write_text(text.replace("Zrotation", "Wrotation", 1))
    with _raises(good, "bad channels"):
        B.read_bvh(good)
    good.write_text(text.replace("Frame Time: 0.05", "Frame Time: 0"))
    with _raises(good, "frame time must be positive"):
        B.read_bvh(good)
    good.write_text("hello\n")
    with _raises(good, "no MOTION section"):
        B.read_bvh(good)
