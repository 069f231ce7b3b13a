"""`comic view`: clips and a run's policy in the browser (viser, served on 127.0.0.1).

A clip set plays with play, pause, scrub, speed and a clip picker. A run shows its mean policy on
a clip from the clip's first frame (`comic.viz.rollouts.rollout_clips`, the whole-clip
evaluation) with the reference as a translucent ghost, or one episode of its other tasks, and
beside it the reward, its terms and the fraction of the clip tracked so far, over time. `--live`
re-rolls when a newer checkpoint appears. The camera follows the body (the scene moves under it,
`comic.viz.recording.Player`) unless "Follow the body" is unticked in the panel (or `--no-follow`).
Poses come from our CPU simulation; the browser only draws them.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from comic.agents.runs import is_pretrained, resolve
from comic.viz.recording import Player, Track, aim

Loaders = dict[str, Callable[[], Track]]
"""Name shown in the picker -> a function making its track (called when first picked)."""

COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f")


def clip_loaders(target: str | None, data: str) -> tuple[Loaders, str]:
    """Tracks of reference clips: the clip set `data` (or the one clip file `target`, .npz),
    and the name to show first (`target`, default the set's first clip)."""
    from comic.mocap.clip import CLIP_SUFFIX
    from comic.mocap.data import open_clip, open_library
    from comic.sim.model import build_model

    model = build_model().model
    if target is not None and target.endswith(CLIP_SUFFIX):
        clips = {Path(target).stem: open_clip(target, data)}
    else:
        lib = open_library(data)
        if target is not None and target not in lib.names:
            raise ValueError(f"no clip {target!r} in {data}; its clips: {', '.join(lib.names)}")
        clips = {n: lib[n] for n in lib.names}

    def make(name: str) -> Callable[[], Track]:
        c = clips[name]
        caption = f"{name}: {c.num_frames} frames, {c.duration:.1f} s"
        return lambda: Track(name, model, c.qpos, 1.0 / c.dt, caption=caption)

    first = Path(target).stem if target is not None else next(iter(clips))
    return {n: make(n) for n in clips}, first


def run_loaders(run: str | Path, checkpoint: str | Path | None = None) -> tuple[Loaders, str]:
    """Tracks of a run's mean policy (its newest checkpoint, or `checkpoint`): one per clip of a
    tracking run (the reference as the ghost) and one per other task of the run."""
    from comic.agents.runs import open_run
    from comic.viz.rollouts import rollout_clips, rollout_task, walker_task_names

    opened = open_run(run)
    loaders: Loaders = {}
    if opened.config.task_name == "tracking":
        task = opened.tracking_task()
        model, fps = task.tm.model, 1.0 / task.control_timestep

        def clip(name: str) -> Callable[[], Track]:
            def make() -> Track:
                r = rollout_clips(opened, (name,), checkpoint, task)[0]
                curves = {"reward": r.reward, **r.terms}
                curves["tracked"] = np.arange(1, len(r.reward) + 1) / max(r.max_length, 1)
                end = "lost track" if r.terminated else "reached the end"
                caption = (
                    f"{name}: tracked {r.tracked:.2f} of the clip ({end}), upright {r.upright:.2f}"
                )
                return Track(name, model, r.qpos, fps, r.ref_qpos, curves, caption)

            return make

        for c in task.usable_clips:
            loaders[task.library.names[c]] = clip(task.library.names[c])

    def other(name: str) -> Callable[[], Track]:
        def make() -> Track:
            r = rollout_task(opened, name, checkpoint)
            # the episode's first frame has no reward yet: its frames are one more than its steps
            curves = {
                k: np.resize(v, len(r.qpos)) for k, v in {"reward": r.reward, **r.terms}.items()
            }
            end = "terminated" if r.terminated else "ran its time"
            caption = f"{name}: {len(r.reward)} steps ({end})"
            return Track(name, r.model, r.qpos, r.fps, None, curves, caption)

        return make

    for name in walker_task_names(opened):
        loaders[name] = other(name)
    if not loaders:
        raise ValueError(f"{run}: nothing to show")
    return loaders, next(iter(loaders))


def _per_frame(per_step: np.ndarray, frames: int) -> np.ndarray:
    """[frames] a figure of the step leaving each frame; NaN for a last frame no step left (an
    episode cut at its step limit keeps one frame more than it took steps)."""
    out = np.full(frames, np.nan)
    out[: min(frames, len(per_step))] = per_step[:frames]
    return out


class Viewer:
    """The GUI of one viser server: a picker over `loaders`, play/pause, frame, speed, whether
    the camera follows the body, a plot."""

    def __init__(self, server, loaders: Loaders, first: str, follow: bool = True):
        self.server, self.loaders = server, loaders
        self._lock = threading.RLock()
        self._cache: dict[str, Track] = {}
        self.player: Player | None = None
        self.track: Track | None = None
        self.plot = None
        self._clock = 0.0
        self.note = ""
        """A line shown under the figures (the checkpoint shown, with --live)."""
        gui = server.gui
        self.picker = gui.add_dropdown("Show", tuple(loaders), initial_value=first)
        self.playing = gui.add_checkbox("Play", True)
        self.frame = gui.add_slider("Frame", 0, 1, 1, 0)
        self.speed = gui.add_slider("Speed", 0.1, 4.0, 0.1, 1.0)
        self.follow_body = gui.add_checkbox(
            "Follow the body", follow, hint="The camera moves with the body (off: it stays put)"
        )
        self.info = gui.add_markdown("")
        self.picker.on_update(lambda _: self.select(self.picker.value))
        self.frame.on_update(lambda _: self._show(int(self.frame.value)))
        self.follow_body.on_update(lambda _: self.set_follow(bool(self.follow_body.value)))
        self.select(first)

    def select(self, name: str) -> None:
        """Show track `name` from its first frame (rolled out now if not yet)."""
        with self._lock:
            if name not in self._cache:
                self.info.content = f"rolling out {name} ..."
                self._cache[name] = self.loaders[name]()
            track = self._cache[name]
            if self.player is None or self.player.model is not track.model:
                if self.player is not None:
                    self.player.remove()
                self.player = Player(self.server.scene, track.model)
            self.player.follow = bool(self.follow_body.value)
            self.player.load(track)
            aim(self.server, track)
            self.track, self._clock = track, 0.0
            self.frame.max = max(len(track.qpos) - 1, 1)
            self.frame.value = 0
            self._set_plot(track)
            self._show(0)

    def set_follow(self, on: bool) -> None:
        """Let the camera follow the body (`on`) or stay put; the cameras of the browsers
        connected move with the scene, so that what they show does not jump."""
        with self._lock:
            if self.player is None:
                return
            t = int(self.frame.value)
            before = self.player.offsets(t)[0]
            self.player.follow = on
            shift = self.player.offsets(t)[0] - before
            for client in self.server.get_clients().values():
                try:  # position moves the camera and the point it looks at together
                    client.camera.position = np.asarray(client.camera.position) + shift
                except AssertionError:  # a browser that has not sent its camera yet
                    pass
            self._show(t)

    def reload(self, note: str = "") -> None:
        """Forget the tracks made so far and show the picked one anew (a newer checkpoint)."""
        with self._lock:
            self._cache.clear()
            self.note = note
            self.select(self.picker.value)

    def _set_plot(self, track: Track) -> None:
        from viser import uplot

        if self.plot is not None:
            self.plot.remove()
            self.plot = None
        if not track.curves:
            return
        x = np.arange(len(track.qpos)) / track.fps
        series = [uplot.Series(label="time (s)")] + [
            uplot.Series(label=k, stroke=COLOURS[i % len(COLOURS)], width=2)
            for i, k in enumerate(track.curves)
        ]
        data = (x, *(np.asarray(v, np.float64) for v in track.curves.values()))
        self.plot = self.server.gui.add_uplot(
            data, tuple(series), title="over time", aspect=1.4,
            scales={"x": uplot.Scale(time=False)},  # seconds, not dates
        )  # fmt: skip

    def _show(self, t: int) -> None:
        with self._lock:
            if self.player is None or self.track is None:
                return
            t = min(max(t, 0), len(self.track.qpos) - 1)
            self.player.show(t)
            figures = ", ".join(f"{k} {v[t]:.3f}" for k, v in self.track.curves.items())
            lines = [
                self.track.caption,
                f"frame {t + 1} of {len(self.track.qpos)}",
                figures,
                self.note,
            ]
            self.info.content = "\n\n".join(x for x in lines if x)

    def tick(self, dt: float) -> None:
        """Advance playback by `dt` seconds of wall time (looping at the track's end)."""
        with self._lock:
            if self.track is None or not self.playing.value:
                return
            self._clock += dt * float(self.speed.value)
            t = int(self._clock * self.track.fps) % len(self.track.qpos)
            if t != int(self.frame.value):
                self.frame.value = t


def follow(
    viewer: Viewer, run: str | Path, stop: threading.Event, seen: Path | None, every: float = 2.0
) -> None:
    """Re-roll the viewer's track each time run `run` writes a checkpoint newer than `seen` (the
    one shown), checking every `every` seconds until `stop`."""
    from comic.agents.checkpoints import latest_checkpoint

    while not stop.wait(every):
        newest = latest_checkpoint(resolve(run))
        if newest is not None and newest != seen:
            seen = newest
            viewer.reload(f"checkpoint {newest.name}")


def play(viewer: Viewer, stop: threading.Event, seconds: float | None = None) -> None:
    """Drive playback at 30 updates per second until `stop` is set (or `seconds` pass)."""
    start = last = time.monotonic()
    while not stop.wait(1 / 30):
        now = time.monotonic()
        viewer.tick(now - last)
        last = now
        if seconds is not None and now - start >= seconds:
            return


def open_viewer(
    target: str | None, data: str, show: str | None, checkpoint: str | None
) -> tuple[Loaders, str, bool]:
    """What `comic view TARGET` shows: the loaders, the one to show first, and whether TARGET
    is a run directory (else clips)."""
    is_run = target is not None and (is_pretrained(target) or Path(target).is_dir())
    if is_run:
        loaders, first = run_loaders(target, checkpoint)  # type: ignore[arg-type]
    elif checkpoint is not None:
        raise ValueError("--checkpoint goes with a run directory, not a clip")
    else:
        loaders, first = clip_loaders(target, data)
    if show is not None:
        if show not in loaders:
            raise ValueError(f"nothing called {show!r} to show; there are: {', '.join(loaders)}")
        first = show
    return loaders, first, is_run


def serve(loaders: Loaders, first: str, port: int = 8080, follow: bool = True):
    """A viser server on 127.0.0.1:`port` (the next free one if taken) with a `Viewer` (its
    camera following the body to begin with unless not `follow`)."""
    from comic.viz.recording import quiet_server

    server = quiet_server("127.0.0.1", port)
    return server, Viewer(server, loaders, first, follow)


def view_command(
    target: str | None, data: str, show: str | None, checkpoint: str | None,
    save: str | None, live: bool, port: int, follow_body: bool = True,
) -> None:  # fmt: skip
    """`comic view` (see `comic.cli.view`): serve until Ctrl-C, or write --save's file."""
    from comic.agents.checkpoints import latest_checkpoint
    from comic.errors import ClipError, UserError
    from comic.viz.recording import check_port, check_recording_path, save_recording, stop

    check_port(port)  # before anything is loaded or started
    if save is not None:
        check_recording_path(save, "--save")
    try:
        shown = latest_checkpoint(resolve(target)) if live and target is not None else None
        loaders, first, is_run = open_viewer(target, data, show, checkpoint)
        if live and not is_run:
            raise ValueError("--live follows a run: give a run directory")
        if live and checkpoint is not None:
            raise ValueError("--live follows the newest checkpoint: drop --checkpoint")
        if save is not None:
            track = loaders[first]()
            path = save_recording(track, save, follow_body)
            print(f"wrote {path} ({first}: {len(track.qpos)} frames at {track.fps:g} fps)")
            return
        server, viewer = serve(loaders, first, port, follow_body)
    except ClipError:
        raise
    except (FileNotFoundError, ValueError) as e:
        raise UserError(f"comic view {target or ''}".strip(), str(e)) from None
    print(f"comic view: http://127.0.0.1:{server.get_port()} (Ctrl-C stops)", flush=True)
    halt = threading.Event()
    if live:
        args = (viewer, target, halt, shown)
        threading.Thread(target=follow, args=args, daemon=True).start()
    try:
        play(viewer, halt)
    except KeyboardInterrupt:
        pass
    finally:
        halt.set()
        stop(server)
