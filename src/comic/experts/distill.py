"""`comic distill`: the skill space learnt from an expert set by supervised learning (the second
stage of two-stage skills; Merel et al. 2019, MoCapAct 2022).

The reference encoder and the low level of any of the four architectures are fitted to the
expert's clean actions through the latent bottleneck: the loss on a sequence of labelled states is

    -log pi_LL(a_expert | s, z) + beta KL(q(z | s, s_ref) || N(0, I)),    z ~ q(z | s, s_ref),

the paper's KL term on z with its beta. The observation statistics are those of the whole set,
computed once. The output is a run directory like `comic train`'s (config.json a `TrainConfig` of
the tracking task on the set's clips, checkpoints of the policy), so `comic eval`, `render`,
`view`, `transfer --skills`, `skills export` and `comic train --init-from` take it unchanged; its
checkpoints also hold the optimiser's state, so `comic distill --resume` continues exactly.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import sys
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization
from tyro.conf import OmitArgPrefixes

from comic.agents import distributions as dists
from comic.agents.actor import AgentFunctions, agent_functions
from comic.agents.checkpoints import (
    SUFFIX,
    atomic_write,
    check_not_held,
    checkpoint_files,
    hold_run_dir,
    json_safe,
    load_checkpoint,
    release_run_dir,
    restore_tree,
    save_best,
    write_checkpoint_file,
)
from comic.agents.config import TrainConfig, config_to_dict
from comic.agents.evaluation import mean_policy
from comic.agents.losses import latent_kl_loss
from comic.agents.metrics import truncate_csv
from comic.agents.networks import NetworkConfig, Networks
from comic.agents.spec import (
    AgentSpec,
    ObsStats,
    init_obs_stats,
    normalize_obs,
    spec_from_task,
    update_obs_stats,
)
from comic.agents.train import Interrupted, best_key, stop_on_signals
from comic.agents.vmpo import TrainState, VMPOConfig
from comic.errors import OptionError, RunError, RunExistsError, Stopped, UserError, runnable
from comic.experts.commands import read_labelled, read_manifest, write_labelled
from comic.experts.config import DistillConfig, clip_weights
from comic.experts.demonstrations import (
    Demonstrations,
    expert_plans,
    join,
    policy_states,
    read_set,
    replanned_states,
    sample_sequences,
)
from comic.experts.planner import PlannerConfig
from comic.tasks import registry
from comic.tasks.tracking import TrackingTask
from comic.tasks.types import LOW

DISTILL_KIND = "distill"
"""The 'kind' of a `comic distill` checkpoint: the policy, its statistics and the optimiser."""
SETTINGS = "distill.json"
"""The run's `DistillConfig`, beside the config.json that `comic eval` and the others read."""
DAGGER = "dagger"
"""RUN/dagger/step_N.npz: the states DAgger added at gradient step N (`_Loop._dagger_round`)."""
COLUMNS = ("step", "wall_s", "samples_per_s", "loss", "nll", "action_mse", "latent_kl")


CONTROL_FIELDS = ("steps", "progress", "checkpoint_minutes", "run_dir", "eval_every_steps")
"""Options a resumed distillation may change."""


def set_statistics(demos: Demonstrations, spec: AgentSpec) -> ObsStats:
    """The observation statistics of the whole set."""
    name = spec.names[0]
    return update_obs_stats(init_obs_stats(spec), {name: demos.obs}, spec)


def make_update(
    networks: Networks, optimizer: optax.GradientTransformation, beta: float, loss: str = "nll"
) -> Any:
    """Jitted `(params, opt_state, obs_stats, obs, label, first, key) -> (params, opt_state,
    [loss, nll, action_mse, latent_kl])` on raw observations [L, B, size]."""
    name = networks.spec.names[0]

    def loss_fn(params: Any, obs: dict, label: Any, first: Any, key: Any) -> Any:
        posterior = networks.encode(params, name, obs)
        kl_loss, kl = latent_kl_loss(posterior, beta)
        z = posterior.mean + posterior.std * jax.random.normal(key, posterior.mean.shape)
        carry = networks.initial_carry(label.shape[1])
        low = networks.inputs(name, LOW, obs)
        dist = networks.low_level_unroll(params, low, z, first, carry)
        nll = -jnp.mean(dists.log_prob(dist, label))
        mse = jnp.mean(jnp.sum((dists.mode(dist) - label) ** 2, axis=-1))
        return (nll if loss == "nll" else mse) + kl_loss, (nll, mse, kl)

    @jax.jit
    def update(params, opt_state, obs_stats, obs, label, first, key):  # type: ignore[no-untyped-def]
        obs = normalize_obs({name: obs}, obs_stats, networks.spec)[name]
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
        (loss, (nll, mse, kl)), grads = grad_fn(params, obs, label, first, key)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, jnp.stack([loss, nll, mse, kl])

    return update


