"""The shipped data sets: every machine loads the same retargeted files (no retargeting, no cache),
and a rebuild from pybullet's motion files gives them again, within `TOLERANCE`."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from comic.mocap import datasets as DS
from comic.mocap import deepmimic as D
from comic.mocap import retarget as RT
from comic.mocap.clip import CLIP_SUFFIX, Clip
from comic.mocap.data import open_library

TOLERANCE = 1e-6
"""How far a rebuilt clip's arrays (qpos in m and rad, velocities, body positions, ...) may lie
from the shipped ones: on the machine that built them a rebuild is bit for bit the same (measured:
0.0); another CPU's floating point moves the iterative retargeting by far less than this."""

ARRAYS = ("qpos", "qvel", "body_pos_world", "body_quat_world", "com_world", "appendages_ego",
          "end_effectors_ego")  # fmt: skip


def _same(a: Clip, b: Clip) -> None:
    def about(c: Clip) -> tuple:
        return c.name, c.dt, c.num_frames, c.body_version

    assert about(a) == about(b)
    for field in ARRAYS:
        np.testing.assert_allclose(getattr(a, field), getattr(b, field), rtol=0, atol=TOLERANCE)
    assert a.report.keys() == b.report.keys()


def test_the_shipped_sets_load_without_retargeting(monkeypatch, tmp_path, body2020):
    """Both sets come from the package's files: nothing retargets, loops or writes a cache."""

    def no(*args, **kwargs):
        raise AssertionError("retargeted although the set is shipped")

    for module, name in ((DS, "retarget_files"), (DS, "_retarget_file"), (RT, "retarget"),
                         (D, "import_deepmimic"), (D, "load_motion")):  # fmt: skip
        monkeypatch.setattr(module, name, no)
    monkeypatch.setenv("COMIC_CACHE", str(tmp_path / "cache"))
    start = time.perf_counter()
    clips = DS.load_dataset("deepmimic", body2020)
    loops = open_library("deepmimic_loops", body=body2020)
    assert time.perf_counter() - start < 10.0
    assert len(clips) == 15 and clips.dt == 0.03 and clips.names == tuple(sorted(clips.names))
    assert loops.names == (*clips.names, "deepmimic_walk_loop", "deepmimic_run_loop")
    assert all(c.body_version == "2020" for c in loops.clips)
    assert not (tmp_path / "cache").exists()


def test_the_shipped_files_and_their_manifests():
    """What the wheel carries (pyproject's wheel target takes all of src/comic): the clips each
    manifest names, readable by every user, and the key of the build that made them."""
    sizes = {}
    for name, count in (("deepmimic", 15), ("deepmimic_loops", 2)):
        root = DS.BUNDLED_DIR / name
        manifest = json.loads((root / "manifest.json").read_text())
        assert (manifest["dataset"], manifest["body"], manifest["dt"]) == (name, "2020", 0.03)
        files = sorted(root.glob(f"*{CLIP_SUFFIX}"))
        assert sorted(manifest["clips"]) == [f.stem for f in files] and len(files) == count
        assert all(f.stat().st_mode & 0o044 == 0o044 for f in files)
        sizes[name] = sum(f.stat().st_size for f in files)
    assert sum(sizes.values()) < 6e6, sizes


def test_a_rebuilt_clip_is_the_shipped_one(body2020):
    """The walk, retargeted now in this process, is the shipped walk within `TOLERANCE`."""
    ((clip, _),) = DS.retarget_files([D.motions_dir() / "humanoid3d_walk.txt"], body2020, workers=1)
    _same(clip, DS.load_dataset("deepmimic", body2020)["deepmimic_walk"])


def test_a_set_that_is_not_shipped_is_built_saying_so(tmp_path, body2019, monkeypatch):
    """Another body is retargeted on first use, each clip said as it is done, then cached."""
    files = [D.motions_dir() / "humanoid3d_walk.txt"]
    monkeypatch.setattr(DS, "deepmimic_inputs", lambda: [*files, D.skeleton_file()])
    lines: list[str] = []
    lib = DS.load_dataset("deepmimic", body2019, cache_dir=tmp_path, workers=1,
                          progress=lines.append)  # fmt: skip
    assert lib.names == ("deepmimic_walk",) and lib.clips[0].body_version == "2019"
    assert "building deepmimic for body 2019" in lines[0] and str(tmp_path) in lines[0]
    assert "retargeting the 1 DeepMimic motions" in lines[1]
    assert lines[2].split()[0] == "deepmimic_walk" and lines[2].endswith("(1/1)")


@pytest.mark.slow
def test_a_rebuild_matches_the_shipped_files(tmp_path, body2020):
    """`comic data build-bundled --out DIR` (about two minutes on two cores) writes both sets
    again: the same clips in the same order, within `TOLERANCE`, the same manifests, every clip
    said as it is done."""
    lines: list[str] = []
    written = DS.build_bundled(tmp_path, workers=2, progress=lines.append)
    assert [p.name for p in written] == list(DS.DATASETS)
    assert sum(line.endswith(("/15)", "/2)")) for line in lines) == 17
    for name in DS.DATASETS:
        built = DS.load_bundled(name, body2020, root=tmp_path)
        shipped = DS.load_bundled(name, body2020)
        assert built.names == shipped.names
        for a, b in zip(built.clips, shipped.clips, strict=True):
            _same(a, b)
        ours, theirs = (json.loads((r / name / "manifest.json").read_text())
                        for r in (tmp_path, DS.BUNDLED_DIR))  # fmt: skip
        assert ours.pop("key") and theirs.pop("key")  # the key follows every byte of the code
        assert ours == theirs
