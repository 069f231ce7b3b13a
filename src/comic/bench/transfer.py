"""`comic bench transfer`: the transfer tasks' speed, the exploration check, learning curves.

- `speed`: env steps/s of each transfer task (go-to-target; gaps and walls with no vision, ray-cast
  depth 16 x 16 and the rendered 64 x 64 RGB camera) and of tracking, side by side, with 64
  environments on every core, actions holding the start pose plus noise; beside each, the physics alone:
  the time its batched `mj_step`s take within the run (so the ratio is the share of the step that
  is physics, the rest being features, rewards, observations and resets);
- `explore --skills RUN`: z ~ N(0, I) drawn afresh every step through RUN's low level (its mode
  action, and a sampled one) against uniform random raw actions, on go-to-target: how long the body
  stays up (steps until a non-foot geom touches the ground, at most 1000) and how far its root
  travels horizontally in that time;
- `learning --skills RUN --minutes M [--task go_to_target|gaps]`: `comic transfer` on the task for M
  minutes of wall clock each: over RUN's frozen skills, over untrained skills, and from scratch
  (`--variants` picks some); the evaluation's return per episode against wall-clock time, a PNG and
  the final figures: for each variant, the mean return of each seed's evaluations in the second
  half of the wall clock all its seeds reached, then the mean and standard error over seeds. A
  run directory that exists is resumed, so a comparison can be lengthened sitting by sitting: M
  more minutes each time;
- `curves [--task go_to_target|gaps]`: the same figures and PNG from the run directories as they
  are, training nothing (after variants were run by separate commands, e.g. side by side).

The last printed line is a JSON object of the figures.
"""

from __future__ import annotations

import argparse
import csv
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from comic.bench.common import print_figures

os.environ.setdefault("MUJOCO_GL", "egl")


# ---------------------------------------------------------------------------------------------
# speed
# ---------------------------------------------------------------------------------------------


def _timed_physics(task) -> list[float]:
    """Wrap `task.sim.step` so the seconds of each call are appended to the returned list."""
    spent: list[float] = []
    step = task.sim.step

    def timed(*args, **kwargs):
        t0 = time.perf_counter()
        out = step(*args, **kwargs)
        spent.append(time.perf_counter() - t0)
        return out

    task.sim.step = timed
    return spent


def _hold_action(task) -> np.ndarray:
    """[nu] the position-controller input that holds every joint at 0 (the upright start pose)."""
    m = task.tm.model
    lo, hi = m.jnt_range[m.actuator_trnid[:, 0]].T
    return np.clip(-(hi + lo) / (hi - lo), -1.0, 1.0)


def speed(task, steps: int, seed: int = 0) -> dict[str, float]:
    """Env steps/s of `task` over `steps` control steps (after 20 of warm-up), and of its physics."""
    rng = np.random.default_rng(seed)
    hold = _hold_action(task)
    task.reset(seed)
    actions = np.clip(hold + 0.1 * rng.standard_normal((steps + 20, *task.sim.ctrl.shape)), -1, 1)
    for a in actions[:20]:
        task.step(a)
    spent = _timed_physics(task)
    t0 = time.perf_counter()
    for a in actions[20:]:
        task.step(a)
    wall = time.perf_counter() - t0
    n = steps * task.num_envs
    return {"steps_per_s": n / wall, "physics_steps_per_s": n / sum(spent)}


def _speed_tasks(num_envs: int) -> dict:
    from comic.bench.env import bench_library
    from comic.tasks import registry
    from comic.tasks.corridors import CorridorConfig, CorridorTask
    from comic.tasks.tracking import TrackingConfig, TrackingTask

    tasks: dict[str, Any] = {
        "go_to_target": registry.build_task(registry.get("go_to_target").config_type(), num_envs)
    }
    for kind in ("gaps", "walls"):
        for vision in ("none", "depth", "rgb"):
            config = CorridorConfig(num_envs=num_envs, vision=vision)
            tasks[f"{kind}_{vision}"] = CorridorTask(kind, config)
    tasks["tracking"] = TrackingTask(bench_library(), TrackingConfig(num_envs=num_envs))
    return tasks


