"""ASF/AMC import: files written from known motions of our body, read back and compared with
MuJoCo's forward kinematics; the rotation and unit conventions against hand-worked values and
dm_control's own CMU converter; bad files."""

from __future__ import annotations

import numpy as np
import pytest

from comic.errors import ClipError
from comic.mocap import asf_amc, asf_amc_writer
from comic.mocap.asf_amc import Bone, Skeleton
from comic.mocap.cleanup import Cleanup
from comic.mocap.features import forward_kinematics as body_fk
from comic.mocap.kinematic_tree import Y_UP_TO_Z_UP, forward_kinematics
from comic.mocap.rotations import quat_from_matrix
from comic.mocap.source import KEYPOINTS


def _write_pair(tmp_path, motion, units_length=0.45):
    sk = asf_amc_writer.skeleton_from_body(motion.body, units_length=units_length)
    asf = asf_amc_writer.write_asf(tmp_path / f"{motion.name}.asf", sk)
    amc = asf_amc_writer.write_amc(
        tmp_path / f"{motion.name}.amc",
        sk,
        asf_amc_writer.amc_values_from_qpos(motion.body, sk, motion.qpos),
    )
    return asf, amc


@pytest.mark.parametrize("name", ["cmuv2019_001", "cmuv2019_002", "synthetic2020"])
def test_keypoints_equal_body_fk(tmp_path, cmu_motions, rig_keypoints, rig_pelvis_frames, name):
    motion = cmu_motions[name]
    asf, amc = _write_pair(tmp_path, motion)
    src = asf_amc.read_amc(amc, asf_amc.read_asf(asf), fps=1 / motion.dt)
    assert set(src.keypoints) == set(KEYPOINTS)
    assert src.dt == pytest.approx(motion.dt) and src.num_frames == len(motion.qpos)
    expected = rig_keypoints(motion.body, motion.qpos)
    err = max(np.abs(src.keypoints[k] - expected[k]).max() for k in KEYPOINTS)
    assert err < 1e-6, f"max keypoint error {err} m"
    # The pelvis frame is the retargeter's, carried by the root; feet have toes, so no frames.
    pelvis = quat_from_matrix(rig_pelvis_frames(motion.body, motion.qpos))
    np.testing.assert_allclose(src.orientations["pelvis"], pelvis, atol=1e-6)
    assert set(src.orientations) == {"pelvis"}


def test_asf_round_trip(tmp_path, body2020):
    sk = asf_amc_writer.skeleton_from_body(body2020)
    back = asf_amc.read_asf(asf_amc_writer.write_asf(tmp_path / "s.asf", sk))
    assert back.bone_names == sk.bone_names
    assert [b.parent for b in back.bones] == [b.parent for b in sk.bones]
    assert back.metres_per_unit == pytest.approx(0.0254 / 0.45)
    for a, b in zip(sk.bones, back.bones, strict=True):
        assert a.dofs == b.dofs and a.axis_order == b.axis_order
        np.testing.assert_allclose(b.vector, a.vector, atol=1e-12)
        np.testing.assert_allclose(b.axis, a.axis, atol=1e-12)
        np.testing.assert_allclose(b.limits, a.limits, atol=1e-12)
    # Fingers and thumb start at different points of the hand: the thumb hangs from a link.
    assert (
        back.bone("lthumb_link").parent == "lhand" and back.bone("lthumb").parent == "lthumb_link"
    )


def test_length_unit_follows_units_section(tmp_path, cmu_motions):
    """Inches (length 1.0) and CMU units (length 0.45) give the same motion in metres."""
    motion = cmu_motions["cmuv2019_001"]
    out = {}
    for units in (0.45, 1.0):
        d = tmp_path / str(units)
        d.mkdir()
        asf, amc = _write_pair(d, motion, units_length=units)
        out[units] = asf_amc.read_amc(amc, asf_amc.read_asf(asf))
    assert "length 1.0" in (tmp_path / "1.0" / "cmuv2019_001.asf").read_text()
    for k in KEYPOINTS:
        np.testing.assert_allclose(out[1.0].keypoints[k], out[0.45].keypoints[k], atol=1e-9)
    assert out[0.45].dt == pytest.approx(1 / 120)  # CMU's rate when none is given


