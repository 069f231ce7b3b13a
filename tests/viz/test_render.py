"""Playback video of a reference clip, rendered offscreen through EGL."""

from __future__ import annotations

import json

import numpy as np
import pytest

from comic.errors import UserError
from comic.viz.render import follow_lookat, render_playback


def test_playback_mp4_has_one_frame_per_clip_frame(dm_test_file, body2019, tmp_path):
    import imageio.v3 as iio

    from comic.mocap.dm_control_h5 import import_h5

    clip = import_h5(dm_test_file, body2019)[0].slice(0, 4)
    path = render_playback(clip, tmp_path / "clip.mp4", width=96, height=64)
    frames = iio.imread(path)
    assert frames.shape == (4, 64, 96, 3)
    # the humanoid moves: consecutive frames differ, and a frame is not one flat colour
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).max() > 20
    assert frames[0].std() > 5


def test_follow_lookat_trails_the_root():
    xy = np.stack([np.arange(5.0), np.zeros(5)], axis=1)
    out = follow_lookat(xy, smoothing=0.5)
    np.testing.assert_allclose(out[:, 0], [0, 0.5, 1.25, 2.125, 3.0625])
    assert (out[1:, 0] < xy[1:, 0]).all()


def test_ghost_is_drawn_over_the_pose(lib2020, body2020, tmp_path):
    """The reference ghost adds translucent geoms: frames with it differ from frames without it,
    most where the ghost's pose differs from the body's."""
    import imageio.v3 as iio

    from comic.viz.render import render_poses

    qpos = lib2020[0].qpos[:3]
    away = qpos.copy()
    away[:, 0] += 0.8  # the ghost a step to the side
    plain = iio.imread(render_poses(body2020, qpos, 30, tmp_path / "a.mp4", width=96, height=64))
    same = iio.imread(render_poses(body2020, qpos, 30, tmp_path / "b.mp4", qpos, 96, 64))
    aside = iio.imread(render_poses(body2020, qpos, 30, tmp_path / "c.mp4", away, 96, 64))
    assert plain.shape == same.shape == aside.shape == (3, 64, 96, 3)
    diff = lambda a, b: np.abs(a.astype(int) - b.astype(int)).mean()  # noqa: E731
    assert diff(plain, aside) > diff(plain, same) > 0.0
    # an offset ghost is the ghost of the moved poses
    moved = render_poses(
        body2020, qpos, 30, tmp_path / "e.mp4", qpos, 96, 64, ghost_offset=(0.8, 0.0)
    )
    np.testing.assert_array_equal(iio.imread(moved), aside)
    with pytest.raises(ValueError, match="ghost_qpos must be"):
        render_poses(body2020, qpos, 30, tmp_path / "d.mp4", qpos[:2])


def test_comic_render_run_writes_one_video_per_clip(lib2020, tmp_path, capsys):
    """`comic render --run RUN`: the mean policy of a (tiny) run on each clip, one frame per step
    it tracked, and its tracked fraction printed."""
    import imageio.v3 as iio

    from comic.agents.commands import eval_cli
    from comic.agents.config import TrainConfig
    from comic.agents.networks import NetworkConfig
    from comic.agents.train import train
    from comic.cli import render
    from comic.tasks.tracking import TrackingTaskConfig
    from comic.viz.rollouts import rollout_clips

    lib2020.save(tmp_path / "clips")
    run = tmp_path / "run"
    config = TrainConfig(
        task=TrackingTaskConfig(data=str(tmp_path / "clips")),
        network=NetworkConfig(width=16, latent_size=8),
        num_envs=2,
        unroll_length=8,
        total_steps=16,
        eval_every_steps=0,
        eval_envs=2,
        run_dir=str(run),
        progress=False,
    )
    train(config)
    render(run=str(run), width=96, height=64)
    printed = capsys.readouterr().out
    rollouts = {r.clip: r for r in rollout_clips(run)}
    for clip in lib2020.names:
        frames = iio.imread(run / "videos" / f"{clip}.mp4")
        rollout = rollouts[clip]
        assert frames.shape == (len(rollout.reward), 64, 96, 3)
        assert iio.imread(run / "videos" / f"{clip}.png").shape == (64, 6 * 96, 3)
        assert f"{clip}: tracked {rollout.tracked:.2f} of the clip" in printed
        assert f"upright {rollout.upright:.2f}, reward per step" in printed
    # `comic eval` lists the same fractions per clip
    eval_cli(str(run))
    figures = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for clip in lib2020.names:
        assert figures[f"clip/{clip}/tracked"] == rollouts[clip].tracked
        assert figures[f"clip/{clip}/upright"] == pytest.approx(rollouts[clip].upright)
    with pytest.raises(UserError, match="not in the run's data"):
        render(run=str(run), clip=("nope",))
    with pytest.raises(UserError, match="one of --playback CLIP, --run RUN or --experts SET"):
        render()


