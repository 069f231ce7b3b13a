"""The training loop (paper section 3): the actor fills a `Trajectory` [T, B], the learner takes
one V-MPO step on it, and so on, with evaluations, metrics and checkpoints. A run directory holds:

    config.json        the TrainConfig
    metrics.csv        one row per `log_every_updates` updates and per evaluation (train, learner
                       and eval columns; eval columns empty on rows without an evaluation)
    tb/                the same scalars for TensorBoard
    checkpoints/       step_<env steps>.msgpack, written atomically every `checkpoint_minutes`, at the
                       end, and when the run is stopped (Ctrl-C or SIGTERM)
    final_eval.json    the evaluation at the end of the last `train` call

`resume=True` restarts from the newest readable checkpoint (`comic.agents.checkpoints`): the
resumed run is the uninterrupted run, update for update. A task without get_state/set_state is
reset on resume (with a warning), and the run is then not identical.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from comic import interrupts
from comic.agents.actor import (
    Actors,
    AgentFunctions,
    LocalActors,
    agent_functions,
    make_actor,
    restore_actor,
)
from comic.agents.checkpoints import (
    SKILLS_KIND,
    atomic_write,
    best_so_far,
    check_not_held,
    check_run_dir,
    clean_tmp,
    has_checkpoints,
    hold_run_dir,
    json_safe,
    load_newest,
    policy_of,
    release_run_dir,
    restore_tree,
    save_best,
    save_checkpoint,
)
from comic.agents.config import TrainConfig, config_to_dict
from comic.agents.evaluation import EVAL_FIGURES, evaluate_agent
from comic.agents.learner import init_train_state
from comic.agents.metrics import (
    accumulate,
    metric_columns,
    new_window,
    truncate_csv,
    window_from,
    window_row,
)
from comic.agents.networks import Networks, Params, param_counts, with_action_std
from comic.agents.runs import (
    PRETRAINED,
    SHIPPED_DIR,
    build_tasks,
    is_pretrained,
    resolve,
    source_checkpoint,
)
from comic.agents.spec import AgentSpec, ObsStats, init_obs_stats, spec_from_tasks, stats_key
from comic.agents.vmpo import TrainState
from comic.errors import CheckpointError, RunError, RunExistsError
from comic.tasks import registry
from comic.tasks.types import LOW, BatchedTask


class Interrupted(KeyboardInterrupt):
    """The run was stopped by a signal at an update boundary, after writing a checkpoint."""

    def __init__(self, checkpoint: Path):
        super().__init__(str(checkpoint))
        self.checkpoint = checkpoint


# ---------------------------------------------------------------------------------------------
# Setting a run up.
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Progress:
    """The counters a checkpoint keeps besides the learner and actor state."""

    env_steps: int = 0
    updates: int = 0
    csv_rows: int = 0
    wall_s: float = 0.0
    next_eval: float = math.inf
    window: dict[str, Any] | None = None


def _evaluations(
    config: TrainConfig, eval_tasks: dict[str, BatchedTask]
) -> dict[str, list[registry.Evaluation]]:
    """Each evaluation task's fixed evaluations (none when `task_evaluations` is off)."""
    out: dict[str, list[registry.Evaluation]] = {}
    for name, task in eval_tasks.items():
        entry = registry.find(name)
        out[name] = entry.evaluations(task) if entry and config.task_evaluations else []
    return out


def load_low_level(
    config: TrainConfig, spec: AgentSpec, params: Params, obs_stats: ObsStats
) -> tuple[Params, ObsStats]:
    """`params` and `obs_stats` with the low level, and the statistics of its inputs, of
    `config.low_level_from` (a run directory or one of its checkpoint files)."""
    where = f"--low-level-from {config.low_level_from}"
    theirs: TrainState = source_checkpoint(config.low_level_from or "", where, config)[
        "train_state"
    ]
    their_stats = theirs.obs_stats
    low = restore_tree(params["low_level"], theirs.params.get("low_level", {}), where)
    params = {**params, "low_level": jax.tree_util.tree_map(jnp.asarray, low)}
    mean, m2, count = dict(obs_stats.mean), dict(obs_stats.m2), dict(obs_stats.counts)
    keys = {stats_key(t.name, g, gs) for t in spec.tasks for g, gs in t.groups if LOW in gs.roles}
    for key in sorted(keys & set(mean)):
        if key not in their_stats.mean or np.shape(their_stats.mean[key]) != mean[key].shape:
            raise RunError(where, f"its low level saw no '{key}' of this size")
        mean[key], m2[key] = their_stats.mean[key], their_stats.m2[key]
        count[key] = their_stats.counts[key]
    stats = jax.tree_util.tree_map(jnp.asarray, ObsStats(mean, m2, count))
    return params, stats


