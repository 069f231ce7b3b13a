"""`comic bench warp`: the `warp` backend (MuJoCo Warp) beside the CPU task, in one short run.

Figures, each named in the last line's JSON:

- fidelity: from the same clip states and the same teacher actions, the per-environment error of
  the warp task against the CPU task with noslip off (and, 'fidelity_noslip/', both with the exact
  task's noslip) after `--fidelity-steps` control steps (median and largest over environments:
  qpos, reward, termination error);
- env steps/s of the warp tracking task (physics, observations, rewards and resets on the device)
  and of its physics alone, at each of `--sizes` worlds, beside the CPU task at `--cpu-sizes`;
- end-to-end `comic train --backend warp` env steps/s (`--train-envs`, `--train-steps`), with the
  device actor (the unroll on the device, as `comic train` runs) and, with `--host-actor` too, the
  host actor (numpy buffers, the actions and observations copied each step);
- with `--run RUN`: that run's mean policy on whole clips (the fraction of each clip tracked), on the
  exact CPU task, on the CPU task with noslip off and on the warp backend.

On a GPU (the default device when there is one) the defaults are the issue's sizes, 1k, 4k and 8k
worlds; on warp's CPU device (`--device cpu`, or no GPU) give small ones:

    comic bench warp                                  # a GPU: 1024 4096 8192 worlds
    comic bench warp --device cpu --sizes 16 64 --cpu-sizes 16 64 --train-envs 16 --train-steps 2048
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from contextlib import nullcontext

import numpy as np


def teacher_task_pair(num_envs: int, device: str | None, noslip: bool = False):
    """The CPU task and the warp task on the bundled clips, with the teacher observed."""
    from comic.mocap.data import open_library
    from comic.tasks.tracking import TrackingConfig, TrackingTask
    from comic.tasks.tracking_warp import WarpTrackingTask

    lib = open_library("deepmimic")
    config = TrackingConfig(num_envs=num_envs, noslip=noslip, reference_action=True)
    return TrackingTask(lib, config), WarpTrackingTask(lib, config, device=device)


def fidelity(num_envs: int, steps: int, device: str | None, noslip: bool) -> dict[str, float]:
    """Per-environment errors of the warp task against the CPU task, both with or without noslip
    ('fidelity/...' or 'fidelity_noslip/...')."""
    cpu, gpu = teacher_task_pair(num_envs, device, noslip)
    cpu.reset(0)
    gpu.reset(0)
    rng = np.random.default_rng(0)
    clip = rng.choice(cpu.usable_clips, num_envs)
    frame = rng.integers(0, np.maximum(cpu._last_step[clip] - steps - 1, 1))
    cpu.reset_to(np.arange(num_envs), clip, frame)
    gpu.reset_to(np.arange(num_envs), clip, frame)
    for _ in range(steps):
        action = np.asarray(cpu.obs["reference_action"])
        c, w = cpu.step(action), gpu.step(action)
    qpos = np.abs(np.asarray(gpu.sim.state().qpos) - cpu.sim.qpos).max(1)
    reward = np.abs(np.asarray(w.reward) - c.reward)
    err = np.abs(np.asarray(w.info["termination_error"]) - c.info["termination_error"])
    out, prefix = {}, "fidelity_noslip" if noslip else "fidelity"
    for name, e in (("qpos", qpos), ("reward", reward), ("termination_error", err)):
        out[f"{prefix}/{name}_median"] = float(np.median(e))
        out[f"{prefix}/{name}_max"] = float(e.max())
    return out


def task_steps_per_s(task, steps: int, physics_only: bool = False) -> float:
    """Env steps/s of `task` (or its physics alone) under actions near the teacher's."""
    import jax.numpy as jnp

    task.reset(0)
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 0.1, (steps, task.num_envs, task.action_size))
    warm = 2

    def one(i: int) -> None:
        a = np.clip(np.asarray(task.obs["reference_action"]) + noise[i], -1, 1)
        if physics_only:
            task.sim.step(jnp.asarray(a, jnp.float32), task.n_substeps)
            task.sim.state().qpos.block_until_ready()
        else:
            np.asarray(task.step(a).reward)  # what the host reads anyway: wait for the step

    for i in range(warm):
        one(i)
    t0 = time.perf_counter()
    for i in range(warm, steps):
        one(i)
    return (steps - warm) * task.num_envs / (time.perf_counter() - t0)


def env_figures(sizes, cpu_sizes, steps: int, device: str | None) -> dict[str, float]:
    from comic.mocap.data import open_library
    from comic.tasks.tracking import TrackingConfig, TrackingTask
    from comic.tasks.tracking_warp import WarpTrackingTask

    lib = open_library("deepmimic")
    out: dict[str, float] = {}
    for n in sizes:
        task = WarpTrackingTask(lib, TrackingConfig(num_envs=n, reference_action=True), device)
        out[f"warp/task_{n}"] = task_steps_per_s(task, steps)
        out[f"warp/physics_{n}"] = task_steps_per_s(task, steps, physics_only=True)
    for n in cpu_sizes:
        for noslip in (True, False):
            config = TrackingConfig(num_envs=n, noslip=noslip, reference_action=True)
            name = "cpu" if noslip else "cpu_noslip_off"
            out[f"{name}/task_{n}"] = task_steps_per_s(TrackingTask(lib, config), steps)
    return out


