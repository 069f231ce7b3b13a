"""One MuJoCo model of the walker in an arena, with the sensors every walker task reads.

`build_model(version, timestep, arena)` composes the CMU humanoid (dm_control's MJCF, built once),
an arena (dm_control's flat floor, plus boxes and a free ball where a task asks for them) and the
feature sensors, and compiles them. The walker comes first in the model, so its qpos, qvel, body
and actuator indices are those of `comic.body.Body` whatever the arena adds after it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from comic.body import (
    APPENDAGES,
    DEFAULT_VERSION,
    END_EFFECTORS,
    PHYSICS_TIMESTEP,
    PREFIX,
    Body,
    build_mjcf,
    load_body,
)


@dataclass(frozen=True, eq=False)
class SensorGroup:
    """Where one feature lies in `sensordata`: indices and the per-environment shape."""

    index: np.ndarray
    """[n] indices into a sensordata row."""
    shape: tuple[int, ...]
    """Per-environment shape of the feature, e.g. (nb, 3)."""

    def take(self, sensordata: np.ndarray) -> np.ndarray:
        """[B, *shape] from sensordata [B, nsensordata]."""
        return sensordata[:, self.index].reshape(sensordata.shape[0], *self.shape)


@dataclass(frozen=True)
class Box:
    """A fixed box in the world (a wall, a platform): centre and half-sizes in metres."""

    pos: tuple[float, float, float]
    size: tuple[float, float, float]
    rgba: tuple[float, float, float, float] = (0.5, 0.5, 0.55, 1.0)


@dataclass(frozen=True)
class Ball:
    """A free ball (dm_control's soccer ball: radius about 0.12 m, 0.45 kg)."""

    radius: float = 0.117
    mass: float = 0.45
    rgba: tuple[float, float, float, float] = (0.9, 0.9, 0.9, 1.0)


CORRIDOR_KINDS = ("gaps", "walls")


@dataclass(frozen=True)
class Corridor:
    """dm_control's corridor arenas (`arenas.corridors.GapsCorridor` / `WallsCorridor`): the ground
    plane and side planes of `EmptyCorridor` for a corridor `width` x `length` m, and `slots` boxes
    that each environment places itself (platforms of gaps in body 'ground', walls in body
    'walls'); `comic.tasks.corridors` draws them. Boxes move per environment, so the model turns
    the collision midphase off (its bounding-volume trees are compiled for one layout)."""

    kind: str
    width: float = 10.0
    length: float = 100.0
    slots: int = 120

    def __post_init__(self) -> None:
        if self.kind not in CORRIDOR_KINDS:
            raise ValueError(f"corridor kind must be one of {CORRIDOR_KINDS}, got {self.kind!r}")


@dataclass(frozen=True)
class Arena:
    """What surrounds the walker: the flat floor (or a corridor), and optional boxes and a ball."""

    boxes: tuple[Box, ...] = ()
    ball: Ball | None = None
    ground_contacts: bool = False
    """Add sensors counting the walker's contacts with the ground geoms (the floor; a corridor's
    ground plane and platforms): all of them and those of each foot's subtree, for termination on
    non-foot contact."""
    corridor: Corridor | None = None


FLOOR = Arena()
"""The flat floor of dm_control's tracking task."""


@dataclass(frozen=True, eq=False)
class WalkerModel:
    """The CMU humanoid in an arena, compiled with the feature sensors, and where they lie."""

    body: Body
    """By-name index (body ids, qpos addresses) of the walker; the same in `model`, whose arena
    only adds after it."""
    model: mujoco.MjModel
    sensors: dict[str, SensorGroup] = field(repr=False)
    """Feature name → its sensordata indices; see `build_model`."""
    arena: Arena = FLOOR
    ball_qpos: slice | None = None
    """Where the ball's free joint lies in qpos (7) ... """
    ball_qvel: slice | None = None
    """... and in qvel (6), when the arena has a ball."""
    slot_geoms: np.ndarray | None = None
    """[slots] geom ids of a corridor's boxes."""


def _add_arena(arena_mjcf, arena: Arena) -> None:
    for i, box in enumerate(arena.boxes):
        arena_mjcf.worldbody.add(
            "geom", name=f"box_{i}", type="box", pos=box.pos, size=box.size, rgba=box.rgba
        )
    if arena.ball is not None:
        b = arena.ball
        ball = arena_mjcf.worldbody.add("body", name="ball", pos=(0.0, 0.0, b.radius))
        ball.add("freejoint", name="ball_root")
        ball.add(
            "geom", name="ball_geom", type="sphere", size=(b.radius,), mass=b.mass, rgba=b.rgba
        )
        arena_mjcf.sensor.add("framepos", name="ball_pos", objtype="xbody", objname=ball)
        arena_mjcf.sensor.add("framelinvel", name="ball_vel", objtype="xbody", objname=ball)


def build_model(
    version: str = DEFAULT_VERSION, timestep: float = PHYSICS_TIMESTEP, arena: Arena = FLOOR
) -> WalkerModel:
    """Compile the humanoid of `version` in `arena` with the feature sensors.

    Sensor groups (per environment):
      body_pos_world [nb, 3], body_quat_world [nb, 4]: tracked bodies (xbody frames);
      root_pos_world [3], root_axes [3, 3] (the root's frame axes, [axis, xyz]);
      com_world [3]: centre of mass of the walker (subtree of the free-joint frame);
      appendages_ego [5, 3]: end effectors and head relative to the root, in the root frame;
      end_effectors_ego [4, 3], gyro [3], velocimeter [3], accelerometer [3], touch [nt],
      torque [ntq]: the walker's own sensors, in its order;
      with a ball: ball_pos_world [3], ball_vel_world [3];
      with `ground_contacts`: ground_contacts [sets, 3] (per ground set: all, left foot, right
      foot; see `GROUND_CONTACT_SUBTREES`); in a corridor: com_vel_world [3] (the walker's
      centre-of-mass velocity, dm_control's `subtree_linvel` of its root).
    """
    from dm_control import mjcf

    body = load_body(version)
    corridor = None if arena.corridor is None else _corridor_mjcf(arena.corridor)
    arena_mjcf, walker = build_mjcf(version, corridor)
    sens = walker.mjcf_model.sensor
    root = walker.mjcf_model.find("body", "root")
    tracked = [walker.mjcf_model.find("body", n) for n in body.body_names]
    for b in tracked:
        sens.add("framepos", name=f"track_pos_{b.name}", objtype="xbody", objname=b)
    for b in tracked:
        sens.add("framequat", name=f"track_quat_{b.name}", objtype="xbody", objname=b)
    sens.add("framepos", name="track_root_pos", objtype="xbody", objname=root)
    for axis in "xyz":
        sens.add(f"frame{axis}axis", name=f"track_root_{axis}axis", objtype="xbody", objname=root)
    for n in APPENDAGES:
        b = walker.mjcf_model.find("body", n)
        sens.add(
            "framepos", name=f"track_app_{n}", objtype="xbody", objname=b, reftype="xbody",
            refname=root,
        )  # fmt: skip
    if arena.corridor is not None:
        sens.add("subtreelinvel", name="track_com_vel", body=root)
    frame = mjcf.get_attachment_frame(walker.mjcf_model)
    arena_mjcf.mjcf_model.sensor.add("subtreecom", name="track_com", body=frame)
    _add_arena(arena_mjcf.mjcf_model, arena)

    spec = mujoco.MjSpec.from_string(
        arena_mjcf.mjcf_model.to_xml_string(), arena_mjcf.mjcf_model.get_assets()
    )
    if arena.ground_contacts:
        _add_ground_contact_sensors(spec, _ground_sets(arena.corridor))
    model = spec.compile()
    model.opt.timestep = timestep
    slots = None
    if arena.corridor is not None:
        _stat_without_slots(spec, model)
        model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MIDPHASE)
        slots = np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"slot_{i}")
             for i in range(arena.corridor.slots)]
        )  # fmt: skip
    _check_walker_first(model, body)
    sensors = _sensor_groups(model, body)
    ball_q = ball_v = None
    if arena.ball is not None:
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "ball_root")
        ball_q = slice(int(model.jnt_qposadr[j]), int(model.jnt_qposadr[j]) + 7)
        ball_v = slice(int(model.jnt_dofadr[j]), int(model.jnt_dofadr[j]) + 6)
    return WalkerModel(body, model, sensors, arena, ball_q, ball_v, slots)


