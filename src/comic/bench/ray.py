"""Actors on Ray against the one-process trainer (`comic bench ray`).

    comic bench ray                      # throughput, bytes, learner capacity, the estimate
    comic bench ray --staleness          # what staleness costs in learning (toy task, tracking)

Throughput: the default training configuration (tracking, bundled clips, 64 environments,
T = 8) for `--updates` learner updates after 10 of warm-up, in one process and with Ray on this
machine (`--ray local`) with each actor count of `--actors`, interleaved over `--repeats`
rounds; env steps/s are the medians of the metrics rows after warm-up, and each Ray figure is
also given over the one-process figure of its round. Beside them: the bytes of one trajectory
batch and of the parameters sent per learner version, the actor's own rate (unrolls alone, no
learner), the learner's capacity (jitted updates alone on one batch, samples/s), and from these
how many actor nodes one learner feeds and what 6e9 transitions cost in node-hours.

Staleness: one actor with queues of depth d learns from batches exactly d - 1 updates old; the
toy task's evaluation after a fixed budget, and a short tracking run's, for each depth.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import statistics
import sys
import tempfile
import time
from typing import Any

import jax
import numpy as np

from comic.bench.common import print_figures

PAPER_TRANSITIONS = 6e9
"""Environment transitions of the paper's runs (section 5)."""


def _config(run_dir: str, updates: int, cluster=None, **kw):
    from comic.agents.config import ClusterConfig, TrainConfig

    base: TrainConfig[Any] = TrainConfig(run_dir=run_dir)
    total = (updates + 10) * base.steps_per_update
    return dataclasses.replace(
        base, total_steps=total, eval_every_steps=0, log_every_updates=5, progress=False,
        eval_envs=4, task_evaluations=False, cluster=cluster or ClusterConfig(), **kw,
    )  # fmt: skip


def throughput(updates: int, actors: int) -> float:
    """Median env steps/s of the metrics rows after the first 10 updates (0 actors: one process)."""
    from comic.agents.config import ClusterConfig
    from comic.agents.train import train

    cluster = ClusterConfig(ray="local", actors=actors) if actors else None
    with tempfile.TemporaryDirectory() as d:
        train(_config(d, updates, cluster))
        rows = list(csv.DictReader(open(f"{d}/metrics.csv")))[2:]
    return statistics.median(float(r["steps_per_s"]) for r in rows)


def nbytes(tree) -> int:
    return int(sum(np.asarray(x).nbytes for x in jax.tree_util.tree_leaves(tree)))


def sizes_and_rates(unrolls: int, learner_steps: int) -> dict:
    """Bytes of a batch and of the policy; the actor's and the learner's rates in this process."""
    from comic.agents.actor import Actor, agent_functions
    from comic.agents.runs import build_tasks
    from comic.agents.spec import spec_from_tasks
    from comic.agents.train import _fresh_state

    config = _config("unused", 0)
    tasks = build_tasks(config, True, config.task_rows(config.num_envs))
    fns = agent_functions(config.network, spec_from_tasks(tasks), config.vmpo, True)
    actor, state = Actor(fns.networks, tasks), _fresh_state(config, fns)
    actor_state = actor.initial_state(0)
    traj, actor_state, _ = actor.unroll(state.params, state.obs_stats, actor_state, 8)  # compiles
    t0 = time.perf_counter()
    for _ in range(unrolls):
        traj, actor_state, _ = actor.unroll(state.params, state.obs_stats, actor_state, 8)
    actor_sps = unrolls * config.steps_per_update / (time.perf_counter() - t0)
    assert fns.update is not None
    jax.block_until_ready(fns.update(state, traj))  # compiles
    t0 = time.perf_counter()
    for _ in range(learner_steps):
        state, _ = fns.update(state, traj)
    jax.block_until_ready(state)
    learner_sps = learner_steps * config.steps_per_update / (time.perf_counter() - t0)
    return {
        "batch_bytes": nbytes(traj),
        "policy_bytes": nbytes((state.params, state.obs_stats)),
        "actor_steps_per_s_per_core": actor_sps,
        "learner_samples_per_s": learner_sps,
        "device": jax.devices()[0].platform,
        "steps_per_update": config.steps_per_update,
    }


def estimate(figures: dict, node_cores: int) -> dict:
    """Actor nodes of `node_cores` cores one learner feeds, and the node-hours of 6e9 transitions
    (assuming the actor's rate scales with cores, one actor per core)."""
    node_sps = figures["actor_steps_per_s_per_core"] * node_cores
    nodes = figures["learner_samples_per_s"] / node_sps
    learner_hours = PAPER_TRANSITIONS / figures["learner_samples_per_s"] / 3600
    return {
        "node_cores": node_cores,
        "actor_node_steps_per_s": node_sps,
        "actor_nodes_per_learner": nodes,
        "learner_bytes_per_s": figures["learner_samples_per_s"]
        / figures["steps_per_update"]
        * figures["batch_bytes"],
        "actor_node_hours_6e9": PAPER_TRANSITIONS / node_sps / 3600,
        "wall_hours_6e9_fed_learner": learner_hours,
    }


