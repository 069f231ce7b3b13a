"""End-to-end training throughput on this machine (`comic bench train`).

Trains the default configuration (cpu preset, mlp low level, 64 environments, the default unroll
length) on the bundled deepmimic clips for a fixed number of environment steps, after a warm-up of
10 learner updates that compiles, and
reports environment steps per second with how the time splits between physics (the batched task's
step), policy inference and learning. Side by side in the same run: physics alone (the same task
stepped with random actions, no networks), so the ratio says what the agent costs on top; and the
run without the imitation teacher (`--imitation 0`), for what the teacher costs.

    comic bench train            # or: python -m comic.bench.train --steps 61440 --repeats 3
    comic bench train --against REV   # this checkout against git revision REV, side by side

`--against REV` runs the default configuration of this checkout and of REV (checked out into a
temporary git worktree) in fresh processes, alternating, `--repeats` rounds, and prints each
round's ratio (ours over REV's env steps/s) and their median.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from comic.bench.common import print_figures
from comic.errors import UserError


def physics_only(num_envs: int, steps: int) -> float:
    """Steps/s of the tracking task alone under uniform random actions."""
    from comic.mocap.data import open_library
    from comic.tasks.tracking import TrackingConfig, TrackingTask

    task = TrackingTask(open_library("deepmimic"), TrackingConfig(num_envs=num_envs))
    task.reset(0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (steps, num_envs, task.action_size))
    t0 = time.perf_counter()
    for a in actions:
        task.step(a)
    return steps * num_envs / (time.perf_counter() - t0)


def bench_train(steps: int = 61440, num_envs: int = 64, unroll: int | None = None, **vmpo) -> dict:
    """Figures of one training run of about `steps` environment steps (+ 10 warm-up updates);
    `unroll` None takes the default unroll length."""
    from comic.agents.config import TrainConfig
    from comic.agents.train import train
    from comic.agents.vmpo import VMPOConfig

    unroll = unroll or TrainConfig.unroll_length
    updates = max(steps // (num_envs * unroll) // 5, 1) * 5
    with tempfile.TemporaryDirectory() as d:
        config: TrainConfig[Any] = TrainConfig(
            vmpo=VMPOConfig(**vmpo),
            num_envs=num_envs,
            unroll_length=unroll,
            total_steps=(updates + 10) * num_envs * unroll,
            run_dir=d,
            eval_every_steps=0,
            log_every_updates=5,
            progress=False,
        )
        t0 = time.perf_counter()
        train(config)
        wall = time.perf_counter() - t0
        with open(f"{d}/metrics.csv") as f:
            rows = list(csv.DictReader(f))[2:]  # the first 10 updates compile
    sps = [float(r["steps_per_s"]) for r in rows]
    frac = {k: statistics.median(float(r[f"time/{k}_frac"]) for r in rows)
            for k in ("physics", "inference", "learn")}  # fmt: skip
    return {"steps_per_s": statistics.median(sps), "wall_s": wall, **{f"{k}_frac": v for k, v in frac.items()}}  # fmt: skip


ROOT = Path(__file__).resolve().parents[3]
"""The checkout this module lies in (src/comic/bench/train.py), when it lies in one."""

_IN_CHECKOUT = """
import importlib, json, sys
sys.path[:0] = [sys.argv[1] + "/src", sys.argv[1]]
bench_train = importlib.import_module(sys.argv[4]).bench_train
r = bench_train(int(sys.argv[2]), int(sys.argv[3]))
import comic
assert comic.__file__.startswith(sys.argv[1]), comic.__file__
print(json.dumps(r))
"""

LAYOUTS = (
    ("src/comic/bench/train.py", "comic.bench.train"),
    ("benchmarks/train.py", "benchmarks.train"),
)
"""Where a revision keeps this benchmark, and its module: src/comic/bench/ since the benchmarks
became part of the package, benchmarks/ at the repository root before."""


def train_module(checkout: Path) -> str:
    """The module of this benchmark in `checkout`, by which of the layouts' files it has."""
    for path, module in LAYOUTS:
        if (checkout / path).is_file():
            return module
    raise UserError(checkout, f"has neither {' nor '.join(p for p, _ in LAYOUTS)}")


