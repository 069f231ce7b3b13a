"""A PNG strip of poses of a clip: the quickest look at what a clip contains."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from comic.body import Body
from comic.mocap.clip import Clip


def pose_strip(
    clip: Clip, body: Body, path: str | Path, num_poses: int = 8, size: int = 240
) -> Path:
    """Render `num_poses` evenly spaced frames of `clip` side by side into a PNG at `path`."""
    import imageio.v3 as iio

    model, data = body.model, body.make_data()
    frames = np.linspace(0, clip.num_frames - 1, num_poses).round().astype(int)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.distance, cam.elevation, cam.azimuth = 3.0, -10.0, 90.0
    images = []
    with mujoco.Renderer(model, size, size) as renderer:
        for t in frames:
            data.qpos[:] = clip.qpos[t]
            mujoco.mj_forward(model, data)
            cam.lookat[:] = data.xpos[body.root_id]
            cam.lookat[2] = 0.9
            renderer.update_scene(data, cam)
            images.append(renderer.render())
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, np.concatenate(images, axis=1))
    return path
