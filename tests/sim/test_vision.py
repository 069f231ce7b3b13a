"""First-person views: ray-cast depth against the rendered depth of the same camera, and our
rendered egocentric image against dm_control's `egocentric_camera` observation."""

from __future__ import annotations

import numpy as np
import pytest

from comic.sim.vision import CameraRenderer, ray_depth, ray_grid
from comic.tasks.corridors import CorridorConfig, CorridorTask


def test_ray_grid_spans_the_field_of_view():
    d = ray_grid(90.0, 2, 4)
    assert d.shape == (8, 3) and (d[:, 2] == -1).all()
    np.testing.assert_allclose(d[0], [-1.5, 0.5, -1.0])  # top left: tan(45) = 1, aspect 2
    np.testing.assert_allclose(d[-1], [1.5, -0.5, -1.0])


@pytest.fixture(scope="module")
def wall_ahead():
    """A walls corridor with one wall across it 3 m ahead of the standing walker."""
    task = CorridorTask("walls", CorridorConfig(num_envs=2, nthread=1))
    task.reset(0)
    task.set_layout(np.array([0]), [np.array([[3.0, 0.0, 1.5, 0.08, 5.0, 1.5]])])
    task.start_at(np.array([0]), task.sim.qpos[:1].copy(), task.sim.qvel[:1].copy())
    return task


def test_ray_depth_and_rendered_depth_agree_on_the_wall(wall_ahead):
    task = wall_ahead
    rays = ray_depth(task.sim.batch, task.tm.model, 16, 16, max_depth=10.0)[0]
    renderer = CameraRenderer(task.tm.model, 64, 64)
    image = renderer.render(task.sim.qpos[0], task._slots, task.boxes[0], depth=True)
    renderer.close()
    # the ray through a 16-grid pixel centre falls between 64-grid pixels 4k+1 and 4k+2
    rendered = image.reshape(16, 4, 16, 4)[:, 1:3, :, 1:3].mean(axis=(1, 3))
    wall_rays, wall_rendered = rays < 2.9, rendered < 2.9
    # the wall (the face at 2.92 m from the root, nearer to the head's camera) fills the middle
    # rows; above it the sky (rays miss), below it the floor and the walker's own body
    assert wall_rays[1:12].all() and not wall_rays[0].any()
    both = wall_rays[:12] & wall_rendered[:12]
    assert both.sum() >= 0.95 * wall_rays[:12].sum()
    np.testing.assert_allclose(rays[:12][both], rendered[:12][both], atol=0.03)
    other = ray_depth(task.sim.batch, task.tm.model, 16, 16, max_depth=10.0, ids=np.array([1]))[0]
    assert (other[1:12] > 3.5).all()  # environment 1 has its own layout: no wall there
    # the task's 'depth' observation is the same image
    np.testing.assert_allclose(task.obs["depth"][0, :, :, 0], rays, atol=1e-5)


def test_rendered_image_is_dm_controls(wall_ahead):
    from tests.tasks.test_corridors_oracle import dm_boxes, dm_env

    env, _ = dm_env("walls", seed=7)
    ts = env.reset()
    theirs = np.asarray(ts.observation["walker/egocentric_camera"])
    task = wall_ahead
    boxes = dm_boxes(env, "walls")
    task.set_layout(np.array([1]), [boxes])
    renderer = CameraRenderer(task.tm.model, 64, 64)
    ours = renderer.render(env.physics.data.qpos, task._slots, task.boxes[1])
    renderer.close()
    fast = CameraRenderer(task.tm.model, 64, 64, shadows=False)
    unshaded = fast.render(env.physics.data.qpos, task._slots, task.boxes[1])
    fast.close()
    diff = np.abs(ours.astype(int) - theirs.astype(int))
    print("mean |diff|", diff.mean(), "max", diff.max())
    assert theirs.shape == ours.shape == (64, 64, 3)
    assert diff.max() <= 2  # measured: 0 (the same renderer on the same scene)
    assert theirs.std() > 10  # a real image: walls, floor and sky
    # without shadows (the task's fast default) only the shadows differ
    off = np.abs(unshaded.astype(int) - theirs.astype(int)).max(axis=2)
    print("without shadows: mean", off.mean(), "pixels off by > 8:", (off > 8).mean())
    assert off.mean() < 8