GROUND_CONTACT_SUBTREES = {"all": "root", "lfoot": "lfoot", "rfoot": "rfoot"}
"""Ground-contact sensor name -> the walker subtree whose contacts with the ground it counts."""


def _corridor_mjcf(c: Corridor):
    """dm_control's corridor arena of kind `c.kind`, its planes laid out (`regenerate`), its own
    boxes replaced by `c.slots` boxes parked far below, named 'slot_i'."""
    import numpy.random as npr
    from dm_control.locomotion.arenas import corridors

    if c.kind == "gaps":
        arena = corridors.GapsCorridor(corridor_width=c.width, corridor_length=c.length)
    else:
        arena = corridors.WallsCorridor(corridor_width=c.width, corridor_length=c.length)
    arena.regenerate(npr.RandomState(0))
    arena._ground_plane.name = "ground_plane"
    # as RunThroughCorridor.initialize_episode_mjcf sets them (the egocentric camera's clipping)
    arena.mjcf_model.visual.map.znear = 0.00025
    arena.mjcf_model.visual.map.zfar = 4.0
    rgba = (0.5, 0.5, 0.5, 1.0) if c.kind == "gaps" else (1.0, 1.0, 1.0, 1.0)
    holder = arena.mjcf_model.find("body", "ground" if c.kind == "gaps" else "walls")
    for g in list(holder.geom):
        g.remove()
    for i in range(c.slots):
        holder.add(
            "geom", type="box", name=f"slot_{i}", pos=PARKED, size=(0.01, 0.01, 0.01), rgba=rgba
        )
    return arena