def load_policy(config: TrainConfig, networks: Networks) -> tuple[Params, ObsStats]:
    """The parameters and observation statistics of `config.init_from` (a run directory or one of
    its checkpoint files), checked against this run's networks: its network options must be this
    run's, and its inputs of the shapes this run's task gives (the value heads are fresh where
    they do not fit, e.g. another clip count)."""
    where = f"--init-from {config.init_from}"
    return policy_of(source_checkpoint(config.init_from or "", where, config), networks)


def _fresh_state(config: TrainConfig, fns: AgentFunctions) -> TrainState:
    """The learner's initial state: fresh, the policy of `config.init_from`, or fresh with the
    loaded low level of `config.low_level_from`."""
    key = jax.random.key(config.seed)
    networks = fns.networks
    if config.init_from is not None:
        params, stats = load_policy(config, networks)
        if config.reset_action_std is not None:
            params = with_action_std(params, networks.config, config.reset_action_std)
        return init_train_state(
            networks, config.vmpo, key, config.train_low_level, params=params, obs_stats=stats
        )
    if config.low_level_from is None:
        return init_train_state(networks, config.vmpo, key, config.train_low_level)
    params, stats = load_low_level(
        config, networks.spec, networks.init(key), init_obs_stats(networks.spec)
    )
    return init_train_state(
        networks, config.vmpo, key, config.train_low_level, params=params, obs_stats=stats
    )


def _restore_learner(
    ck: dict[str, Any], config: TrainConfig, fns: AgentFunctions, what: str
) -> tuple[TrainState, Progress]:
    """The learner state and counters of checkpoint `ck`, restored into the structure a fresh run
    of `config` has (the file's own structure is not trusted)."""
    if ck.get("kind") == SKILLS_KIND:
        raise RunError(what, "holds trained skills only (no optimiser state): it cannot be resumed")
    if ck.get("kind") is not None:
        raise RunError(
            what,
            f"is a checkpoint of comic {ck['kind']}, not of comic train: resume it with comic "
            f"{ck['kind']} --resume, or start a training run from it with --init-from",
        )
    key = jax.random.key(config.seed)
    template = init_train_state(fns.networks, config.vmpo, key, config.train_low_level)
    state = restore_tree(template, serialization.to_state_dict(ck["train_state"]), what)
    state = jax.tree_util.tree_map(jnp.asarray, state)
    try:  # the counters' ranges were checked as the file was read (`check_contents`)
        window = window_from(ck["window"])
        progress = Progress(
            ck["env_steps"], ck["updates"], ck["csv_rows"], ck["wall_s"], ck["next_eval"], window
        )
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise CheckpointError(what, f"unreadable counters ({e!r})") from None
    return state, progress


# ---------------------------------------------------------------------------------------------
# The loop.
# ---------------------------------------------------------------------------------------------


SAME_REQUEST_S = 1.0


@contextlib.contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """While inside: the first SIGINT or SIGTERM sets the event (the loop stops at the next update
    boundary, after a checkpoint); a second one stops at once (KeyboardInterrupt). A signal within
    `SAME_REQUEST_S` of the first is the same request delivered twice (a wrapper such as `uv run`
    passing on a Ctrl-C, a kill sent to the wrapper and the process), not a second one."""
    stop = threading.Event()
    deferred = interrupts.deferred()
    interrupts.raise_if_requested()  # a Ctrl-C of the set-up: deferred, or swallowed by a callback
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    first = math.inf

    def handler(signum: int, frame: Any) -> None:
        nonlocal first
        if stop.is_set():
            if time.monotonic() - first < SAME_REQUEST_S:
                return
            raise KeyboardInterrupt
        first = time.monotonic()
        stop.set()
        print(
            f"\n{signal.Signals(signum).name}: stopping after this update (again to stop now)",
            file=sys.stderr,
        )

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if deferred:  # after the loop (the final evaluation), a Ctrl-C raises at once
            interrupts.install()


