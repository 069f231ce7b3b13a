"""`comic plan`: the tracking expert of every clip of a data set, written as an expert set.

An expert set is a directory: `manifest.json` (the data, the search's options, and per clip its
figures), `plans/CLIP.npz` per clip (the expert's offsets to the teacher's actions and its
rewards, step by step from the clip's first frame; `comic.experts.planner.Plan`) and
`rollouts/CLIP.npz` (the expert's episodes, noisy but one, with the observations the policy sees
and the expert's clean action as the label; `comic.experts.planner.Rollouts`). Clips are
independent, so they are planned in `--workers` processes, and a stopped set resumes: a clip
whose plan is written is not planned again, and a clip whose beam search was stopped goes on from
its `plans/CLIP.partial` (`PARTIAL`).
"""

from __future__ import annotations

import dataclasses
import json
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tyro.conf import OmitArgPrefixes

from comic.errors import OptionError, UserError, check_output_dir
from comic.experts.planner import (
    Plan,
    PlannerConfig,
    Rollouts,
    expert_action_of,
    expert_rollouts,
    plan_clip,
)
from comic.mocap.clip import atomic_write
from comic.mocap.data import DEFAULT_DATA
from comic.tasks.expert_plans import PLANS, read_plan

PROGRESS_SECONDS = 30.0
"""Seconds between the progress lines of a clip being planned."""
MANIFEST = "manifest.json"
ROLLOUTS = "rollouts"


@dataclass(frozen=True)
class PlanConfig:
    """What `comic plan` plans, where it writes, and the search."""

    data: str = DEFAULT_DATA
    """The clips: a bundled set name, a clip directory, a dm_control .h5 or one .npz."""
    clips: tuple[str, ...] = ()
    """Clip names in --data to plan (default: all)."""
    out: str = "experts/default"
    """The expert set's directory (made if missing; a stopped set in it resumes)."""
    samples: int = 128
    """CEM samples: environments stepped together by each search."""
    seed: int = 0
    """Seed of every clip's search."""
    workers: int = 1
    """Processes planning clips side by side (one core each)."""
    rollouts: int = 8
    """Episodes of each clip's expert written for distillation: the expert itself and, in the
    others, its actions plus noise, each labelled with the expert's clean action (0: none)."""
    noise: float = 0.1
    """Std of the noise added to the executed actions of the noisy rollouts."""
    noise_steps: int = 0
    """> 0: each noisy rollout gets its noise in one burst of this many steps, the bursts spread
    over the clip, the expert alone around them (0: noise at every step)."""
    remake_rollouts: bool = False
    """Make the rollouts of the clips planned in --out again from their saved plans, with these
    --rollouts, --noise and --noise-steps (the plans, the costly part, are kept)."""
    search: PlannerConfig = field(default_factory=PlannerConfig)
    """The search and its backtracking."""
    fall_termination: bool = False
    """Plan (and roll out) in a task whose episodes also end where the body fell
    (`TrackingConfig.fall_termination`): a branch on the floor is dead, so the search backtracks
    from a fall as from a tracking failure, where the tracking error alone lets a plan lie on the
    floor for seconds and count them tracked."""

    def __post_init__(self) -> None:
        for name in ("samples", "workers"):
            if getattr(self, name) < 1:
                raise OptionError(name, getattr(self, name), "must be >= 1")
        if self.rollouts < 0 or not self.noise >= 0 or self.noise_steps < 0:
            raise OptionError(
                "rollouts/noise/noise_steps",
                (self.rollouts, self.noise, self.noise_steps),
                "must be >= 0",
            )
        if self.search.lookahead_through_falls and not self.fall_termination:
            raise OptionError(
                "lookahead_through_falls", True, "needs --fall-termination (no fall ends a plan)"
            )
        if self.search.method == "cem" and self.samples <= self.search.elites:
            raise OptionError(
                "samples", self.samples, f"must exceed --elites ({self.search.elites})"
            )


def _identity(config: PlanConfig, rollouts: bool = True) -> dict[str, Any]:
    """What makes two plans of a clip the same: the data, samples, seed, search and the fall
    termination; and, with `rollouts`, the rollouts' options (fall_termination and noise_steps
    only where set: sets made before them had none)."""
    plans = {
        "data": config.data,
        "samples": config.samples,
        "seed": config.seed,
        "search": dataclasses.asdict(config.search),
    }
    if config.fall_termination:  # only where set: sets made before it had none
        plans["fall_termination"] = True
    if not rollouts:
        return plans
    burst = {"noise_steps": config.noise_steps} if config.noise_steps else {}
    return {**plans, "rollouts": config.rollouts, "noise": config.noise, **burst}


