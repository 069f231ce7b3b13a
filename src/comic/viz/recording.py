"""Poses per frame in a viser scene, and recordings of them that play with no server.

`Player` puts a model's geoms into a viser scene (the body, the arena; optionally the reference
as a translucent ghost) and poses them frame by frame from recorded qpos. `save_recording` plays
a `Track` once into viser's scene serializer: a `.viser` file (for viser's static client) or one
self-contained `.html` page (viser's client with the recording inside; it fetches nothing).
`read_recording` decodes either back into the poses per frame (the round trip the tests check).
"""

from __future__ import annotations

import base64
import contextlib
import io
import re
import socket
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from comic.viz.render import GHOST_RGBA
from comic.viz.scene import GeomMesh, geom_poses, model_meshes


@dataclass(frozen=True, eq=False)
class Track:
    """Something to play: the poses of `model` per frame, a reference ghost and curves over time."""

    name: str
    model: mujoco.MjModel
    qpos: np.ndarray
    """[T, model.nq] the pose of each frame."""
    fps: float
    ghost_qpos: np.ndarray | None = None
    """[T, model.nq] the reference at the same frames (drawn translucent), or None."""
    curves: dict[str, np.ndarray] = field(default_factory=dict)
    """Name -> [T] a figure per frame (reward, its terms, the fraction tracked so far)."""
    caption: str = ""

    def __post_init__(self) -> None:
        shape = (len(self.qpos), self.model.nq)
        if self.qpos.ndim != 2 or self.qpos.shape != shape or not len(self.qpos):
            raise ValueError(f"{self.name}: qpos must be [T >= 1, {self.model.nq}]")
        if self.ghost_qpos is not None and self.ghost_qpos.shape != shape:
            raise ValueError(f"{self.name}: ghost_qpos must be {shape} like qpos")
        for k, v in self.curves.items():
            if np.shape(v) != (shape[0],):
                raise ValueError(f"{self.name}: curve {k!r} must be [{shape[0]}]")


def _rgb(rgba: tuple[float, ...]) -> tuple[int, int, int]:
    return (int(255 * rgba[0]), int(255 * rgba[1]), int(255 * rgba[2]))


class Player:
    """A model's geoms in a viser scene (under /body and /ghost), posed per frame of a track."""

    def __init__(self, scene, model: mujoco.MjModel, ghost: bool = False):
        self.scene, self.model = scene, model
        self.meshes = model_meshes(model)
        moving = [m for m in self.meshes if m.moving]
        self.body = [self._add(f"/body/{m.geom}_{_safe(m.name)}", m, m.rgba) for m in self.meshes]
        self.ghost = [self._add(f"/ghost/{m.geom}_{_safe(m.name)}", m, GHOST_RGBA) for m in moving]
        self._moving = np.array([m.geom for m in moving], np.intp)
        self.grids = [self._grid(m) for m in self.meshes if _is_plane(model, m)]
        Poses = tuple[np.ndarray, np.ndarray] | None
        self._poses: Poses = None
        self._ghost_poses: Poses = None
        self.set_ghost_visible(ghost)

    def _add(self, name: str, m: GeomMesh, rgba: tuple[float, ...]):
        opacity = float(rgba[3]) if rgba[3] < 1 else None
        return self.scene.add_mesh_simple(
            name, m.vertices, m.faces, color=_rgb(rgba), opacity=opacity,
            side="front" if m.moving else "double",  # a floor seen from below too
        )  # fmt: skip

    def _grid(self, m: GeomMesh):
        """Lines a metre apart on a plane (a floor of one colour gives no sense of distance)."""
        size = np.ptp(m.vertices, axis=0)
        pos, wxyz = (p[0, m.geom] for p in geom_poses(self.model, self.model.qpos0[None]))
        return self.scene.add_grid(
            f"/grid/{m.geom}", float(size[0]), float(size[1]), cell_size=1.0, section_size=5.0,
            position=pos + 1e-3 * _z_axis(wxyz), wxyz=wxyz,
        )  # fmt: skip

    def set_ghost_visible(self, visible: bool) -> None:
        for h in self.ghost:
            h.visible = visible

    def load(self, track: Track) -> None:
        """Compute the poses of every frame of `track` (its model must be this player's)."""
        if track.model is not self.model:
            raise ValueError(f"{track.name}: the track's model is not the player's")
        self._poses = geom_poses(self.model, track.qpos)
        self._ghost_poses = None
        if track.ghost_qpos is not None:
            self._ghost_poses = geom_poses(self.model, track.ghost_qpos)
        self.set_ghost_visible(track.ghost_qpos is not None)
        self.show(0)

    def show(self, t: int) -> None:
        """Pose the body (and the ghost) as at frame `t` of the loaded track."""
        assert self._poses is not None, "load a track first"
        pos, wxyz = self._poses[0][t], self._poses[1][t]
        for m, h in zip(self.meshes, self.body, strict=True):
            h.position, h.wxyz = pos[m.geom], wxyz[m.geom]
        if self._ghost_poses is not None:
            gpos, gwxyz = self._ghost_poses[0][t], self._ghost_poses[1][t]
            for g, h in zip(self._moving, self.ghost, strict=True):
                h.position, h.wxyz = gpos[g], gwxyz[g]

    def remove(self) -> None:
        for h in (*self.body, *self.ghost, *self.grids):
            h.remove()


