"""What the importers refuse, and accept, before retargeting: a joint map that sends a keypoint to
the wrong joint (which the error report cannot see: it measures the clip against the keypoints it
was given), files too long or at no capture's frame rate, one-frame files; and byte-order marks,
which they read past."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from comic.errors import ClipError
from comic.mocap import asf_amc as A
from comic.mocap import bvh as B
from comic.mocap import limits
from comic.mocap.skeleton_checks import BODY_BONES

CMU = Path(__file__).parents[1] / "data" / "cmu"
RUN = CMU / "09_01.bvh"
FLIP = (CMU / "backflip.asf", CMU / "backflip.amc")
DEFAULT = {k: v[0] for k, v in B.KEYPOINT_JOINTS.items()} | {"chest": "Neck1"}
"""09_01.bvh's joints for every keypoint (what the default candidates find)."""


def _swap(pairs: list[tuple[str, str]]) -> dict[str, str]:
    out = dict(DEFAULT)
    for a, b in pairs:
        out[a], out[b] = out[b], out[a]
    return out


def test_body_bones_are_the_bodys(body2020):
    from comic.mocap.rig import make_rig

    lengths = make_rig(body2020).bone_length
    assert set(lengths) == set(BODY_BONES)
    for bone, n in BODY_BONES.items():
        assert n == pytest.approx(lengths[bone], abs=0.002), bone


def test_the_real_files_and_their_default_maps_pass():
    assert set(B.read_bvh(RUN, joint_map=DEFAULT).keypoints) == set(DEFAULT)
    assert "ltoe" in A.read_amc(FLIP[1], A.read_asf(FLIP[0])).keypoints


WRONG_BVH_MAPS = [
    # the case: a knee mapped to the hips imported with every report figure in bounds
    ({**DEFAULT, "lknee": "Hips"}, "lknee", "'lknee' is joint 'Hips', which is not below 'lhip'"),
    (_swap([("lknee", "lankle")]), "lankle", "which is not below 'lknee'"),
    ({**DEFAULT, "rknee": "LeftLeg"}, "rknee", "which is not below 'rhip'"),
    ({**DEFAULT, "lhip": "LHipJoint"}, "lhip", "'pelvis' -> 'lhip' is 0.000 m long"),
    ({**DEFAULT, "lankle": "LeftToeBase"}, "ltoe", "which is not below 'lankle'"),
    ({**DEFAULT, "lelbow": "LeftHand", "lwrist": "LeftFingerBase"}, "lwrist", "a bone of length 0"),
    (_swap([("lelbow", "lwrist")]), "lwrist", "which is not below 'lelbow'"),
    (_swap([(f"l{k}", f"r{k}") for k in ("shoulder", "elbow", "wrist")]), "lshoulder",
     "'lshoulder' is on the right of 'rshoulder'"),
    (_swap([(f"l{k}", f"r{k}") for k in ("hip", "knee", "ankle", "toe", "shoulder", "elbow",
                                         "wrist")]), "ltoe", "points backwards"),
    ({**DEFAULT, "chest": "LowerBack"}, "chest", "0.19 times as long"),
    ({**DEFAULT, "head": "Neck"}, "head", "which is not below 'chest'"),
    ({**DEFAULT, "pelvis": "LowerBack"}, "lhip", "which is not below 'pelvis'"),
]  # fmt: skip


@pytest.mark.parametrize("joint_map,keypoint,problem", WRONG_BVH_MAPS)
def test_a_wrong_bvh_joint_map_names_the_file_and_keypoint(joint_map, keypoint, problem):
    with pytest.raises(ClipError) as e:
        B.read_bvh(RUN, joint_map=joint_map)
    assert e.value.where == str(RUN) and problem in e.value.problem, e.value.problem
    assert f"is {keypoint!r}" in e.value.problem or f"keypoint {keypoint!r}" in e.value.problem


