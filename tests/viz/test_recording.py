"""Recordings: what `comic view --save` writes plays back the poses it was given, frame for frame."""

from __future__ import annotations

import numpy as np
import pytest

from comic.errors import UserError
from comic.viz.recording import Track, read_recording, save_recording
from comic.viz.scene import geom_poses


@pytest.fixture(scope="module")
def walker():
    from comic.sim.model import Arena, Ball, build_model

    return build_model(arena=Arena(ball=Ball())).model


def _clip_track(lib2020, model, ghost_shift=None):
    """Frames of a test clip in the walker's model (the ball rolling along), a ghost offset."""
    clip = lib2020[0]
    qpos = np.tile(model.qpos0, (12, 1))
    qpos[:, : clip.qpos.shape[1]] = clip.qpos[:12]
    qpos[:, -7] = np.linspace(1.0, 2.0, 12)  # the ball's x
    ghost = None
    if ghost_shift is not None:
        ghost = qpos.copy()
        ghost[:, 1] += ghost_shift
    return Track("clip", model, qpos, 1.0 / clip.dt, ghost)


@pytest.mark.parametrize("suffix", [".viser", ".html"])
def test_recording_round_trip_frames_in_are_frames_out(lib2020, walker, tmp_path, suffix):
    """Each geom of the body (and of the ghost) is, at each frame of the file, where MuJoCo put
    it at that frame of the track: same number of frames, same poses."""
    track = _clip_track(lib2020, walker, ghost_shift=0.7)
    path = save_recording(track, tmp_path / f"clip{suffix}")
    nodes = read_recording(path, track.fps)
    pos, wxyz = geom_poses(walker, track.qpos)
    gpos, gwxyz = geom_poses(walker, track.ghost_qpos)
    checked = 0
    for name, (p, q) in nodes.items():
        layer, _, rest = name.strip("/").partition("/")
        if layer not in ("body", "ghost"):
            continue
        g = int(rest.split("_")[0])
        want_p, want_q = (pos, wxyz) if layer == "body" else (gpos, gwxyz)
        assert p.shape == (len(track.qpos), 3), name
        np.testing.assert_allclose(p, want_p[:, g], atol=1e-6, err_msg=name)
        # q and -q are one rotation
        sign = np.sign(np.sum(q * want_q[:, g], axis=1, keepdims=True))
        np.testing.assert_allclose(q * sign, want_q[:, g], atol=1e-6, err_msg=name)
        checked += 1
    moving = int((walker.body_weldid[walker.geom_bodyid] != 0).sum())
    assert checked == walker.ngeom - 1 + moving  # every geom but the unmoved floor, and the ghost


def test_a_page_plays_offline_a_file_is_compact(lib2020, walker, tmp_path):
    """The .html page holds viser's client and the recording and names no address to fetch."""
    import re

    page = save_recording(_clip_track(lib2020, walker), tmp_path / "a.html").read_text()
    assert "__VISER_EMBED_DATA__" in page and "<html" in page.lower()
    assert re.findall(r"(?:src|href)=[\"']https?://", page) == []
    with pytest.raises(UserError, match="a .html or a .viser file"):
        save_recording(_clip_track(lib2020, walker), tmp_path / "a.mp4")


def test_tracks_refuse_mismatched_frames(walker):
    q = np.tile(walker.qpos0, (3, 1))
    with pytest.raises(ValueError, match="ghost_qpos must be"):
        Track("x", walker, q, 30.0, q[:2])
    with pytest.raises(ValueError, match="curve 'reward' must be"):
        Track("x", walker, q, 30.0, curves={"reward": np.zeros(2)})