def _task_config(config: PlanConfig, num_envs: int) -> Any:
    """The tracking task the search plans in and the rollouts run in: the teacher observed."""
    from comic.tasks.tracking import TrackingConfig

    return TrackingConfig(num_envs=num_envs, nthread=1, reference_action=True,
                          fall_termination=config.fall_termination)  # fmt: skip


def _plan_one(config: PlanConfig, name: str) -> dict[str, Any]:
    """Plan clip `name` in this process and write its file; its manifest entry."""
    from comic.mocap.data import open_library
    from comic.tasks.tracking import TrackingTask

    lib = open_library(config.data)
    task = TrackingTask(lib, _task_config(config, config.samples))
    partial = _Partial(Path(config.out) / PLANS / f"{name}{PARTIAL}")
    if partial.was is not None:
        print(f"  {name:28s} goes on from step {partial.was['search']['done']}", flush=True)
    t0, c0 = time.perf_counter(), time.process_time()
    shown = [t0]

    def progress(steps: int, bound: int, retries: int) -> None:
        if time.perf_counter() - shown[0] > PROGRESS_SECONDS:
            shown[0] = time.perf_counter()
            print(
                f"  {name:28s} step {steps}/{bound}, {retries} retries, {shown[0] - t0:.0f} s",
                flush=True,
            )

    def spent() -> dict[str, float]:  # this clip's seconds, those before a stop included
        was = partial.was["spent"] if partial.was else {"core": 0.0, "wall": 0.0}
        return {"core": was["core"] + time.process_time() - c0,
                "wall": was["wall"] + time.perf_counter() - t0}  # fmt: skip

    saved = partial.was["search"] if partial.was else None
    try:
        plan = plan_clip(task, lib.index(name), config.search, config.seed, progress, saved,
                         lambda snapshot: partial.save(snapshot, spent))  # fmt: skip
    except KeyboardInterrupt:
        partial.save(None, spent, now=True)
        raise
    core_s = spent()["core"]
    clip_s = len(plan.rewards) * float(lib.dt)
    entry = {
        "tracked": plan.tracked,
        "upright": _replayed(_replay_task(lib), name, plan.offsets).upright,
        "reward_per_step": plan.reward_per_step,
        "steps": len(plan.rewards),
        "retries": plan.retries,
        "core_seconds": core_s,
        "wall_seconds": spent()["wall"],
        "core_seconds_per_clip_second": core_s / clip_s if clip_s else float("nan"),
    }
    entry |= _write_rollouts_of(config, lib, name, plan.offsets)
    write_plan(Path(config.out) / PLANS / f"{name}.npz", plan, entry)
    partial.path.unlink(missing_ok=True)
    return entry


PARTIAL = ".partial"
"""SET/plans/CLIP.partial: the beam search of a clip not yet planned, as it stood when last saved
(every `PARTIAL_SECONDS`, and at a Ctrl-C): a stopped set goes on within the clip, exactly as if
it had not stopped. Removed once the clip's plan is written."""
PARTIAL_SECONDS = 60.0


class _Partial:
    """A clip's SET/plans/CLIP.partial: `was` what it held (None: none, or unreadable), `save`
    writes the search's latest snapshot."""

    def __init__(self, path: Path) -> None:
        self.path, self.written = path, time.perf_counter()
        self.latest: dict | None = None
        self.was: dict[str, Any] | None = None
        if path.is_file():
            from flax import serialization

            from comic.agents.checkpoints import unplain

            try:
                self.was = unplain(serialization.msgpack_restore(path.read_bytes()))
            except Exception as e:  # a file cut short by a crash: the clip starts again
                print(f"  {path}: unreadable ({type(e).__name__}), planned from the start")

    def save(self, snapshot: dict | None, spent: Any, now: bool = False) -> None:
        """Keep `snapshot` (None: the last one kept), written if `now` or if the last write was
        `PARTIAL_SECONDS` ago; `spent()` the clip's core and wall seconds so far."""
        self.latest = snapshot if snapshot is not None else self.latest
        if self.latest is None or not (now or time.perf_counter() - self.written > PARTIAL_SECONDS):
            return
        from flax import serialization

        from comic.agents.checkpoints import plain

        body = serialization.msgpack_serialize(plain({"search": self.latest, "spent": spent()}))
        atomic_write(self.path, lambda f: f.write(body))
        self.written = time.perf_counter()


