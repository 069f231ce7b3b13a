"""`comic data import | show` and `comic render --playback` on real files: the error report, out of
bounds clips, clip files as the clip, and one clear error line (exit status 1) for each bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from comic.cli import main

CMU = Path(__file__).parent / "data" / "cmu"
RUN = CMU / "09_01.bvh"


def run(capsys, *argv: str) -> tuple[str, str]:
    main([str(a) for a in argv])
    out = capsys.readouterr()
    return out.out, out.err


def fails(capsys, *argv: str) -> str:
    """The one error line a bad command prints (exit status 1, no traceback)."""
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert e.value.code == 1 and "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


@pytest.fixture(scope="module")
def run_clip(tmp_path_factory) -> Path:
    """09_01.bvh imported once (the T-pose dropped): clips/09_01.npz."""
    out = tmp_path_factory.mktemp("clips")
    main(["data", "import", "bvh", str(RUN), "--out", str(out)])
    return out / "09_01.npz"


def test_import_prints_the_report_with_bounds(capsys, tmp_path):
    out, err = run(capsys, "data", "import", "bvh", RUN, "--out", tmp_path)
    assert "joint speed, fastest" in out and "<= 50" in out and "foot contact" in out
    assert "rest-pose frames dropped" in out and "OUT" not in out and err == ""
    assert "imported 1 clips" in out and (tmp_path / "09_01.npz").is_file()


def test_out_of_bounds_warns_and_strict_fails(capsys, tmp_path):
    out, err = run(capsys, "data", "import", "bvh", RUN, "--out", tmp_path, "--keep-rest-pose")
    assert "OUT" in out and "1 out of bounds" in out
    assert err.startswith("warning: ") and "joint speed, fastest" in err
    assert (tmp_path / "09_01.npz").is_file()  # written all the same
    strict = tmp_path / "strict"
    line = fails(capsys, "data", "import", "bvh", RUN, "--out", strict, "--keep-rest-pose",
                 "--strict")  # fmt: skip
    assert "09_01.bvh" in line and "out of bounds" in line and not strict.exists()


def test_clip_file_is_accepted_as_the_clip(capsys, tmp_path, run_clip):
    png = tmp_path / "strip.png"
    out, _ = run(capsys, "data", "show", run_clip, "--out", png, "--poses", "2")
    assert "clip      09_01" in out and "frames    41 at 0.030 s" in out and png.is_file()
    assert f"wrote {png}" in out
    # without --out the strip goes beside the clip file, and says so
    beside = tmp_path / "beside" / "09_01.npz"
    beside.parent.mkdir()
    beside.write_bytes(Path(run_clip).read_bytes())
    out, _ = run(capsys, "data", "show", beside, "--poses", "2")
    assert f"wrote {beside.with_suffix('.png')} (the pose strip)" in out
    assert beside.with_suffix(".png").is_file()
    old_name = tmp_path / "by_its_old_name.png"  # --png, the option's name before --out
    run(capsys, "data", "show", beside, "--png", old_name, "--poses", "2")
    assert old_name.is_file()
    assert "joint speed, fastest" in out
    mp4 = tmp_path / "run.mp4"
    out, _ = run(capsys, "render", "--playback", run_clip, "--out", mp4, "--width", "64",
                 "--height", "48")  # fmt: skip
    assert "41 frames" in out and mp4.stat().st_size > 1000


def test_two_inputs_with_one_name_are_refused(capsys, tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(RUN, other / RUN.name)
    out = tmp_path / "clips"
    line = fails(capsys, "data", "import", "bvh", RUN, other / RUN.name, "--out", out)
    assert "'09_01'" in line and "rename one" in line and not out.exists()


def test_existing_clip_file_needs_overwrite(capsys, tmp_path, run_clip):
    line = fails(capsys, "data", "import", "bvh", RUN, "--out", run_clip.parent)
    assert "09_01.npz" in line and "--overwrite" in line


def test_frames_option(capsys, tmp_path):
    out, _ = run(capsys, "data", "import", "bvh", RUN, "--out", tmp_path, "--frames", "30:90")
    assert "17 frames" in out
    assert "frame range" in fails(capsys, "data", "import", "bvh", RUN, "--out", tmp_path,
                                  "--frames", "30-90")  # fmt: skip


def test_joint_map_for_other_names(capsys, tmp_path):
    """The run with every joint renamed 'X<name>' needs a joint map; with one it imports."""
    text = RUN.read_text()
    names = ["Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "RightUpLeg", "RightLeg",
             "RightFoot", "RightToeBase", "Neck1", "Head", "LeftArm", "LeftForeArm", "LeftHand",
             "RightArm", "RightForeArm", "RightHand"]  # fmt: skip
    renamed = text.replace("ROOT ", "ROOT X").replace("JOINT ", "JOINT X")
    path = tmp_path / "renamed.bvh"
    path.write_text(renamed)
    assert "pass a joint map" in fails(capsys, "data", "import", "bvh", path, "--out", tmp_path)
    kps = ["pelvis", "lhip", "lknee", "lankle", "ltoe", "rhip", "rknee", "rankle", "rtoe", "chest",
           "head", "lshoulder", "lelbow", "lwrist", "rshoulder", "relbow", "rwrist"]  # fmt: skip
    jmap = tmp_path / "map.json"
    jmap.write_text(json.dumps({k: "X" + n for k, n in zip(kps, names, strict=True)}))
    out, _ = run(capsys, "data", "import", "bvh", path, "--out", tmp_path, "--joint-map", jmap)
    assert "41 frames" in out and "OUT" not in out
    jmap.write_text("[1, 2]")
    assert "JSON object" in fails(capsys, "data", "import", "bvh", path, "--out", tmp_path,
                                  "--joint-map", jmap, "--overwrite")  # fmt: skip


def test_fps_sets_the_capture_rate_of_amc(capsys, tmp_path):
    asf, amc = CMU / "backflip.asf", CMU / "backflip.amc"
    out, _ = run(capsys, "data", "import", "asf_amc", asf, amc, "--out", tmp_path, "--frames",
                 "0:120", "--fps", "60")  # fmt: skip
    # 120 frames at 60 Hz span 1.98 s: 67 frames of 0.03 s (at the default 120 Hz: 34).
    assert "67 frames  1.98 s" in out


def test_fps_only_for_asf_amc(capsys, tmp_path):
    line = fails(capsys, "data", "import", "bvh", RUN, "--out", tmp_path, "--fps", "60")
    assert "--fps" in line and "bvh files state it" in line


@pytest.mark.parametrize("fps", ["0.001", "0", "inf", "nan", "5000", "-120"])
def test_fps_outside_capture_rates_is_one_option_error(capsys, tmp_path, fps):
    """--fps 0.001 imported without end, --fps inf divided by zero: each a line, exit status 2."""
    asf, amc = CMU / "backflip.asf", CMU / "backflip.amc"
    with pytest.raises(SystemExit) as e:
        main(["data", "import", "asf_amc", str(asf), str(amc), "--out", str(tmp_path / "o"),
              f"--fps={fps}"])  # fmt: skip
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.startswith(f"error: --fps {float(fps)}: must be within "
                                                "1..1000 frames per second\n"), err  # fmt: skip
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("dt", ["0", "1e-09", "5"])
def test_dt_outside_frame_times_is_one_option_error(capsys, tmp_path, dt):
    with pytest.raises(SystemExit) as e:
        main(["data", "import", "bvh", str(RUN), "--out", str(tmp_path), f"--dt={dt}"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err == (
        f"error: --dt {float(dt)}: must be within 0.001..1 seconds per frame\n"
    )


def test_a_wrong_joint_map_file_is_one_line_naming_file_and_keypoint(capsys, tmp_path):
    """The issue's case: `lknee` sent to `Hips` imported with every report figure in bounds."""
    from comic.mocap.bvh import KEYPOINT_JOINTS

    kps = {k: v[0] for k, v in KEYPOINT_JOINTS.items()}
    jmap = tmp_path / "map.json"
    jmap.write_text(json.dumps({**kps, "chest": "Neck1", "lknee": "Hips"}))
    line = fails(capsys, "data", "import", "bvh", RUN, "--out", tmp_path, "--joint-map", jmap)
    assert line.startswith(f"error: {RUN}: joint map: keypoint 'lknee' is joint 'Hips'"), line
    assert not list(tmp_path.glob("*.npz"))


