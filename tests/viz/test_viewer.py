"""`comic view`: the server on 127.0.0.1 serves viser's page and stops; the viewer plays clips
and a run's rollouts (the reference as the ghost, the reward and its terms over time)."""

from __future__ import annotations

import shutil
import threading
import urllib.request

import numpy as np
import pytest

from comic.errors import UserError
from comic.viz.recording import stop
from comic.viz.scene import geom_poses
from comic.viz.viewer import clip_loaders, follow, open_viewer, run_loaders, serve


@pytest.fixture(scope="module")
def clips_dir(lib2020, tmp_path_factory):
    out = tmp_path_factory.mktemp("clips")
    lib2020.save(out)
    return out


@pytest.fixture(scope="module")
def tiny_run(clips_dir, tmp_path_factory):
    from comic.agents.config import TrainConfig
    from comic.agents.networks import NetworkConfig
    from comic.agents.train import train
    from comic.tasks.tracking import TrackingTaskConfig

    run = tmp_path_factory.mktemp("run") / "run"
    config = TrainConfig(
        task=TrackingTaskConfig(data=str(clips_dir)), network=NetworkConfig(width=16, latent_size=8),
        num_envs=2, unroll_length=8, total_steps=16, eval_every_steps=0, eval_envs=2,
        run_dir=str(run), progress=False,
    )  # fmt: skip
    train(config)
    return run


def _body_pose(viewer, g):
    h = viewer.player.body[[m.geom for m in viewer.player.meshes].index(g)]
    return np.asarray(h.position), np.asarray(h.wxyz)


def test_server_on_loopback_serves_the_client_page_plays_and_stops(lib2020, clips_dir):
    loaders, first = clip_loaders(None, str(clips_dir))
    assert set(loaders) == set(lib2020.names) and first == lib2020.names[0]
    server, viewer = serve(loaders, first, port=0)
    port = server.get_port()
    try:
        assert server.get_host() == "127.0.0.1"
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10).read().decode()
        assert "<html" in page.lower() and "viser" in page.lower()
        # play advances the frame by the clip's rate times the speed; the body follows
        track = viewer.track
        viewer.speed.value = 2.0
        viewer.tick(3.5 / track.fps / 2.0)
        assert viewer.frame.value == 3
        pos, _ = geom_poses(track.model, track.qpos[3:4])
        g = next(m.geom for m in viewer.player.meshes if m.moving)
        np.testing.assert_allclose(_body_pose(viewer, g)[0], pos[0, g], atol=1e-6)
        viewer.playing.value = False
        viewer.tick(1.0)
        assert viewer.frame.value == 3  # paused
        viewer.frame.value = 7  # scrubbed
        pos, _ = geom_poses(track.model, track.qpos[7:8])
        np.testing.assert_allclose(_body_pose(viewer, g)[0], pos[0, g], atol=1e-6)
        viewer.select(lib2020.names[1])  # picked
        assert viewer.track.name == lib2020.names[1] and viewer.frame.value == 0
        assert not any(h.visible for h in viewer.player.ghost)  # a clip has no ghost
    finally:
        stop(server)
    with pytest.raises(OSError):
        urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2)


@pytest.mark.slow
def test_run_rollouts_with_the_reference_ghost_and_reward_terms(tiny_run, lib2020):
    from comic.viz.rollouts import rollout_clips

    loaders, first = run_loaders(tiny_run)
    assert set(loaders) == set(lib2020.names)
    track = loaders[first]()
    rollout = rollout_clips(tiny_run, (first,))[0]
    np.testing.assert_array_equal(track.qpos, rollout.qpos)
    np.testing.assert_array_equal(track.ghost_qpos, rollout.ref_qpos)
    terms = {k: v for k, v in track.curves.items() if k not in ("reward", "tracked")}
    assert len(terms) == 5  # the tracking reward's named terms, which sum to it
    np.testing.assert_allclose(sum(terms.values()), track.curves["reward"], atol=1e-5)
    np.testing.assert_allclose(track.curves["tracked"][-1], rollout.tracked)
    server, viewer = serve(loaders, first, port=0)
    try:
        assert all(h.visible for h in viewer.player.ghost)
        assert viewer.plot is not None
        assert "tracked" in viewer.info.content
    finally:
        stop(server)


