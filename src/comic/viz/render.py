"""Videos: `comic render --playback CLIP` plays a reference clip (the tracking targets of section 4);
`comic render --run RUN` shows a trained policy tracking clips, the reference drawn over it.

Rendering is offscreen through EGL (`MUJOCO_GL=egl`, Mesa llvmpipe on CPU-only machines). The camera
follows the root at a fixed distance, with its height held constant so the floor stays put.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from comic.agents.runs import Run, open_run, videos_dir
from comic.body import Body, load_body
from comic.mocap.clip import Clip
from comic.mocap.data import DEFAULT_DATA
from comic.sim.vision import CameraRenderer


def follow_lookat(root_xy: np.ndarray, smoothing: float = 0.9) -> np.ndarray:
    """[T, 2] camera targets trailing the root path [T, 2] (exponential smoothing, no lag at t=0)."""
    out = np.empty_like(root_xy, dtype=np.float64)
    out[0] = root_xy[0]
    for t in range(1, len(root_xy)):
        out[t] = smoothing * out[t - 1] + (1 - smoothing) * root_xy[t]
    return out


def render_playback(
    clip: Clip,
    path: str | Path,
    body: Body | None = None,
    width: int = 640,
    height: int = 480,
) -> Path:
    """Write an MP4 of `clip` played back kinematically at its own frame rate; returns the path."""
    body = body or load_body(clip.body_version)
    if body.version != clip.body_version:
        raise ValueError(f"clip is for body {clip.body_version}, not {body.version}")
    return render_poses(body, clip.qpos, 1.0 / clip.dt, path, width=width, height=height)


GHOST_RGBA = (0.3, 0.6, 1.0, 0.35)
"""Colour of the reference pose drawn with a simulated one: translucent blue."""


def render_poses(
    body: Body,
    qpos: np.ndarray,
    fps: float,
    path: str | Path,
    ghost_qpos: np.ndarray | None = None,
    width: int = 640,
    height: int = 480,
    distance: float = 3.5,
    azimuth: float = 90.0,
    elevation: float = -12.0,
    strip: str | Path | None = None,
    strip_frames: int = 6,
    ghost_offset: tuple[float, float] = (0.0, 0.0),
    model: mujoco.MjModel | None = None,
    markers: np.ndarray | None = None,
    side_camera: str | None = None,
    side_pixels: int = 64,
) -> Path:
    """Write an MP4 of the poses `qpos` [T, nq] of `body`, one frame each, with `ghost_qpos`
    [T, nq] (e.g. the reference being tracked) drawn over them in `GHOST_RGBA`, moved by
    `ghost_offset` (x, y metres; (0, 0): overlaid, where the gap is the tracking error); returns
    the path. `strip`: also a PNG of `strip_frames` evenly spaced frames side by side. `model`:
    a model holding the body and more (a task's arena: a ball, boxes), whose qpos `qpos` is.
    `markers` [T, 3]: a sphere drawn at each frame's point (go-to-target's target). `side_camera`:
    a camera of `model` whose view, rendered at `side_pixels` square (what a policy sees) and
    scaled up to the frame's height, is drawn to the right of each frame."""
    import imageio.v2 as imageio

    qpos = _checked_poses(qpos, ghost_qpos, (model or body.model).nq)
    model = _framebuffer_model(body, model, width, height)
    data = mujoco.MjData(model)
    ghost = mujoco.MjData(model)
    option, perturb = mujoco.MjvOption(), mujoco.MjvPerturb()
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.distance, cam.azimuth, cam.elevation = distance, azimuth, elevation
    lookat = follow_lookat(qpos[:, :2])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1)
    keep = set(np.linspace(0, len(qpos) - 1, strip_frames).round().astype(int).tolist())
    kept = []
    side = (
        None
        if side_camera is None
        else CameraRenderer(model, side_pixels, side_pixels, side_camera, False)
    )
    rows = np.arange(height) * side_pixels // height  # nearest pixel, scaled to the frame's height
    try:
        with mujoco.Renderer(model, height, width) as renderer:
            for t in range(len(qpos)):
                data.qpos[:] = qpos[t]
                mujoco.mj_kinematics(model, data)
                cam.lookat[:] = (lookat[t, 0], lookat[t, 1], 0.9)
                renderer.update_scene(data, cam)
                if ghost_qpos is not None:
                    pose = ghost_qpos[t].copy()
                    pose[:2] += ghost_offset
                    _add_ghost(model, ghost, pose, option, perturb, renderer.scene)
                if markers is not None:
                    _add_marker(renderer.scene, markers[t])
                image = renderer.render()
                if side is not None:
                    view = side.render(qpos[t])[rows][:, rows]
                    image = np.concatenate([image, view], axis=1)
                writer.append_data(image)
                if strip is not None and t in keep:
                    kept.append(image)
    finally:
        writer.close()
        if side is not None:
            side.close()
    if strip is not None:
        imageio.imwrite(strip, np.concatenate(kept, axis=1))
    return path


