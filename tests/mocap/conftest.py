"""Known motions of our own body and the points the retargeter tracks on it: the oracle against
which the skeleton-file importers (ASF/AMC, BVH) are tested."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import pytest

from comic.body import Body
from comic.mocap.dm_control_h5 import import_h5


@dataclass(frozen=True, eq=False)
class Motion:
    name: str
    body: Body
    qpos: np.ndarray
    """[T, nq]"""
    dt: float


@pytest.fixture(scope="session")
def cmu_motions(dm_test_file, body2019, body2020) -> dict[str, Motion]:
    """dm_control's real 2019 test clips, and one 2020 motion made from a real clip by moving every
    joint by up to 0.4 rad within its range (the 2020 body has the same joints)."""
    lib = import_h5(dm_test_file, body2019)
    out = {c.name: Motion(c.name, body2019, c.qpos, c.dt) for c in lib.clips}
    qpos = lib.clips[0].qpos.copy()
    rng = np.random.default_rng(7)
    lo, hi = body2020.model.jnt_range[1:].T  # joint 0 is the free joint
    qpos[:, 7:] = np.clip(qpos[:, 7:] + rng.uniform(-0.4, 0.4, qpos[:, 7:].shape), lo, hi)
    out["synthetic2020"] = Motion("synthetic2020", body2020, qpos, lib.clips[0].dt)
    return out


def _rig_keypoints(body: Body, qpos: np.ndarray) -> dict[str, np.ndarray]:
    """Keypoint -> [T, 3] world positions of the points `retarget` tracks on `body`, plus 'pelvis'
    (the root body's origin), by MuJoCo forward kinematics."""
    from comic.mocap.rig import make_rig

    rig = make_rig(body)
    data = body.make_data()
    out = {k: np.empty((len(qpos), 3)) for k in (*rig.keypoint_names, "pelvis")}
    for t, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(body.model, data)
        for i, k in enumerate(rig.keypoint_names):
            b = rig.keypoint_body[i]
            out[k][t] = data.xpos[b] + data.xmat[b].reshape(3, 3) @ rig.keypoint_local[i]
        out["pelvis"][t] = data.xpos[body.root_id]
    return out


def _rig_pelvis_frames(body: Body, qpos: np.ndarray) -> np.ndarray:
    """[T, 3, 3] the retargeter's pelvis frame (forward, left, up) of `body` in each frame."""
    from comic.mocap.rig import make_rig

    rig = make_rig(body)
    data = body.make_data()
    out = np.empty((len(qpos), 3, 3))
    for t, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(body.model, data)
        out[t] = data.xmat[body.root_id].reshape(3, 3) @ rig.pelvis_offset
    return out


@pytest.fixture(scope="session")
def rig_keypoints():
    return _rig_keypoints


@pytest.fixture(scope="session")
def rig_pelvis_frames():
    return _rig_pelvis_frames
