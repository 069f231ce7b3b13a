"""Recordings: what `comic view --save` writes plays back the poses it was given, frame for frame,
the scene moved so that the body stays in view, from the first frame (and back to it at the end)."""

from __future__ import annotations

import numpy as np
import pytest

from comic.errors import UserError
from comic.viz.recording import (
    FLOOR_PERIOD,
    Track,
    in_world,
    read_recording,
    root_xy,
    save_recording,
)
from comic.viz.scene import geom_poses


@pytest.fixture(scope="module")
def walker():
    from comic.sim.model import Arena, Ball, build_model

    return build_model(arena=Arena(ball=Ball())).model


def _clip_track(lib2020, model, ghost_shift=None, travel=0.0):
    """Frames of a test clip in the walker's model (the ball rolling along), a ghost offset, the
    body carried `travel` metres along x over the clip."""
    clip = lib2020[0]
    qpos = np.tile(model.qpos0, (12, 1))
    qpos[:, : clip.qpos.shape[1]] = clip.qpos[:12]
    qpos[:, 0] += np.linspace(0.0, travel, 12)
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
    track = _clip_track(lib2020, walker, ghost_shift=0.7, travel=3.0)
    path = save_recording(track, tmp_path / f"clip{suffix}", follow=False)
    nodes = in_world(read_recording(path, track.fps))
    assert "/world" not in nodes  # the camera fixed: the scene is not moved
    checked = _check_layers(nodes, track, np.zeros(3))
    moving = int((walker.body_weldid[walker.geom_bodyid] != 0).sum())
    assert checked == walker.ngeom - 1 + moving  # every geom but the unmoved floor, and the ghost


def _check_layers(nodes, track, shift) -> int:
    """How many body and ghost nodes are, at each frame, where MuJoCo put their geom, moved by
    `shift` ([3] or [T, 3]); a failed assertion where one is not."""
    pos, wxyz = geom_poses(track.model, track.qpos)
    gpos, gwxyz = geom_poses(track.model, track.ghost_qpos)
    checked = 0
    for name, (p, q) in nodes.items():
        top, layer, rest = (name.strip("/").split("/") + ["", ""])[:3]
        if top != "world" or layer not in ("body", "ghost"):
            continue
        g = int(rest.split("_")[0])
        want_p, want_q = (pos, wxyz) if layer == "body" else (gpos, gwxyz)
        assert p.shape == (len(track.qpos), 3), name
        np.testing.assert_allclose(p, want_p[:, g] + shift, atol=1e-6, err_msg=name)
        # q and -q are one rotation
        sign = np.sign(np.sum(q * want_q[:, g], axis=1, keepdims=True))
        np.testing.assert_allclose(q * sign, want_q[:, g], atol=1e-6, err_msg=name)
        checked += 1
    return checked


def test_the_camera_follows_the_body_the_floor_stays_under_it(lib2020, walker, tmp_path):
    """With the camera following (the default), the body's root stays, in the page, where it was
    at the first frame: everything but the floor moves back by the body's travel, and the floor
    by the travel less whole periods of its grid (its lines where they were, the plane under the
    body however far it goes)."""
    track = _clip_track(lib2020, walker, ghost_shift=0.7, travel=7.0)
    path = save_recording(track, tmp_path / "walk.html")
    nodes = in_world(read_recording(path, track.fps))
    root = root_xy(walker, track.qpos)
    travel = np.zeros((len(root), 3))
    travel[:, :2] = root - root[0]
    moving = int((walker.body_weldid[walker.geom_bodyid] != 0).sum())
    assert _check_layers(nodes, track, -travel) == walker.ngeom - 1 + moving
    body_root = next(n for n in nodes if n.startswith("/world/body/1_"))
    drawn = nodes[body_root][0][:, :2]  # the pelvis sways about the root, but travels not
    assert np.abs(drawn - drawn[0]).max() < 0.2 and travel[-1, 0] > 6.5  # the clip walks too
    floor = nodes["/floor"][0]
    assert np.all(np.abs(floor) <= FLOOR_PERIOD / 2 + 1e-9)
    whole = (floor - nodes["/world"][0]) / FLOOR_PERIOD
    np.testing.assert_allclose(whole, np.round(whole), atol=1e-9)
    assert np.ptp(nodes["/world"][0][:, 0]) > FLOOR_PERIOD  # it did travel past a period


@pytest.mark.parametrize("follow", [True, False])
def test_a_saved_page_opens_at_the_first_frame_and_ends_there(lib2020, walker, tmp_path, follow):
    """At time 0 a page shows the track's first frame (body and ghost); after its last update,
    what viser's client shows as it loops back to time 0.0, the first frame again, not the last
    (the page opened at a late frame when a slow browser's first tick ran past the end)."""
    track = _clip_track(lib2020, walker, ghost_shift=0.7, travel=2.0)
    path = save_recording(track, tmp_path / "walk.html", follow=follow)
    nodes = in_world(read_recording(path, track.fps, at=np.array([0.0, np.inf])))
    first = Track("first", walker, track.qpos[[0, 0]], track.fps, track.ghost_qpos[[0, 0]])
    moving = int((walker.body_weldid[walker.geom_bodyid] != 0).sum())
    assert _check_layers(nodes, first, np.zeros(3)) == walker.ngeom - 1 + moving
    frames = read_recording(path, track.fps)
    assert {len(p) for p, _ in frames.values()} == {len(track.qpos)}  # the end adds no frame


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
