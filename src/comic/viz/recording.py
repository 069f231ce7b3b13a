"""Poses per frame in a viser scene, and recordings of them that play with no server.

`Player` puts a model's geoms into a viser scene (the body, the arena; optionally the reference
as a translucent ghost) and poses them frame by frame from recorded qpos. A camera that follows the
body is the scene moved under a camera that stays put: everything but the floor hangs under
`WORLD`, shifted each frame by the body's horizontal travel since the first frame, and the floor
under `FLOOR`, shifted by the same modulo its grid's period, so the body stays where the camera
looks and the floor (a plane, endless to MuJoCo) under it. `save_recording` plays a `Track` once
into viser's scene serializer: a `.viser` file (for viser's static client) or one self-contained
`.html` page (viser's client with the recording inside; it fetches nothing), which opens at the
first frame. `read_recording` decodes either back into the poses per frame (the round trip the
tests check).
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


WORLD = "/world"
"""The scene node the body, the ghost and the arena's props hang under (moved to follow the body)."""
FLOOR = "/floor"
"""The scene node the floor planes and their grids hang under."""
FLOOR_PERIOD = 5.0
"""Metres after which a floor's grid repeats (its section lines, `Player._grid`)."""


def root_xy(model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
    """[T, 2] the x, y of the model's first free joint (the walker's root) at each frame of
    `qpos` [T, nq]; zeros for a model with no free joint."""
    free = np.flatnonzero(np.asarray(model.jnt_type) == mujoco.mjtJoint.mjJNT_FREE)
    if not len(free):
        return np.zeros((len(qpos), 2))
    adr = int(model.jnt_qposadr[free[0]])
    return np.asarray(qpos[:, adr : adr + 2], np.float64)


def follow_offsets(travel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The positions of `WORLD` and `FLOOR` that keep a body `travel` [2] (x, y) from where it
    started where it started: minus the travel, and minus the travel less whole grid periods
    (within half a period), so the floor's lines move as the world's would."""
    d = np.asarray(travel, np.float64)
    r = d - FLOOR_PERIOD * np.round(d / FLOOR_PERIOD)
    return np.array([-d[0], -d[1], 0.0]), np.array([-r[0], -r[1], 0.0])


def _rgb(rgba: tuple[float, ...]) -> tuple[int, int, int]:
    return (int(255 * rgba[0]), int(255 * rgba[1]), int(255 * rgba[2]))


class Player:
    """A model's geoms in a viser scene (`WORLD`/body/..., `WORLD`/ghost/...; the floor's under
    `FLOOR`), posed per frame of a track; with `follow`, the scene moves so that the body's root
    stays where it was at the track's first frame (a camera that follows the body)."""

    def __init__(self, scene, model: mujoco.MjModel, ghost: bool = False, follow: bool = True):
        self.scene, self.model, self.follow = scene, model, follow
        self.meshes = model_meshes(model)
        self.frames = [scene.add_frame(n, show_axes=False) for n in (WORLD, FLOOR)]
        moving = [m for m in self.meshes if m.moving]
        self.body = [self._add(self._parent(m) + "/body", m, m.rgba) for m in self.meshes]
        self.ghost = [self._add(f"{WORLD}/ghost", m, GHOST_RGBA) for m in moving]
        self._moving = np.array([m.geom for m in moving], np.intp)
        self.grids = [self._grid(m) for m in self.meshes if _is_plane(model, m)]
        Poses = tuple[np.ndarray, np.ndarray] | None
        self._poses: Poses = None
        self._ghost_poses: Poses = None
        self._root = np.zeros((1, 2))
        self.set_ghost_visible(ghost)

    def _parent(self, m: GeomMesh) -> str:
        return FLOOR if _is_plane(self.model, m) else WORLD

    def _add(self, layer: str, m: GeomMesh, rgba: tuple[float, ...]):
        opacity = float(rgba[3]) if rgba[3] < 1 else None
        return self.scene.add_mesh_simple(
            f"{layer}/{m.geom}_{_safe(m.name)}", m.vertices, m.faces, color=_rgb(rgba), opacity=opacity,
            side="front" if m.moving else "double",  # a floor seen from below too
        )  # fmt: skip

    def _grid(self, m: GeomMesh):
        """Lines a metre apart on a plane (a floor of one colour gives no sense of distance)."""
        size = np.ptp(m.vertices, axis=0)
        pos, wxyz = (p[0, m.geom] for p in geom_poses(self.model, self.model.qpos0[None]))
        return self.scene.add_grid(
            f"{FLOOR}/grid/{m.geom}", float(size[0]), float(size[1]), cell_size=1.0, section_size=5.0,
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
        self._root = root_xy(self.model, track.qpos)
        self.set_ghost_visible(track.ghost_qpos is not None)
        self.show(0)

    def offsets(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """The positions of `WORLD` and `FLOOR` at frame `t`: zeros unless `follow`."""
        travel = self._root[t] - self._root[0] if self.follow else np.zeros(2)
        return follow_offsets(travel)

    def show(self, t: int) -> None:
        """Pose the body (and the ghost) as at frame `t` of the loaded track, and the scene
        under the camera (`offsets`)."""
        assert self._poses is not None, "load a track first"
        for h, p in zip(self.frames, self.offsets(t), strict=True):
            h.position = p
        pos, wxyz = self._poses[0][t], self._poses[1][t]
        for m, h in zip(self.meshes, self.body, strict=True):
            h.position, h.wxyz = pos[m.geom], wxyz[m.geom]
        if self._ghost_poses is not None:
            gpos, gwxyz = self._ghost_poses[0][t], self._ghost_poses[1][t]
            for g, h in zip(self._moving, self.ghost, strict=True):
                h.position, h.wxyz = gpos[g], gwxyz[g]

    def remove(self) -> None:
        for h in (*self.body, *self.ghost, *self.grids, *self.frames):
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


def save_recording(track: Track, path: str | Path, follow: bool = True) -> Path:
    """Write `track` played once as a recording: PATH.viser (viser's static client) or PATH.html
    (one self-contained page), the camera following the body unless not `follow`; returns the
    path. It starts, and ends, at the track's first frame."""
    path = Path(path)
    check_recording_path(path)
    server = quiet_server()
    try:
        player = Player(server.scene, track.model, follow=follow)
        player.load(track)
        aim(server, track)
        recorder = server.get_scene_serializer()
        for t in range(len(track.qpos)):
            player.show(t)
            recorder.insert_sleep(1.0 / track.fps)
        # viser's client, reaching the end, applies every update up to there and then shows time
        # 0.0 (it starts over at the next tick, or never when a slow tick is a whole loop): the
        # first frame again at the end keeps it from showing the last frame at time 0.0
        player.show(0)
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


NodePoses = dict[str, tuple[np.ndarray, np.ndarray]]
"""Scene node -> (positions [T, 3], orientations [T, 4] w x y z) at T times."""


def read_recording(path: str | Path, fps: float, at: np.ndarray | None = None) -> NodePoses:
    """Per scene node of a recording played at `fps` frames per second, its pose (in its parent
    node's frame) at each frame, T the recording's duration times `fps`: what a player of the
    file shows frame by frame; or at the times `at` [T] (seconds, ascending; inf: after every
    update, what viser's client shows when it loops). A node keeps its pose until an update
    moves it (viser sends only the changes)."""
    payload = _decode(Path(path))
    frames = int(round(float(payload["durationSeconds"]) * fps))
    times = (np.arange(frames) + 0.5) / fps  # mid-frame: after the frame's updates, before the next
    if at is not None:
        times = np.asarray(at, np.float64)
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


def in_world(poses: NodePoses) -> NodePoses:
    """`poses` (each node's in its parent's frame, as `read_recording` gives them) in the world:
    each composed with those of the nodes above it (a node with no pose is where its parent is)."""
    out: NodePoses = {}
    for name, (pos, wxyz) in poses.items():
        parts = name.strip("/").split("/")
        for i in range(len(parts) - 1, 0, -1):
            parent = poses.get("/" + "/".join(parts[:i]))
            if parent is not None:
                pos = parent[0] + _rotate(parent[1], pos)
                wxyz = _qmul(parent[1], wxyz)
        out[name] = (pos, wxyz)
    return out


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[T, 4] the products a b of quaternions (w x y z) [T, 4]."""
    aw, av, bw, bv = a[:, :1], a[:, 1:], b[:, :1], b[:, 1:]
    w = aw * bw - np.sum(av * bv, axis=1, keepdims=True)
    return np.concatenate([w, aw * bv + bw * av + np.cross(av, bv)], axis=1)


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """[T, 3] vectors v [T, 3] rotated by unit quaternions q [T, 4] (w x y z)."""
    u, w = q[:, 1:], q[:, :1]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)
