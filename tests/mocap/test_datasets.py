"""The bundled `deepmimic` data set built rather than read as shipped (`shipped=False`, or another
body): built once, cached by content, rebuilt when the cache is bad, the same clips from worker
processes as in-process."""

from __future__ import annotations

import time

import numpy as np
import pytest

from comic.errors import ClipError
from comic.mocap import datasets as DS
from comic.mocap import deepmimic as D


@pytest.fixture()
def two_files(monkeypatch):
    """Shrink the data set to walk and run so a build takes seconds."""
    files = [D.motions_dir() / f"humanoid3d_{s}.txt" for s in ("walk", "run")]
    monkeypatch.setattr(DS, "deepmimic_inputs", lambda: [*files, D.skeleton_file()])
    return files


def test_cache_root_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("COMIC_CACHE", str(tmp_path / "c"))
    assert DS.cache_root() == tmp_path / "c"
    assert DS.cache_root(tmp_path / "x") == tmp_path / "x"
    monkeypatch.delenv("COMIC_CACHE")
    assert DS.cache_root().parts[-2:] == (".cache", "comic")


def test_built_once_then_read_from_cache(two_files, tmp_path, body2020, monkeypatch):
    lib = DS.load_dataset("deepmimic", body2020, shipped=False, cache_dir=tmp_path, workers=1)
    assert lib.names == ("deepmimic_run", "deepmimic_walk")
    assert all(c.report["bone_direction_error_deg"] < 5 for c in lib.clips)
    (entry,) = [p for p in tmp_path.iterdir() if not p.name.startswith(".")]
    assert (entry / "manifest.json").is_file() and len(list(entry.glob("*.npz"))) == 2

    def no_build(*args, **kwargs):
        raise AssertionError("rebuilt although cached")

    monkeypatch.setattr(DS, "retarget_files", no_build)
    again = DS.load_dataset("deepmimic", body2020, shipped=False, cache_dir=tmp_path)
    assert again.names == lib.names
    for a, b in zip(lib.clips, again.clips, strict=True):
        assert np.array_equal(a.qpos, b.qpos) and a.report == b.report


@pytest.mark.slow  # the default run covers the cache: test_built_once_then_read_from_cache
def test_bad_cache_entry_is_rebuilt(two_files, tmp_path, body2020):
    DS.load_dataset("deepmimic", body2020, shipped=False, cache_dir=tmp_path, workers=1)
    (entry,) = [p for p in tmp_path.iterdir() if not p.name.startswith(".")]
    clip_file = entry / "deepmimic_walk.npz"
    clip_file.write_bytes(clip_file.read_bytes()[:100])
    lib = DS.load_dataset("deepmimic", body2020, shipped=False, cache_dir=tmp_path, workers=1)
    assert lib.names == ("deepmimic_run", "deepmimic_walk")
    assert clip_file.stat().st_size > 1000
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no scratch left


def test_cache_key_follows_inputs_body_and_dt(tmp_path, body2019, body2020):
    walk = D.motions_dir() / "humanoid3d_walk.txt"
    copy = tmp_path / walk.name
    copy.write_bytes(walk.read_bytes())
    key = DS.cache_key([copy], body2020, 0.03)
    assert DS.cache_key([copy], body2020, 0.03) == key
    assert DS.cache_key([copy], body2019, 0.03) != key
    assert DS.cache_key([copy], body2020, 0.05) != key
    copy.write_bytes(walk.read_bytes().replace(b"0.847532", b"0.847533", 1))
    assert DS.cache_key([copy], body2020, 0.03) != key


@pytest.mark.slow
def test_workers_give_the_same_clips(two_files, body2020):
    inline = DS.retarget_files(two_files, body2020, workers=1)
    spread = DS.retarget_files(two_files, body2020, workers=2)
    for (a, _), (b, seconds) in zip(inline, spread, strict=True):
        assert a.name == b.name and np.array_equal(a.qpos, b.qpos) and seconds > 0


def test_worker_failure_names_the_file(tmp_path, body2020):
    # Both workers fail fast: a truncated file and a file whose frames are too short.
    bad = tmp_path / "humanoid3d_bad.txt"
    bad.write_text('{"Loop": "wrap", "Frames": [[0.1]')
    short = tmp_path / "humanoid3d_short.txt"
    short.write_text('{"Loop": "wrap", "Frames": [[0.1, 0.0], [0.0, 0.0]]}')
    with pytest.raises(ClipError, match=r"humanoid3d_(bad|short)\.txt"):
        DS.retarget_files([bad, short], body2020, workers=2)


def test_unknown_data_set():
    with pytest.raises(ClipError, match="unknown data set"):
        DS.load_dataset("nope")


@pytest.mark.slow
def test_whole_data_set_under_a_minute(tmp_path, body2020):
    start = time.perf_counter()
    lib = DS.load_dataset("deepmimic", body2020, shipped=False, cache_dir=tmp_path, workers=2)
    seconds = time.perf_counter() - start
    assert len(lib) == 15 and lib.dt == 0.03
    assert seconds < 60.0
    assert max(c.report["foot_penetration_max_cm"] for c in lib.clips) <= 1.0


@pytest.mark.slow
def test_deepmimic_loops_adds_ten_second_walk_and_run(tmp_path, body2020):
    from comic.mocap.datasets import load_dataset

    lib = load_dataset("deepmimic_loops", body2020, shipped=False, cache_dir=tmp_path)
    assert len(lib) == 17
    for name in ("deepmimic_walk_loop", "deepmimic_run_loop"):
        clip = lib[name]
        assert 10.0 <= clip.duration < 11.5
        assert clip.report["joint_speed_max_rad_s"] < 20.0
        assert clip.report["loop_cycles"] > 5
    # from the cache
    again = load_dataset("deepmimic_loops", body2020, shipped=False, cache_dir=tmp_path)
    np.testing.assert_array_equal(again["deepmimic_run_loop"].qpos, lib["deepmimic_run_loop"].qpos)


def test_a_cache_entry_keeps_the_clip_order_of_its_build(lib2020, tmp_path, body2020):
    """A run that reads the cache must be the run that built it, clip index for clip index: the
    looped walk and run are built walk first, and their files sort run first."""
    DS._store(lib2020, tmp_path / "entry", {"dataset": "x"})
    reverse = DS.ClipLibrary(lib2020.clips[::-1])
    DS._store(reverse, tmp_path / "reverse", {"dataset": "x"})
    assert DS.load_entry(tmp_path / "entry", body2020).names == lib2020.names
    assert DS.load_entry(tmp_path / "reverse", body2020).names == reverse.names
    assert reverse.names != tuple(sorted(reverse.names))
    manifest = tmp_path / "reverse" / "manifest.json"
    manifest.write_text(manifest.read_text().replace(lib2020.names[0], "other"))
    with pytest.raises(ClipError, match="other clips than its files"):
        DS.load_entry(tmp_path / "reverse", body2020)