def _checked_poses(qpos: np.ndarray, ghost_qpos: np.ndarray | None, nq: int) -> np.ndarray:
    """`qpos` as an array [T >= 1, nq], and `ghost_qpos` (if any) of its shape, or an error."""
    qpos = np.asarray(qpos)
    if qpos.ndim != 2 or qpos.shape[1] != nq or len(qpos) == 0:
        raise ValueError(f"qpos must be [T >= 1, {nq}], got {qpos.shape}")
    if ghost_qpos is not None and np.shape(ghost_qpos) != qpos.shape:
        raise ValueError(f"ghost_qpos must be {qpos.shape} like qpos, got {np.shape(ghost_qpos)}")
    return qpos


def _framebuffer_model(
    body: Body, model: mujoco.MjModel | None, width: int, height: int
) -> mujoco.MjModel:
    """`model` (default: the body's) with an offscreen framebuffer of at least width x height."""
    if model is not None:
        model.vis.global_.offwidth = max(width, model.vis.global_.offwidth)
        model.vis.global_.offheight = max(height, model.vis.global_.offheight)
        return model
    if body.model.vis.global_.offwidth < width or body.model.vis.global_.offheight < height:
        return _with_framebuffer(body, width, height)
    return body.model


def _add_ghost(
    model: mujoco.MjModel,
    ghost: mujoco.MjData,
    qpos: np.ndarray,
    option: mujoco.MjvOption,
    perturb: mujoco.MjvPerturb,
    scene: mujoco.MjvScene,
) -> None:
    """Append the moving geoms of the body at `qpos` to `scene`, coloured `GHOST_RGBA`."""
    ghost.qpos[:] = qpos
    mujoco.mj_kinematics(model, ghost)
    n0 = scene.ngeom
    mujoco.mjv_addGeoms(model, ghost, option, perturb, int(mujoco.mjtCatBit.mjCAT_DYNAMIC), scene)
    for i in range(n0, scene.ngeom):
        scene.geoms[i].rgba[:] = GHOST_RGBA


MARKER_RGBA = np.array([0.9, 0.6, 0.6, 1.0], np.float32)
"""Colour of a marker (dm_control's go-to-target sphere)."""


def _add_marker(scene: mujoco.MjvScene, pos: np.ndarray, radius: float = 0.1) -> None:
    """Append a sphere at `pos` [3] to `scene` (if it has room)."""
    if scene.ngeom >= scene.maxgeom:
        return
    mujoco.mjv_initGeom(
        scene.geoms[scene.ngeom], int(mujoco.mjtGeom.mjGEOM_SPHERE), np.full(3, radius),
        np.asarray(pos, np.float64), np.eye(3).ravel(), MARKER_RGBA,
    )  # fmt: skip
    scene.ngeom += 1