def _one_bone(direction, axis_deg=(0.0, 0.0, 0.0), dofs=("rx", "ry")) -> Skeleton:
    bone = Bone("b", "root", np.asarray(direction, float), 1.0, np.deg2rad(axis_deg), "XYZ", dofs)
    return Skeleton("t", "<test>", (bone,))


def _bone_end(sk: Skeleton, values) -> np.ndarray:
    tree = asf_amc.joint_tree(sk)
    trans, rot = asf_amc.local_motion(sk, values)
    pos, _ = forward_kinematics(tree, trans, rot)
    return pos[0, tree.index("b_end")]


def test_dofs_turn_about_fixed_axes_in_listed_order():
    """dof rx ry is Ry @ Rx: +y turned 90 deg about x is +z, then 90 deg about y is +x."""
    sk = _one_bone((0, 1, 0))
    values = {"root": np.zeros((1, 6)), "b": np.deg2rad([[90.0, 90.0]])}
    np.testing.assert_allclose(_bone_end(sk, values), [1, 0, 0], atol=1e-12)


def test_dofs_turn_in_the_bone_axis_frame():
    """With axis 0 0 90 (C = Rz(90)) 'rx' turns about C's x axis, the global y: +z goes to +x."""
    sk = _one_bone((0, 0, 1), axis_deg=(0, 0, 90), dofs=("rx",))
    values = {"root": np.zeros((1, 6)), "b": np.deg2rad([[90.0]])}
    np.testing.assert_allclose(_bone_end(sk, values), [1, 0, 0], atol=1e-12)


def test_root_matches_dm_control_parse_amc():
    """Root translation and rotation as dm_control's CMU converter maps them into its z-up world."""
    from dm_control.suite.utils import parse_amc

    names = [f"root{i}" for i in range(6)] + ["pad"]
    convert = parse_amc.Amcvals2qpos(names, names)
    rng = np.random.default_rng(3)
    sk = _one_bone((0, 1, 0))
    for _ in range(5):
        root = np.concatenate([rng.uniform(-20, 20, 3), rng.uniform(-180, 180, 3)])
        qpos = convert(np.append(root, 0.0))
        values = {
            "root": np.concatenate([root[:3], np.deg2rad(root[3:])])[None],
            "b": np.zeros((1, 2)),
        }
        trans, rot = asf_amc.local_motion(sk, values)
        # dm_control rounds the CMU unit 0.0254 / 0.45 to 0.056444: agree to that rounding.
        pos = Y_UP_TO_Z_UP @ trans[0] * sk.metres_per_unit
        np.testing.assert_allclose(pos, qpos[:3], rtol=1e-5, atol=0)
        quat = quat_from_matrix(Y_UP_TO_Z_UP @ rot[0, 0])
        np.testing.assert_allclose(quat * np.sign(quat[0] * qpos[3]), qpos[3:7], atol=1e-9)


def test_retargeted_clip_is_close(tmp_path, cmu_motions, body2019):
    """Write a real clip of the 2019 body, import it onto the same body: the clip comes back."""
    motion = cmu_motions["cmuv2019_001"]
    asf, amc = _write_pair(tmp_path, motion)
    keep = Cleanup(keep_rest_pose=True)
    clip = asf_amc.import_asf_amc(asf, amc, body2019, dt=motion.dt, fps=1 / motion.dt, cleanup=keep)
    assert clip.num_frames == len(motion.qpos) and clip.source.format == "asf_amc"
    want = body_fk(body2019, motion.qpos)["body_pos_world"]
    dist = np.linalg.norm(clip.body_pos_world - want, axis=-1)
    # Measured: mean 0.4-0.9 cm, max 1.7-3.1 cm over all 30 bodies and frames (the retargeter's
    # IK, not the file, sets these; the bounds leave it room to change).
    assert dist.mean() < 0.02 and dist.max() < 0.10
    assert clip.report["keypoint_error_cm"] < 4.0
    # dm_control's clip starts in the body's rest pose (all 56 joints 0), then falls into the motion:
    # by default that frame is dropped.
    assert (motion.qpos[0, 7:] == 0).all() and (motion.qpos[1:, 7:] != 0).any(axis=1).all()
    dropped = asf_amc.import_asf_amc(asf, amc, body2019, dt=motion.dt, fps=1 / motion.dt)
    assert dropped.num_frames == len(motion.qpos) - 1
    assert dropped.report["rest_frames_dropped"] == 1 and clip.report["rest_frames_dropped"] == 0


