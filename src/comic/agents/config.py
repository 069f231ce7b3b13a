"""Configuration of skill learning by tracking (paper sections 3 and 5): one frozen tree of dataclasses.

`TrainConfig` composes the task, the networks (`NetworkConfig`) and the learner (`VMPOConfig`); it
is saved as `config.json` in the run directory and read back by `config_from_dict`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from comic.agents.networks import NetworkConfig
from comic.agents.vmpo import VMPOConfig
from comic.tasks.tracking import TrackingConfig

TaskName = Literal["tracking", "toy"]


@dataclass(frozen=True)
class TaskConfig:
    """Which task to train on, and its data."""

    name: TaskName = "tracking"
    """'tracking' (the humanoid mocap tracking task) or 'toy' (the point-mass task of `comic.tasks.toy`)."""
    dataset: str = "deepmimic"
    """A bundled data set name ('deepmimic') or a path to a clip file (e.g. dm_control's cmu_2020 HDF5)."""
    subset: str | None = None
    """Clip subset of the data set (e.g. 'walk_tiny', 'locomotion_small'); None takes all clips."""
    toy_num_clips: int = 4
    """Number of reference circles of the toy task."""
    teacher_lookahead: int = TrackingConfig.teacher_lookahead
    """The imitation teacher's target frame, control steps ahead (`TrackingConfig`)."""
    teacher_kp: float = TrackingConfig.teacher_kp
    """The teacher's feedback on the joint angle error (`TrackingConfig`; 0 with kd 0: open loop)."""
    teacher_kd: float = TrackingConfig.teacher_kd
    """The teacher's feedback on the joint speed error (`TrackingConfig`)."""

    def __post_init__(self) -> None:
        if self.name not in ("tracking", "toy"):
            raise ValueError(f"task name must be 'tracking' or 'toy', got {self.name!r}")
        if not self.dataset:
            raise ValueError("dataset must name a bundled data set or a file")
        if self.toy_num_clips < 1:
            raise ValueError(f"toy_num_clips must be >= 1, got {self.toy_num_clips}")


@dataclass(frozen=True)
class TrainConfig:
    """A training run: task, networks, learner, actor batch, schedule and outputs."""

    task: TaskConfig = field(default_factory=TaskConfig)
    """The task and its data."""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """Architecture (mlp, lstm, mixture, product), latent size D and size preset."""
    vmpo: VMPOConfig = field(default_factory=VMPOConfig)
    """V-MPO hyperparameters, beta included."""
    num_envs: int = 64
    """B, environments stepped together by the actor."""
    unroll_length: int = 8
    """T, steps per environment in each learner batch [T, B]. Short unrolls mean more learner steps
    (and target syncs) per environment step at the same cost per step: on the deepmimic data, 10
    minutes on one core reached the training episode length that T = 32 reached in 20."""
    total_steps: int = 10_000_000
    """Environment steps to train for (all environments together)."""
    seed: int = 0
    """Seed of parameters, actor noise and environment resets: the same seed gives the same run."""
    run_dir: str = "runs/comic"
    """Directory for config.json, metrics.csv, tb/ and checkpoints/."""
    eval_every_steps: int = 500_000
    """Environment steps between evaluations of the mean policy (0 disables periodic evaluation)."""
    eval_envs: int = 32
    """Environments (one episode each) per evaluation."""
    eval_whole_clips: bool = True
    """Each evaluation also tracks every clip once from its first frame (tracking task), logged as
    eval/clip/...: there the normalised episode length is the fraction of the whole clips tracked.
    (From random starts, as in training, even an untrained policy scores about 0.5.)"""
    log_every_updates: int = 10
    """Learner updates between rows of metrics.csv."""
    checkpoint_minutes: float = 5.0
    """Wall-clock minutes between checkpoints (one is always written at the end)."""
    keep_checkpoints: int = 3
    """Most recent checkpoints kept on disk."""
    progress: bool = True
    """Show a progress bar on stderr."""

    def __post_init__(self) -> None:
        for name in (
            "num_envs",
            "unroll_length",
            "total_steps",
            "eval_envs",
            "log_every_updates",
            "keep_checkpoints",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.eval_every_steps < 0:
            raise ValueError(f"eval_every_steps must be >= 0, got {self.eval_every_steps}")
        if self.checkpoint_minutes <= 0:
            raise ValueError(f"checkpoint_minutes must be > 0, got {self.checkpoint_minutes}")
        if self.vmpo.top_k_fraction * self.num_envs * self.unroll_length < 1:
            raise ValueError(
                "top_k_fraction * num_envs * unroll_length must keep at least one sample"
            )
        if not self.run_dir:
            raise ValueError("run_dir must be set")

    @property
    def steps_per_update(self) -> int:
        """Environment steps per learner update: T * B."""
        return self.num_envs * self.unroll_length


def config_to_dict(config: TrainConfig) -> dict[str, Any]:
    """JSON-able dict of the config tree."""
    return dataclasses.asdict(config)


ADDED_FIELDS: dict[str, dict[str, Any]] = {
    "vmpo": {"imitation_weight": 0.0},
    "task": {"teacher_lookahead": 1, "teacher_kp": 0.0, "teacher_kd": 0.0},
}
"""Fields added after runs were first saved, with the value those runs had where their new default
differs: a run saved before the imitation teacher existed resumes without it, one saved before the
teacher had feedback resumes with the open-loop teacher."""


def config_from_dict(d: dict[str, Any]) -> TrainConfig:
    """Inverse of `config_to_dict`; unknown keys are an error (naming the key); fields missing
    from an older run's dict take their `ADDED_FIELDS` value, else their default."""
    d = {k: ({**ADDED_FIELDS[k], **v} if k in ADDED_FIELDS else v) for k, v in d.items()}

    def build(cls: type, values: dict[str, Any]) -> Any:
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(values) - set(names)
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields in config: {sorted(unknown)}")
        kwargs = {}
        for k, v in values.items():
            sub = (
                {"task": TaskConfig, "network": NetworkConfig, "vmpo": VMPOConfig}.get(k)
                if cls is TrainConfig
                else None
            )
            kwargs[k] = build(sub, v) if sub is not None else v
        return cls(**kwargs)

    return build(TrainConfig, d)