@pytest.mark.slow
def test_live_rerolls_on_a_newer_checkpoint(tiny_run, tmp_path):
    """`--live`: a new checkpoint in the run makes the viewer roll out again."""
    from comic.agents.checkpoints import latest_checkpoint

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    loaders, first = run_loaders(run)
    calls = []
    counted = {k: (lambda f=f: calls.append(1) or f()) for k, f in loaders.items()}
    server, viewer = serve(counted, first, port=0)
    halt = threading.Event()
    shown = latest_checkpoint(run)
    watcher = threading.Thread(target=follow, args=(viewer, run, halt, shown, 0.05))
    try:
        watcher.start()
        halt.wait(0.2)
        assert len(calls) == 1  # nothing new: no re-roll
        shutil.copy(shown, run / "checkpoints" / f"step_999999999999{shown.suffix}")
        for _ in range(600):
            if "step_999999999999" in viewer.info.content:
                break
            halt.wait(0.05)
        assert len(calls) == 2
        assert "step_999999999999" in viewer.info.content
    finally:
        halt.set()
        watcher.join()
        stop(server)


def test_comic_view_save_and_bad_input(clips_dir, lib2020, tmp_path, capsys):
    from comic.cli import view
    from comic.viz.recording import read_recording

    name = lib2020.names[0]
    view(name, data=str(clips_dir), save=str(tmp_path / "clip.viser"))
    assert f"{name}: {lib2020[0].num_frames} frames" in capsys.readouterr().out
    nodes = read_recording(tmp_path / "clip.viser", 1.0 / lib2020[0].dt)
    assert {len(p) for p, _ in nodes.values()} == {lib2020[0].num_frames}
    assert "/world" in nodes  # the camera follows the body: the scene moves under it
    view(name, data=str(clips_dir), save=str(tmp_path / "fixed.viser"), follow=False)
    assert "/world" not in read_recording(tmp_path / "fixed.viser", 1.0 / lib2020[0].dt)
    with pytest.raises(UserError, match="--live follows a run"):
        view(name, data=str(clips_dir), live=True)
    with pytest.raises(UserError, match="no clip 'nope'"):
        view("nope", data=str(clips_dir))
    with pytest.raises(UserError, match="nothing called 'x' to show"):
        view(None, data=str(clips_dir), show="x")
    with pytest.raises(ValueError, match="--checkpoint goes with a run"):
        open_viewer(name, str(clips_dir), None, "ck.pkl")


