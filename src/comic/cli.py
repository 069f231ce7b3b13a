"""The `comic` command: `comic train | transfer | eval | render | view | report | plan | distill |
study | data | checkpoint | skills | bench`.

Each subcommand is a function whose typed, documented arguments tyro turns into options; the functions
live beside the code they drive (`comic.mocap.commands`, ...), this module only lists them.
"""

from __future__ import annotations

import sys

from comic.mocap.data import DEFAULT_DATA

BENCHMARKS = (
    "data", "env", "train", "learning", "teacher", "planner", "joint", "transfer", "skills",
    "warp", "ray", "routes", "gym", "sb3", "takeover",
)  # fmt: skip
"""Modules `comic.bench.<name>` (src/comic/bench/<name>.py), each with a `main()` whose last line is
JSON."""


def run_benchmark(name: str, args: list[str]) -> None:
    """`comic bench NAME [ARGS]`: run the benchmark `comic.bench.NAME` with ARGS as its argv."""
    import importlib

    from comic.errors import UserError

    if name not in BENCHMARKS:
        raise UserError(
            f"comic bench {name}", f"no such benchmark; benchmarks: {', '.join(BENCHMARKS)}"
        )
    sys.argv = [f"comic bench {name}", *args]
    importlib.import_module(f"comic.bench.{name}").main()


def render(
    playback: str | None = None,
    run: str | None = None,
    clip: tuple[str, ...] = (),
    out: str | None = None,
    checkpoint: str | None = None,
    data: str = DEFAULT_DATA,
    width: int = 640,
    height: int = 480,
    ghost_offset: tuple[float, float] = (0.0, 0.0),
    experts: str | None = None,
) -> None:
    """Render MP4 videos offscreen (MUJOCO_GL=egl): a reference clip (--playback CLIP), or a trained
    policy tracking clips from their first frames, the reference in translucent blue over it (--run RUN),
    or the experts of an expert set likewise (--experts SET).

    Args:
        playback: Clip to play back: a name in --data (see `comic data list`) or a clip file (.npz).
        run: A run directory ('pretrained': the shipped skills): a tracking run's mean policy on
            each clip of --clip (default: all);
            another walker task's run (e.g. comic transfer's go_to_target), one episode, the
            target drawn as a sphere.
        clip: With --run, the clips to render.
        out: Output MP4 path (--playback; default playback.mp4), or output directory (--run; default
            RUN/videos, and videos/pretrained for the shipped skills).
        checkpoint: With --run, a checkpoint file of the run (default: the newest).
        data: Clip data the --playback clip is in (bundled set name, clip directory or file).
        width: Frame width in pixels.
        height: Frame height in pixels.
        ghost_offset: With --run, where the reference is drawn relative to the body, x y in metres
            (default 0 0: over it, so the gap shows the tracking error; 0 1 draws it a metre behind,
            seen from the default camera).
        experts: An expert set of `comic plan`: its planned clips' experts (or those of --clip), to
            --out (default SET/videos).
    """
    from pathlib import Path

    from comic.errors import OptionError, UserError, check_output_dir, check_output_file

    for name, pixels in (("width", width), ("height", height)):
        if not 16 <= pixels <= 4096:  # MuJoCo's offscreen buffer, and a memory a frame fits in
            raise OptionError(name, pixels, "must be 16..4096 pixels")
    if experts is not None:
        if playback is not None or run is not None or checkpoint is not None:
            raise UserError("--experts", "renders the set's experts: no --playback or --run")
        from comic.experts.commands import render_experts

        check_output_dir(out or Path(experts) / "videos", "--out")
        render_experts(experts, clip, out, width, height)
        return
    if (playback is None) == (run is None):
        raise UserError("comic render", "takes one of --playback CLIP, --run RUN or --experts SET")
    if playback is not None:
        if clip or checkpoint:
            raise UserError("--clip and --checkpoint", "go with --run, not --playback")
        if ghost_offset != (0.0, 0.0):
            raise UserError("--ghost-offset", "goes with --run, not --playback")
        from comic.viz.render import playback as play

        check_output_file(out or "playback.mp4", "--out")
        play(playback, Path(out or "playback.mp4"), data=data, width=width, height=height)
        return
    from comic.agents.runs import videos_dir
    from comic.viz.render import policy_videos

    check_output_dir(out or videos_dir(str(run)), "--out")
    try:
        policy_videos(run, clip, out, checkpoint, width, height, ghost_offset)  # type: ignore[arg-type]
    except (FileNotFoundError, ValueError) as e:
        raise UserError("--run " + str(run), str(e)) from None


