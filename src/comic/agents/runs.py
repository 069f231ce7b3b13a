"""A run directory opened for reading: the one place that names it, builds its tasks and acts with
its mean policy.

    run = open_run("runs/walk")        # or open_run("pretrained"): the shipped skills
    ck = run.checkpoint()              # its newest readable checkpoint
    task = run.task(num_envs=4)        # its main task, as it trained (a joint task: run.task("get_up"))
    act = run.policy(task, ck).act(4)  # act(obs, first) -> action [4, A]

`comic train` (its tasks, `--init-from`, `--low-level-from`), `comic eval`, `render`, `view`,
`transfer --skills`, `skills export` and the benchmarks all come here; `comic.skills`, which makes
and shows shipped skills, sits above it. The checkpoint files themselves are
`comic.agents.checkpoints`'s.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from comic.errors import OptionError, RunError, UserError

if TYPE_CHECKING:  # the heavy modules (JAX) are imported where they are used
    from comic.agents.actor import AgentFunctions
    from comic.agents.config import TrainConfig
    from comic.agents.evaluation import Policy
    from comic.agents.networks import Params
    from comic.agents.spec import ObsStats
    from comic.tasks.types import BatchedTask

PRETRAINED = "pretrained"
"""The name of the shipped skills: `comic eval pretrained`, `comic transfer --skills pretrained`.
A directory of that name in the working directory is reached as ./pretrained."""
SHIPPED_DIR = Path(__file__).resolve().parents[1] / "skills"
"""The package's directory that holds the shipped skills (SHIPPED_DIR/pretrained)."""


def is_pretrained(run: str | Path) -> bool:
    return str(run) == PRETRAINED


def resolve(run: str | Path) -> Path:
    """The directory (or checkpoint file) `run` names: the shipped skills for 'pretrained', else
    the path itself."""
    if not is_pretrained(run):
        return Path(run)
    path = SHIPPED_DIR / PRETRAINED
    if not (path / "config.json").is_file():
        raise UserError(PRETRAINED, "this installation of comic ships no trained skills")
    return path


def videos_dir(run: str | Path) -> Path:
    """Where `comic render --run RUN` writes by default: RUN/videos (videos/pretrained for the
    shipped skills, which live inside the package)."""
    return Path("videos") / PRETRAINED if is_pretrained(run) else Path(run) / "videos"


# ---------------------------------------------------------------------------------------------
# A run's tasks, built from its config.
# ---------------------------------------------------------------------------------------------


def task_options(config: TrainConfig, name: str) -> Any:
    """The options of task `name` of a run: the main task's as configured, a complementary task's
    defaults (with the main task's `data` where both take clips)."""
    from comic.tasks import registry

    if name == config.task_name:
        return config.task
    if name not in config.joint_fractions():
        raise RunError(config.run_dir, f"trains no task {name!r}")
    options = registry.get(name).config_type()
    data = getattr(config.task, "data", None)
    if data is not None and hasattr(options, "data"):
        options = dataclasses.replace(options, data=data)
    return options


def build_tasks(
    config: TrainConfig, learner_groups: bool, rows: dict[str, int]
) -> dict[str, BatchedTask]:
    """The run's tasks with rows[name] environments each (`task_options`)."""
    from comic.tasks import registry

    return {
        name: registry.get(name).build(task_options(config, name), n, learner_groups)
        for name, n in rows.items()
    }


# ---------------------------------------------------------------------------------------------
# A run opened for reading.
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Acting:
    """A checkpoint's policy, checked against the networks a task of the run gives: what acting
    with it needs."""

    fns: AgentFunctions
    params: Params
    obs_stats: ObsStats
    task: str
    """The registry name of the task the policy acts in (its high level and observations)."""
    env_steps: int

    def act(self, num_envs: int, seed: int = 0) -> Policy:
        """`act(obs, first) -> action [num_envs, A]` of the mean policy (`mean_policy`)."""
        from comic.agents.evaluation import mean_policy

        step = self.fns.act_mean_by_task[self.task]
        return mean_policy(
            self.fns.networks, self.params, self.obs_stats, num_envs, seed, step, self.task
        )


@dataclasses.dataclass(frozen=True)
class Run:
    """A run directory of `comic train`, `comic distill` or `comic skills export`, by the name the
    user gave it (`name`) and where it is (`path`)."""

    name: str
    path: Path
    config: TrainConfig

    def checkpoint(self, file: str | Path | None = None) -> dict[str, Any]:
        """Its newest readable checkpoint, or the checkpoint file `file`."""
        from comic.agents.checkpoints import load_checkpoint, load_newest

        return load_checkpoint(file) if file is not None else load_newest(self.path)[1]

    def checkpoint_files(self) -> list[Path]:
        from comic.agents.checkpoints import checkpoint_files

        return checkpoint_files(self.path)

    @property
    def task_names(self) -> tuple[str, ...]:
        """Its main task and its complementary (joint) tasks."""
        return (self.config.task_name, *self.config.joint_fractions())

    def task(
        self, name: str | None = None, num_envs: int = 1, learner_groups: bool = False,
        options: Any = None,
    ) -> BatchedTask:  # fmt: skip
        """Task `name` (default: its main task) as the run trained it (`task_options`), or with
        `options` in place of those."""
        from comic.tasks import registry

        name = name or self.config.task_name
        options = task_options(self.config, name) if options is None else options
        return registry.get(name).build(options, num_envs, learner_groups)

    def tracking_task(self, num_envs: int = 1) -> Any:
        """Its tracking task (`comic.tasks.tracking.TrackingTask`); an error for other runs."""
        if self.config.task_name != "tracking":
            raise RunError(self.name, f"a {self.config.task_name!r} run, not a tracking run")
        return self.task(num_envs=num_envs)

    def policy(
        self, task: BatchedTask, ck: dict[str, Any] | None = None, name: str | None = None
    ) -> Acting:
        """The policy of checkpoint `ck` (default: the newest) in task `name` (default: its main
        task), `task` being one of the run's tasks of that name (any number of environments)."""
        name = name or self.config.task_name
        ck = self.checkpoint() if ck is None else ck
        fns, params, obs_stats = self.agent({name: task}, ck)
        return Acting(fns, params, obs_stats, name, int(ck["env_steps"]))

    def agent(
        self, tasks: dict[str, BatchedTask], ck: dict[str, Any]
    ) -> tuple[AgentFunctions, Params, ObsStats]:
        """The agent of `tasks` (some of the run's, by name) with checkpoint `ck`'s parameters and
        statistics, checked against the structure those tasks give them (`policy_of`)."""
        from comic.agents.actor import agent_functions
        from comic.agents.checkpoints import policy_of
        from comic.agents.spec import spec_from_tasks

        fns = agent_functions(self.config.network, spec_from_tasks(tasks), None)
        params, obs_stats = policy_of(ck, fns.networks)
        return fns, params, obs_stats


