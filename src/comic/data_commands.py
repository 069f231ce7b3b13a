"""`comic data list | import | show | export | build-bundled`: the clip data commands.

They sit above `comic.mocap` (clips, importers, retargeting) and `comic.viz` (the pose strip of
`show`), so neither layer reaches up into the other.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from comic.body import DEFAULT_VERSION, Body, load_body
from comic.errors import ClipError, OptionError, check_output_dir, check_output_file
from comic.mocap.cleanup import Cleanup, parse_frame_range
from comic.mocap.clip import CLIP_SUFFIX, FRAME_TIME, Clip, save_clip
from comic.mocap.data import DEFAULT_DATA, open_clip, open_library
from comic.mocap.library import ClipLibrary
from comic.mocap.limits import fps_problem
from comic.mocap.report import bounds_summary, format_report, out_of_bounds

Format = Literal["dm_control", "deepmimic", "asf_amc", "bvh"]


@dataclass(frozen=True)
class DataArgs:
    """Which clips a data command reads."""

    data: str = DEFAULT_DATA
    """Bundled data set name, a directory of .npz clips, a dm_control .h5 file, or one .npz clip."""
    subset: str | None = None
    """For .h5 files: a dm_control subset name (walk_tiny, run_jump_tiny, locomotion_small, all,
    get_up); otherwise unused unless it names one clip."""
    body: Literal["2020", "2019"] = DEFAULT_VERSION
    """Body version the clips are for (2019 only for dm_control's bundled test file)."""

    def library(self) -> ClipLibrary:
        return open_library(self.data, self.subset, load_body(self.body))


_REPORT_COLUMNS = (
    ("keypoint_error_cm", "kp cm"),
    ("bone_direction_error_deg", "dir deg"),
    ("foot_penetration_max_cm", "pen cm"),
    ("foot_sliding_cm_per_step", "slide cm/step"),
    ("foot_contact_fraction", "contact"),
    ("joint_speed_max_rad_s", "jspeed"),
)
"""Retargeting report figures shown by `comic data list`, and their column headers."""


def _row(c: Clip) -> list[str]:
    report = [f"{c.report[k]:.2f}" if k in c.report else "-" for k, _ in _REPORT_COLUMNS]
    flag = "OUT" if out_of_bounds(c.report) else ""
    return [
        c.name,
        str(c.num_frames),
        f"{c.duration:.2f}",
        f"{c.source.format}:{c.source.file}",
        *report,
        flag,
    ]


def format_table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(x) for x in col) for col in zip(header, *rows, strict=True)]
    lines = ["  ".join(x.ljust(w) for x, w in zip(r, widths, strict=True)) for r in [header, *rows]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def list_clips(args: Annotated[DataArgs, tyro.conf.OmitArgPrefixes]) -> None:
    """List clips: frames, seconds, source and, for retargeted clips, the retargeting error (mean
    keypoint error after scaling, mean bone direction error, max foot penetration, foot sliding per
    step in contact, foot contact fraction, fastest joint speed); 'OUT' marks a clip with a figure
    out of bounds (`comic data show CLIP` prints which)."""
    lib = args.library()
    header = ["clip", "frames", "seconds", "source", *(h for _, h in _REPORT_COLUMNS), "bounds"]
    print(format_table([_row(c) for c in lib.clips], header))
    print(f"{len(lib)} clips, {lib.total_duration:.1f} s at {lib.dt:.3f} s/frame")


def import_clips(
    format: Annotated[Format, tyro.conf.Positional],
    paths: Annotated[tuple[Path, ...], tyro.conf.Positional],
    out: Path = Path("clips"),
    subset: str | None = None,
    dt: float = FRAME_TIME,
    body: Literal["2020", "2019"] = DEFAULT_VERSION,
    frames: str | None = None,
    fps: float | None = None,
    joint_map: Path | None = None,
    keep_rest_pose: bool = False,
    loop_seconds: float | None = None,
    strict: bool = False,
    overwrite: bool = False,
) -> None:
    """Import clip files into a directory of .npz clips (`--data` of other commands), printing each
    clip's error report: every figure beside its bound, 'OUT' where it is out of bounds.

    A clip out of bounds is written all the same, with a warning on stderr (exit status 0), unless
    --strict: then nothing is written and the command fails (exit status 1). Two inputs that give the
    same clip name, or a clip file already in --out, are refused before anything is written.

    Args:
        format: dm_control (.h5), deepmimic (humanoid3d .txt), asf_amc (pairs: skeleton.asf motion.amc
            ...), bvh.
        paths: Files to import.
        out: Directory the clips are written to (atomically, one .npz per clip).
        subset: For dm_control files: a subset name; default all clips in the file.
        dt: Frame time the retargeted formats are resampled to, seconds.
        body: Body version of the clips (2019 only for dm_control's bundled test file).
        frames: Source frames START:STOP to import (counted from 0, STOP excluded; either may be left
            out), before rest poses are dropped.
        fps: asf_amc only: the capture rate, frames per second (AMC files do not store one; default
            120, the CMU database's).
        joint_map: bvh and asf_amc: a JSON file {keypoint: joint or bone name} for skeletons whose
            names the defaults do not know (keypoints: pelvis, chest, head, lhip, rhip, lknee, rknee,
            lankle, rankle, ltoe, rtoe, lshoulder, rshoulder, lelbow, relbow, lwrist, rwrist).
        keep_rest_pose: Keep rest-pose (T-pose) frames at the ends of a clip instead of dropping them.
        loop_seconds: deepmimic only: repeat a cyclic motion ("Loop": "wrap": walk, run, ...) to
            last at least this long, root travel and heading carried on, the seams blended; the
            clip is named <name>_loop and its report covers the seams.
        strict: Fail (write nothing) when a clip is out of bounds, instead of warning.
        overwrite: Replace clip files already in --out.
    """
    check_output_dir(out, "--out")
    options = _ImportOptions(format, load_body(body), subset, dt, frames, fps, joint_map,
                             keep_rest_pose, loop_seconds)  # fmt: skip
    clips = _import_all(paths, options)
    _check_names(clips, out, overwrite)
    bad = [(p, c) for p, c in clips if out_of_bounds(c.report)]
    if strict and bad:
        p, c = bad[0]
        raise ClipError(p, f"clip {c.name} out of bounds: {bounds_summary(c.report)} (--strict)")
    for _, c in clips:
        print(format_report(c.name, c.report))
        path = save_clip(c, out / f"{c.name}{CLIP_SUFFIX}")
        print(f"  wrote {path}  {c.num_frames} frames  {c.duration:.2f} s")
    for p, c in bad:
        print(f"warning: {p}: clip {c.name} out of bounds: {bounds_summary(c.report)}",
              file=sys.stderr)  # fmt: skip
    print(
        f"imported {len(clips)} clips into {out}" + (f", {len(bad)} out of bounds" if bad else "")
    )


@dataclass(frozen=True)
class _ImportOptions:
    format: Format
    body: Body
    subset: str | None
    dt: float
    frames: str | None
    fps: float | None
    joint_map: Path | None
    keep_rest_pose: bool
    loop_seconds: float | None = None

    def cleanup(self) -> Cleanup:
        try:
            frames = None if self.frames is None else parse_frame_range(self.frames)
        except ValueError as e:
            raise ClipError("--frames", str(e)) from None
        return Cleanup(frames=frames, keep_rest_pose=self.keep_rest_pose)


MIN_DT, MAX_DT = 0.001, 1.0
"""The frame times (`--dt`) clips are resampled to, seconds: 1000 to 1 frames per second."""


def _import_all(paths: tuple[Path, ...], o: _ImportOptions) -> list[tuple[Path, Clip]]:
    """(input file, clip) for every clip of every input, in order."""
    if not paths:
        raise ClipError("comic data import", "no input files given")
    if o.fps is not None and o.format != "asf_amc":
        raise ClipError("--fps", f"only asf_amc files lack a frame rate; {o.format} files state it")
    if o.joint_map is not None and o.format not in ("bvh", "asf_amc"):
        raise ClipError("--joint-map", f"only bvh and asf_amc files name joints, not {o.format}")
    if o.fps is not None and fps_problem(o.fps):
        raise OptionError("fps", o.fps, fps_problem(o.fps) or "")
    if not (MIN_DT <= o.dt <= MAX_DT):  # False for NaN
        raise OptionError("dt", o.dt, f"must be within {MIN_DT:g}..{MAX_DT:g} seconds per frame")
    if o.loop_seconds is not None and o.format != "deepmimic":
        raise ClipError(
            "--loop-seconds", f"only deepmimic files mark cyclic motions, not {o.format}"
        )
    if o.loop_seconds is not None and not (0 < o.loop_seconds < 3600):
        raise ClipError("--loop-seconds", f"must be in (0, 3600) seconds, got {o.loop_seconds}")
    cleanup, joint_map = o.cleanup(), read_joint_map(o.joint_map)
    if o.format == "dm_control":
        from comic.mocap.dm_control_h5 import import_h5

        return [
            (p, _frame_range(c, cleanup))
            for p in paths
            for c in import_h5(p, o.body, o.subset).clips
        ]
    if o.format == "deepmimic":
        from comic.mocap.deepmimic import import_deepmimic

        loop = o.loop_seconds
        return [
            (p, import_deepmimic(p, o.body, dt=o.dt, cleanup=cleanup, loop_seconds=loop))
            for p in paths
        ]
    if o.format == "bvh":
        from comic.mocap.bvh import import_bvh

        return [(p, import_bvh(p, o.body, joint_map, dt=o.dt, cleanup=cleanup)) for p in paths]
    from comic.mocap.asf_amc import CMU_FPS, import_asf_amc

    if len(paths) % 2:
        raise ClipError(paths[-1], "asf_amc takes pairs of files: skeleton.asf motion.amc")
    fps = CMU_FPS if o.fps is None else o.fps
    return [
        (amc, import_asf_amc(asf, amc, o.body, o.dt, fps, joint_map=joint_map, cleanup=cleanup))
        for asf, amc in zip(paths[::2], paths[1::2], strict=True)
    ]


def _frame_range(clip: Clip, cleanup: Cleanup) -> Clip:
    """A dm_control clip's frames `cleanup.frames` (its clips hold the body's own poses: no cleaning)."""
    if cleanup.frames is None:
        return clip
    start, stop = cleanup.frames
    start, stop = start or 0, clip.num_frames if stop is None else min(stop, clip.num_frames)
    if stop - start < 2:
        raise ClipError(clip.name, f"--frames keeps {max(stop - start, 0)} of {clip.num_frames}")
    return clip.slice(start, stop)


def read_joint_map(path: Path | None) -> dict[str, str] | None:
    """A joint map file: a JSON object {keypoint: joint name}; None for no file."""
    if path is None:
        return None
    try:
        data = json.loads(Path(path).read_text())
    except OSError as e:
        raise ClipError(path, f"cannot read joint map ({e.strerror or e})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ClipError(path, f"joint map is not JSON ({e})") from None
    if not isinstance(data, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in data.items()
    ):
        raise ClipError(path, 'a joint map is a JSON object {"keypoint": "joint name", ...}')
    return data


def _check_names(clips: list[tuple[Path, Clip]], out: Path, overwrite: bool) -> None:
    """Refuse two inputs giving one clip name, and clip files already in `out` (unless overwrite)."""
    seen: dict[str, Path] = {}
    for p, c in clips:
        if c.name in seen and seen[c.name] != p:
            raise ClipError(
                p,
                f"gives clip name {c.name!r}, as {seen[c.name]} does (clips are named after the "
                "file stem); rename one of them",
            )
        seen[c.name] = p
        target = out / f"{c.name}{CLIP_SUFFIX}"
        if target.exists() and not overwrite:
            raise ClipError(target, "clip file exists; pass --overwrite to replace it")


def show_clip(
    clip: Annotated[str, tyro.conf.Positional],
    args: Annotated[DataArgs, tyro.conf.OmitArgPrefixes],
    out: Annotated[Path | None, tyro.conf.arg(aliases=("--png",))] = None,
    poses: int = 8,
) -> None:
    """Summarise one clip, with its error report, and write a PNG strip of its poses.

    Args:
        clip: Clip name (in --data), or a clip file (.npz).
        out: Where to write the pose strip (PNG); default beside a clip file (`CLIP.png`), or
            `<clip>.png` in the current directory for a clip named in --data.
        poses: Number of evenly spaced poses in the strip.
    """
    from comic.viz.strip import pose_strip

    body = load_body(args.body)
    c = open_clip(clip, args.data, args.subset, body)
    root = c.qpos[:, :3]
    print(f"clip      {c.name}")
    print(f"source    {c.source.format} {c.source.file} [{c.source.clip_id}] {c.source.licence}")
    print(f"frames    {c.num_frames} at {c.dt:.3f} s ({c.duration:.2f} s)")
    print(f"root      travels {float(((root[-1] - root[0])[:2] ** 2).sum() ** 0.5):.2f} m, "
          f"height {root[:, 2].min():.2f}..{root[:, 2].max():.2f} m")  # fmt: skip
    print(format_report("report", c.report))
    beside = Path(clip).with_suffix(".png") if str(clip).endswith(CLIP_SUFFIX) else None
    path = pose_strip(c, body, out or beside or Path(f"{c.name}.png"), num_poses=poses)
    print(f"wrote {path} (the pose strip)")


def export_clips(
    args: Annotated[DataArgs, tyro.conf.OmitArgPrefixes],
    out: Path = Path("clips.h5"),
    format: Literal["dm_control"] = "dm_control",
) -> None:
    """Export clips as a dm_control mocap HDF5 file that dm_control's `MultiClipMocapTracking` loads.

    Args:
        out: Output file (written atomically).
        format: Output format.
    """
    from comic.mocap.dm_control_h5 import export_h5

    check_output_file(out, "--out")
    lib = args.library()
    export_h5(lib, out, load_body(args.body))
    print(f"wrote {len(lib)} clips ({lib.total_duration:.1f} s) to {out}")


def build_bundled(out: Path | None = None, workers: int = 2) -> None:
    """Rebuild the shipped data sets deepmimic and deepmimic_loops from pybullet's DeepMimic motion
    files: retarget them onto the 2020 CMU body (about two minutes on two cores, each clip named
    as it is done) and write them where the package ships them (every machine loads those files,
    so that evaluations agree), or into --out.

    Args:
        out: Directory to write the sets into, one subdirectory each (default: the package's,
            src/comic/mocap/bundled).
        workers: Processes that retarget in parallel.
    """
    from comic.mocap import datasets

    if workers < 1:
        raise OptionError("workers", workers, "must be >= 1")
    root = datasets.BUNDLED_DIR if out is None else out
    check_output_dir(root, "--out")
    for target in datasets.build_bundled(root, workers):
        files = sorted(target.glob(f"*{CLIP_SUFFIX}"))
        size = sum(f.stat().st_size for f in files) / 1e6
        print(f"wrote {target} ({len(files)} clips, {size:.1f} MB)")