def train(
    config: TrainConfig,
    resume: bool = False,
    task: BatchedTask | None = None,
    eval_task: BatchedTask | None = None,
    tasks: dict[str, BatchedTask] | None = None,
    eval_tasks: dict[str, BatchedTask] | None = None,
) -> dict[str, Any]:
    """Train by V-MPO for `config.total_steps` environment steps; returns a summary with the final
    evaluation. `task`/`eval_task` replace the tasks `config.task` names (tests, other callers);
    `tasks`/`eval_tasks` give several tasks that share one batch and one low level (their
    `num_envs` summing to `config.num_envs`), each with its own high level and value. With
    `config.cluster.ray` the actors are Ray actors that build their tasks from the config."""
    run_dir = Path(config.run_dir)
    shipped = (SHIPPED_DIR / PRETRAINED).resolve()
    if is_pretrained(config.run_dir) or run_dir.resolve() == shipped:
        raise RunError(
            f"{'--resume' if resume else '--run-dir'} {config.run_dir}",
            "names the shipped skills, which are read-only: train into another directory (start "
            "from them with --init-from pretrained; to use a directory named pretrained, write "
            "./pretrained)",
        )
    if run_dir.is_dir():  # a live run holds it (a fresh one is held once it starts)
        check_not_held(run_dir, "--resume" if resume else "--run-dir")
    check_run_dir(run_dir, config, resume)
    for flag, source in (
        ("--low-level-from", config.low_level_from),
        ("--init-from", config.init_from),
    ):
        if source is not None and not resolve(source).exists():
            raise RunError(f"{flag} {source}", "no such run directory or checkpoint file")
    on_ray = config.cluster.ray is not None
    if on_ray and (task is not None or tasks is not None):
        raise ValueError("actors on Ray build their tasks from the config: pass no task objects")
    name = config.task_name
    if tasks is None and not on_ray:
        rows = config.task_rows(config.num_envs)
        imitate = config.vmpo.imitation_weight > 0
        tasks = {name: task} if task is not None else build_tasks(config, imitate, rows)
    if eval_tasks is None:
        eval_tasks = (
            {name: eval_task}
            if eval_task is not None
            else build_tasks(
                config, False, dict.fromkeys(config.task_rows(config.num_envs), config.eval_envs)
            )
        )
    if run_dir.is_dir() and (stale := clean_tmp(run_dir)):
        names = ", ".join(str(p.relative_to(run_dir)) for p in stale)
        print(
            f"note: removed what an interrupted write left in {run_dir}: {names}", file=sys.stderr
        )
    ck_path, ck = load_newest(run_dir, tasks) if resume else (None, None)
    if tasks is None:
        from comic.agents.distributed import RayActors

        actors: Actors = RayActors(config, first_update=ck["updates"] if ck else 0)
        fns, state, progress = _learner(config, actors.spec, ck, ck_path)  # type: ignore[attr-defined]
    else:
        actors, fns, state, progress = _local(config, tasks, ck, ck_path)
    try:
        loop = _start(config, fns, actors, eval_tasks, state, progress, fresh=ck is None)
        with stop_on_signals() as stop:
            loop.run(stop)
    finally:
        actors.close()
    final = loop.evaluate(config.seed + 104729)
    summary = {
        "env_steps": loop.progress.env_steps,
        "updates": loop.progress.updates,
        "wall_s": loop.progress.wall_s,
        **{f"eval/{k}": v for k, v in final.items()},
    }
    atomic_write(run_dir / "final_eval.json", json.dumps(json_safe(summary), indent=2).encode())
    release_run_dir(run_dir)  # finished: no longer a live run (export, resume may take it)
    return summary


def _learner(
    config: TrainConfig, spec: AgentSpec, ck: dict[str, Any] | None, where: Path | None
) -> tuple[AgentFunctions, TrainState, Progress]:
    """The learner's functions for the tasks of `spec`, its state and the counters: fresh, or
    those of checkpoint `ck` (read from `where`)."""
    fns = agent_functions(config.network, spec, config.vmpo, config.train_low_level)
    if ck is not None:
        state, progress = _restore_learner(ck, config, fns, str(where))
    else:
        state = _fresh_state(config, fns)
        next_eval = config.eval_every_steps if config.eval_every_steps > 0 else math.inf
        progress = Progress(next_eval=next_eval)
    return fns, state, progress


def _local(
    config: TrainConfig,
    tasks: dict[str, BatchedTask],
    ck: dict[str, Any] | None,
    where: Path | None,
) -> tuple[LocalActors, AgentFunctions, TrainState, Progress]:
    """The actor in this process over `tasks`, and the learner, fresh or from checkpoint `ck`."""
    total = sum(t.num_envs for t in tasks.values())
    if total != config.num_envs:
        raise ValueError(f"task has {total} environments, config.num_envs is {config.num_envs}")
    fns, state, progress = _learner(config, spec_from_tasks(tasks), ck, where)
    actor = make_actor(fns.networks, tasks)  # on the device where the tasks are (warp)
    if ck is not None:
        actor_state = restore_actor(ck, actor, config.seed, str(where))
    else:
        actor_state = actor.initial_state(config.seed)
    return LocalActors(actor, actor_state, config.unroll_length), fns, state, progress


