"""Actors on a Ray cluster feeding one learner (`comic train --ray ADDRESS|local --actors K`).

The paper trains on billions of transitions with many machines of actors (section 5). Here each
Ray actor (`RolloutWorker`, on any node of the cluster) builds the run's tasks, `num_envs`
environments with the same rows per task as one process has (mixed batches included), and runs
the policy on its CPU (`comic.agents.actor.Actor`, JAX pinned to the CPU); this process keeps the
learner, on the GPU where JAX has one, and its loop (`comic.agents.train`: updates, evaluations,
metrics, checkpoints) is the one-process loop, with `RayActors` as the source of its batches.

Parameters go to the actors through Ray's object store (one `ray.put` per learner version, only
when an actor is given work); trajectories come back as the results of `unroll` calls. The queues
are bounded: at most `queue_depth` calls wait per actor, each carrying the learner version
(updates so far) of the parameters it was given, so a trajectory's staleness is the updates made
between then and the update that learns from it. In steady state it is `actors * queue_depth - 1`
at most; a trajectory staler than `max_staleness` (a slow or stalled actor) is dropped unused.

Faults: a call's result is a whole trajectory or an error, never part of one, and each is taken
once (its reference leaves the queue when it arrives). An actor that dies (its process killed,
its node lost) loses its queued calls, counted as ray/lost; a fresh actor takes its place with new
seeds and the learner goes on, so a run makes the updates it would have made. Actors belong to
the learner's process: when it dies Ray ends them, and the resumed learner (`--resume`, from its
newest checkpoint) starts new ones, which reconnect to it through the cluster; the checkpoint
holds the learner, the counters and the metrics window, the actors' episodes start afresh.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import subprocess
import sys
import time
import warnings
from typing import Any

import jax
import numpy as np

from comic.agents.actor import Actor, UnrollStats, agent_functions, term_keys
from comic.agents.config import ClusterConfig, TrainConfig, config_from_dict, config_to_dict
from comic.agents.spec import AgentSpec, spec_from_tasks
from comic.agents.vmpo import TrainState, Trajectory
from comic.errors import RunError, UserError
from comic.sim.batched import THREADS_ENV

COLUMNS = (
    "ray/staleness",
    "ray/staleness_max",
    "ray/dropped",
    "ray/lost",
    "ray/restarts",
    "ray/actors",
    "ray/learner_wait_frac",
)
"""The metrics.csv columns of a Ray run: mean and largest staleness (learner updates) of the
batches learnt from, batches dropped as too stale, lost with a dead actor, actors replaced, actors
alive, and the fraction of the time the learner waited for a batch."""
MAX_FAILURES_PER_ACTOR = 2
"""Actor deaths in a row, with no batch in between, per actor of the run after which it stops
(an actor that cannot start would otherwise be replaced for ever; a lost node takes many)."""


def _ray() -> Any:
    """The `ray` module, imported only for runs on Ray. Under `uv run`, Ray would make each worker
    a virtual environment of its own; actors run in this environment instead (every node has
    comic installed) unless RAY_ENABLE_UV_RUN_RUNTIME_ENV says otherwise."""
    os.environ.setdefault("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")
    import ray

    return ray


_REAPER = r"""
import os, select, signal, sys, time
roots = [int(p) for p in sys.argv[1:]]
def stat(p):  # (parent, start time) of process p, None if gone
    try:
        with open(f"/proc/{p}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return int(fields[1]), int(fields[19])
    except (OSError, IndexError, ValueError):
        return None
def is_ray(p):
    try:
        with open(f"/proc/{p}/cmdline", "rb") as f:
            return b"ray" in f.read()
    except OSError:
        return False
seen = {}  # pid -> start time of every ray process below the roots seen so far
def look():
    kids = {}
    for d in filter(str.isdigit, os.listdir("/proc")):
        s = stat(d)
        if s:
            kids.setdefault(s[0], []).append(int(d))
    todo = list(roots)
    while todo:
        p = todo.pop()
        s = stat(p)
        if s and is_ray(p):
            seen.setdefault(p, s[1])
        todo += kids.get(p, [])
message = b""
while True:  # look every second while the driver lives: Ray's own children may die with it
    look()
    if select.select([sys.stdin], [], [], 1.0)[0]:
        chunk = os.read(sys.stdin.fileno(), 64)
        if not chunk:
            break
        message += chunk
if message == b"done":  # Ray was shut down by its driver
    sys.exit(0)
look()
for sig in (signal.SIGTERM, signal.SIGKILL):
    for p, started in seen.items():
        s = stat(p)
        if s and s[1] == started:  # the same process, not a new one with its pid
            try:
                os.kill(p, sig)
            except OSError:
                pass
    time.sleep(1.0)
"""
"""The reaper of a local Ray (Linux): started after `ray.init` with the PIDs of the processes Ray
started, it notes every second the Ray processes below them (agents and workers included) until
its stdin closes. 'done' first: the driver shut Ray down. Otherwise the driver died (a SIGKILL, the
out-of-memory killer), and the reaper ends every Ray process it saw that still lives (SIGTERM, then
SIGKILL; a PID is checked against its start time), which would otherwise outlive their driver by a
minute or two, polling for it: the raylet dies with its driver, and its agents, reparented, wait."""
_reaper: Any = None


def _start_reaper(ray: Any) -> None:
    global _reaper
    node = getattr(getattr(ray, "_private", None), "worker", None)
    node = getattr(node, "_global_node", None)
    if not sys.platform.startswith("linux") or node is None:
        return
    pids = [str(info.process.pid) for infos in node.all_processes.values() for info in infos]
    _reaper = subprocess.Popen([sys.executable, "-c", _REAPER, *pids], stdin=subprocess.PIPE,
                               start_new_session=True)  # fmt: skip


def disconnect_ray() -> None:
    """Shut down Ray's connection (and a local Ray this process started, with its reaper)."""
    global _reaper
    _ray().shutdown()
    if _reaper is not None:
        try:
            _reaper.communicate(b"done", timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            _reaper.kill()
        _reaper = None


def connect(cluster: ClusterConfig) -> bool:
    """Join the cluster of `cluster.ray` (or start Ray on this machine for 'local', with CPUs for
    all its actors); True when this call started the connection (and `close` should end it). A
    process already connected (tests, a notebook) keeps its connection."""
    return connect_ray(str(cluster.ray), cluster.actors * cluster.actor_cpus)


def connect_ray(address: str, num_cpus: int = 1) -> bool:
    """Join the Ray cluster at `address` ('local': start Ray here, with this process's CPUs or
    `num_cpus`, whichever is more; 'auto' or HOST:PORT: a running one); True when this call
    started the connection. `comic study` runs its grid here too."""
    ray = _ray()
    if ray.is_initialized():
        return False
    where = f"--ray {address}"
    common = {"include_dashboard": False, "logging_level": "warning", "log_to_driver": True}
    if address == "local":
        try:
            cpus = len(os.sched_getaffinity(0))
        except AttributeError:  # not Linux
            cpus = os.cpu_count() or 1
        with warnings.catch_warnings():
            # Ray starts its processes with fork + exec, which Python warns about once JAX runs
            # threads; nothing runs between the two
            warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
            ray.init(
                address="local", num_cpus=max(cpus, num_cpus), _node_ip_address="127.0.0.1",
                **common,
            )  # fmt: skip
        _start_reaper(ray)
        return True
    if address != "auto":
        host, _, port = address.removeprefix("ray://").rpartition(":")
        try:
            socket.create_connection((host, int(port)), timeout=5.0).close()
        except OSError as e:
            raise UserError(where, f"no Ray cluster answers there ({e.strerror or e})") from None
    try:
        ray.init(address=address, **common)
    except (ConnectionError, RuntimeError, ValueError) as e:
        raise UserError(where, f"cannot join the Ray cluster ({str(e).splitlines()[0]})") from None
    return True


class RolloutWorker:
    """One Ray actor: the run's tasks (`num_envs` environments) and the stochastic policy on this
    node's CPU, recording a `Trajectory` [T, B] per `unroll` call."""

    def __init__(self, config: dict[str, Any], seed: int):
        from comic.agents.runs import build_tasks

        cfg: TrainConfig = config_from_dict(config)
        # Set here rather than as Ray's runtime_env, which would start workers of its own instead
        # of taking those Ray keeps started: JAX on the CPU (a GPU is the learner's), physics
        # on the CPUs the actor reserved.
        jax.config.update("jax_platforms", "cpu")
        os.environ[THREADS_ENV] = str(cfg.cluster.actor_cpus)
        imitate = cfg.vmpo.imitation_weight > 0
        tasks = build_tasks(cfg, imitate, cfg.task_rows(cfg.num_envs))
        networks = agent_functions(cfg.network, spec_from_tasks(tasks), None).networks
        self.actor = Actor(networks, tasks)
        self.state = self.actor.initial_state(seed)
        self.unroll_length = cfg.unroll_length

    def spec(self) -> AgentSpec:
        return self.actor.networks.spec

    def pid(self) -> int:
        return os.getpid()

    def unroll(self, policy: tuple[Any, Any]) -> tuple[Trajectory, UnrollStats]:
        """One unroll with `policy` = (params, obs_stats), from where the last one ended."""
        params, obs_stats = policy
        traj, self.state, stats = self.actor.unroll(
            params, obs_stats, self.state, self.unroll_length
        )
        return traj, stats


@dataclasses.dataclass
class _Call:
    """A queued `unroll` call: which actor, and the learner version of its parameters."""

    slot: int
    version: int
    batch: int
    """This run's number for the call (unique: a batch is learnt from once)."""


class RayActors:
    """`cluster.actors` Ray actors feeding the learner: `next` gives the learner's next batch (the
    `Actors` source of `comic.agents.train`), keeping every actor's queue full."""

    columns: tuple[str, ...] = COLUMNS

    def __init__(self, config: TrainConfig, first_update: int = 0):
        self.ray = _ray()
        self.config, self.cluster = config, config.cluster
        self.owns = connect(self.cluster)
        self.first_update = first_update
        self.saved = config_to_dict(config)
        self.remote = self.ray.remote(RolloutWorker).options(
            num_cpus=self.cluster.actor_cpus,
            max_restarts=0,  # we replace dead actors ourselves, with fresh seeds
            max_task_retries=0,  # a call is never run twice
        )
        self.incarnations = 0
        self.workers: list[Any] = []
        self.queued: dict[Any, _Call] = {}
        self.used: set[int] = set()
        self.batches = 0
        self.failures = 0
        self.policy: tuple[int, Any] = (-1, None)
        try:
            self.workers = [self._start() for _ in range(self.cluster.actors)]
            self.spec: AgentSpec = self._first_spec()
        except BaseException:
            self.close()
            raise
        self.term_keys = term_keys(self.spec)

    def _start(self) -> Any:
        """A new actor with seeds of its own (they differ per actor, replacement and resume)."""
        self.incarnations += 1
        entropy = [self.config.seed, self.first_update, self.incarnations]
        seed = int(np.random.SeedSequence(entropy).generate_state(1)[0] % 2**30)
        return self.remote.remote(self.saved, seed)

    def _first_spec(self) -> AgentSpec:
        try:
            return self.ray.get(self.workers[0].spec.remote())
        except self.ray.exceptions.RayError as e:
            # one line: the last of Ray's report is the actor's own error (its traceback's end)
            why = [line.strip() for line in str(e).splitlines() if line.strip()] or [repr(e)]
            where = f"--ray {self.cluster.ray}"
            raise RunError(where, f"an actor failed to start: {why[-1]}") from None

    def _fill(self, learner: TrainState, version: int) -> None:
        """Queue `unroll` calls until every actor has `queue_depth`, with the newest parameters."""
        depth = {slot: 0 for slot in range(len(self.workers))}
        for call in self.queued.values():
            depth[call.slot] += 1
        for slot, n in depth.items():
            for _ in range(self.cluster.queue_depth - n):
                if self.policy[0] != version:
                    policy = jax.device_get((learner.params, learner.obs_stats))
                    self.policy = (version, self.ray.put(policy))
                ref = self.workers[slot].unroll.remote(self.policy[1])
                self.queued[ref] = _Call(slot, version, self.batches)
                self.batches += 1

    def _replace(self, slot: int) -> int:
        """Kill the actor in `slot` (if it still runs) and start another; its queued calls are
        lost (never learnt from): returns how many."""
        self.ray.kill(self.workers[slot], no_restart=True)
        lost = [ref for ref, call in self.queued.items() if call.slot == slot]
        for ref in lost:
            del self.queued[ref]
        self.workers[slot] = self._start()
        return len(lost)

    def next(
        self, learner: TrainState, version: int
    ) -> tuple[Trajectory, UnrollStats, dict[str, float]]:
        """The batch of the learner's update number `version` + 1, collected at most
        `max_staleness` updates ago; waits for the first actor to deliver one."""
        figures = {"dropped": 0.0, "lost": 0.0, "restarts": 0.0}
        t0 = time.perf_counter()
        while True:
            self._fill(learner, version)
            [ref], _ = self.ray.wait(list(self.queued), num_returns=1)
            call = self.queued.pop(ref)
            try:
                traj, stats = self.ray.get(ref)
            except (self.ray.exceptions.RayActorError, self.ray.exceptions.ActorUnavailableError):
                self._died(call, figures)
                continue
            self.failures = 0
            if version - call.version > self.cluster.max_staleness:
                figures["dropped"] += 1
                continue
            if call.batch in self.used:  # cannot happen: each reference is taken once
                raise RuntimeError(f"batch {call.batch} arrived twice")
            self.used.add(call.batch)
            figures["staleness"] = float(version - call.version)
            figures["wait_s"] = time.perf_counter() - t0
            return traj, stats, figures

    def _died(self, call: _Call, figures: dict[str, float]) -> None:
        self.failures += 1
        if self.failures > MAX_FAILURES_PER_ACTOR * len(self.workers):
            raise RunError(
                f"--ray {self.cluster.ray}",
                f"actors died {self.failures} times in a row without delivering a batch",
            )
        print(f"ray: actor {call.slot} died; starting another", file=sys.stderr)
        figures["lost"] += 1 + self._replace(call.slot)
        figures["restarts"] += 1

    def summarise(self, figures: list[dict[str, float]], elapsed: float) -> dict[str, float]:
        """The ray/ columns of a metrics row over the updates of a window."""
        staleness = [f["staleness"] for f in figures if "staleness" in f]
        return {
            "ray/staleness": float(np.mean(staleness)) if staleness else float("nan"),
            "ray/staleness_max": max(staleness, default=float("nan")),
            "ray/dropped": sum(f.get("dropped", 0.0) for f in figures),
            "ray/lost": sum(f.get("lost", 0.0) for f in figures),
            "ray/restarts": sum(f.get("restarts", 0.0) for f in figures),
            "ray/actors": float(len(self.workers)),
            "ray/learner_wait_frac": sum(f.get("wait_s", 0.0) for f in figures) / elapsed,
        }

    def snapshot(self) -> dict[str, Any]:
        return {"actor": None, "tasks": {}}

    def close(self) -> None:
        """End the actors (and the connection, if this object made it)."""
        for worker in self.workers:
            try:
                self.ray.kill(worker, no_restart=True)
            except Exception:  # a dead cluster has nothing left to end
                pass
        self.workers, self.queued = [], {}
        if self.owns:
            disconnect_ray()
            self.owns = False
