"""Configuration of a training run (paper sections 3 and 5): one frozen tree of dataclasses.

`TrainConfig` composes the task's options (the options dataclass its registry entry names: for
tracking `TrackingTaskConfig`, its clips and the `TrackingConfig`), the networks (`NetworkConfig`)
and the learner (`VMPOConfig`). Each option is declared once, in its dataclass, with its default
and its documentation; `comic train`'s options are generated from the tree (`comic.agents.commands`).
It is saved as `config.json` in the run directory (`config_to_dict`, with a format version) and read
back by `config_from_dict`, which also reads the configs of runs saved by earlier versions.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Annotated, Any, Generic, TypeVar

from tyro.conf import arg

from comic.agents.networks import NetworkConfig
from comic.agents.vmpo import VMPOConfig
from comic.errors import OptionError, require_finite
from comic.tasks import registry

T = TypeVar("T")

CONFIG_VERSION = 13
"""The format of config.json: 1 (no 'version' key) before tasks had a registry, 2 since, 3 since
tracking's `start_priority`, 4 since the cluster options (`--ray`), 5 since the walker's
`hold_start_pose`, 6 since the learner's `value_learning_rate`, `kl_guard` and `min_alpha`, 7
since `init_from`, 8 since tracking's `experts`, 9 since the network's `value_heads` and tracking's `value_clip_id`, 10 since tracking's
`residual` and `expert_starts`, 11 since the learner's `value_warmup`, `hold_obs_stats` and `reset_action_std`, 12 since its
`anchor_weight`, 13 since tracking's `fall_termination`. A config of an earlier version gives
each field added since the value that reproduces the behaviour of the comic that wrote it: its
default, except `kl_guard`, 0 (no guard) there."""


MAX_ENVS = 4096
"""The most environments a run (or its evaluation) steps together on the CPU backends: each
takes a MuJoCo model's data, observation and trajectory rows (about 1 MB at the default
unroll), so a mistyped --num-envs 100000 would grow until the system kills the process."""
MAX_WARP_ENVS = 65536
"""... and on the GPU (`--backend warp`), whose worlds share one device's memory."""


def _default_task_options() -> Any:
    return registry.get(registry.DEFAULT_TASK).config_type()


@dataclass(frozen=True)
class ClusterConfig:
    """Where the actors run: in this process (the default), or as Ray actors on a cluster, each
    with its own batch of `num_envs` environments, feeding this process's learner
    (`comic.agents.distributed`)."""

    ray: str | None = None
    """Run the actors on Ray: 'local' starts Ray on this machine; HOST:PORT (or ray://HOST:PORT)
    joins a running cluster (`ray start --head` on one node, every node with this comic
    installed). Without it, actor and learner take turns in this process."""
    actors: int = 1
    """With --ray: Ray actors, each stepping its own batch of num_envs environments; each learner
    update takes one actor's batch, so the updates of a run do not depend on the actor count."""
    actor_cpus: int = 1
    """With --ray: CPUs each actor reserves on its node (its physics threads)."""
    queue_depth: int = 2
    """With --ray: unrolls queued per actor; 2 lets an actor step the next unroll while the
    learner learns from the last one, at the price of one learner update of staleness."""
    max_staleness: int = 8
    """With --ray: the most learner updates a trajectory may lag behind the parameters it is
    learnt with (updates since those it was collected with); older ones are dropped, counted as
    ray/dropped. actors * queue_depth - 1 is what the queues give in steady state and must not
    exceed it."""

    def __post_init__(self) -> None:
        for name in ("actors", "actor_cpus", "queue_depth"):
            if getattr(self, name) < 1:
                raise OptionError(name, getattr(self, name), "must be >= 1")
        if self.max_staleness < 0:
            raise OptionError("max_staleness", self.max_staleness, "must be >= 0")
        if self.ray is None:
            if self.actors != 1:
                raise OptionError("actors", self.actors, "needs --ray ADDRESS (or --ray local)")
            return
        host, _, port = self.ray.removeprefix("ray://").rpartition(":")
        if self.ray not in ("local", "auto") and not (host and port.isdigit()):
            raise OptionError("ray", self.ray, "is neither 'local', 'auto' nor HOST:PORT")
        if self.actors * self.queue_depth - 1 > self.max_staleness:
            raise OptionError(
                "max_staleness",
                self.max_staleness,
                f"is below what {self.actors} actors with queues of {self.queue_depth} give "
                f"({self.actors * self.queue_depth - 1}): raise it or lower --queue-depth",
            )