def bench_checkout(checkout: Path, steps: int, num_envs: int) -> dict:
    """`bench_train` of the code in `checkout`, in a fresh process."""
    module = train_module(checkout)
    out = subprocess.run(
        [sys.executable, "-c", _IN_CHECKOUT, str(checkout), str(steps), str(num_envs), module],
        capture_output=True, text=True, check=True, cwd=checkout,
        env={**os.environ, "PYTHONPATH": ""},
    )  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def versus(rev: str, steps: int, num_envs: int, repeats: int) -> dict:
    """This checkout against git revision `rev`: rounds of (ours, theirs), fresh processes."""
    if not (ROOT / ".git").exists() or not (ROOT / LAYOUTS[0][0]).is_file():
        raise UserError("--against", f"runs from a git checkout of comic; {__file__} is not in one")
    with tempfile.TemporaryDirectory() as d:
        theirs = Path(d) / "rev"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(theirs), rev],
                       check=True, capture_output=True)  # fmt: skip
        try:
            ratios, ours_sps, theirs_sps = [], [], []
            for k in range(repeats):
                a = bench_checkout(ROOT, steps, num_envs)["steps_per_s"]
                b = bench_checkout(theirs, steps, num_envs)["steps_per_s"]
                ours_sps.append(a)
                theirs_sps.append(b)
                ratios.append(a / b)
                print(f"[{k + 1}/{repeats}] this checkout {a:8.0f}, {rev} {b:8.0f} env steps/s: "
                      f"ratio {a / b:.3f}", flush=True)  # fmt: skip
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(theirs)],
                           check=False, capture_output=True)  # fmt: skip
    out = {
        "against": rev,
        "repeats": repeats,
        "ours_steps_per_s": statistics.median(ours_sps),
        "theirs_steps_per_s": statistics.median(theirs_sps),
        "ratio_median": statistics.median(ratios),
    }
    print(f"median: this checkout {out['ours_steps_per_s']:.0f}, {rev} "
          f"{out['theirs_steps_per_s']:.0f} env steps/s; ratio per round, median "
          f"{out['ratio_median']:.3f}")  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=61440, help="measured env steps (after warm-up)")
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="rounds of (task alone, each training variant), interleaved; figures are medians",
    )
    p.add_argument("--against", metavar="REV", help="compare with git revision REV instead")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.repeats < 1:
        p.error(f"--repeats must be >= 1, got {args.repeats}")
    if args.against:
        print_figures(versus(args.against, args.steps, args.num_envs, args.repeats))
        return
    from comic.agents.vmpo import VMPOConfig

    default = VMPOConfig()
    variants: dict[str, dict] = {"default": {}}
    if default.epochs * default.minibatches > 1:
        variants["one_step_per_batch"] = {"epochs": 1, "minibatches": 1}
    if default.imitation_weight > 0:
        variants["no_teacher"] = {"imitation_weight": 0.0}  # the paper's pure V-MPO
    phys: list[float] = []
    runs: dict[str, list[dict]] = {name: [] for name in variants}
    for k in range(args.repeats):
        phys.append(physics_only(args.num_envs, 200))
        print(f"[{k + 1}/{args.repeats}] task alone, random actions, {args.num_envs} envs: "
              f"{phys[-1]:8.0f} steps/s", flush=True)  # fmt: skip
        for name, kw in variants.items():
            r = bench_train(args.steps, args.num_envs, **kw)
            runs[name].append(r)
            print(f"[{k + 1}/{args.repeats}] train [{name}]: {r['steps_per_s']:8.0f} env steps/s; "
                  f"time: physics {r['physics_frac']:.2f}, inference {r['inference_frac']:.2f}, "
                  f"learning {r['learn_frac']:.2f}", flush=True)  # fmt: skip
    out: dict = {"repeats": args.repeats, "task_only_steps_per_s": statistics.median(phys)}
    print(f"task alone: median {out['task_only_steps_per_s']:.0f} steps/s")
    for name, rs in runs.items():
        med = {key: statistics.median(r[key] for r in rs) for key in rs[0]}
        # each training run against the task alone of its own round, then the median
        ratio = statistics.median(r["steps_per_s"] / ph for r, ph in zip(rs, phys, strict=True))
        each = ", ".join(f"{r['steps_per_s']:.0f}" for r in rs)
        print(f"train [{name}]: median {med['steps_per_s']:.0f} env steps/s ({each}); "
              f"time: physics "
              f"{med['physics_frac']:.2f}, inference {med['inference_frac']:.2f}, learning "
              f"{med['learn_frac']:.2f}; ratio to task alone {ratio:.2f}")  # fmt: skip
        out.update({f"{name}/{k}": v for k, v in med.items()})
        out[f"{name}/ratio_to_task_only"] = ratio
    if "no_teacher" in runs:
        out["default_over_no_teacher"] = statistics.median(
            a["steps_per_s"] / b["steps_per_s"]
            for a, b in zip(runs["default"], runs["no_teacher"], strict=True)
        )
        print(f"default / no teacher, median per round: {out['default_over_no_teacher']:.2f}")
    print_figures(out)


if __name__ == "__main__":
    main()