def test_a_wrong_asf_amc_joint_map_names_the_file_and_keypoint():
    sk = A.read_asf(FLIP[0])
    default = {k: v[0] for k, v in A.KEYPOINT_BONES.items()}
    with pytest.raises(ClipError, match=r"backflip.amc: .*'lknee' is joint 'root', which is not"):
        A.read_amc(FLIP[1], sk, joint_map={**default, "lknee": "root"})
    shifted = {**default, "lknee": "lfoot", "lankle": "ltoes"}
    shifted.pop("ltoe")
    with pytest.raises(ClipError, match=r"backflip.amc: .*'lhip' -> 'lknee' is .* m long"):
        A.read_amc(FLIP[1], sk, joint_map=shifted)


def test_a_z_up_file_read_as_y_up_is_refused(tmp_path, cmu_motions):
    motion = cmu_motions["cmuv2019_001"]
    data = B.bvh_from_body(motion.body, motion.qpos, motion.dt, unit=0.01, up="z")
    path = B.write_bvh(tmp_path / "zup.bvh", data)
    assert B.read_bvh(path, up="z").num_frames == len(motion.qpos)
    with pytest.raises(ClipError, match=r"zup.bvh: .*from upright .*up axis not y"):
        B.read_bvh(path)


def test_byte_order_marks_are_read_past(tmp_path):
    bom = tmp_path / "bom.bvh"
    bom.write_bytes(b"\xef\xbb\xbf" + RUN.read_bytes())
    np.testing.assert_array_equal(B.parse_bvh(bom).frames, B.parse_bvh(RUN).frames)
    asf, amc = tmp_path / "bom.asf", tmp_path / "bom.amc"
    asf.write_bytes(b"\xef\xbb\xbf" + FLIP[0].read_bytes())
    amc.write_bytes(b"\xef\xbb\xbf" + FLIP[1].read_bytes())
    ours, theirs = A.read_amc(amc, A.read_asf(asf)), A.read_amc(FLIP[1], A.read_asf(FLIP[0]))
    np.testing.assert_array_equal(ours.keypoints["lknee"], theirs.keypoints["lknee"])


def _run_frames(tmp_path: Path, frames: slice, frame_time: float | None = None) -> Path:
    bvh = B.parse_bvh(RUN)
    path = tmp_path / "cut.bvh"
    return B.write_bvh(path, B.Bvh(bvh.joints, frame_time or bvh.frame_time, bvh.frames[frames]))


def test_a_one_frame_file_is_named_as_such(tmp_path, body2020):
    with pytest.raises(ClipError, match="cut.bvh: has 1 frame; a clip needs at least 2"):
        B.import_bvh(_run_frames(tmp_path, slice(5, 6)), body2020)


def test_frame_counts_and_rates_are_bounded(tmp_path, monkeypatch):
    path = _run_frames(tmp_path, slice(0, 3))
    text = path.read_text().replace("Frames: 3", "Frames: 200000")
    path.write_text(text)  # the header is read before 200000 rows would be
    with pytest.raises(
        ClipError, match="cut.bvh: 200000 frames in its header, more than the 100000"
    ):
        B.parse_bvh(path)
    for frame_time, fps in ((1e-5, "1e\\+05"), (2.0, "0.5")):
        with pytest.raises(ClipError, match=f"is {fps} frames per second; .* within 1..1000"):
            B.parse_bvh(_run_frames(tmp_path, slice(0, 3), frame_time))
    sk = A.read_asf(FLIP[0])
    for fps in (0.001, 0.0, 5000.0, float("inf"), float("nan")):
        with pytest.raises(ClipError, match=r"backflip.amc: fps .*within 1..1000"):
            A.read_amc(FLIP[1], sk, fps=fps)
    monkeypatch.setattr(limits, "MAX_FRAMES", 50)
    with pytest.raises(ClipError, match="backflip.amc: 51 frames, more than the 50 an import"):
        A.parse_amc(FLIP[1], sk)