def _is_plane(model: mujoco.MjModel, m: GeomMesh) -> bool:
    return int(model.geom_type[m.geom]) == mujoco.mjtGeom.mjGEOM_PLANE


def _z_axis(wxyz: np.ndarray) -> np.ndarray:
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, wxyz)
    return rot.reshape(3, 3)[:, 2]


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", name) or "geom"


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on `host` now."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


PORTS_TRIED = 100
"""A server asked for a port that is taken takes the next free one among this many."""

START_TIMEOUT_S = 60.0
"""A viser server that has not started within this many seconds is given up on."""


def check_port(port: int, option: str = "port") -> None:
    """An `OptionError` (naming `option`) unless `port` is a TCP port, 1..65535, or 0 (any)."""
    from comic.errors import OptionError

    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise OptionError(option, port, "must be a TCP port, 1..65535 (or 0: any free one)")


def first_free_port(host: str, port: int) -> int:
    """The first of `PORTS_TRIED` ports from `port` (up to 65535) free on `host` now; a
    `UserError` if none is."""
    from comic.errors import UserError

    check_port(port)
    last = min(port + PORTS_TRIED - 1, 65535)
    problem = "taken"
    for p in range(port, last + 1):
        with socket.socket() as s:
            try:
                s.bind((host, p))
                return p
            except OSError as e:
                problem = e.strerror or str(e)
    raise UserError(f"--port {port}", f"no port of {port}..{last} free on {host} ({problem})")


def quiet_server(host: str = "127.0.0.1", port: int | None = None):
    """A viser server on `host` (loopback by default; `port`, or the next free one if it is
    taken; any free one for 0 or None), z up, its banner not printed. A server that cannot start is a `UserError` (viser's
    server thread would die and leave this one waiting for it forever)."""
    import threading
    import time

    import viser

    from comic.errors import UserError

    port = first_free_port(host, port) if port else free_port(host)  # 0, None: any free one
    made: dict = {}

    def start() -> None:
        try:
            made["server"] = viser.ViserServer(host=host, port=port, verbose=False)
        except Exception as e:
            made["error"] = e

    failed: list[BaseException | None] = []
    hook = threading.excepthook
    threading.excepthook = lambda args: failed.append(args.exc_value)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            starter = threading.Thread(target=start, daemon=True)
            starter.start()
            deadline = time.monotonic() + START_TIMEOUT_S
            while starter.is_alive() and not failed and time.monotonic() < deadline:
                starter.join(0.05)
    finally:
        threading.excepthook = hook
    if "server" not in made:
        e = made.get("error") or (failed[0] if failed else None)
        why = f"{type(e).__name__}: {e}" if e is not None else "it did not start in time"
        raise UserError(f"--port {port}", f"the viewer's server cannot start on {host} ({why})")
    server = made["server"]
    server.scene.set_up_direction("+z")
    return server