def _stat_without_slots(spec: mujoco.MjSpec, model: mujoco.MjModel) -> None:
    """Give `model` the centre and extent of its arena without the parked boxes, as dm_control's
    model of a corridor has (they scale the camera's clipping planes and the shadows)."""
    for geom in [g for g in spec.geoms if g.name.startswith("slot_")]:
        spec.delete(geom)
    bare = spec.compile()
    model.stat.center[:] = bare.stat.center
    model.stat.extent = bare.stat.extent


PARKED = (0.0, 0.0, -11.0)
"""Where a corridor's unused boxes wait: below the ground plane (at 0, or -10 in gaps), where
nothing reaches them, and inside the arena's bounds, so the model's extent (which scales the
camera's clipping planes and shadows) stays dm_control's."""


def _ground_sets(corridor: Corridor | None) -> list[tuple[mujoco.mjtObj, str]]:
    """The ground contact sets of an arena (dm_control's `ground_geoms`): the floor's world body;
    a corridor's ground plane, and for gaps its platforms' body."""
    if corridor is None:
        return [(mujoco.mjtObj.mjOBJ_BODY, "world")]
    sets = [(mujoco.mjtObj.mjOBJ_GEOM, "ground_plane")]
    if corridor.kind == "gaps":
        sets.append((mujoco.mjtObj.mjOBJ_BODY, "ground"))
    return sets


def _add_ground_contact_sensors(
    spec: mujoco.MjSpec, ground: list[tuple[mujoco.mjtObj, str]]
) -> None:
    """Contact sensors ('found': the number of contacts) between walker subtrees and each ground
    set; summed over the sets, `all - lfoot - rfoot` counts the non-foot contacts (dm_control's
    foot geoms are those of the foot bodies' subtrees, toes included)."""
    for k, (reftype, refname) in enumerate(ground):
        for name, subtree in GROUND_CONTACT_SUBTREES.items():
            s = spec.add_sensor(
                name=f"ground_contacts_{name}_{k}",
                type=mujoco.mjtSensor.mjSENS_CONTACT,
                objtype=mujoco.mjtObj.mjOBJ_XBODY,  # a subtree
                objname=PREFIX + subtree,
                reftype=reftype,
                refname=refname,
            )
            s.intprm[0] = 1  # data: 'found'
            s.intprm[1] = 0  # no reduction
            s.intprm[2] = 1