@dataclass(frozen=True)
class TrainConfig(Generic[T]):
    """A training run: task, networks, learner, actor batch, schedule and outputs."""

    task: T = field(default_factory=_default_task_options)  # type: ignore[assignment]
    """The task's options (its registry entry's options dataclass)."""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """Architecture (mlp, lstm, mixture, product), latent size D and size preset."""
    vmpo: VMPOConfig = field(default_factory=VMPOConfig)
    """V-MPO hyperparameters, beta included."""
    num_envs: int = 64
    """B, environments stepped together by the actor."""
    unroll_length: int = 8
    """T, steps per environment in each learner batch [T, B]. 8: short unrolls mean more learner
    steps (and target syncs) per environment step at the same cost per step."""
    total_steps: Annotated[int, arg(name="steps")] = 10_000_000
    """Environment steps to train for (all environments together)."""
    seed: int = 0
    """Seed of parameters, actor noise and environment resets: the same seed gives the same run."""
    run_dir: str = "runs/comic"
    """Directory for config.json, metrics.csv, tb/ and checkpoints/."""
    eval_every_steps: int = 500_000
    """Environment steps between evaluations of the mean policy (0 disables periodic evaluation)."""
    eval_envs: int = 32
    """Environments (one episode each) per evaluation."""
    task_evaluations: bool = True
    """Each evaluation also runs the task's fixed evaluations: for tracking, every clip once from its
    first frame, logged as eval/clip/..., where the normalised episode length is the fraction of the
    whole clips tracked (from random starts, as in training, even an untrained policy scores about
    0.5)."""
    log_every_updates: int = 10
    """Learner updates between rows of metrics.csv."""
    checkpoint_minutes: float = 5.0
    """Wall-clock minutes between checkpoints (one is also written at the end and on Ctrl-C)."""
    keep_checkpoints: int = 3
    """Most recent checkpoints kept on disk."""
    progress: bool = True
    """Show a progress bar on stderr."""
    low_level_from: str | None = None
    """A run directory (its newest checkpoint) or a checkpoint file whose low level, and the
    statistics of the low level's inputs, this run starts from; its network options must match."""
    freeze_low_level: bool = True
    """With `low_level_from`: keep the loaded low level fixed (transfer: V-MPO then improves the
    high level, whose action is z); False fine-tunes it."""
    init_from: str | None = None
    """A run directory (its newest checkpoint) or a checkpoint file, e.g. of `comic distill`, whose
    whole policy (encoder, low level, the value heads where they fit) and observation statistics
    this run starts from, to fine-tune it; its network options must be this run's."""
    reset_action_std: float | None = None
    """With `init_from`: the loaded low level's action std set to this in every state (the std
    half of its output layer made constant), so that V-MPO explores around a distilled mean
    whose std `comic distill`'s NLL made small; None keeps the loaded std."""
    joint: tuple[str, ...] = ()
    """Joint training (section 3): complementary tasks as NAME=FRACTION (e.g. get_up=0.1
    catch=0.2), each taking that fraction of the environments, with its own high level and value
    heads and its default options (and the run's --data where it takes clips), all sharing the low
    level with the main task, which keeps the rest."""
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    """Where the actors run (--ray, --actors): this process, or Ray actors on a cluster."""

    def __post_init__(self) -> None:
        require_finite(self)
        for name in (
            "num_envs",
            "unroll_length",
            "total_steps",
            "eval_envs",
            "log_every_updates",
            "keep_checkpoints",
        ):
            if getattr(self, name) < 1:
                raise OptionError(name, getattr(self, name), "must be >= 1")
        most = MAX_WARP_ENVS if getattr(self.task, "backend", "cpu") == "warp" else MAX_ENVS
        for name in ("num_envs", "eval_envs"):
            if getattr(self, name) > most:
                raise OptionError(name, getattr(self, name), f"must be at most {most}")
        if self.seed < 0:
            raise OptionError("seed", self.seed, "must be >= 0")
        if self.eval_every_steps < 0:
            raise OptionError("eval_every_steps", self.eval_every_steps, "must be >= 0")
        if not (self.checkpoint_minutes > 0 and math.isfinite(self.checkpoint_minutes)):
            raise OptionError("checkpoint_minutes", self.checkpoint_minutes, "must be > 0")
        if self.vmpo.top_k_fraction * self.num_envs * self.unroll_length < 1:
            raise ValueError(
                "top_k_fraction * num_envs * unroll_length must keep at least one sample"
            )
        if not self.run_dir:
            raise ValueError("run_dir must be set")
        if self.init_from is not None and self.low_level_from is not None:
            raise OptionError(
                "init_from", self.init_from, "starts the whole policy: drop --low-level-from"
            )
        if self.vmpo.anchor_weight > 0 and self.init_from is None:
            raise OptionError(
                "anchor_weight", self.vmpo.anchor_weight,
                "pulls toward the policy a run starts from: give --init-from",
            )  # fmt: skip
        if self.reset_action_std is not None:
            if self.init_from is None:
                raise OptionError(
                    "reset_action_std",
                    self.reset_action_std,
                    "resets a loaded policy: give --init-from",
                )
            if self.network.architecture == "product":
                raise OptionError(
                    "reset_action_std", self.reset_action_std,
                    "the product low level's mean weighs its factors by their stds: it would change",
                )  # fmt: skip
            if not self.network.min_action_std < self.reset_action_std:
                raise OptionError(
                    "reset_action_std", self.reset_action_std,
                    f"must be above the network's min_action_std {self.network.min_action_std}",
                )  # fmt: skip
        registry.entry_of(self.task)  # an options type of a registered task
        self.joint_fractions()  # validates the entries

    def joint_fractions(self) -> dict[str, float]:
        """The complementary tasks of `joint`: name -> fraction of the environments."""
        out: dict[str, float] = {}
        for item in self.joint:
            name, _, value = item.partition("=")
            try:
                fraction = float(value)
            except ValueError:
                raise OptionError("joint", item, "is not NAME=FRACTION") from None
            if registry.find(name) is None:
                known = ", ".join(registry.names())
                raise OptionError("joint", item, f"names an unknown task; tasks: {known}")
            if not 0.0 < fraction < 1.0 or name in out or name == self.task_name:
                raise OptionError(
                    "joint", item, "each task once, not the main task, a fraction in (0, 1)"
                )
            out[name] = fraction
        if sum(out.values()) >= 1.0:
            raise OptionError(
                "joint", " ".join(self.joint), "leaves no environment to the main task"
            )
        return out

    def task_rows(self, num_envs: int) -> dict[str, int]:
        """Environments of each task among `num_envs`: the complementary tasks' fractions (at least
        one each), the main task the rest."""
        rows = {n: max(1, round(f * num_envs)) for n, f in self.joint_fractions().items()}
        main = num_envs - sum(rows.values())
        if main < 1:
            raise OptionError("num_envs", num_envs, f"is too few for the tasks {self.joint}")
        return {self.task_name: main, **rows}

    @property
    def steps_per_update(self) -> int:
        """Environment steps per learner update: T * B."""
        return self.num_envs * self.unroll_length

    @property
    def task_name(self) -> str:
        """The registry name of the run's task."""
        return registry.entry_of(self.task).name

    @property
    def train_low_level(self) -> bool:
        """Whether the learner updates the low level (not when a loaded one is frozen)."""
        return self.low_level_from is None or not self.freeze_low_level


