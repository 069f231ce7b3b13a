"""Learning against the usual recipe: comic (V-MPO, batched) vs Stable-Baselines3 PPO on dm_control.

Both learn to track the same clips (the bundled deepmimic set; the peer reads them exported to
dm_control's HDF5 format, our importer's export) for the same wall-clock budget, side by side, each
pinned to one of the two cores, so neither takes the other's time. Both evaluate their deterministic
policy periodically: tracking reward per step and normalised episode length (episode steps over the
steps left in the clip at its start), from random starts as in training and from each clip's first
frame (whole clips; from random starts even an untrained policy scores about 0.5). The peer's clock
stops while it evaluates; ours does not (its `wall_s` counts its evaluations), which can only
understate us.

    python -m comic.bench.learning --seconds 3600 --out bench_out/learning

Writes `ours/` (a comic run directory), `peer.csv`, `learning.png`, and prints a table; the last line
is a JSON object of named figures.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from comic.errors import UserError

HERE = Path(__file__).resolve().parent


def run_ours(seconds: float, run_dir: Path, seed: int, eval_every: int, num_envs: int) -> None:
    """comic train on one core for `seconds` of wall clock (then interrupted like a Ctrl-C)."""
    import dataclasses

    from comic.agents.config import TrainConfig
    from comic.agents.train import train
    from comic.mocap.data import open_library
    from comic.tasks.tracking import TrackingConfig, TrackingTask, TrackingTaskConfig

    lib = open_library("deepmimic")
    config = TrainConfig(
        task=TrackingTaskConfig(data="deepmimic"),
        num_envs=num_envs,
        total_steps=10**12,
        seed=seed,
        run_dir=str(run_dir),
        eval_every_steps=eval_every,
        progress=False,
    )
    imitate = config.vmpo.imitation_weight > 0
    task_config = dataclasses.replace(
        config.task.tracking, num_envs=num_envs, nthread=1, reference_action=imitate
    )
    task = TrackingTask(lib, task_config)
    eval_task = TrackingTask(lib, TrackingConfig(num_envs=config.eval_envs, nthread=1))

    def stop(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGALRM, stop)
    signal.alarm(int(seconds))
    try:
        train(config, task=task, eval_task=eval_task)
    except KeyboardInterrupt:
        print(f"[ours] stopped after {seconds:.0f} s", flush=True)


FIGURES = (
    ("reward_per_step", "tracking reward per step, random starts"),
    ("norm_episode_length", "normalised episode length, random starts"),
    ("clip_reward_per_step", "tracking reward per step, whole clips"),
    ("clip_norm_episode_length", "normalised episode length, whole clips"),
)
"""The evaluation figures compared: from random starts (as in training; an untrained policy scores a
normalised length of about 0.5 there) and from each clip's first frame (the fraction of the whole
clips tracked)."""

OUR_COLUMNS = ("wall_s", "eval/reward_per_step", "eval/normalised_episode_length",
               "eval/clip/reward_per_step", "eval/clip/normalised_episode_length")  # fmt: skip
PEER_COLUMNS = ("seconds", "reward_per_step", "normalised_episode_length",
                "clip_reward_per_step", "clip_normalised_episode_length")  # fmt: skip


def teacher_figures(seed: int, num_envs: int = 32, **options: Any) -> tuple[float, ...]:
    """The FIGURES of the imitation teacher alone, no learning: PD position targets toward the
    reference joint angles (`TrackingConfig.reference_action`; `options` overrides its fields,
    e.g. teacher_lookahead, teacher_kp, teacher_kd, hold_start_pose), the line a learner has to
    pass."""
    from comic.agents.evaluation import evaluate_actions
    from comic.mocap.data import open_library
    from comic.tasks.tracking import TrackingConfig, TrackingTask
    from comic.tasks.tracking_entry import whole_clip_task

    config = TrackingConfig(num_envs=num_envs, nthread=1, reference_action=True, **options)
    task = TrackingTask(open_library("deepmimic"), config)
    clip_task = whole_clip_task(task)

    def act(obs, first):
        return obs["reference_action"]

    starts = evaluate_actions(task, act, seed)
    whole = evaluate_actions(clip_task, act, 0)
    return tuple(
        (whole if column.startswith("eval/clip/") else starts)[column.rsplit("/", 1)[-1]]
        for column in OUR_COLUMNS[1:]
    )


def read_rows(path: Path, columns: tuple[str, ...]) -> list[tuple]:
    """(seconds, *FIGURES) of each evaluation row of a CSV, read from `columns` (time first)."""
    rows = []
    with open(path) as f:
        for r in csv.DictReader(f):
            if r.get(columns[1]):
                rows.append(tuple(float(r[c]) if r.get(c) else math.nan for c in columns))
    return rows


def plot(
    ours: list[tuple],
    peer: list[tuple],
    path: Path,
    teacher: tuple[float, ...] | None = None,
    planner: float | None = None,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    for ax, (i, (_, label)) in zip(axes.flat, enumerate(FIGURES, start=1), strict=True):
        for rows, name in ((ours, "comic V-MPO (ours)"), (peer, "SB3 PPO on dm_control")):
            if rows:
                ax.plot([r[0] / 60 for r in rows], [r[i] for r in rows], marker=".", label=name)
        if teacher is not None:
            ax.axhline(teacher[i - 1], color="gray", ls="--", label="the PD teacher alone")
        if planner is not None and FIGURES[i - 1][0] == "clip_norm_episode_length":
            ax.axhline(planner, color="black", ls=":", label="planner with simulator resets")
        ax.set_ylabel(label, fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("wall-clock minutes (one core each)")
    axes[0, 1].legend()
    if planner is not None:
        axes[1, 1].legend()
    fig.suptitle("Tracking the bundled deepmimic clips: equal wall-clock")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def summary(
    ours: list[tuple],
    peer: list[tuple],
    window_s: float = 900.0,
    teacher: tuple[float, ...] | None = None,
) -> dict[str, float]:
    """Per figure: the last evaluation, the best, and the mean over the last `window_s` seconds of
    each learner; ours over the peer's for the last and the last-window mean; the teacher's."""

    def tail(rows: list[tuple]) -> list[tuple]:
        return [r for r in rows if r[0] >= rows[-1][0] - window_s] if rows else []

    def values(rows: list[tuple], i: int) -> list[float]:
        return [r[i] for r in rows if not math.isnan(r[i])]

    def mean(rows: list[tuple], i: int) -> float:
        vals = values(rows, i)
        return sum(vals) / len(vals) if vals else math.nan

    out: dict[str, float] = {"ours_seconds": ours[-1][0] if ours else math.nan,
                             "peer_seconds": peer[-1][0] if peer else math.nan}  # fmt: skip
    for i, (name, _) in enumerate(FIGURES, start=1):
        for who, rows in (("ours", ours), ("peer", peer)):
            out[f"{who}_{name}_final"] = rows[-1][i] if rows else math.nan
            out[f"{who}_{name}_best"] = max(values(rows, i), default=math.nan)
            out[f"{who}_{name}_last15min"] = mean(tail(rows), i)
        for kind in ("final", "last15min"):
            out[f"{name}_ratio_{kind}"] = out[f"ours_{name}_{kind}"] / out[f"peer_{name}_{kind}"]
        if teacher is not None:
            out[f"teacher_{name}"] = teacher[i - 1]
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=3600.0, help="wall clock for each learner")
    p.add_argument("--out", type=Path, default=Path("bench_out/learning"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--eval-every", type=int, default=100_000, help="our env steps between evals")
    p.add_argument(
        "--peer-eval-every", type=float, default=120.0, help="peer seconds between evals"
    )
    p.add_argument(
        "--planner", action="store_true", help="also run comic bench planner (~7 min) for the plot"
    )
    p.add_argument(
        "--replot", action="store_true", help="only plot and print the run already in --out"
    )
    p.add_argument("--ours-only", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    out: Path = args.out
    if args.replot:
        report(out, args.seed, args.planner)
        return
    if args.ours_only:
        run_ours(args.seconds, out / "ours", args.seed, args.eval_every, args.num_envs)
        return

    out.mkdir(parents=True, exist_ok=True)
    if (out / "ours").exists():
        raise UserError(f"--out {out}", f"{out / 'ours'} exists: choose another --out")
    from comic.body import load_body
    from comic.mocap.data import open_library
    from comic.mocap.dm_control_h5 import export_h5

    clips = export_h5(open_library("deepmimic"), out / "deepmimic.h5", load_body())
    venv = subprocess.run(
        ["bash", str(HERE / "peer" / "setup.sh")], check=True, capture_output=True, text=True
    ).stdout.strip().splitlines()[-1]  # fmt: skip

    cores = sorted(os.sched_getaffinity(0))
    peer_core, our_core = (cores[0], cores[-1]) if len(cores) > 1 else (cores[0], cores[0])
    one_thread = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                  "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false"}  # fmt: skip
    peer_cmd = [
        "taskset", "-c", str(peer_core), f"{venv}/bin/python", str(HERE / "peer" / "sb3_tracking.py"),
        "--clips", str(clips), "--seconds", str(args.seconds), "--envs", "1",
        "--eval-every", str(args.peer_eval_every), "--seed", str(args.seed), "--out", str(out / "peer.csv"),
    ]  # fmt: skip
    ours_cmd = [
        "taskset", "-c", str(our_core), sys.executable, "-m", "comic.bench.learning", "--ours-only",
        "--seconds", str(args.seconds), "--out", str(out), "--seed", str(args.seed),
        "--num-envs", str(args.num_envs), "--eval-every", str(args.eval_every),
    ]  # fmt: skip
    t0 = time.time()
    procs = [
        subprocess.Popen(peer_cmd, env=one_thread),
        subprocess.Popen(ours_cmd, env=one_thread),
    ]
    for proc in procs:
        proc.wait()
    print(f"both learners done in {time.time() - t0:.0f} s")
    report(out, args.seed, args.planner)


def report(out: Path, seed: int, planner: bool = False) -> None:
    """Plot and print the figures of the learners' files in `out`, with the teacher alone (and,
    with `planner`, `comic bench planner`'s mean over the clips, about 7 minutes)."""
    for path in (out / "ours" / "metrics.csv", out / "peer.csv"):
        if not path.exists():
            raise UserError(path, f"is missing: {out} holds no finished benchmark run")
    ours = read_rows(out / "ours" / "metrics.csv", OUR_COLUMNS)
    peer = read_rows(out / "peer.csv", PEER_COLUMNS)
    teacher = teacher_figures(seed)
    ceiling = planner_figure(seed) if planner else None
    plot(ours, peer, out / "learning.png", teacher, ceiling)
    print(f"{'minutes':>8} {'ours r/step':>11} {'len':>6} {'clip len':>8} | "
          f"{'peer r/step':>11} {'len':>6} {'clip len':>8}")  # fmt: skip
    for k in range(max(len(ours), len(peer))):
        o = ours[k] if k < len(ours) else None
        q = peer[k] if k < len(peer) else None
        left = f"{o[0] / 60:8.1f} {o[1]:11.3f} {o[2]:6.3f} {o[4]:8.3f}" if o else " " * 36
        right = f"{q[0] / 60:6.1f}m {q[1]:11.3f} {q[2]:6.3f} {q[4]:8.3f}" if q else ""
        print(f"{left} | {right}")
    print(f"plot: {out / 'learning.png'}")
    print("the teacher alone (no learning): " + ", ".join(
        f"{name} {v:.3f}" for (name, _), v in zip(FIGURES, teacher, strict=True)))  # fmt: skip
    figures = summary(ours, peer, teacher=teacher)
    if ceiling is not None:
        print(f"the planner with simulator resets, whole clips tracked: {ceiling:.3f}")
        figures["planner_clip_norm_episode_length"] = ceiling
    print(json.dumps(figures))


def planner_figure(seed: int) -> float:
    """`comic bench planner`'s mean fraction of the clips tracked (src/comic/bench/planner.py)."""
    from comic.bench.planner import plan_bundled_clips

    return plan_bundled_clips(seed=seed)["mean"]


if __name__ == "__main__":
    main()