def view(
    target: str | None = None,
    /,
    data: str = DEFAULT_DATA,
    show: str | None = None,
    checkpoint: str | None = None,
    save: str | None = None,
    live: bool = False,
    port: int = 8080,
    follow: bool = True,
) -> None:
    """View in the browser (served on 127.0.0.1 only): reference clips, or a run's mean policy on
    its clips with the reference as a translucent ghost and the reward over time; or --save the
    shown track as one file that plays with no server.

    Args:
        target: A clip name in --data, a clip file (.npz), or a run directory ('pretrained': the
            shipped skills; default: the clips of --data).
        data: Clip data the clips are in (bundled set name, clip directory or file).
        show: What to show first: a clip name (or, for a run, a task such as get_up).
        checkpoint: With a run, a checkpoint file of it (default: the newest).
        save: Write the shown track to this file instead of serving: .html (one page that plays
            offline) or .viser (viser's recording format).
        live: With a run, follow its training: re-roll when a newer checkpoint appears.
        port: Port on 127.0.0.1 to serve on, 1..65535 (the next free one if it is taken; 0: any).
        follow: The camera follows the body (--no-follow: it stays put; the viewer's panel
            toggles it).
    """
    from comic.viz.viewer import view_command

    view_command(target, data, show, checkpoint, save, live, port, follow)


def report(target: str, /, out: str | None = None, html: bool = False) -> None:
    """Report on a run (how its learner behaved: each V-MPO KL beside its bound, the multipliers,
    the best evaluation beside what the run kept, and a plot) or on a study of `comic study` (the
    paper's tables with ours beside them, learning curves and which setting won).

    Args:
        target: A run directory of comic train or transfer, or a study directory.
        out: A run's plot (PNG; default RUN/report.png).
        html: A study's report also as one HTML page (STUDY/report.html).
    """
    from pathlib import Path

    from comic.studies.runner import MANIFEST

    if (Path(target) / MANIFEST).is_file():
        from comic.studies.report import write_report

        print(f"wrote {write_report(Path(target), html)}{' and report.html' if html else ''}")
        return
    from comic.agents.report import report as run_report

    run_report(target, out=out)


COMMANDS = {
    "train": None,
    "transfer": None,
    "eval": None,
    "render": None,
    "view": None,
    "report": None,
    "plan": None,
    "distill": None,
    "study": None,
    "data": ("list", "import", "show", "export", "experts", "build-bundled"),
    "checkpoint": ("convert",),
    "skills": ("show", "export"),
    "bench": BENCHMARKS,
}
"""Command names (and subcommand names of groups), known without importing anything heavy."""


def _command(name: str) -> object:
    """The function of command `name`, or {subcommand: function} of a group; imported on demand
    (JAX only for the commands that use it)."""
    if name == "eval":
        from comic.agents.commands import eval_cli

        return eval_cli
    if name == "render":
        return render
    if name == "view":
        return view
    if name == "plan":
        from comic.experts.commands import plan

        return plan
    if name == "distill":
        from comic.experts.distill import distill

        return distill
    if name == "report":
        return report
    if name == "study":
        from comic.studies.commands import study

        return study
    if name == "checkpoint":
        from comic.agents.checkpoints import convert_checkpoints

        return {"convert": convert_checkpoints}
    if name == "skills":
        from comic.skills import commands

        return {"show": commands.show, "export": commands.export}
    if name == "data":
        from comic import data_commands as data
        from comic.experts.commands import show_set

        return {
            "list": data.list_clips,
            "import": data.import_clips,
            "show": data.show_clip,
            "export": data.export_clips,
            "experts": show_set,
            "build-bundled": data.build_bundled,
        }
    raise KeyError(name)