def _with_framebuffer(body: Body, width: int, height: int) -> mujoco.MjModel:
    """The body's model recompiled with an offscreen buffer of at least width x height."""
    spec = mujoco.MjSpec.from_string(body.xml, body.assets)
    spec.visual.global_.offwidth = max(width, spec.visual.global_.offwidth)
    spec.visual.global_.offheight = max(height, spec.visual.global_.offheight)
    model = spec.compile()
    model.opt.timestep = body.model.opt.timestep
    return model


def playback(
    clip: str,
    out: Path = Path("playback.mp4"),
    data: str = DEFAULT_DATA,
    width: int = 640,
    height: int = 480,
) -> None:
    """Render reference clip CLIP (a name in the clip data DATA, see `comic data list`, or a clip
    file .npz) to an MP4 at OUT."""
    from comic.mocap.data import open_clip

    c = open_clip(clip, data)
    path = render_playback(c, out, width=width, height=height)
    print(f"wrote {path} ({c.num_frames} frames, {c.duration:.1f} s)")


def policy_videos(
    run: str | Path,
    clips: tuple[str, ...] = (),
    out_dir: str | Path | None = None,
    checkpoint: str | Path | None = None,
    width: int = 640,
    height: int = 480,
    ghost_offset: tuple[float, float] = (0.0, 0.0),
) -> list[Path]:
    """Render the mean policy of run `run`: for a tracking run, on each clip of `clips` (default:
    all its clips) from the clip's first frame, the reference drawn over it, to OUT_DIR/CLIP.mp4,
    and six of its frames to OUT_DIR/CLIP.png (default OUT_DIR: RUN/videos), printing each clip's
    tracked fraction; for each other task of the run (its main task, or joint ones: get_up,
    catch), one episode to OUT_DIR/TASK.mp4 and TASK.png (`task_video`). Returns the MP4 paths."""
    from comic.viz.rollouts import rollout_clips, walker_task_names

    opened = open_run(run)
    out = Path(out_dir) if out_dir is not None else videos_dir(run)
    paths = [
        task_video(opened, name, out, checkpoint, width, height)
        for name in walker_task_names(opened)
    ]
    if opened.config.task_name != "tracking":
        return paths
    task = opened.tracking_task()
    for r in rollout_clips(opened, clips, checkpoint, task):
        name = r.clip
        path = render_poses(
            task.body, r.qpos, 1.0 / task.control_timestep, out / f"{name}.mp4", r.ref_qpos,
            width=width, height=height, strip=out / f"{name}.png", ghost_offset=ghost_offset,
        )  # fmt: skip
        end = "lost track" if r.terminated else "reached the end"
        print(
            f"{name}: tracked {r.tracked:.2f} of the clip ({len(r.reward)} of {r.max_length} "
            f"steps, {end}), upright {r.upright:.2f}, reward per step {r.reward.mean():.3f}; wrote {path} and "
            f"{out / f'{name}.png'} (six of its frames)",
            flush=True,
        )
        paths.append(path)
    return paths


def task_video(
    run: str | Path | Run,
    name: str,
    out: Path,
    checkpoint: str | Path | None = None,
    width: int = 640,
    height: int = 480,
) -> Path:
    """OUT/NAME.mp4 (and NAME.png, six frames) of one episode of the run's mean policy in its
    task NAME (a get-up, a catch, ...), the arena's bodies included; prints its figures."""
    from comic.viz.rollouts import rollout_task

    r = rollout_task(run, name, checkpoint)
    path = render_poses(
        load_body(), r.qpos, r.fps, out / f"{name}.mp4", width=width, height=height,
        strip=out / f"{name}.png", model=r.model, markers=r.markers, side_camera=r.camera,
    )  # fmt: skip
    end = "terminated" if r.terminated else "ran its time"
    print(
        f"{name}: {len(r.reward)} steps ({end}), reward per step {r.reward.mean():.3f}; wrote {path}"
    )
    return path