def _check_walker_first(model: mujoco.MjModel, body: Body) -> None:
    """The walker's indices in `model` are the body index's (the arena only adds after it)."""
    bm = body.model
    same = (
        model.nu == body.nu
        and model.nbody >= bm.nbody
        and model.njnt >= bm.njnt
        and np.array_equal(model.jnt_qposadr[: bm.njnt], bm.jnt_qposadr)
        and np.array_equal(model.jnt_dofadr[: bm.njnt], bm.jnt_dofadr)
    )
    if not same:
        raise RuntimeError("the arena moved the walker's indices: add it after the walker")


def _sensor_groups(model: mujoco.MjModel, body: Body) -> dict[str, SensorGroup]:
    def idx(names: list[str]) -> np.ndarray:
        out: list[int] = []
        for n in names:
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, n)
            if i < 0:
                raise KeyError(f"sensor {n!r} missing")
            out.extend(range(model.sensor_adr[i], model.sensor_adr[i] + model.sensor_dim[i]))
        return np.asarray(out, dtype=np.intp)

    def of_type(t: mujoco.mjtSensor) -> list[str]:
        return [model.sensor(i).name for i in range(model.nsensor) if model.sensor_type[i] == t]

    nb = len(body.body_names)
    p = PREFIX
    touch, torque = of_type(mujoco.mjtSensor.mjSENS_TOUCH), of_type(mujoco.mjtSensor.mjSENS_TORQUE)
    groups = {
        "body_pos_world": SensorGroup(
            idx([p + f"track_pos_{n}" for n in body.body_names]), (nb, 3)
        ),
        "body_quat_world": SensorGroup(
            idx([p + f"track_quat_{n}" for n in body.body_names]), (nb, 4)
        ),
        "root_pos_world": SensorGroup(idx([p + "track_root_pos"]), (3,)),
        # frame axes are the columns of xmat: stored as [axis, xyz] and transposed on read.
        "root_axes": SensorGroup(idx([p + f"track_root_{a}axis" for a in "xyz"]), (3, 3)),
        "com_world": SensorGroup(idx(["track_com"]), (3,)),
        "appendages_ego": SensorGroup(
            idx([p + f"track_app_{n}" for n in APPENDAGES]), (len(APPENDAGES), 3)
        ),
        "end_effectors_ego": SensorGroup(
            idx([p + f"{n}_end_effector" for n in END_EFFECTORS]), (len(END_EFFECTORS), 3)
        ),
        "gyro": SensorGroup(idx(of_type(mujoco.mjtSensor.mjSENS_GYRO)), (3,)),
        "velocimeter": SensorGroup(idx(of_type(mujoco.mjtSensor.mjSENS_VELOCIMETER)), (3,)),
        "accelerometer": SensorGroup(idx(of_type(mujoco.mjtSensor.mjSENS_ACCELEROMETER)), (3,)),
        "touch": SensorGroup(idx(touch), (len(touch),)),
        "torque": SensorGroup(idx(torque), (3 * len(torque),)),
    }
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, "ground_contacts_all_0") >= 0:
        sets = sum(
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, f"ground_contacts_all_{k}") >= 0
            for k in range(2)
        )
        names = [f"ground_contacts_{n}_{k}" for k in range(sets) for n in GROUND_CONTACT_SUBTREES]
        groups["ground_contacts"] = SensorGroup(idx(names), (sets, len(GROUND_CONTACT_SUBTREES)))
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, p + "track_com_vel") >= 0:
        groups["com_vel_world"] = SensorGroup(idx([p + "track_com_vel"]), (3,))
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, "ball_pos") >= 0:
        groups["ball_pos_world"] = SensorGroup(idx(["ball_pos"]), (3,))
        groups["ball_vel_world"] = SensorGroup(idx(["ball_vel"]), (3,))
    return groups