def _start(
    config: TrainConfig,
    fns: AgentFunctions,
    actors: Actors,
    eval_tasks: dict[str, BatchedTask],
    state: TrainState,
    progress: Progress,
    fresh: bool = True,
) -> _Loop:
    """The loop, once the run can start: config.json written (so a run that failed to start
    leaves no run directory), the directory held by this process (`hold_run_dir`) and the
    networks' sizes said."""
    run_dir = Path(config.run_dir)
    hold_run_dir(run_dir, "--run-dir")
    if fresh and has_checkpoints(run_dir):  # another process started a run here meanwhile
        raise RunExistsError(f"--run-dir {run_dir}", "another process has started a run here")
    atomic_write(run_dir / "config.json", json.dumps(config_to_dict(config), indent=2).encode())
    command = (
        "comic transfer" if config.low_level_from and config.freeze_low_level else "comic train"
    )
    print(
        f"{command}: {config.network.architecture} low level, D={config.network.latent_size}, "
        f"beta={config.vmpo.beta}, parameters {param_counts(state.params)}"
        + ("" if config.train_low_level else f", low level frozen from {config.low_level_from}"),
        file=sys.stderr,
    )
    evaluations = _evaluations(config, eval_tasks)
    return _Loop(config, fns, actors, eval_tasks, evaluations, state, progress)