def _write_rollouts_of(
    config: PlanConfig, lib: Any, name: str, offsets: np.ndarray
) -> dict[str, Any]:
    """Write the rollouts of clip `name`'s expert (`offsets`), if the config asks for any; their
    figures for the manifest."""
    from comic.tasks.tracking import TrackingTask

    if not config.rollouts:
        return {}
    rows = TrackingTask(lib, _task_config(config, config.rollouts))
    clip = lib.index(name)
    ro = expert_rollouts(rows, clip, offsets, config.noise, config.seed, config.noise_steps)
    bound = int(rows.ref.num_frames[clip]) - rows.max_ref_step - 1  # the episode's steps
    write_rollouts(Path(config.out) / ROLLOUTS / f"{name}.npz", ro)
    return {
        "rollouts_tracked": float(np.mean(ro.alive[1:].sum(axis=1) / bound)),
        "rollout_steps": int(ro.alive.sum()),
    }


def write_labelled(path: Path, obs: dict[str, np.ndarray], **arrays: np.ndarray) -> None:
    """Observation groups (float32, as 'obs/GROUP') and other arrays as one compressed .npz,
    written whole or not at all: the files of labelled states (rollouts, DAgger rounds)."""
    packed = {f"obs/{k}": v.astype(np.float32) for k, v in obs.items()} | arrays
    atomic_write(path, lambda f: np.savez_compressed(f, **packed))  # type: ignore[arg-type]


