"""The CMU humanoid body (paper section 4): built once from dm_control's MJCF, simulated with `mujoco`.

dm_control is used only to *build* the model: the walker is attached to a flat floor exactly as
`MultiClipMocapTracking` does, the MJCF is serialised to XML, and from then on everything runs on a plain
`mujoco.MjModel`. `Body` is the index the rest of the code uses by name: which qpos entries are the 56
mocap joints, which bodies are tracked, which are end effectors and appendages.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Final

import mujoco
import numpy as np

PHYSICS_TIMESTEP = 0.005
"""Physics step of the tracking task (dm_control's `MultiClipMocapTracking` default), seconds."""

END_EFFECTORS = ("rradius", "lradius", "rfoot", "lfoot")
"""dm_control's `end_effectors` of the CMU humanoid, in its order."""
APPENDAGES = END_EFFECTORS + ("head",)
"""dm_control's `appendages_pos`: the end effectors with the head appended."""
DEFAULT_VERSION: Final = "2020"
"""The body every clip, task and command is for unless told otherwise: the paper's."""
VERSIONS = (DEFAULT_VERSION, "2019")
"""Body versions `build_mjcf` knows ('2019' only to read dm_control's test file)."""

PREFIX = "walker/"


@dataclass(frozen=True, eq=False)
class Body:
    """A compiled CMU humanoid and a by-name index into it.

    Every index array is into the compiled `model` (body ids, qpos / qvel addresses).
    """

    version: str
    """'2020' (the paper's body, the default) or '2019' (only to read dm_control's test file)."""
    model: mujoco.MjModel
    """Compiled model: floor + walker, physics step `PHYSICS_TIMESTEP`."""
    xml: str = field(repr=False)
    """The MJCF the model was compiled from (assets in `assets`)."""
    assets: dict[str, bytes] = field(repr=False)
    joint_names: tuple[str, ...]
    """The 56 mocap joints in dm_control's CMU order (= their qpos order)."""
    joint_qpos_adr: np.ndarray
    """[56] qpos address of each mocap joint."""
    joint_dof_adr: np.ndarray
    """[56] qvel address of each mocap joint."""
    body_names: tuple[str, ...]
    """Tracked bodies: every walker body except `root` (dm_control's `mocap_tracking_bodies`)."""
    body_ids: np.ndarray
    """[nb] model body id of each tracked body."""
    root_id: int
    """Body id of the walker's `root` body (its frame is the egocentric frame)."""
    free_body_id: int
    """Body id of the attachment frame that carries the free joint (its subtree is the walker)."""
    end_effector_ids: np.ndarray
    """[4] body ids of `END_EFFECTORS`."""
    appendage_ids: np.ndarray
    """[5] body ids of `APPENDAGES`."""
    head_id: int
    actuator_joint_ids: np.ndarray
    """[nu] index into `joint_names` of the joint each actuator drives (actuators are alphabetical)."""

    @property
    def nq(self) -> int:
        return int(self.model.nq)

    @property
    def nv(self) -> int:
        return int(self.model.nv)

    @property
    def nu(self) -> int:
        return int(self.model.nu)

    def body_index(self, name: str) -> int:
        """Index into `body_names` of a tracked body, e.g. 'lfoot'."""
        try:
            return self.body_names.index(name)
        except ValueError:
            raise KeyError(
                f"unknown body {name!r}; bodies are {', '.join(self.body_names)}"
            ) from None

    def joint_index(self, name: str) -> int:
        """Index into `joint_names` of a mocap joint, e.g. 'ltibiarx'."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(
                f"unknown joint {name!r}; joints are {', '.join(self.joint_names)}"
            ) from None

    def make_data(self) -> mujoco.MjData:
        return mujoco.MjData(self.model)


def build_mjcf(version: str = DEFAULT_VERSION, arena=None):
    """The dm_control arena (`arena`, default its floor) with the position-controlled CMU walker
    attached, and the walker.

    Returns (arena, walker) as dm_control MJCF objects, for callers that add to the model (sensors,
    props, terrain) before compiling.
    """
    if version not in VERSIONS:
        raise ValueError(f"body version must be one of {VERSIONS}, got {version!r}")
    from dm_control.locomotion import arenas
    from dm_control.locomotion.walkers import cmu_humanoid

    if version == "2020":
        walker = cmu_humanoid.CMUHumanoidPositionControlledV2020(name="walker")
    else:
        walker = cmu_humanoid.CMUHumanoidPositionControlled(name="walker")
    arena = arenas.Floor() if arena is None else arena
    walker.create_root_joints(arena.attach(walker))
    return arena, walker


@functools.lru_cache(maxsize=4)
def load_body(version: str = DEFAULT_VERSION) -> Body:
    """Build (once per process) and index the CMU humanoid of the given version."""
    arena, walker = build_mjcf(version)
    xml = arena.mjcf_model.to_xml_string()
    assets = arena.mjcf_model.get_assets()
    model = mujoco.MjModel.from_xml_string(xml, assets)
    model.opt.timestep = PHYSICS_TIMESTEP

    from dm_control.locomotion.walkers import cmu_humanoid

    joint_names = tuple(cmu_humanoid._CMU_MOCAP_JOINTS)
    jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, PREFIX + n) for n in joint_names]
    body_names = tuple(b.name for b in walker.mocap_tracking_bodies)

    def bid(name: str) -> int:
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, PREFIX + name)
        if i < 0:
            raise KeyError(f"body {name!r} not in the CMU humanoid {version}")
        return i

    actuator_joint = [
        joint_names.index(model.joint(model.actuator_trnid[a, 0]).name[len(PREFIX) :])
        for a in range(model.nu)
    ]
    return Body(
        version=version,
        model=model,
        xml=xml,
        assets=assets,
        joint_names=joint_names,
        joint_qpos_adr=np.asarray(model.jnt_qposadr[jids]),
        joint_dof_adr=np.asarray(model.jnt_dofadr[jids]),
        body_names=body_names,
        body_ids=np.array([bid(n) for n in body_names]),
        root_id=bid("root"),
        free_body_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, PREFIX),
        end_effector_ids=np.array([bid(n) for n in END_EFFECTORS]),
        appendage_ids=np.array([bid(n) for n in APPENDAGES]),
        head_id=bid("head"),
        actuator_joint_ids=np.array(actuator_joint),
    )