class _Loop:
    """One `train` call's loop: updates, evaluations, metrics rows and checkpoints."""

    def __init__(
        self,
        config: TrainConfig,
        fns: AgentFunctions,
        actors: Actors,
        eval_tasks: dict[str, BatchedTask],
        evaluations: dict[str, list[registry.Evaluation]],
        state: TrainState,
        progress: Progress,
    ):
        self.config, self.fns, self.actors = config, fns, actors
        self.eval_tasks, self.evaluations = eval_tasks, evaluations
        self.state, self.progress = state, progress
        self.terms = actors.term_keys
        self.columns = metric_columns(self.terms, self.eval_keys(), actors.columns)
        self.run_dir = Path(config.run_dir)
        self.best_key = best_key(config, fns.networks.spec, evaluations)
        self.best = best_so_far(self.run_dir)
        self.elapsed0 = progress.wall_s
        self.start = time.perf_counter()
        # the policy the anchor loss pulls toward, read again from --init-from on --resume
        anchor = config.vmpo.anchor_weight > 0
        self.anchor = load_policy(config, fns.networks)[0] if anchor else None

    def eval_keys(self) -> list[str]:
        """The evaluation figures logged (under 'eval/'): headline, per reward term, and the
        tasks' fixed evaluations; for several tasks, each under '<task>/'."""
        keys = []
        spec = self.fns.networks.spec
        for t in spec.tasks:
            prefix = "" if len(spec.tasks) == 1 else f"{t.name}/"
            fixed = [f"{ev.prefix}{k}" for ev in self.evaluations[t.name] for k in EVAL_FIGURES]
            terms = [f"reward/{k}" for k in t.reward_terms]
            keys += [prefix + k for k in (*EVAL_FIGURES, *terms, *fixed)]
        return keys

    def evaluate(self, seed: int) -> dict[str, float]:
        s = self.state
        return evaluate_agent(
            self.fns, s.params, s.obs_stats, self.eval_tasks, self.evaluations, seed
        )

    def wall(self) -> float:
        return self.elapsed0 + time.perf_counter() - self.start

    def checkpoint(self, window: dict[str, Any]) -> Path:
        p = self.progress
        payload = {
            "train_state": self.state,
            **self.actors.snapshot(),
            "env_steps": p.env_steps,
            "updates": p.updates,
            "csv_rows": p.csv_rows,
            "next_eval": p.next_eval,
            "wall_s": self.wall(),
            "window": {k: v for k, v in window.items() if k != "t0"},
        }
        return save_checkpoint(self.run_dir, payload, self.config.keep_checkpoints)

    def run(self, stop: threading.Event) -> None:
        config, p = self.config, self.progress
        csv_path = self.run_dir / "metrics.csv"
        truncate_csv(csv_path, p.csv_rows, self.columns)
        from tensorboardX import SummaryWriter
        from tqdm import tqdm

        writer = SummaryWriter(str(self.run_dir / "tb"), purge_step=p.env_steps or None)
        # the run stops at the first whole update at or past --steps: the bar's total is that
        whole = -(-config.total_steps // config.steps_per_update) * config.steps_per_update
        bar = tqdm(
            total=whole,
            initial=min(p.env_steps, whole),
            unit="step",
            disable=not config.progress,
            dynamic_ncols=True,
            file=sys.stderr,
        )
        window: dict[str, Any] = new_window(bool(self.actors.columns))
        if p.window is not None:  # the updates since the last row, so the next row is complete
            window.update(p.window)
        last_ckpt = time.perf_counter()
        with open(csv_path, "a", newline="") as csv_file:
            rows = csv.DictWriter(csv_file, fieldnames=self.columns)
            try:
                while p.env_steps < config.total_steps:
                    window = self._update(window, rows, writer, bar)
                    if stop.is_set():
                        csv_file.flush()
                        raise Interrupted(self.checkpoint(window))
                    if time.perf_counter() - last_ckpt > 60.0 * config.checkpoint_minutes:
                        csv_file.flush()
                        self.checkpoint(window)
                        last_ckpt = time.perf_counter()
                csv_file.flush()
                self.checkpoint(window)
            finally:
                bar.close()
                writer.close()
        p.wall_s = self.wall()

    def _keep_best(self, metrics: dict[str, float]) -> None:
        """Write the policy to checkpoints/best.msgpack when `best_key` beats every evaluation
        before it."""
        value = metrics.get(self.best_key, math.nan)
        if not np.isfinite(value) or (self.best is not None and value <= self.best):
            return
        self.best = value
        p = self.progress
        save_best(self.run_dir, self.state, p.env_steps, p.updates, self.best_key, value)

    def _update(self, window: dict[str, Any], rows: Any, writer: Any, bar: Any) -> dict[str, Any]:
        """One unroll and learner step, with the evaluation and the metrics row when due."""
        config, p = self.config, self.progress
        traj, stats, figures = self.actors.next(self.state, p.updates)
        t0 = time.perf_counter()
        assert self.fns.update is not None
        self.state, diag = self.fns.update(self.state, traj, self.anchor)
        diag = jax.device_get(diag)
        t_learn = time.perf_counter() - t0
        p.env_steps += config.steps_per_update
        p.updates += 1
        accumulate(window, stats, diag, t_learn, figures)
        bar.update(config.steps_per_update)
        do_eval = p.env_steps >= p.next_eval
        eval_metrics: dict[str, float] = {}
        if do_eval:
            eval_metrics = self.evaluate(config.seed + 7919 * p.updates)
            while p.next_eval <= p.env_steps:
                p.next_eval += config.eval_every_steps
            self._keep_best(eval_metrics)
        # Rows fall only on the update schedule (not at a segment's end), so a resumed run
        # writes the rows of the uninterrupted one.
        if p.updates % config.log_every_updates == 0 or do_eval:
            row = window_row(
                window, self.terms, self.columns, p.env_steps, p.updates, self.wall(),
                eval_metrics, self.actors.summarise if self.actors.columns else None,
            )  # fmt: skip
            rows.writerow(row)
            p.csv_rows += 1
            for k, v in row.items():
                if k not in ("env_steps", "updates") and v != "" and np.isfinite(v):
                    writer.add_scalar(k, v, p.env_steps)
            vmpo = config.vmpo
            bar.set_postfix(
                {
                    "r/step": f"{row['reward_per_step']:.3f}",
                    "ep_len": f"{row['episode_length']:.1f}",
                    "sps": f"{row['steps_per_s']:.0f}",
                    # each KL in multiples of its bound: above 1 the trust region is not held
                    "kl_mean/bound": f"{row['learner/kl_mean'] / vmpo.epsilon_mean:.2f}",
                    "kl_cov/bound": f"{row['learner/kl_cov'] / vmpo.epsilon_cov:.2f}",
                }
            )
            window = new_window(bool(self.actors.columns))
        if not np.isfinite(diag.loss):
            raise RunError(
                f"update {p.updates}", "the loss is not finite (the run diverged): lower --learning-rate"
            )  # fmt: skip
        return window


def best_key(
    config: TrainConfig, spec: AgentSpec, evaluations: dict[str, list[registry.Evaluation]]
) -> str:
    """The evaluation figure that picks the best policy: the main task's first fixed evaluation's
    normalised episode length (tracking: the fraction of the whole clips tracked), else its
    reward per step."""
    main = config.task_name
    prefix = "" if len(spec.tasks) == 1 else f"{main}/"
    fixed = evaluations.get(main, [])
    return prefix + (f"{fixed[0].prefix}normalised_episode_length" if fixed else "reward_per_step")