def read_labelled(path: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(observation groups, the other arrays) of a file `write_labelled` wrote."""
    with np.load(path, allow_pickle=False) as f:
        obs = {k.removeprefix("obs/"): f[k] for k in f.files if k.startswith("obs/")}
        return obs, {k: f[k] for k in f.files if not k.startswith("obs/")}


def write_rollouts(path: Path, ro: Rollouts) -> None:
    """A clip's expert rollouts (observations float32), written whole or not at all."""
    write_labelled(path, ro.obs, label=ro.label, executed=ro.executed, alive=ro.alive,
                   reward=ro.reward)  # fmt: skip


def read_rollouts(path: Path) -> Rollouts:
    """A clip's expert rollouts as `write_rollouts` wrote them."""
    obs, a = read_labelled(path)
    return Rollouts(obs, a["label"], a["executed"], a["alive"], a["reward"])


def read_manifest(directory: str | Path, where: str | None = None) -> dict[str, Any]:
    """The manifest.json of the expert set in `directory`; a `UserError` at `where` (default: the
    directory) where there is none."""
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise UserError(where or directory, f"no {MANIFEST}: not an expert set of comic plan")
    return json.loads(path.read_text())


def write_plan(path: Path, plan: Plan, entry: dict[str, Any]) -> None:
    """One clip's plan, written whole or not at all (a temporary file renamed into place)."""
    figures = json.dumps(entry)
    atomic_write(
        path, lambda f: np.savez(f, offsets=plan.offsets, rewards=plan.rewards, figures=figures)
    )


def _write_manifest(out: Path, config: PlanConfig, names: list[str], done: dict) -> None:
    figures = [done[n] for n in names if n in done]
    summary = {
        k: float(np.mean([f[k] for f in figures])) if figures else None
        for k in ("tracked", "reward_per_step", "core_seconds_per_clip_second")
    }
    if figures and all("upright" in f for f in figures):  # sets planned before it have none
        summary["upright"] = float(np.mean([f["upright"] for f in figures]))
    manifest = {
        **_identity(config),
        "clips": {n: done.get(n) for n in names},
        "planned": len(figures),
        "mean": summary,
    }
    text = json.dumps(manifest, indent=1).encode()
    atomic_write(out / MANIFEST, lambda f: f.write(text))


def plan(config: OmitArgPrefixes[PlanConfig]) -> None:  # type: ignore[valid-type]
    """Plan the tracking expert of every clip (the first stage of two-stage skills): a search
    with the simulator in hand, from each clip's first frame, adding offsets to the feedback
    teacher's actions, backtracking where the body falls; then the expert's rollouts, noisy but
    one, labelled with its clean actions. Writes an expert set (OUT/manifest.json,
    OUT/plans/CLIP.npz, OUT/rollouts/CLIP.npz); a stopped set resumes, within a clip too.
    """
    from comic.mocap.data import open_library

    lib = open_library(config.data)
    names = list(config.clips) or list(lib.names)
    for n in names:
        lib.index(n)  # an unknown name is an error before anything is written
    out = Path(config.out)
    check_output_dir(out, "--out")
    out.mkdir(parents=True, exist_ok=True)
    done: dict[str, Any] = {}
    if (out / MANIFEST).is_file():
        old = json.loads((out / MANIFEST).read_text())
        if isinstance(old.get("search"), dict):  # search options added since: their defaults
            old["search"] = {**dataclasses.asdict(PlannerConfig()), **old["search"]}
        same = _identity(config, rollouts=not config.remake_rollouts)
        ends = bool(old.get("fall_termination")) != config.fall_termination
        if {k: old.get(k) for k in same} != same or ends:
            raise UserError(
                f"--out {out}",
                "holds an expert set planned with other options (its manifest.json): use "
                "another --out, or the same options to resume it",
            )
        done = {n: e for n, e in old.get("clips", {}).items() if e is not None}
    done = {n: e for n, e in done.items() if (out / PLANS / f"{n}.npz").is_file()}
    todo = [n for n in names if n not in done]
    if config.remake_rollouts:
        _remake_rollouts(config, lib, out, [n for n in names if n in done], done)
    print(
        f"comic plan: {len(names)} clips of {config.data} into {out} "
        f"({len(done)} planned before, {len(todo)} to plan, {config.workers} workers)",
        flush=True,
    )
    _write_manifest(out, config, names, done)

    def report(name: str, e: dict[str, Any]) -> None:
        done[name] = e
        _write_manifest(out, config, names, done)
        print(
            f"  {name:28s} tracked {e['tracked']:.3f}  upright {e['upright']:.3f}  reward per "
            f"step {e['reward_per_step']:.3f}"
            f"  retries {e['retries']:3d}  {e['core_seconds_per_clip_second']:.0f} core-s per "
            f"clip-s  ({len(done)}/{len(names)})",
            flush=True,
        )

    if config.workers == 1:
        for n in todo:
            report(n, _plan_one(config, n))
    else:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(config.workers, mp_context=ctx) as pool:
            futures = {pool.submit(_plan_one, config, n): n for n in todo}
            for fut in as_completed(futures):
                report(futures[fut], fut.result())
    mean = {n: done[n] for n in names}
    print(
        f"  {'mean over clips':28s} tracked {np.mean([e['tracked'] for e in mean.values()]):.3f}"
        f"  reward per step {np.mean([e['reward_per_step'] for e in mean.values()]):.3f}"
    )


def _remake_rollouts(
    config: PlanConfig, lib: Any, out: Path, names: list[str], done: dict[str, Any]
) -> None:
    """The rollouts of the planned clips `names` made again from their saved plans."""
    print(f"comic plan: the rollouts of {len(names)} planned clips made again", flush=True)
    task = _replay_task(lib)
    for name in names:
        with np.load(out / PLANS / f"{name}.npz") as f:
            offsets = f["offsets"]
        done[name] = {**done[name], **_write_rollouts_of(config, lib, name, offsets),
                      "upright": _replayed(task, name, offsets).upright}  # fmt: skip
        print(f"  {name:28s} rollouts tracked {done[name].get('rollouts_tracked', 0):.3f}")


def show_set(directory: str, /) -> None:
    """Show what an expert set of `comic plan` holds: its data and search, and per clip the
    expert's figures (fraction tracked, upright, reward per step, retries, core-seconds per
    clip-second), its rollouts (noisy rows' fraction tracked, labelled steps) and the size on disk.

    Args:
        directory: The expert set (the --out of comic plan).
    """
    from comic.data_commands import format_table

    out = Path(directory)
    m = read_manifest(out)
    print(f"{out}: {m['planned']} of {len(m['clips'])} clips of {m['data']} planned")
    print(
        f"  search: {m['samples']} samples, "
        + ", ".join(f"{k} {v}" for k, v in m["search"].items())
    )
    print(f"  rollouts: {m.get('rollouts', 0)} per clip, noise {m.get('noise', 0)}")
    rows = []
    for name, e in m["clips"].items():
        files = [out / PLANS / f"{name}.npz", out / ROLLOUTS / f"{name}.npz"]
        size = sum(f.stat().st_size for f in files if f.is_file()) / 1e6
        if e is None:
            rows.append([name, "not planned", "", "", "", "", "", "", ""])
            continue
        rows.append([
            name, f"{e['tracked']:.3f}", f"{e.get('upright', float('nan')):.3f}",
            f"{e['reward_per_step']:.3f}", str(e["retries"]),
            f"{e['core_seconds_per_clip_second']:.0f}",
            f"{e.get('rollouts_tracked', float('nan')):.3f}", str(e.get("rollout_steps", 0)),
            f"{size:.1f}",
        ])  # fmt: skip
    header = ["clip", "tracked", "upright", "reward/step", "retries", "core-s/clip-s",
              "noisy tracked", "labelled steps", "MB"]  # fmt: skip
    print(format_table(rows, header))
    if m["mean"]["tracked"] is not None:
        up = f", upright {m['mean']['upright']:.3f}" if "upright" in m["mean"] else ""
        print(
            f"mean over the planned clips: tracked {m['mean']['tracked']:.3f}{up}, reward per "
            f"step {m['mean']['reward_per_step']:.3f}"
        )


def _replay_task(lib: Any) -> Any:
    """One environment of `lib`'s clips with the teacher observed: where `_replayed` replays."""
    from comic.tasks.tracking import TrackingConfig, TrackingTask

    return TrackingTask(lib, TrackingConfig(num_envs=1, nthread=1, reference_action=True))


def _replayed(task: Any, name: str, offsets: np.ndarray) -> Any:
    """The episode of clip `name`'s plan (`offsets`) replayed in `task` (`_replay_task`) from
    the clip's first frame (`rollout_clip`)."""
    from comic.tasks.tracking import rollout_clip

    return rollout_clip(task, task.library.index(name), _replay(offsets), len(offsets))


def _replay(offsets: np.ndarray) -> Any:
    """A policy (`act(obs, first)`) that is the expert of a plan: the teacher plus the plan's
    offset of each step in turn."""
    steps = iter(offsets)
    return lambda obs, first: expert_action_of(obs, next(steps))


def render_experts(
    directory: str | Path, clips: tuple[str, ...] = (), out: str | Path | None = None,
    width: int = 640, height: int = 480,
) -> list[Path]:  # fmt: skip
    """Render the expert of each planned clip of `clips` (default: all planned) from the clip's
    first frame, the reference drawn over it, to OUT/CLIP.mp4 and six of its frames to
    OUT/CLIP.png (default OUT: SET/videos), printing what it tracked. The episode is the plan's
    offsets replayed on the feedback teacher, so it is the plan's, step for step."""
    from comic.mocap.data import open_library
    from comic.viz.render import render_poses

    root = Path(directory)
    manifest = read_manifest(root)
    planned = [n for n, e in manifest["clips"].items() if e is not None]
    missing = [c for c in clips if c not in planned]
    if missing:
        raise UserError(f"--clip {' '.join(missing)}", f"not planned in {root}; planned: {planned}")
    lib = open_library(manifest["data"])
    task = _replay_task(lib)
    out_dir = Path(out) if out is not None else root / "videos"
    paths = []
    for name in clips or tuple(planned):
        offsets, _, figures = read_plan(root / PLANS / f"{name}.npz")
        r = _replayed(task, name, offsets)
        path = render_poses(
            task.body, r.qpos, 1.0 / task.control_timestep, out_dir / f"{name}.mp4", r.ref_qpos,
            width=width, height=height, strip=out_dir / f"{name}.png",
        )  # fmt: skip
        print(
            f"{name}: the expert tracked {len(r.reward) / r.max_length:.2f} of the clip "
            f"({len(r.reward) * task.control_timestep:.1f} s; planned {figures['tracked']:.2f}), "
            f"upright {r.upright:.2f}, "
            f"reward per step {r.reward.mean():.3f}; wrote {path} and {path.with_suffix('.png')}",
            flush=True,
        )
        paths.append(path)
    return paths