def train_figures(num_envs: int, steps: int, host_actor: bool = False) -> dict[str, float]:
    """End-to-end `comic train --backend warp` env steps/s (metrics.csv after the first rows), with
    the device actor `comic train` picks, or with `host_actor` the host one."""
    import csv
    from unittest import mock

    from comic.agents import train as train_module
    from comic.agents.actor import Actor
    from comic.agents.config import TrainConfig
    from comic.agents.train import train
    from comic.tasks.tracking import TrackingTaskConfig

    with tempfile.TemporaryDirectory() as d:
        config = TrainConfig(
            task=TrackingTaskConfig(backend="warp"),
            num_envs=num_envs,
            total_steps=steps,
            run_dir=d,
            eval_every_steps=0,
            log_every_updates=2,
            progress=False,
        )
        t0 = time.perf_counter()
        with mock.patch.object(train_module, "make_actor", Actor) if host_actor else nullcontext():
            train(config)
        wall = time.perf_counter() - t0
        with open(f"{d}/metrics.csv") as f:
            rows = list(csv.DictReader(f))[1:]  # the first row holds the compiles
    sps = [float(r["steps_per_s"]) for r in rows] or [float("nan")]
    name = "train/warp_host_actor" if host_actor else "train/warp"
    return {f"{name}_steps_per_s": statistics.median(sps), f"{name}_wall_s": wall}


def policy_figures(run: str) -> dict[str, float]:
    """A run's mean policy on whole clips: the fraction of each clip tracked, per backend."""
    import dataclasses

    from comic.agents.runs import evaluate, open_run

    opened = open_run(run)
    options = opened.config.task
    out: dict[str, float] = {}
    for name, noslip, backend in (("cpu", True, "cpu"), ("cpu_noslip_off", False, "cpu"),
                                  ("warp", True, "warp"), ("warp_noslip_off", False, "warp")):  # fmt: skip
        tracking = dataclasses.replace(options.tracking, noslip=noslip)
        opts = dataclasses.replace(options, tracking=tracking, backend=backend)
        figs = evaluate(run, task=opened.task(num_envs=16, options=opts))
        out[f"policy/{name}/clip_tracked"] = figs["clip/normalised_episode_length"]
    return out


def main() -> None:
    p = argparse.ArgumentParser(prog="comic bench warp", description=__doc__.split("\n")[0])
    p.add_argument(
        "--device", default=None, help="warp device ('cpu', 'cuda:0'); default: a GPU if any"
    )
    p.add_argument("--sizes", type=int, nargs="*", default=None, help="worlds of the warp task")
    p.add_argument("--cpu-sizes", type=int, nargs="*", default=[64], help="envs of the CPU task")
    p.add_argument("--steps", type=int, default=20, help="control steps per throughput figure")
    p.add_argument("--fidelity-envs", type=int, default=16)
    p.add_argument("--fidelity-steps", type=int, default=5)
    p.add_argument("--train-envs", type=int, default=4096)
    p.add_argument("--train-steps", type=int, default=0, help="0: no end-to-end training figure")
    p.add_argument(
        "--host-actor", action="store_true", help="also train with the host actor (the old one)"
    )
    p.add_argument("--run", default=None, help="a run directory whose policy to evaluate")
    a = p.parse_args()
    from comic.sim import mjwarp

    mjwarp.require("comic bench warp")
    device = mjwarp.init(a.device)
    gpu = device.startswith("cuda")
    sizes = a.sizes if a.sizes is not None else ([1024, 4096, 8192] if gpu else [16])
    figures: dict[str, float | str] = {"device": device}
    for noslip in (False, True):
        figures |= fidelity(a.fidelity_envs, a.fidelity_steps, device, noslip)
    figures |= env_figures(sizes, a.cpu_sizes, a.steps, device)
    if a.train_steps:
        figures |= train_figures(a.train_envs, a.train_steps)
        if a.host_actor:
            figures |= train_figures(a.train_envs, a.train_steps, host_actor=True)
    if a.run:
        figures |= policy_figures(a.run)
    for k, v in figures.items():
        print(f"{k:40s} {v:.4g}" if isinstance(v, float) else f"{k:40s} {v}")
    # errors span 1e-8 to 1e-1: 4 significant digits, not 4 decimal places
    print(
        json.dumps(
            {k: float(f"{v:.4g}") if isinstance(v, float) else v for k, v in figures.items()}
        )
    )


if __name__ == "__main__":
    main()