def config_to_dict(config: TrainConfig) -> dict[str, Any]:
    """JSON-able dict of the config tree, with the format version and the task's name."""
    d = dataclasses.asdict(config)
    d["task"] = {"name": config.task_name, **d["task"]}
    return {"version": CONFIG_VERSION, **d}


def _migrate_v1(d: dict[str, Any]) -> dict[str, Any]:
    """A version-1 config.json (no 'version') in version 2's form: the task's options were one
    dataclass for every task, and fields added later take the values those runs had."""
    d = dict(d)
    old = dict(d.get("task", {}))
    name = old.pop("name", "tracking")
    if name == "toy":
        d["task"] = {"name": "toy", "num_clips": old.get("toy_num_clips", 4)}
    else:
        # a run saved before the imitation teacher existed resumes without it, one saved before
        # the teacher had feedback resumes with the open-loop teacher
        teacher = {"teacher_lookahead": 1, "teacher_kp": 0.0, "teacher_kd": 0.0}
        teacher |= {k: old[k] for k in teacher if k in old}
        d["task"] = {
            "name": name,
            "data": old.get("dataset", "deepmimic"),
            "subset": old.get("subset"),
            "tracking": teacher,
        }
    d["vmpo"] = {"imitation_weight": 0.0, **d.get("vmpo", {})}
    if "eval_whole_clips" in d:
        d["task_evaluations"] = d.pop("eval_whole_clips")
    return d