def open_run(run: str | Path) -> Run:
    """The run `run` names: a run directory or 'pretrained'; a clear error for anything else."""
    from comic.agents.checkpoints import run_config

    path = resolve(run)
    return Run(str(run), path, run_config(path))


def open_source(source: str | Path) -> tuple[Run, Path | None]:
    """The run that `source` names, a run directory or one of its checkpoint files (then that
    file, else None): what `--init-from`, `--low-level-from` and `--skills` take."""
    from comic.agents.checkpoints import run_config

    path = resolve(source)
    if path.is_file():
        return Run(str(source), path.parent.parent, run_config(path.parent.parent)), path
    return open_run(source), None


def source_checkpoint(source: str, where: str, config: TrainConfig) -> dict[str, Any]:
    """The checkpoint a run starts from (`open_source`): the newest of a run directory or the
    given file; its run's network options must be `config`'s, but for those that only set fresh
    parameters' first values (init_*: the parameters taken from the source are not fresh, and a
    new high level may start with another std)."""
    run, file = open_source(source)
    a, b = dataclasses.asdict(run.config.network), dataclasses.asdict(config.network)
    diff = {k: (a[k], b[k]) for k in a if a[k] != b[k] and not k.startswith("init_")}
    if diff:
        raise RunError(where, f"its network options differ from this run's (theirs, ours): {diff}")
    return run.checkpoint(file)


def headline(
    label: str, tracked: float, reward_per_step: float, upright: float | None = None
) -> str:
    """One line of whole-clip figures, as `comic eval`, `comic skills show` and the README give
    them: '15 clips: tracked 0.853, reward per step 0.378', with ', upright 0.812' after the
    tracked fraction where the evaluation counted it (`rewards.upright_steps`)."""
    up = "" if upright is None or math.isnan(upright) else f", upright {upright:.3f}"
    return f"{label}: tracked {tracked:.3f}{up}, reward per step {reward_per_step:.3f}"


def headlines(figures: dict[str, float]) -> list[str]:
    """The headline lines of a tracking evaluation with per-clip figures (`evaluate`,
    `per_clip`): its clips' whole-clip figures and, on a line of their own, its loops'
    ('<task>/' before them where a run has several tasks)."""
    lines = []
    for key in figures:
        head, sep, group = key.removesuffix("/count").rpartition("clip/group/")
        if not sep or not key.endswith("/count"):
            continue
        n = int(figures[key])
        label = f"{head[:-1]} " * bool(head) + f"{n} {group if n != 1 else group[:-1]}"
        base = f"{head}clip/group/{group}/"
        lines.append(headline(label, figures[f"{base}tracked"], figures[f"{base}reward_per_step"],
                              figures.get(f"{base}upright")))  # fmt: skip
    return lines


def evaluate(
    run_dir: str | Path,
    checkpoint: str | Path | None = None,
    num_envs: int | None = None,
    seed: int = 12345,
    task: BatchedTask | None = None,
    per_clip: bool = False,
    hold_start_pose: bool | None = None,
) -> dict[str, float]:
    """Evaluate the mean policy of a run's newest (or the given) checkpoint on each of its tasks
    and their fixed evaluations (`evaluate_agent`, as its training loop evaluates them: one
    task's figures as they are, several under '<task>/'; `per_clip` adds the fixed evaluations
    environment by environment). `task`: the main task alone, on that task object.
    `hold_start_pose` (True or False) overrides the walker option of that name in the run's
    tasks, to compare runs trained with and without it under one rule."""
    from comic.agents.evaluation import evaluate_agent, replace_walker_options
    from comic.tasks import registry

    if num_envs is not None and num_envs < 1:
        raise OptionError("num_envs", num_envs, "must be >= 1")
    run = open_run(run_dir)
    ck = run.checkpoint(checkpoint)
    if task is not None:
        tasks = {run.config.task_name: task}
    else:
        tasks = {}
        for name in run.task_names:
            options = task_options(run.config, name)
            if hold_start_pose is not None:
                options = replace_walker_options(options, hold_start_pose=hold_start_pose)
            tasks[name] = run.task(name, num_envs or run.config.eval_envs, options=options)
    fns, params, obs_stats = run.agent(tasks, ck)
    evaluations = {name: registry.get(name).evaluations(t) for name, t in tasks.items()}
    figures = evaluate_agent(fns, params, obs_stats, tasks, evaluations, seed, per_clip)
    return {"env_steps": float(ck["env_steps"]), **figures}