def test_joint_map(tmp_path, cmu_motions, rig_keypoints):
    motion = cmu_motions["cmuv2019_001"]
    asf, amc = _write_pair(tmp_path, motion)
    sk = asf_amc.read_asf(asf)
    joint_map = {k: v[0] for k, v in asf_amc.KEYPOINT_BONES.items()}
    joint_map["chest"] = "thorax"
    src = asf_amc.read_amc(amc, sk, joint_map=joint_map)
    default = asf_amc.read_amc(amc, sk)
    np.testing.assert_array_equal(src.keypoints["lknee"], default.keypoints["lknee"])
    assert np.linalg.norm(src.keypoints["chest"] - default.keypoints["chest"], axis=1).min() > 0.1
    with pytest.raises(ClipError, match=r"cmuv2019_001.amc.*\['femur'\] not in the skeleton"):
        asf_amc.read_amc(amc, sk, joint_map={**joint_map, "lhip": "femur"})


def test_hand_written_cmu_style_file(tmp_path):
    """The layout of the CMU database's files: documentation text, ':units' with length 0.45,
    limits over several lines, a bone without dofs, comments; AMC with its '#!' and ':' header."""
    asf = tmp_path / "07.asf"
    asf.write_text(
        "# AST/ASF file generated using VICON BodyLanguage\n:version 1.10\n:name VICON\n"
        ":units\n  mass 1.0\n  length 0.45\n  angle deg\n:documentation\n"
        "   Free text, which may say begin or end.\n:root\n   order TX TY TZ RX RY RZ\n"
        "   axis XYZ\n   position 0 0 0\n   orientation 0 0 0\n:bonedata\n"
    )
    bones = [
        ("lhipjoint", (1, -1, 0), 2.0, (0, 0, 0), ""),
        ("lfemur", (0.34202, -0.939693, 0), 7.0, (0, 0, 20), "rx ry rz"),
        ("ltibia", (0.34202, -0.939693, 0), 7.0, (0, 0, 20), "rx"),
        ("lfoot", (0, 0, 1), 2.0, (-90, 0, 20), "rx rz"),
        ("rhipjoint", (-1, -1, 0), 2.0, (0, 0, 0), ""),
        ("rfemur", (-0.34202, -0.939693, 0), 7.0, (0, 0, -20), "rx ry rz"),
        ("rtibia", (-0.34202, -0.939693, 0), 7.0, (0, 0, -20), "rx"),
        ("rfoot", (0, 0, 1), 2.0, (-90, 0, -20), "rx rz"),
    ]
    with asf.open("a") as f:
        for i, (name, d, length, axis, dof) in enumerate(bones, start=1):
            f.write(
                f"  begin\n     id {i}\n     name {name}\n     direction {d[0]} {d[1]} {d[2]}\n"
            )
            f.write(f"     length {length}\n     axis {axis[0]} {axis[1]} {axis[2]}  XYZ\n")
            if dof:
                f.write(f"    dof {dof}\n    limits (-160.0 20.0)\n")
                f.write("           (-70.0 70.0)\n" * (len(dof.split()) - 1))
            f.write("  end\n")
        f.write(":hierarchy\n  begin\n    root lhipjoint rhipjoint\n    lhipjoint lfemur\n")
        f.write("    lfemur ltibia\n    ltibia lfoot\n    rhipjoint rfemur\n")
        f.write("    rfemur rtibia\n    rtibia rfoot\n  end\n")
    amc = tmp_path / "07_01.amc"
    frame = (
        "root 0 16 0 0 0 0\nlfemur 0 0 0\nltibia 90\nlfoot 0 0\nrfemur 0 0 0\nrtibia 0\nrfoot 0 0\n"
    )
    amc.write_text("#!OML:ASF 07.asf\n:FULLY-SPECIFIED\n:DEGREES\n1\n" + frame + "2\n" + frame)
    sk = asf_amc.read_asf(asf)
    assert sk.bone("lfemur").limits[1] == pytest.approx((np.deg2rad(-70), np.deg2rad(70)))
    src = asf_amc.read_amc(amc, sk)
    unit = 0.0254 / 0.45
    np.testing.assert_allclose(src.keypoints["pelvis"][0], [0, 0, 16 * unit], atol=1e-12)
    np.testing.assert_allclose(
        src.keypoints["lhip"][0], np.array([1, 0, -1]) / np.sqrt(2) * 2 * unit + [0, 0, 16 * unit]
    )
    # The left knee bent 90 deg about its axis frame's x (global x turned 20 deg about z, square to
    # the shin): the shin swings back to level. CMU faces +z, which is our -y.
    shin = src.keypoints["lankle"][0] - src.keypoints["lknee"][0]
    np.testing.assert_allclose(shin, [0, 7 * unit, 0], atol=1e-6)
    assert set(src.keypoints) == {"pelvis", "lhip", "rhip", "lknee", "rknee", "lankle", "rankle"}


