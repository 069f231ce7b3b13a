"""First-person views of the walker (paper section 5: the corridors' egocentric camera).

- `ray_depth`: a depth image by ray casting (`mujoco.batch.Batch.ray`, MuJoCo's `mj_multiRay` per
  simulation) on a rows x cols grid over the egocentric camera's field of view (80 degrees), for the
  whole batch at once; cheap, and blind to colour;
- `CameraRenderer`: the 64 x 64 RGB (or depth) image of the same camera rendered offscreen
  (`MUJOCO_GL=egl`) environment by environment, as dm_control's `egocentric_camera` observable draws
  it (the walker's invisible geoms hidden).

Depths are z-depths (distance along the camera's optical axis, metres), as OpenGL's depth buffer
gives once linearised, so the two agree where they see the same surface.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np

EGOCENTRIC = "walker/egocentric"
"""The walker's head camera (dm_control's `egocentric_camera`: fovy 80 degrees)."""
WALKER_INVISIBLE_GROUP = 1
"""dm_control's `_WALKER_INVIS_GROUP`: geoms its egocentric camera does not draw."""
RAY_GROUPS = np.array([1, 0, 0, 0, 0, 0], np.uint8)
"""Geom groups rays hit: the arena's (group 0: ground, platforms, walls), not the walker's (1, 2)
nor a corridor's transparent side planes (3)."""


def camera_id(model: mujoco.MjModel, name: str = EGOCENTRIC) -> int:
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if i < 0:
        raise KeyError(f"camera {name!r} missing")
    return int(i)


def ray_grid(fovy_deg: float, rows: int, cols: int) -> np.ndarray:
    """[rows * cols, 3] directions in the camera frame (x right, y up, looking along -z, z = -1)
    through the centres of a rows x cols image of vertical field of view `fovy_deg` (square pixels),
    row 0 at the top as in a rendered image."""
    t = np.tan(np.deg2rad(fovy_deg) / 2)
    y = (1 - 2 * (np.arange(rows) + 0.5) / rows) * t
    x = (2 * (np.arange(cols) + 0.5) / cols - 1) * t * cols / rows
    xx, yy = np.meshgrid(x, y)
    return np.stack([xx.ravel(), yy.ravel(), -np.ones(rows * cols)], axis=1)


def bind_camera(batch) -> None:
    """Have `batch` copy out the cameras' poses after every call (`ray_depth` reads them)."""
    batch.bind("cam_xpos")
    batch.bind("cam_xmat")


def ray_depth(
    batch,
    model: mujoco.MjModel,
    rows: int = 16,
    cols: int = 16,
    max_depth: float = 10.0,
    camera: str = EGOCENTRIC,
    ids: np.ndarray | None = None,
) -> np.ndarray:
    """[B, rows, cols] z-depth (m) seen by `camera` in every simulation of `batch`, by ray casting
    from the current state; misses and anything farther read `max_depth`. The batch must have bound
    'cam_xpos' and 'cam_xmat' before its last call (`bind_camera`). `ids`: only those simulations
    ([n, rows, cols] then). The ray call refreshes the batch's bound outputs (sensordata, ...) from
    kinematics only: read them before it."""
    cam = camera_id(model, camera)
    dirs_cam = ray_grid(float(model.cam_fovy[cam]), rows, cols)
    sel = slice(None) if ids is None else ids
    xpos = batch.bind("cam_xpos")[sel, cam]
    xmat = batch.bind("cam_xmat")[sel, cam].reshape(-1, 3, 3)
    dirs = np.einsum("bij,nj->bni", xmat, dirs_cam)
    pnt = np.broadcast_to(xpos[:, None, :], dirs.shape)
    dist, _ = batch.ray(
        np.ascontiguousarray(pnt),
        np.ascontiguousarray(dirs),
        geomgroup=RAY_GROUPS,
        ids=None if ids is None else np.asarray(ids, np.int32),
    )
    depth = np.where(dist < 0, max_depth, np.minimum(dist, max_depth))
    return depth.reshape(-1, rows, cols)


class CameraRenderer:
    """Offscreen images of one camera for environments of a batch, one at a time.

    The renderer keeps its own copy of the model, so per-environment geometry (a corridor's boxes)
    can be written into it (`geom_pos`, `geom_size` of the given geoms) before each image."""

    def __init__(
        self,
        model: mujoco.MjModel,
        width: int = 64,
        height: int = 64,
        camera: str = EGOCENTRIC,
        shadows: bool = True,
    ):
        """`shadows`: as dm_control draws them (its 4096 x 4096 shadow map is ~98% of the time of a
        64 x 64 image on a software renderer: ~300 ms against ~7 ms without, here)."""
        self.model = copy.deepcopy(model)
        self.data = mujoco.MjData(self.model)
        self.camera = camera_id(self.model, camera)
        self.option = mujoco.MjvOption()
        self.option.geomgroup[WALKER_INVISIBLE_GROUP] = 0
        self.renderer = mujoco.Renderer(self.model, height, width)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(shadows)

    def render(
        self,
        qpos: np.ndarray,
        geoms: np.ndarray | None = None,
        boxes: np.ndarray | None = None,
        depth: bool = False,
    ) -> np.ndarray:
        """The image [H, W, 3] uint8 (or depth [H, W] float32, m) at qpos [nq]; `boxes` [k, 6]
        (centre, half sizes) placed at geom ids `geoms` [k] first."""
        m, d = self.model, self.data
        if geoms is not None and boxes is not None:
            m.geom_pos[geoms] = boxes[:, :3]
            m.geom_size[geoms] = boxes[:, 3:]
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)  # the light tracks the walker's centre of mass
        mujoco.mj_camlight(m, d)
        if depth:
            self.renderer.enable_depth_rendering()
        else:
            self.renderer.disable_depth_rendering()
        self.renderer.update_scene(d, camera=self.camera, scene_option=self.option)
        return self.renderer.render().copy()

    def close(self) -> None:
        self.renderer.close()