def train_config(config: DistillConfig, data: str) -> TrainConfig:
    """The config.json of the run: the tracking task on the set's clips, the networks, beta."""
    from comic.tasks.tracking import TrackingTaskConfig

    return TrainConfig(
        task=TrackingTaskConfig(data=data),
        network=config.network,
        vmpo=VMPOConfig(beta=config.beta),
        total_steps=1,
        seed=config.seed,
        run_dir=config.run_dir,
        eval_envs=config.eval_envs,
        progress=config.progress,
    )


def _check_run_dir(config: DistillConfig, resume: bool) -> DistillConfig:
    """The run's options: `config` for a fresh start in a directory that holds no run; for a
    resume, the run's own (distill.json), with the control options given and no other given
    option (one not at its default) differing from the run's."""
    run_dir = Path(config.run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise RunError(f"--run-dir {run_dir}", "a file, not a directory")
    saved = run_dir / SETTINGS
    if not resume:
        if checkpoint_files(run_dir):
            raise RunExistsError(
                f"--run-dir {run_dir}",
                "already holds a run: continue it with --resume, or choose another --run-dir",
            )
        return config
    if not saved.is_file() or not checkpoint_files(run_dir):
        raise RunError(
            f"--resume {run_dir}", f"no distillation to resume (no {SETTINGS} or checkpoint)"
        )
    theirs = json.loads(saved.read_text())
    given = json.loads(json.dumps(dataclasses.asdict(config)))
    default = json.loads(json.dumps(dataclasses.asdict(DistillConfig())))
    merged = {}
    for k, v in theirs.items():
        set_here = given.get(k) != default.get(k)
        if k in CONTROL_FIELDS:
            merged[k] = given[k] if set_here or k == "run_dir" else v
        elif set_here and given.get(k) != v:
            raise RunError(
                f"--resume {run_dir}",
                f"--{k.replace('_', '-')} differs from the run's {SETTINGS} ({given.get(k)!r}, the run's {v!r})",
            )
        else:
            merged[k] = v
    try:
        return DistillConfig(**{**merged, "network": NetworkConfig(**merged["network"])})
    except (TypeError, ValueError) as e:
        raise UserError(saved, f"unreadable ({e})") from None


def distill(config: OmitArgPrefixes[DistillConfig], resume: bool = False) -> dict[str, float]:  # type: ignore[valid-type]
    """Distill an expert set (`comic plan`) into the skill space: the reference encoder and low
    level learnt by supervised learning of the expert's clean actions through the latent
    bottleneck (with the KL term on z), for any of the four architectures. Writes a run directory
    that `comic eval`, `render`, `view`, `transfer --skills`, `skills export` and `comic train
    --init-from` read; Ctrl-C checkpoints, `--resume` continues.

    Args:
        config: The options.
        resume: Continue the distillation in --run-dir from its newest checkpoint.
    """
    assert isinstance(config, DistillConfig)
    if Path(config.run_dir).is_dir():
        check_not_held(Path(config.run_dir), "--resume" if resume else "--run-dir")
    config = _check_run_dir(config, resume)
    manifest = read_manifest(config.experts, f"--experts {config.experts}")
    tconfig = train_config(config, manifest["data"])
    entry = registry.entry_of(tconfig.task)
    task = entry.build(tconfig.task, config.eval_envs, False)
    assert isinstance(task, TrackingTask)
    spec = spec_from_task(task, entry.name)
    fns = agent_functions(config.network, spec, None)
    demos = read_set(config.experts, spec, task.obs_shapes, task.library.names)
    stats = jax.tree_util.tree_map(jnp.asarray, set_statistics(demos, spec))
    loop = _Loop(config, tconfig, fns, task, entry.evaluations(task), demos, stats, manifest)
    if resume:
        loop.restore()
    try:
        return loop.run()
    except Interrupted as e:
        again = runnable(
            f"comic distill --experts {config.experts} --run-dir {config.run_dir} --resume"
        )
        raise Stopped(f"stopped; checkpoint: {e.checkpoint}; continue with: {again}") from None


class _Loop:
    """One `distill` call: gradient steps, metrics rows, evaluations and checkpoints."""

    def __init__(
        self,
        config: DistillConfig,
        tconfig: TrainConfig,
        fns: AgentFunctions,
        task: TrackingTask,
        evaluations: list[registry.Evaluation],
        demos: Demonstrations,
        stats: ObsStats,
        manifest: dict[str, Any],
    ):
        self.config, self.tconfig, self.fns = config, tconfig, fns
        self.task, self.evaluations, self.demos, self.stats = task, evaluations, demos, stats
        optimizer = optax.chain(
            optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate)
        )
        self.params = fns.networks.init(jax.random.key(config.seed))
        self.opt_state = optimizer.init(self.params)
        self.update = make_update(fns.networks, optimizer, config.beta, config.loss)
        self.best_key = best_key(tconfig, fns.networks.spec, {tconfig.task_name: evaluations})
        self.run_dir = Path(config.run_dir)
        self.step, self.csv_rows, self.wall0 = 0, 0, 0.0
        self.key = jax.random.key(config.seed + 1)
        self.rng = np.random.default_rng(config.seed)
        self.best: float | None = None
        self.eval_keys = [f"eval/{k}" for k in self._evaluate_figures_keys()]
        self.plans = expert_plans(config.experts, task)
        self.dagger_at = 0
        """The gradient step of the last DAgger round."""
        self._dagger_task: TrackingTask | None = None
        self._searcher: TrackingTask | None = None
        # without its retries: a state the search cannot hold is not searched five times over
        self._search = dataclasses.replace(PlannerConfig(**manifest["search"]), retries=0)
        if config.dagger_labels == "search" and self._search.method != "beam":
            raise OptionError("dagger_labels", "search", f"needs a set planned by the beam "
                              f"search; {config.experts} was planned by {self._search.method}")  # fmt: skip
        self._samples = int(manifest["samples"])
        self._fall_termination = bool(manifest.get("fall_termination"))  # sets before it: none
        self._replanned = self._replanned_clips() if config.dagger_labels == "search" else set()
        self.clip_weights = self._weights()

    def _clips(self, option: str, names: Iterable[str]) -> list[int]:
        """The indices in the run's library of clips `names` (of option --OPTION)."""
        library = list(self.task.library.names)
        unknown = [c for c in names if c not in library]
        if unknown:
            raise OptionError(option, unknown, f"are not clips of the set ({', '.join(library)})")
        return [library.index(c) for c in names]

    def _weights(self) -> np.ndarray | None:
        """[clips] the weight of each clip of the run's library (--clip-weights), or None."""
        given = clip_weights(self.config.clip_weights)
        if not given:
            return None
        weights = np.ones(len(self.task.library.names))
        weights[self._clips("clip_weights", given)] = list(given.values())
        return weights

    def _replanned_clips(self) -> set[int]:
        """Clip indices of --replan-clips (every planned clip where none is named)."""
        wanted = set(self._clips("replan_clips", self.config.replan_clips))
        if not self.config.replan_clips:
            return set(self.plans)
        unplanned = [self.task.library.names[c] for c in wanted - set(self.plans)]
        if unplanned:
            raise OptionError("replan_clips", unplanned, "have no plan in --experts")
        return wanted

    def _task_with_teacher(self, **changes: Any) -> TrackingTask:
        """The evaluation task's options with the teacher ('reference_action') and `changes`."""
        options = dataclasses.replace(self.task.config, reference_action=True, **changes)
        return TrackingTask(self.task.library, options)

    def _dagger_round(self) -> None:
        """Add the states the policy visits now, labelled by the expert (`policy_states`), to the
        data, and write them to RUN/dagger/step_N.npz so that a resume adds them again."""
        config, name = self.config, self.tconfig.task_name
        if self._dagger_task is None:
            self._dagger_task = self._task_with_teacher(num_envs=config.dagger_envs)
        rows = self._dagger_task
        act = mean_policy(self.fns.networks, self.params, self.stats, rows.num_envs, 0,
                          self.fns.act_mean_by_task[name])  # fmt: skip
        rng = np.random.default_rng([config.seed, self.step])
        groups = tuple(self.demos.obs)
        parts, searched, reached = [], [], 0
        for clip, offsets in self.plans.items():
            if clip in self._replanned:
                got = replanned_states(rows, self._search_task(), act, clip, len(offsets),
                                       self._search, config.replan_every, config.replan_steps,
                                       config.replan_most, groups, config.dagger_noise, rng)  # fmt: skip
                parts.append(got.demos)
                reached += got.reached
                searched.append(f"{rows.library.names[clip]} {got.held}/{got.searches}")
            else:
                parts.append(policy_states(rows, act, clip, offsets, groups,
                                           config.dagger_noise, rng))  # fmt: skip
                reached += len(parts[-1].label)
        new = join(*parts)
        path = self.run_dir / DAGGER / f"step_{self.step:012d}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_labelled(path, new.obs, label=new.label, first=new.first, clip=new.clip)
        self.demos = join(self.demos, new)
        self.dagger_at = self.step
        planned = sum(len(o) for o in self.plans.values()) * config.dagger_envs
        print(
            f"comic distill: DAgger at step {self.step}: {len(new.label)} labelled states (the "
            f"policy reached {reached / planned:.2f} of the planned steps), "
            f"{len(self.demos.label)} in all",
            file=sys.stderr,
        )
        if searched:
            print(f"  searches that held {config.replan_steps} steps: {', '.join(searched)}",
                  file=sys.stderr)  # fmt: skip

    def _search_task(self) -> TrackingTask:
        """The task the searches of `--dagger-labels search` run in: the set's samples, and the
        set's fall termination (its search backtracks from a fall as the set's did)."""
        if self._searcher is None:
            self._searcher = self._task_with_teacher(num_envs=self._samples, nthread=1,
                                                     fall_termination=self._fall_termination)  # fmt: skip
        return self._searcher

    def _reload_dagger(self) -> None:
        """The DAgger rounds written up to the restored step, added back in order."""
        for path in sorted((self.run_dir / DAGGER).glob("step_*.npz")):
            if int(path.stem.removeprefix("step_")) > self.step:
                continue
            obs, arrays = read_labelled(path)
            clip = arrays.get("clip", np.full(len(arrays["label"]), -1, np.int64))
            self.demos = join(
                self.demos, Demonstrations(obs, arrays["label"], arrays["first"], clip)
            )
            self.dagger_at = int(path.stem.removeprefix("step_"))

    def _evaluate_figures_keys(self) -> list[str]:
        from comic.agents.evaluation import EVAL_FIGURES

        return [
            *EVAL_FIGURES,
            *(f"{ev.prefix}{k}" for ev in self.evaluations for k in EVAL_FIGURES),
        ]

    def restore(self) -> None:
        path = checkpoint_files(self.run_dir)[-1]
        ck = load_checkpoint(path)
        if ck.get("kind") != DISTILL_KIND or "distill" not in ck:
            raise RunError(
                f"--resume {self.run_dir}", f"{path.name} is no comic distill checkpoint"
            )
        d = ck["distill"]
        where = str(path)
        self.params = jax.tree_util.tree_map(
            jnp.asarray, restore_tree(self.params, ck["train_state"].params, where)
        )
        self.opt_state = jax.tree_util.tree_map(
            jnp.asarray, restore_tree(self.opt_state, d["opt_state"], where)
        )
        self.key = jax.random.wrap_key_data(jnp.asarray(d["key"], jnp.uint32))
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = d["rng"]
        self.step, self.csv_rows, self.wall0 = (
            int(d["step"]),
            int(d["csv_rows"]),
            float(d["wall_s"]),
        )
        self.best = d.get("best")
        self._reload_dagger()

    def _policy_state(self) -> TrainState:
        return TrainState(self.params, None, None, None, None, jnp.int32(self.step), self.stats)  # type: ignore[arg-type]

    def checkpoint(self, wall: float) -> Path:
        ckpt_dir = self.run_dir / "checkpoints"
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        path = ckpt_dir / f"step_{self.step:012d}{SUFFIX}"
        tree = {
            "kind": DISTILL_KIND,
            "env_steps": 0,
            "updates": self.step,
            "train_state": {
                "params": jax.device_get(self.params),
                "obs_stats": jax.device_get(self.stats)._asdict(),
                "step": np.int32(self.step),
            },
            "distill": {
                "opt_state": serialization.to_state_dict(jax.device_get(self.opt_state)),
                "key": np.asarray(jax.random.key_data(self.key)),
                "rng": self.rng.bit_generator.state,
                "step": self.step,
                "csv_rows": self.csv_rows,
                "wall_s": wall,
                "best": self.best,
            },
        }
        write_checkpoint_file(path, tree)
        for old in checkpoint_files(self.run_dir)[:-3]:
            old.unlink()
        return path

    def evaluate(self, seed: int) -> dict[str, float]:
        from comic.agents.evaluation import evaluate_task

        return evaluate_task(self.fns, self.params, self.stats, self.task, self.evaluations, seed)

    def _keep_best(self, figures: dict[str, float]) -> None:
        value = figures.get(self.best_key, math.nan)
        if np.isfinite(value) and (self.best is None or value > self.best):
            self.best = float(value)
            save_best(self.run_dir, self._policy_state(), 0, self.step, self.best_key, self.best)

    def _open(self) -> list[str]:
        """Hold the run directory and write its config files; the metrics.csv columns."""
        config = self.config
        hold_run_dir(self.run_dir, "--run-dir")
        atomic_write(
            self.run_dir / "config.json",
            json.dumps(config_to_dict(self.tconfig), indent=2).encode(),
        )
        atomic_write(
            self.run_dir / SETTINGS, json.dumps(dataclasses.asdict(config), indent=2).encode()
        )
        columns = [*COLUMNS, *self.eval_keys]
        truncate_csv(self.run_dir / "metrics.csv", self.csv_rows, columns)
        print(
            f"comic distill: {len(self.demos.label)} labelled states of {config.experts}, "
            f"{config.network.architecture} low level, D={config.network.latent_size}, beta={config.beta}",
            file=sys.stderr,
        )
        return columns

    def run(self) -> dict[str, float]:
        from tqdm import tqdm

        config = self.config
        columns = self._open()
        csv_path = self.run_dir / "metrics.csv"
        start, last_ckpt = time.perf_counter(), time.perf_counter()
        wall = lambda: self.wall0 + time.perf_counter() - start  # noqa: E731
        bar = tqdm(total=config.steps, initial=self.step, unit="step", disable=not config.progress,
                   dynamic_ncols=True, file=sys.stderr)  # fmt: skip
        sums, t_row = np.zeros(4), time.perf_counter()
        with open(csv_path, "a", newline="") as f, stop_on_signals() as stop:
            rows = csv.DictWriter(f, fieldnames=columns, restval="")
            try:
                while self.step < config.steps:
                    every = config.dagger_every_steps
                    if every and self.step % every == 0 and 0 < self.step != self.dagger_at:
                        self._dagger_round()
                    obs, label, first = sample_sequences(
                        self.demos,
                        self.rng,
                        config.batch_size,
                        config.sequence_length,
                        self.clip_weights,
                    )
                    self.key, k = jax.random.split(self.key)
                    self.params, self.opt_state, figures = self.update(
                        self.params, self.opt_state, self.stats, obs, label, first, k
                    )
                    sums += np.asarray(figures)
                    self.step += 1
                    bar.update(1)

                    if self.step % config.log_every_steps == 0 or self.step == config.steps:
                        n = self.step % config.log_every_steps or config.log_every_steps
                        row: dict[str, Any] = dict(zip(COLUMNS[3:], sums / n, strict=True))
                        elapsed = time.perf_counter() - t_row
                        row |= {"step": self.step, "wall_s": wall(),
                                "samples_per_s": n * label.size / label.shape[-1] / elapsed}  # fmt: skip
                        due = config.eval_every_steps and self.step % config.eval_every_steps == 0
                        if due or self.step == config.steps:
                            figs = self.evaluate(config.seed + self.step)
                            self._keep_best(figs)
                            row |= {
                                f"eval/{k}": v for k, v in figs.items() if f"eval/{k}" in columns
                            }
                        rows.writerow(row)
                        f.flush()
                        self.csv_rows += 1
                        bar.set_postfix(nll=f"{row['nll']:.2f}", mse=f"{row['action_mse']:.3f}")
                        sums, t_row = np.zeros(4), time.perf_counter()
                    if stop.is_set():
                        raise Interrupted(self.checkpoint(wall()))
                    if time.perf_counter() - last_ckpt > 60.0 * config.checkpoint_minutes:
                        self.checkpoint(wall())
                        last_ckpt = time.perf_counter()
                self.checkpoint(wall())
            finally:
                bar.close()
        final = self.evaluate(config.seed + 104729)
        summary = {
            "steps": float(self.step),
            "wall_s": wall(),
            **{f"eval/{k}": v for k, v in final.items()},
        }
        atomic_write(
            self.run_dir / "final_eval.json", json.dumps(json_safe(summary), indent=2).encode()
        )
        release_run_dir(self.run_dir)  # finished: no longer a live run
        return summary