def config_from_dict(d: dict[str, Any]) -> TrainConfig:
    """Inverse of `config_to_dict`, for configs of this and earlier versions. An unknown key is an
    error naming it; so is a field missing from a config of this version. Earlier versions miss
    fields added since: those take the values `_migrate_v1` gives (version 1), else their
    defaults."""
    d = dict(d)
    version = d.pop("version", 1)
    if not isinstance(version, int) or not 1 <= version <= CONFIG_VERSION:
        raise ValueError(
            f"config.json has format version {version!r}; this comic reads versions 1 to "
            f"{CONFIG_VERSION} (a newer comic wrote it?)"
        )
    if version == 1:
        d = _migrate_v1(d)
    if version < 6:  # saved before the KL guard: they ran without one
        d["vmpo"] = {"kl_guard": 0.0, **d.get("vmpo", {})}
    task = dict(d.pop("task", {}))
    entry = registry.get(task.pop("name", registry.DEFAULT_TASK))
    strict = version == CONFIG_VERSION  # earlier ones lack the fields added since: defaults
    options = _build(entry.config_type, task, strict, version)
    return _build(TrainConfig, {**d, "task": options}, strict, version, built=("task",))


def _build(
    cls: type, values: dict[str, Any], strict: bool, version: int, built: tuple[str, ...] = ()
) -> Any:
    """`cls(**values)`, nested dataclasses built from dicts and lists made tuples where the field
    is a tuple."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(values) - set(fields)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields in config: {sorted(unknown)}")
    missing = [n for n in fields if n not in values]
    if strict and missing:
        raise ValueError(
            f"config.json (format version {version}) lacks {cls.__name__} fields {missing}"
        )
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for k, v in values.items():
        hint = hints[k]
        if k in built:
            kwargs[k] = v
        elif dataclasses.is_dataclass(hint) and isinstance(v, dict):
            kwargs[k] = _build(hint, v, strict, version)  # type: ignore[arg-type]
        elif _is_tuple(hint) and isinstance(v, list):
            kwargs[k] = tuple(v)
        else:
            kwargs[k] = v
    return cls(**kwargs)


def _is_tuple(hint: Any) -> bool:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_is_tuple(a) for a in typing.get_args(hint))
    return origin is tuple or hint is tuple
