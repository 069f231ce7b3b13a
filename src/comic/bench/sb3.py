"""SB3 PPO over the skills, on raw actions, and `comic transfer`: `comic bench sb3 [learning|curves]`.

The gymnasium environments (`comic.tasks.gym`) and the skills wrapper (`comic.skills.gym`) driven
by Stable-Baselines3's PPO as a user would (README, "Every task a gymnasium environment"), against
comic's own route, at equal wall clock on one core each:

- `sb3_skills`: PPO (`MultiInputPolicy`) on `SkillsWrapper(gym.make("comic/<Task>-v0"),
  skills=SKILLS)`: its action the skills' z;
- `sb3_raw`: the same PPO on the task's raw actions (56 position targets);
- `comic_skills`: `comic transfer --task TASK --skills SKILLS` (V-MPO, a batch of 64 environments).

PPO: `--envs` single environments in SB3's `DummyVecEnv` (`make_vec_env`), observations (not the
reward, which the figures report raw) standardised by `VecNormalize`, n_steps 256 per environment,
minibatches of 256, 10 epochs, one torch thread; the rest SB3's defaults. Every `--eval-every` env
steps the deterministic policy plays one episode in each of 16 environments of the task's vector
environment (the same kind of seeded random starts as `comic transfer`'s evaluation; the seed of
evaluation k is 7919 k); the clock includes the evaluations, as comic's does. Each variant writes
`<out>/<task>_<variant>/metrics.csv` (env_steps, wall_s, eval/reward_per_step, eval/episode_length,
train/episode_return) and, when its minutes are up, `done.json`; a variant that has it is not run
again. `--cores` runs one variant per core at a time, each pinned to its core (`taskset`).

SB3 and PyTorch are not comic's dependencies: the SB3 variants run under `uv run --with-requirements
src/comic/bench/peer/sb3_comic.txt` (comic's own environment with the two pinned beside it).

`curves` prints the figures and writes `<out>/sb3_<task>.png` from the directories as they are: for
each variant the mean evaluation return over the second half of the wall clock every variant
reached (and its standard error over those evaluations). The last printed line is a JSON object.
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

import numpy as np

from comic.bench.common import print_figures

HERE = Path(__file__).parent
REQUIREMENTS = HERE / "peer" / "sb3_comic.txt"
VARIANTS = ("sb3_skills", "sb3_raw", "comic_skills")
COLUMNS = ("env_steps", "wall_s", "eval/reward_per_step", "eval/episode_length",
           "train/episode_return")  # fmt: skip


# ---------------------------------------------------------------------------------------------
# The SB3 worker (runs where stable-baselines3 and torch are installed)
# ---------------------------------------------------------------------------------------------


def evaluate(model, normalizer, env, seed: int) -> tuple[float, float]:
    """(mean return, mean length) of one episode in each of `env`'s rows, the deterministic
    policy on observations standardised by `normalizer` (frozen)."""
    obs, _ = env.reset(seed=seed)
    live = np.ones(env.num_envs, bool)
    ret, length = np.zeros(env.num_envs), np.zeros(env.num_envs)
    while live.any():
        action, _ = model.predict(normalizer.normalize_obs(obs), deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(action)
        ret += np.where(live, reward, 0.0)
        length += live
        live &= ~(np.asarray(terminated) | np.asarray(truncated))
    return float(ret.mean()), float(length.mean())


def worker(args) -> None:
    """Train SB3 PPO on `args.task` (over `args.skills` unless `args.raw`) for `args.minutes`."""
    import torch

    # torch's optimisers import triton lazily, and triton's extension crashes (SIGSEGV) when it is
    # loaded after comic's task and skills: load it first.
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    import comic.tasks.gym as comic_gym
    from comic.skills.gym import SkillsVectorWrapper, SkillsWrapper

    start = time.monotonic()
    torch.set_num_threads(1)
    eid = comic_gym.env_id(args.task)

    def make():
        env = gym.make(eid, nthread=1)
        return env if args.raw else SkillsWrapper(env, skills=args.skills)

    envs = VecNormalize(make_vec_env(make, n_envs=args.envs, seed=args.seed), norm_reward=False)
    evaluation = gym.make_vec(eid, num_envs=16, nthread=1)
    if not args.raw:
        evaluation = SkillsVectorWrapper(evaluation, skills=args.skills)
    model = PPO("MultiInputPolicy", envs, n_steps=256, batch_size=256, seed=args.seed, verbose=0)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "metrics.csv", "w", newline="") as f:
        rows = csv.writer(f)
        rows.writerow(COLUMNS)

        class Clock(BaseCallback):
            next_eval = 0

            def _on_step(self) -> bool:
                wall = time.monotonic() - start
                if self.num_timesteps >= self.next_eval:
                    self.next_eval += args.eval_every
                    k = self.num_timesteps // args.eval_every
                    ret, length = evaluate(model, envs, evaluation, 7919 * k)
                    train = [e["r"] for e in model.ep_info_buffer]
                    rows.writerow([self.num_timesteps, f"{wall:.1f}", ret / max(length, 1.0),
                                   length, np.mean(train) if train else ""])  # fmt: skip
                    f.flush()
                    print(f"{self.num_timesteps:9d} env steps {wall / 60:5.1f} min: eval return "
                          f"{ret:7.3f}, length {length:5.1f}", flush=True)  # fmt: skip
                return wall < 60 * args.minutes

        try:
            model.learn(total_timesteps=10**12, callback=Clock())
        except KeyboardInterrupt:  # stopped from outside: what it learnt so far is the result
            pass
    model.save(out / "model")
    (out / "done.json").write_text(json.dumps({"env_steps": model.num_timesteps,
                                               "wall_s": time.monotonic() - start}) + "\n")  # fmt: skip


# ---------------------------------------------------------------------------------------------
# The driver and the curves (comic's own environment)
# ---------------------------------------------------------------------------------------------


def _sb3_command(args, variant: str, run: Path) -> list[str]:
    return ["uv", "run", "--frozen", "--with-requirements", str(REQUIREMENTS), "python", "-m",
            "comic.bench.sb3", "worker", "--task", args.task, "--skills", args.skills,
            "--minutes", str(args.minutes), "--eval-every", str(args.eval_every), "--envs",
            str(args.envs), "--seed", str(args.seed), "--out", str(run),
            *(["--raw"] if variant == "sb3_raw" else [])]  # fmt: skip


def _comic_command(args, run: Path) -> list[str]:
    return [sys.executable, "-m", "comic.cli", "transfer", "--task", args.task, "--skills",
            args.skills, "--run-dir", str(run), "--steps", "100000000", "--eval-every-steps",
            str(args.eval_every), "--eval-envs", "16", "--seed", str(args.seed), "--nthread", "1",
            "--no-progress", "--checkpoint-minutes", "5"]  # fmt: skip


def _run_batch(cmds: list[list[str]], logs: list[Path], stop_at: list[float]) -> None:
    """Run the commands side by side; Ctrl-C each still running `stop_at` minutes after the start
    (comic transfer checkpoints and stops; an SB3 worker stops by its own clock before)."""
    start = time.monotonic()
    procs = []
    for cmd, log in zip(cmds, logs, strict=True):
        print(" ".join(cmd), flush=True)
        procs.append(subprocess.Popen(cmd, stdout=open(log, "a"), stderr=subprocess.STDOUT))
    for proc, minutes in sorted(zip(procs, stop_at, strict=True), key=lambda x: x[1]):
        try:
            proc.wait(timeout=max(start + 60 * minutes - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGINT)
            proc.wait()


def run_learning(args) -> None:
    """Run every variant without a done.json, one per core of `args.cores` at a time."""
    todo = [
        v for v in args.variants if not (Path(args.out) / f"{args.task}_{v}" / "done.json").exists()
    ]
    one_thread = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                  "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"}  # fmt: skip
    os.environ.update(one_thread)
    while todo:
        batch, todo = todo[: len(args.cores)], todo[len(args.cores) :]
        cmds, logs, stop_at = [], [], []
        for core, variant in zip(args.cores, batch, strict=False):
            run = Path(args.out) / f"{args.task}_{variant}"
            if variant == "comic_skills" and run.exists():
                raise SystemExit(f"{run} exists but has no done.json: remove it to run it again")
            cmd = (
                _comic_command(args, run)
                if variant == "comic_skills"
                else _sb3_command(args, variant, run)
            )
            cmds.append(["taskset", "-c", str(core), *cmd])
            logs.append(Path(args.out) / f"{args.task}_{variant}.log")
            stop_at.append(args.minutes + (0.0 if variant == "comic_skills" else 5.0))
        Path(args.out).mkdir(parents=True, exist_ok=True)
        _run_batch(cmds, logs, stop_at)
        for cmd, variant in zip(cmds, batch, strict=False):
            run = Path(args.out) / f"{args.task}_{variant}"
            if variant == "comic_skills" and (run / "metrics.csv").exists():
                (run / "done.json").write_text(json.dumps({"command": cmd}) + "\n")


def run_curves(args) -> dict[str, float]:
    """The figures and the PNG of the variants' directories as they are."""
    from comic.bench.transfer import _curve, _late_mean, _plot

    curves = {v: _curve(Path(args.out) / f"{args.task}_{v}") for v in args.variants}
    reached = [c[-1][0] for c in curves.values() if c]
    wall = min(reached, default=0.0)
    figures: dict[str, float] = {"wall_s": wall}
    for name, c in curves.items():
        late = [x[1] for x in c if wall / 2 <= x[0] <= wall]
        se = float(np.std(late, ddof=1) / math.sqrt(len(late))) if len(late) > 1 else math.nan
        figures |= {f"{name}_eval_return": _late_mean(c, wall), f"{name}_eval_return_se": se,
                    f"{name}_evaluations": float(len(c)), f"{name}_best": max((x[1] for x in c), default=math.nan),
                    f"{name}_env_steps": float(_last_steps(Path(args.out) / f"{args.task}_{name}"))}  # fmt: skip
        print(f"{name:13s} return over {wall / 2 / 60:.1f}-{wall / 60:.1f} min: "
              f"{figures[f'{name}_eval_return']:.3f} +- {se:.3f} ({len(late)} evaluations)")  # fmt: skip
    _plot({k: [c] for k, c in curves.items()}, Path(args.out) / f"sb3_{args.task}.png", args.task)
    return figures


def _last_steps(run: Path) -> int:
    if not (run / "metrics.csv").exists():
        return 0
    with open(run / "metrics.csv") as f:
        steps = [int(float(r["env_steps"])) for r in csv.DictReader(f) if r.get("env_steps")]
    return max(steps, default=0)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("part", choices=("learning", "curves", "worker"), nargs="?", default="learning")
    p.add_argument("--task", choices=("gaps", "go_to_target", "walls"), default="gaps")
    p.add_argument("--skills", default="pretrained", help="'pretrained' or a run directory")
    p.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    p.add_argument("--minutes", type=float, default=30.0, help="wall clock per variant")
    p.add_argument("--eval-every", type=int, default=40_000, help="env steps between evaluations")
    p.add_argument("--envs", type=int, default=8, help="SB3's environments (DummyVecEnv)")
    p.add_argument(
        "--cores", type=int, nargs="+", default=[0], help="one variant per core at a time"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--raw", action="store_true", help="worker: raw actions, no skills")
    p.add_argument("--out", default="bench_out/sb3")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.part == "worker":
        worker(args)
        return
    if args.part == "learning":
        run_learning(args)
    print_figures(run_curves(args))


if __name__ == "__main__":
    main()