def run_speed(args) -> dict[str, float]:
    figures: dict[str, float] = {}
    for name, task in _speed_tasks(args.num_envs).items():
        steps = max(args.steps // 8, 4) if name.endswith("rgb") else args.steps  # slow renders
        rounds = [speed(task, steps, seed=k) for k in range(args.repeats)]
        s = statistics.median(r["steps_per_s"] for r in rounds)
        p = statistics.median(r["physics_steps_per_s"] for r in rounds)
        print(f"{name:14s} {s:8.0f} env steps/s, physics alone {p:8.0f}, ratio {s / p:.2f}")
        figures |= {f"{name}_steps_per_s": s, f"{name}_physics_steps_per_s": p}
        figures[f"{name}_ratio"] = s / p
    return figures


# ---------------------------------------------------------------------------------------------
# explore
# ---------------------------------------------------------------------------------------------


def _latent_policy(skills: str, task, mode: bool):
    """`act(obs, key) -> action [B, A]`: RUN's low level on z ~ N(0, I) (mode or sampled action)."""
    import jax

    from comic.agents import distributions as dists
    from comic.agents.checkpoints import restore_tree
    from comic.agents.networks import make_networks
    from comic.agents.runs import open_run
    from comic.agents.spec import flatten_obs, normalize_obs, spec_from_tasks
    from comic.tasks.types import LOW, obs_shapes

    run = open_run(skills)
    config, state = run.config, run.checkpoint()["train_state"]
    nets = make_networks(config.network, spec_from_tasks({"go_to_target": task}))
    # the low level, checked against the structure this task's networks give it
    template = jax.eval_shape(nets.init, jax.random.key(0))["low_level"]
    low = restore_tree(template, state.params.get("low_level"), f"--skills {skills}")
    stats = jax.tree_util.tree_map(jax.numpy.asarray, state.obs_stats)
    params = jax.tree_util.tree_map(jax.numpy.asarray, {**state.params, "low_level": low})
    d = config.network.latent_size

    @jax.jit
    def act(obs, carry, key):
        # the low level's input only: the skills run holds the statistics of no task group
        obs = normalize_obs({"go_to_target": {"proprio": obs["proprio"]}}, stats, nets.spec)
        obs = obs["go_to_target"]
        k_z, k_a = jax.random.split(key)
        z = jax.random.normal(k_z, (obs["proprio"].shape[0], d))
        dist, carry = nets.low_level_step(params, nets.inputs("go_to_target", LOW, obs), z, carry)
        return (dists.mode(dist) if mode else dists.sample(dist, k_a)), carry

    shapes = obs_shapes(task)
    carry0 = nets.initial_carry(task.num_envs)

    def policy(obs, carry, key):
        action, carry = act(flatten_obs(obs, shapes), carry, key)
        return np.clip(np.asarray(action, np.float64), -1, 1), carry

    return policy, carry0


def explore(task, policy, carry, seed: int, max_steps: int = 1000) -> dict[str, float]:
    """Each environment's first episode under `policy`: its length and its root's travel (m)."""
    import jax

    ts = task.reset(seed)
    key = jax.random.key(seed)
    start = task.sim.qpos[:, :2].copy()
    length = np.full(task.num_envs, max_steps)
    travel = np.zeros(task.num_envs)
    live = np.ones(task.num_envs, bool)
    for t in range(max_steps):
        key, k = jax.random.split(key)
        action, carry = policy(ts.obs, carry, k)
        before = task.sim.qpos[:, :2].copy()
        ts = task.step(action)
        done = (ts.terminated | ts.truncated) & live
        travel[done] = np.linalg.norm(before[done] - start[done], axis=1)
        length[done] = t + 1
        live &= ~done
        if not live.any():
            break
    travel[live] = np.linalg.norm(task.sim.qpos[live, :2] - start[live], axis=1)
    return {
        "seconds_up": float(np.mean(length)) * task.control_timestep,
        "travel_m": float(np.mean(travel)),
    }


def run_explore(args) -> dict[str, float]:
    from comic.tasks.go_to_target import GoToTargetConfig, GoToTargetTask

    task = GoToTargetTask(GoToTargetConfig(num_envs=args.num_envs, moving_target=False))
    rng = np.random.default_rng(0)

    def uniform(obs, carry, key):
        return rng.uniform(-1, 1, (task.num_envs, task.action_size)), carry

    def still(obs, carry, key):
        return np.repeat(_hold_action(task)[None], task.num_envs, axis=0), carry

    policies = {"random_actions": (uniform, None), "hold_pose": (still, None)}
    if args.skills:
        policies["z_prior_mode"] = _latent_policy(args.skills, task, mode=True)
        policies["z_prior_sampled"] = _latent_policy(args.skills, task, mode=False)
    figures: dict[str, float] = {}
    for name, (policy, carry) in policies.items():
        r = explore(task, policy, carry, seed=1)
        print(f"{name:16s} up {r['seconds_up']:5.2f} s, travelled {r['travel_m']:5.2f} m")
        figures |= {
            f"explore_{name}_seconds_up": r["seconds_up"],
            f"explore_{name}_travel_m": r["travel_m"],
        }
    return figures


# ---------------------------------------------------------------------------------------------
# learning
# ---------------------------------------------------------------------------------------------

VARIANTS = {
    "skills": [],
    "untrained": ["--baseline", "untrained"],
    "scratch": ["--baseline", "scratch"],
}


def _curve(run: Path) -> list[tuple[float, float, float]]:
    """(wall_s, eval return per episode, eval episode length) of each evaluation row."""
    out: list[tuple[float, float, float]] = []
    if not (run / "metrics.csv").exists():
        return out
    with open(run / "metrics.csv") as f:
        for row in csv.DictReader(f):
            if row.get("eval/reward_per_step"):
                r, n = float(row["eval/reward_per_step"]), float(row["eval/episode_length"])
                out.append((float(row["wall_s"]), r * n, n))
    return out


def _command(run: Path, args, extra: list[str], seed: int) -> list[str]:
    if (run / "config.json").exists():
        return [sys.executable, "-m", "comic.cli", "transfer", "--run-dir", str(run), "--resume"]
    return [sys.executable, "-m", "comic.cli", "transfer", "--task", args.task,
            "--skills", args.skills, *extra, "--run-dir", str(run), "--steps", "100000000",
            "--eval-every-steps", str(args.eval_every), "--eval-envs", "16", "--seed", str(seed),
            "--nthread", str(args.nthread), "--no-progress", "--checkpoint-minutes", "5"]  # fmt: skip


def _run_for(cmds: list[list[str]], logs: list[Path], minutes: float) -> None:
    """Run the commands side by side for `minutes` of wall clock, then Ctrl-C them."""
    procs = []
    for cmd, log in zip(cmds, logs, strict=True):
        print(" ".join(cmd[2:]), flush=True)
        procs.append(subprocess.Popen(cmd, stdout=open(log, "a"), stderr=subprocess.STDOUT))
    deadline = time.monotonic() + 60 * minutes
    for proc in procs:
        try:
            proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            pass
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # a checkpoint, then it stops
    for proc in procs:
        proc.wait()


def _late_mean(curve: list[tuple[float, float, float]], wall: float) -> float:
    """The mean return of the evaluations in the second half of the first `wall` seconds (nan if
    none): one evaluation of 16 episodes is noisy, and the second half is where runs compare."""
    late = [c[1] for c in curve if wall / 2 <= c[0] <= wall]
    return float(np.mean(late)) if late else float("nan")


def run_learning(args, train: bool = True) -> dict[str, float]:
    """Train each variant for `args.minutes` (unless not `train`), then its figures and the PNG."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    figures: dict[str, float] = {}
    curves: dict[str, list] = {}
    for name in args.variants:
        extra = VARIANTS[name]
        runs = [out / f"{args.task}_{name}_seed{s}" for s in args.seeds]
        if train:
            cmds = [_command(r, args, extra, s) for r, s in zip(runs, args.seeds, strict=True)]
            _run_for(cmds, [out / f"{r.name}.log" for r in runs], args.minutes)
        curves[name] = [_curve(r) for r in runs]
        wall = min((c[-1][0] for c in curves[name] if c), default=0.0)
        finals = np.array([_late_mean(c, wall) for c in curves[name]])
        finite = finals[np.isfinite(finals)]
        mean = float(finite.mean()) if finite.size else float("nan")
        # over the seeds evaluated by then; undefined (nan) for fewer than two
        se = float(finite.std(ddof=1) / np.sqrt(finite.size)) if finite.size > 1 else float("nan")
        print(f"{name:10s} return over {wall / 2:.0f}-{wall:.0f} s: {mean:.3f} +- {se:.3f} "
              f"(seeds {list(args.seeds)}: {np.round(finals, 3).tolist()})", flush=True)  # fmt: skip
        figures |= {f"{name}_eval_return": mean, f"{name}_eval_return_se": se}
        figures[f"{name}_wall_s"] = wall
    _plot(curves, out / f"transfer_learning_{args.task}.png", args.task)
    return figures


def _plot(curves: dict, path: Path, task: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, runs in curves.items():
        for k, c in enumerate(runs):
            if c:
                ax.plot([x[0] / 60 for x in c], [x[1] for x in c], marker="o", ms=3,
                        color=f"C{list(curves).index(name)}", label=name if k == 0 else None)  # fmt: skip
    ax.set_xlabel("wall clock (min)")
    ax.set_ylabel("evaluation return per episode")
    ax.set_title(f"{task}: {', '.join(curves)}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "part", choices=("speed", "explore", "learning", "curves", "all"), nargs="?", default="all"
    )
    p.add_argument("--skills", default=None, help="a run of comic train (explore, learning)")
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=200, help="control steps per speed round")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--minutes", type=float, default=60.0, help="wall clock per learning run")
    p.add_argument("--eval-every", type=int, default=50_000, help="env steps between evaluations")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="run side by side")
    p.add_argument("--task", choices=("go_to_target", "gaps"), default="go_to_target")
    p.add_argument("--variants", nargs="+", choices=tuple(VARIANTS), default=list(VARIANTS))
    p.add_argument("--nthread", type=int, default=1, help="physics threads per learning run")
    p.add_argument("--out", default="bench_out/transfer")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.part == "learning" and not args.skills:
        p.error("learning needs --skills RUN")
    figures: dict[str, float] = {}
    if args.part in ("speed", "all"):
        figures |= run_speed(args)
    if args.part in ("explore", "all"):
        figures |= run_explore(args)
    if args.part == "learning" or (args.part == "all" and args.skills):
        figures |= run_learning(args)
    if args.part == "curves":
        figures |= run_learning(args, train=False)
    print_figures(figures)


if __name__ == "__main__":
    main()