# --- bad input -----------------------------------------------------------------------------------


@pytest.fixture()
def good_pair(tmp_path, cmu_motions):
    return _write_pair(tmp_path, cmu_motions["cmuv2019_001"])


def _raises(path, match):
    return pytest.raises(ClipError, match=rf"{path.name}.*{match}")


def test_missing_files(tmp_path, good_pair):
    asf, _ = good_pair
    with _raises(tmp_path / "none.asf", "no such file"):
        asf_amc.read_asf(tmp_path / "none.asf")
    with _raises(tmp_path / "none.amc", "no such file"):
        asf_amc.read_amc(tmp_path / "none.amc", asf_amc.read_asf(asf))


def test_truncated_asf(good_pair):
    asf, _ = good_pair
    text = asf.read_text()
    asf.write_text(text[: text.index(":hierarchy")])
    with _raises(asf, "no :hierarchy section"):
        asf_amc.read_asf(asf)
    cut = text.index("name ltibia")
    asf.write_text(text[:cut] + text[text.index(":hierarchy") :])
    with _raises(asf, r"bone opened at line \d+ has no 'end'"):
        asf_amc.read_asf(asf)


def test_truncated_amc(good_pair):
    asf, amc = good_pair
    sk = asf_amc.read_asf(asf)
    lines = amc.read_text().splitlines()
    amc.write_text("\n".join(lines[:-5]))
    with _raises(amc, r"frame 10 .*lacks bones \[.*'rthumb'\]"):
        asf_amc.read_amc(amc, sk)


def test_wrong_number_of_values(good_pair):
    asf, amc = good_pair
    text = amc.read_text()
    i = text.index("\nltibia ", text.index("\n3\n"))
    amc.write_text(text[: i + 8] + "1.0 " + text[i + 8 :])
    with _raises(amc, "frame 3 .*'ltibia' has 2 values, expected 1"):
        asf_amc.read_amc(amc, asf_amc.read_asf(asf))


def test_nan_value(good_pair):
    asf, amc = good_pair
    text = amc.read_text()
    i = text.index("\nlfemur ", text.index("\n4\n"))
    amc.write_text(text[: i + 8] + "nan" + text[text.index(" ", i + 8) :])
    with _raises(amc, "frame 4: bone 'lfemur' has NaN"):
        asf_amc.read_amc(amc, asf_amc.read_asf(asf))


def test_unknown_bone_and_frame_gap(good_pair):
    asf, amc = good_pair
    sk = asf_amc.read_asf(asf)
    text = amc.read_text()
    amc.write_text(text.replace("\nltibia ", "\nltibiaX ", 1))
    with _raises(amc, "unknown bone 'ltibiaX'"):
        asf_amc.read_amc(amc, sk)
    amc.write_text(text.replace("\n5\n", "\n6\n"))
    with _raises(amc, "frame number 6 after 4"):
        asf_amc.read_amc(amc, sk)


def test_not_an_asf_file(tmp_path):
    bad = tmp_path / "x.asf"
    bad.write_text("hello world\n")
    with _raises(bad, "data before the first ':' keyword"):
        asf_amc.read_asf(bad)