def staleness_cost(depths: list[int], seeds: list[int], toy_steps: int, track_updates: int):
    """Evaluation reward per step after a fixed budget, for one actor with each queue depth."""
    from comic.agents.config import ClusterConfig, TrainConfig
    from comic.agents.networks import NetworkConfig
    from comic.agents.train import train
    from comic.agents.vmpo import VMPOConfig
    from comic.tasks.toy import ToyTaskConfig

    vmpo = VMPOConfig(discount=0.9, target_period=5)  # the toy learning test's learner
    out: dict = {}
    for depth in depths:
        cluster = ClusterConfig(ray="local", queue_depth=depth, max_staleness=max(depth - 1, 0))
        toy, track = [], []
        for seed in seeds:
            with tempfile.TemporaryDirectory() as d:
                cfg = TrainConfig(
                    task=ToyTaskConfig(), network=NetworkConfig(width=32, latent_size=4),
                    vmpo=vmpo, num_envs=32, unroll_length=16, total_steps=toy_steps, seed=seed,
                    run_dir=d, eval_every_steps=0, eval_envs=32, progress=False, cluster=cluster,
                )  # fmt: skip
                toy.append(train(cfg)["eval/reward_per_step"])
            if track_updates:
                with tempfile.TemporaryDirectory() as d:
                    cfg = dataclasses.replace(_config(d, track_updates - 10, cluster), seed=seed)
                    cfg = dataclasses.replace(cfg, eval_envs=32, task_evaluations=True)
                    track.append(train(cfg)["eval/clip/normalised_episode_length"])
        out[f"toy/staleness_{depth - 1}"] = statistics.mean(toy)
        print(f"staleness {depth - 1}: toy eval reward/step {toy}", flush=True)
        if track:
            out[f"tracking/staleness_{depth - 1}"] = statistics.mean(track)
            print(f"staleness {depth - 1}: tracking whole-clip fraction {track}", flush=True)
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--updates", type=int, default=30, help="measured learner updates per run")
    p.add_argument("--actors", type=int, nargs="+", default=[1, 2])
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--node-cores", type=int, default=16, help="cores of an actor node (estimate)")
    p.add_argument("--staleness", action="store_true", help="measure what staleness costs")
    p.add_argument("--depths", type=int, nargs="+", default=[1, 2, 5, 9])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--toy-steps", type=int, default=20_480)
    p.add_argument("--tracking-updates", type=int, default=0, help="0: no tracking run")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if min(args.actors) < 1 or args.repeats < 1 or args.updates < 5:
        p.error("--actors must be >= 1, --repeats >= 1, --updates >= 5")
    from comic.agents.config import ClusterConfig
    from comic.agents.distributed import connect, disconnect_ray

    connect(ClusterConfig(ray="local", actors=max(args.actors)))  # one Ray instance for all runs
    if args.staleness:
        figures = staleness_cost(args.depths, args.seeds, args.toy_steps, args.tracking_updates)
        disconnect_ray()
        print_figures(figures)
        return
    runs: dict[int, list[float]] = {k: [] for k in [0, *args.actors]}
    for r in range(args.repeats):
        for k in runs:
            runs[k].append(throughput(args.updates, k))
            name = f"Ray, {k} actor(s)" if k else "one process"
            print(f"[{r + 1}/{args.repeats}] {name}: {runs[k][-1]:.0f} env steps/s", flush=True)
    disconnect_ray()
    out: dict = {"one_process_steps_per_s": statistics.median(runs[0])}
    for k in args.actors:
        out[f"ray_{k}_steps_per_s"] = statistics.median(runs[k])
        ratios = [a / b for a, b in zip(runs[k], runs[0], strict=True)]
        out[f"ray_{k}_over_one_process"] = statistics.median(ratios)
        print(f"Ray, {k} actor(s): median {out[f'ray_{k}_steps_per_s']:.0f} env steps/s, "
              f"{out[f'ray_{k}_over_one_process']:.3f} of one process (median per round)")  # fmt: skip
    figures = sizes_and_rates(unrolls=20, learner_steps=20)
    out |= figures | estimate(figures, args.node_cores)
    print(f"batch {figures['batch_bytes'] / 1e6:.2f} MB, policy {figures['policy_bytes'] / 1e6:.2f}"
          f" MB; actor {figures['actor_steps_per_s_per_core']:.0f} env steps/s per core; learner "
          f"({figures['device']}) {figures['learner_samples_per_s']:.0f} samples/s")  # fmt: skip
    print_figures(out)


if __name__ == "__main__":
    main()