def aim(server, track: Track) -> None:
    """Point the camera new viewers open with at where the track's body starts."""
    x, y = (float(v) for v in track.qpos[0, :2])
    server.initial_camera.look_at = (x, y, 0.9)
    server.initial_camera.position = (x + 2.5, y - 3.0, 1.8)
    server.initial_camera.up = (0.0, 0.0, 1.0)


def save_recording(track: Track, path: str | Path) -> Path:
    """Write `track` played once as a recording: PATH.viser (viser's static client) or PATH.html
    (one self-contained page); returns the path."""
    path = Path(path)
    check_recording_path(path)
    server = quiet_server()
    try:
        player = Player(server.scene, track.model)
        player.load(track)
        aim(server, track)
        recorder = server.get_scene_serializer()
        for t in range(len(track.qpos)):
            player.show(t)
            recorder.insert_sleep(1.0 / track.fps)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix == ".html":
            path.write_text(recorder.as_html())
        else:
            path.write_bytes(recorder.serialize())
    finally:
        stop(server)
    return path


def check_recording_path(path: str | Path, option: str = "--save") -> None:
    """A `UserError` (naming `option`) unless `path` is a .html or .viser file that can be
    written: not a directory, in a directory that exists or can be made, and writable."""
    from comic.errors import UserError, check_output_file

    if Path(path).suffix not in (".html", ".viser"):
        raise UserError(f"{option} {path}", "a recording is a .html or a .viser file")
    check_output_file(path, option)


def stop(server) -> None:
    """Stop a viser server, quietly."""
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()


def _decode(path: Path) -> dict:
    """The message payload of a .viser file or of a page `save_recording` wrote."""
    import msgspec
    import zstandard

    data = path.read_bytes()
    if path.suffix == ".html":
        found = re.search(rb'__VISER_EMBED_DATA__="([A-Za-z0-9+/=]*)"', data)
        if found is None:
            raise ValueError(f"{path}: no viser recording in this page")
        data = base64.b64decode(found.group(1))
    size = int.from_bytes(data[:8], "little")
    inner = zstandard.ZstdDecompressor().decompress(data[8:], max_output_size=size)
    n = int.from_bytes(inner[:8], "little")
    return msgspec.msgpack.decode(inner[8 : 8 + n])


def read_recording(path: str | Path, fps: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per scene node of a recording played at `fps` frames per second, its pose at each frame:
    (positions [T, 3], orientations [T, 4] w x y z), T the recording's duration times `fps`;
    what a player of the file shows frame by frame. A node keeps its pose until an update moves
    it (viser sends only the changes)."""
    payload = _decode(Path(path))
    frames = int(round(float(payload["durationSeconds"]) * fps))
    times = (np.arange(frames) + 0.5) / fps  # mid-frame: after the frame's updates, before the next
    updates: dict[str, list[tuple[float, str, list[float]]]] = {}
    for time, message in payload["messages"]:
        kind = {"SetPositionMessage": "position", "SetOrientationMessage": "wxyz"}.get(
            message.get("type", "")
        )
        if kind is not None:
            updates.setdefault(message["name"], []).append((time, kind, message[kind]))
    return {name: _replay(u, times) for name, u in updates.items()}


def _replay(
    updates: list[tuple[float, str, list[float]]], times: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """[T, 3] positions and [T, 4] orientations of a node at `times` [T] (ascending) from its
    updates (time, field, value) in time order."""
    state = {"position": [0.0, 0.0, 0.0], "wxyz": [1.0, 0.0, 0.0, 0.0]}
    pos, wxyz, i = [], [], 0
    for t in times:
        while i < len(updates) and updates[i][0] <= t:
            state[updates[i][1]] = updates[i][2]
            i += 1
        pos.append(state["position"])
        wxyz.append(state["wxyz"])
    return np.array(pos), np.array(wxyz)