def test_comic_view_serves_until_ctrl_c(clips_dir, lib2020):
    """The command itself: `comic view CLIP` prints its 127.0.0.1 address, serves the page there,
    and Ctrl-C (SIGINT) stops it with status 0."""
    import re
    import signal
    import subprocess
    import sys

    # Ctrl-C as a terminal gives it, even where the tests run with SIGINT ignored (nohup, `&`):
    # a process started so keeps ignoring it, and Python then installs no handler of its own
    ctrl_c = "import runpy, signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
    ctrl_c += "runpy.run_module('comic.cli', run_name='__main__')"
    proc = subprocess.Popen(
        [sys.executable, "-c", ctrl_c, "view", lib2020.names[0], "--data", str(clips_dir),
         "--port", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        lines: list[str] = []
        found = None
        while found is None and len(lines) < 50:  # warnings may come first
            lines.append(proc.stdout.readline())
            found = re.search(r"http://127\.0\.0\.1:(\d+)", lines[-1])
        assert found, "".join(lines)
        page = urllib.request.urlopen(found.group(0), timeout=10).read().decode()
        assert "<html" in page.lower()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 0, proc.stdout.read()
    finally:
        proc.kill()


def test_the_camera_follows_the_body_and_the_panel_fixes_it(lib2020):
    """The body's root stays where it started as a clip carries it 7 m (the scene moves under
    the camera); unticking "Follow the body" puts the scene back where MuJoCo has it."""
    from comic.sim.model import build_model
    from comic.viz.recording import Track

    model = build_model().model
    clip = lib2020[0]
    qpos = np.array(clip.qpos)
    qpos[:, 0] += np.linspace(0.0, 7.0, len(qpos))
    track = Track("far", model, qpos, 1.0 / clip.dt)
    server, viewer = serve({"far": lambda: track}, "far", port=0)
    try:
        assert viewer.follow_body.value is True
        last = len(qpos) - 1
        viewer.frame.value = last
        pos, _ = geom_poses(model, qpos[[0, last]])
        g = next(m.geom for m in viewer.player.meshes if m.moving)
        world = np.asarray(viewer.player.frames[0].position)
        travel = qpos[last, :2] - qpos[0, :2]
        np.testing.assert_allclose(world[:2], -travel, atol=1e-9)
        np.testing.assert_allclose(_body_pose(viewer, g)[0] + world, pos[1, g] - [*travel, 0])
        viewer.follow_body.value = False
        np.testing.assert_allclose(np.asarray(viewer.player.frames[0].position), 0.0)
        np.testing.assert_allclose(_body_pose(viewer, g)[0], pos[1, g], atol=1e-6)
        viewer.select("far")  # a track picked again keeps the choice
        assert viewer.player.follow is False
    finally:
        stop(server)
    _, fixed = serve({"far": lambda: track}, "far", port=0, follow=False)
    try:
        assert fixed.follow_body.value is False and fixed.player.follow is False
    finally:
        stop(fixed.server)


def test_per_step_figures_align_with_frames():
    from comic.viz.viewer import _per_frame

    np.testing.assert_array_equal(_per_frame(np.array([1.0, 2.0]), 2), [1.0, 2.0])
    np.testing.assert_array_equal(_per_frame(np.array([1.0, 2.0]), 3), [1.0, 2.0, np.nan])


def test_a_port_outside_1_to_65535_is_refused_before_anything_starts():
    """`comic view --port 99999` (also 65536, -5): the server thread died with a traceback and
    the command waited forever; now an OptionError before a clip is read or a server started."""
    from comic.errors import OptionError
    from comic.viz.viewer import view_command

    for port in (99999, 65536, -5):
        with pytest.raises(OptionError) as e:
            view_command("no-such-clip", "no-such-data", None, None, None, False, port)
        assert str(e.value) == f"port must be a TCP port, 1..65535 (or 0: any free one), got {port}"


def test_a_server_that_cannot_start_is_one_error(monkeypatch):
    """A server whose thread dies starting (here: port 65535 taken, so viser tries 65536) is a
    UserError at once, not a wait for ever."""
    import socket
    import time

    from comic.viz import recording

    with socket.socket() as held:
        try:
            held.bind(("127.0.0.1", 65535))
            held.listen()
        except OSError:
            pass  # taken by someone else already: as good
        monkeypatch.setattr(recording, "first_free_port", lambda host, port: 65535)
        start = time.monotonic()
        with pytest.raises(UserError, match="the viewer's server cannot start on 127.0.0.1"):
            recording.quiet_server("127.0.0.1", 8080)
        assert time.monotonic() - start < 30


def test_a_taken_port_gives_the_next_free_one():
    import socket

    from comic.viz.recording import first_free_port, free_port

    port = free_port()
    with socket.socket() as held:
        held.bind(("127.0.0.1", port))
        held.listen()
        assert first_free_port("127.0.0.1", port) > port