@pytest.mark.slow
def test_comic_render_run_of_a_joint_run_shows_each_task(lib2020, tmp_path, capsys):
    """A joint run (tracking with get-up and catching): one episode video of each complementary
    task, the ball in the catching one, beside the clips' videos."""
    import imageio.v3 as iio

    from comic.agents.commands import train_cli
    from comic.cli import render

    lib2020.save(tmp_path / "clips")
    run = tmp_path / "joint"
    train_cli(
        ["--data", str(tmp_path / "clips"), "--joint", "get_up=0.25", "catch=0.25",
         "--num-envs", "8", "--steps", "64", "--eval-every-steps", "0", "--eval-envs", "2",
         "--width", "16", "--latent-size", "8", "--no-progress", "--run-dir", str(run)]
    )  # fmt: skip
    render(run=str(run), width=96, height=64)
    printed = capsys.readouterr().out
    for name in ("get_up", "catch", *lib2020.names):
        assert iio.imread(run / "videos" / f"{name}.mp4").shape[1:] == (64, 96, 3)
    assert "get_up: 300 steps (ran its time)" in printed


@pytest.mark.slow  # the default run covers videos: test_comic_render_run_writes_one_video_per_clip
def test_a_corridor_video_shows_its_course_and_the_camera_view(tmp_path):
    """`comic render --run` of a walls run: the episode's course is in the model rendered (the
    boxes where the task put environment 0's), and the egocentric camera's 64 x 64 view, scaled to
    the frame's height, is drawn beside the body."""
    import imageio.v3 as iio

    from comic.cli import main
    from comic.tasks.corridors import WallsConfig, _builder
    from comic.viz.rollouts import rollout_task

    run = tmp_path / "walls"
    main(["train", "--task", "walls", "--vision", "none", "--num-envs", "2", "--unroll-length",
          "8", "--steps", "16", "--eval-every-steps", "0", "--eval-envs", "1", "--width", "16",
          "--latent-size", "4", "--no-progress", "--nthread", "1", "--run-dir", str(run)])  # fmt: skip
    main(["render", "--run", str(run), "--width", "64", "--height", "48"])
    frames = iio.imread(run / "videos" / "walls.mp4")
    rollout = rollout_task(run, "walls")
    assert frames.shape == (len(rollout.reward), 48, 64 + 48, 3)
    view = frames[:, :, 64:].astype(float)
    assert view.std() > 5 and np.abs(view[0] - frames[0, :, :48]).mean() > 5
    task = _builder("walls")(WallsConfig(vision="none"), 1)
    task.reset(0)
    slots = task.tm.slot_geoms
    np.testing.assert_array_equal(rollout.model.geom_pos[slots], task.boxes[0, :, :3])
    np.testing.assert_array_equal(rollout.model.geom_size[slots], task.boxes[0, :, 3:])
    assert not np.array_equal(task.tm.model.geom_pos[slots], task.boxes[0, :, :3])
    assert rollout.camera == "walker/egocentric"
