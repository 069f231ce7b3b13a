"""The options of `comic distill` (`DistillConfig`), beside the code that runs it
(`comic.experts.distill`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from comic.agents.networks import NetworkConfig
from comic.agents.vmpo import VMPOConfig
from comic.errors import OptionError


@dataclass(frozen=True)
class DistillConfig:
    """What `comic distill` learns from, the networks, the optimiser and the outputs."""

    experts: str = "experts/default"
    """The expert set (the --out of `comic plan`) whose rollouts are the labelled states."""
    run_dir: str = "runs/distill"
    """Where the run directory is written (config.json, distill.json, metrics.csv, checkpoints/)."""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """The architecture and sizes of the encoder and low level."""
    beta: float = VMPOConfig.beta
    """Weight of the KL of the encoder's z to N(0, I) (the paper's beta)."""
    loss: Literal["nll", "mse"] = "nll"
    """'nll': -log pi(a_expert | s, z), which fits the action std too (it shrinks toward the
    labels' spread); 'mse': the squared error of the policy's mode alone, the std left as
    initialised (the std head is not trained), so that RL fine-tuning (`comic train --init-from`)
    starts with the exploration of a fresh policy."""
    steps: int = 20_000
    """Gradient steps."""
    batch_size: int = 64
    """Sequences per gradient step."""
    sequence_length: int = 16
    """Consecutive labelled states per sequence (an LSTM low level unrolls over them)."""
    learning_rate: float = 3e-4
    """Adam's step size."""
    max_grad_norm: float = 10.0
    """Gradients are clipped to this global norm."""
    eval_every_steps: int = 5_000
    """Evaluate the mean policy on the tracking task and every clip from its first frame (0: only
    at the end)."""
    eval_envs: int = 32
    """Environments of the random-start evaluation."""
    log_every_steps: int = 100
    """Gradient steps per metrics.csv row."""
    checkpoint_minutes: float = 5.0
    """Minutes between checkpoints (and one at the end or on Ctrl-C)."""
    dagger_every_steps: int = 0
    """Every so many gradient steps, the policy's own states are added to the data, labelled by
    the expert (DAgger): the mean policy plus `--dagger-noise` runs each planned clip from its
    first frame in `--dagger-envs` environments, and each state it visits at step t gets the
    label clip(teacher + the plan's offset t), the expert at that state, with no search (0:
    the set's rollouts alone)."""
    dagger_envs: int = 8
    """Environments of each clip's DAgger rollouts."""
    dagger_labels: Literal["plan", "search"] = "plan"
    """Where DAgger's labels come from. 'plan': the expert at the policy's state, the teacher
    there plus the plan's offset of that step (no search; the offsets were found for the expert's
    own path). 'search': the set's search run again from the policy's states (every
    `--replan-every` steps until it falls, `--replan-steps` ahead, at most `--replan-most` per
    clip and round), each search's episode labelled by its clean actions: an expert that acts
    from states its plan never reached, at the cost of a search per state."""
    replan_clips: tuple[str, ...] = ()
    """With --dagger-labels search: the clips labelled by search (the others by their plan);
    empty: every planned clip."""
    replan_every: int = 6
    """With --dagger-labels search: steps of the policy's rollout between the states searched
    from."""
    replan_steps: int = 15
    """With --dagger-labels search: steps each search plans ahead from the policy's state."""
    replan_most: int = 16
    """With --dagger-labels search: searches per clip and round at most (drawn at random among
    the policy's states)."""
    dagger_noise: float = 0.1
    """Std of the noise added to the policy's actions in its DAgger rollouts."""
    clip_weights: tuple[str, ...] = ()
    """NAME=W ...: the sequences start at states of clip NAME W times as often as at others'
    (every clip 1 where not named): a larger share of the gradient steps for the long clips."""
    seed: int = 0
    """Seed of the parameters, the sequences drawn and z's noise."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        if self.loss not in ("nll", "mse"):
            raise OptionError("loss", self.loss, "must be 'nll' or 'mse'")
        clip_weights(self.clip_weights)
        if self.dagger_labels not in ("plan", "search"):
            raise OptionError("dagger_labels", self.dagger_labels, "must be 'plan' or 'search'")
        if self.dagger_every_steps < 0 or not self.dagger_noise >= 0:
            raise OptionError(
                "dagger_every_steps/dagger_noise",
                (self.dagger_every_steps, self.dagger_noise),
                "must be >= 0",
            )
        for name in ("steps", "batch_size", "sequence_length", "eval_envs", "log_every_steps",
                     "dagger_envs", "replan_every", "replan_steps", "replan_most"):  # fmt: skip
            if getattr(self, name) < 1:
                raise OptionError(name, getattr(self, name), "must be >= 1")
        for name in ("beta", "eval_every_steps", "seed"):
            if getattr(self, name) < 0:
                raise OptionError(name, getattr(self, name), "must be >= 0")
        for name in ("learning_rate", "max_grad_norm", "checkpoint_minutes"):
            if not getattr(self, name) > 0:
                raise OptionError(name, getattr(self, name), "must be > 0")


def clip_weights(items: tuple[str, ...]) -> dict[str, float]:
    """--clip-weights NAME=W ... as {NAME: W}; an `OptionError` for an item that is not NAME=W
    with W > 0."""
    out = {}
    for item in items:
        name, _, weight = item.partition("=")
        try:
            ok = bool(name) and float(weight) > 0
        except ValueError:
            ok = False
        if not ok:
            raise OptionError("clip_weights", item, "must be NAME=W with W > 0")
        out[name] = float(weight)
    return out