def main(argv: list[str] | None = None) -> None:
    """`comic ARGV`: a user's mistake (`comic.errors.UserError`) prints one line and exits 1 or 2;
    a run stopped on request (`comic.errors.Stopped`) says how to continue and exits 130, as does
    a Ctrl-C anywhere else (`comic.interrupts`)."""
    import signal
    import threading

    from comic import interrupts
    from comic.errors import Stopped, UserError, error_line

    if argv is not None:  # called from Python (not the entry point): a fresh command
        interrupts.requested.clear()
    handler = signal.getsignal(signal.SIGINT)
    interrupts.install(defer=True)
    quiet_known_warnings()
    try:
        _main(sys.argv[1:] if argv is None else argv)
    except UserError as e:
        print(error_line(e), file=sys.stderr)
        sys.exit(e.status)
    except Stopped as e:
        print(e, file=sys.stderr)
        sys.exit(e.status)
    except KeyboardInterrupt:  # a command without a stop of its own: what it wrote stays whole
        print("interrupted", file=sys.stderr)
        sys.exit(Stopped.status)
    except Exception:
        if not interrupts.requested.is_set():
            raise
        # what a library made of the KeyboardInterrupt (numpy's "initialization failed" while it
        # was imported, ctypes' ArgumentError): the Ctrl-C is the cause
        print("interrupted", file=sys.stderr)
        sys.exit(Stopped.status)
    finally:  # a caller in Python (tests, a notebook) gets its own handler back
        if handler is not None and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, handler)


def quiet_known_warnings() -> None:
    """Silence the warnings our dependencies print that say nothing to a user (they would break
    the progress bar's line): google.api_core's Python end-of-life notice and
    tensorflow_probability's use of a deprecated JAX name. A filter cannot hold the second:
    importing dm_control's composer puts an 'always' filter for every DeprecationWarning in front
    of the others, so that warning is dropped where it would be shown."""
    import warnings

    warnings.filterwarnings("ignore", category=FutureWarning, module="google.api_core")
    show = warnings.showwarning

    def showwarning(message, category, filename, lineno, file=None, line=None):  # type: ignore[no-untyped-def]
        if issubclass(category, DeprecationWarning) and "tensorflow_probability" in filename:
            return
        show(message, category, filename, lineno, file, line)

    warnings.showwarning = showwarning


def _main(argv: list[str]) -> None:
    """Dispatch ARGV; a Ctrl-C is deferred until the command's modules are imported."""
    import tyro

    from comic import interrupts

    if not argv or argv[0] not in COMMANDS:
        print("usage: comic {" + ",".join(COMMANDS) + "} ...\n")
        for g, subs in COMMANDS.items():
            print(f"  comic {g} {{{','.join(subs)}}}" if subs else f"  comic {g}")
        sys.exit(0 if argv and argv[0] in ("-h", "--help") else 2)
    if argv[0] == "bench":
        if len(argv) < 2 or argv[1] in ("-h", "--help"):
            print(f"usage: comic bench {{{','.join(BENCHMARKS)}}} [ARGS]")
            sys.exit(0 if len(argv) > 1 else 2)
        interrupts.arm()
        run_benchmark(argv[1], argv[2:])
        return
    if argv[0] in ("train", "transfer"):
        from comic.agents.commands import train_cli
        from comic.agents.transfer import transfer_cli

        # armed where the loop starts (`stop_on_signals`), after the set-up's compilation
        (train_cli if argv[0] == "train" else transfer_cli)(argv[1:])
        return
    command = _command(argv[0])
    interrupts.arm()
    prog = f"comic {argv[0]}"
    if isinstance(command, dict):
        tyro.extras.subcommand_cli_from_dict(command, args=argv[1:], prog=prog)
    else:
        tyro.cli(command, args=argv[1:], prog=prog)  # type: ignore[call-overload]


if __name__ == "__main__":
    main()