def test_deepmimic_root_far_away_names_file_frame_field(capsys, tmp_path):
    from comic.mocap import deepmimic as D

    data = json.loads((D.motions_dir() / "humanoid3d_walk.txt").read_text())
    data["Frames"][3][1] = 1e30  # root x
    path = tmp_path / "walk.txt"
    path.write_text(json.dumps(data))
    out = tmp_path / "clips"
    line = fails(capsys, "data", "import", "deepmimic", path, "--out", out)
    assert line == (
        f"error: {path}: frame 3: root position x = 1e+30 is far out of range (beyond 1000); "
        "a corrupt frame?"
    )
    assert not out.exists()


def test_2019_file_needs_body_2019(capsys, tmp_path, dm_test_file):
    line = fails(capsys, "data", "import", "dm_control", dm_test_file, "--out", tmp_path)
    assert "for the 2019 body" in line and "--body 2019" in line


def test_bad_clip_files_name_the_problem(capsys, tmp_path, run_clip):
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"not a zip archive at all" * 10)
    line = fails(capsys, "data", "show", corrupt)
    assert "corrupt" in line and "pickle" not in line
    with np.load(run_clip) as z:
        arrays = dict(z)
    arrays["qpos"] = arrays["qpos"][:-3]
    short = tmp_path / "short.npz"
    np.savez(short, **arrays)
    assert "field 'qpos' has shape (38, 63), expected (41, 63)" in fails(capsys, "data", "show",
                                                                         short)  # fmt: skip
    arrays["qpos"] = np.concatenate([arrays["qpos"], arrays["qpos"][-3:]])
    arrays["qpos"][20, 0] = 1e30
    far = tmp_path / "far.npz"
    np.savez(far, **arrays)
    assert "frame 20: qpos root x = 1e+30 m is far out of range" in fails(
        capsys, "data", "show", far
    )


def test_loop_seconds_repeats_a_cyclic_deepmimic_motion(capsys, tmp_path):
    from comic.mocap import deepmimic as D

    walk = D.motions_dir() / "humanoid3d_walk.txt"
    out, _ = run(
        capsys, "data", "import", "deepmimic", walk, "--out", tmp_path, "--loop-seconds", "3"
    )
    assert "deepmimic_walk_loop:\n  joint speed" in out  # the report covers the looped clip
    clip = np.load(tmp_path / "deepmimic_walk_loop.npz")
    frames = clip["qpos"].shape[0]
    assert 3.0 <= (frames - 1) * 0.03 < 3.0 + 1.3  # whole cycles of 1.27 s: three of them
    kick = D.motions_dir() / "humanoid3d_kick.txt"  # not cyclic
    line = fails(
        capsys, "data", "import", "deepmimic", kick, "--out", tmp_path, "--loop-seconds", "3"
    )
    assert "does not loop" in line
    line = fails(capsys, "data", "import", "bvh", RUN, "--out", tmp_path, "--loop-seconds", "3")
    assert "--loop-seconds" in line and "only deepmimic" in line
