"""`comic transfer`: reuse a skill space on a new task (paper section 3, "Transferring skills").

A thin face of `comic train`: `--skills RUN` is `--low-level-from RUN` with the low level frozen and
the network options of RUN (so its low level fits), and a fresh high level of the task learns by
V-MPO to output z. Baselines in the same command (`--baseline`):

- `scratch`: the whole policy, high level and low level, trained together from random weights on
  the task, V-MPO then acting on the raw action. This is the "policy in the raw action space of
  comparable size": it has exactly the parameters of the transfer policy (same architecture,
  `--skills` RUN's network options when given), so the comparison isolates what the learnt skills
  bring, with no second network family to tune;
- `untrained`: the high level over a frozen low level that was never trained. It is made by a
  one-update run of the task at learning rate 1e-9 in RUN_DIR/untrained_skills (its weights stay
  their random initialisation to within ~1e-9; its input statistics are those of the task's first
  batch), then loaded and frozen like trained skills.

Progress, checkpoints, `--resume`, Ctrl-C and actors on Ray (`--ray ADDRESS --actors K`) are
`comic train`'s; `comic eval RUN_DIR` evaluates the run like any other.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Literal

import tyro

from comic.agents.commands import peek, train_cli, train_command
from comic.agents.config import ClusterConfig, TrainConfig
from comic.agents.runs import open_source
from comic.errors import OptionError, RunExistsError, UserError

BASELINES = ("scratch", "untrained")
"""What `--baseline` may name (without it: the high level over the trained skills)."""
UNTRAINED_DIR = "untrained_skills"
"""Where, inside the run directory, the untrained baseline keeps its untrained low level."""
UNTRAINED_LEARNING_RATE = 1e-9
"""The learning rate of the untrained low level's single update (its weights stay random)."""

DESCRIPTION = """Reuse a skill space on a new task (paper section 3): a fresh high level learns by
V-MPO to drive the frozen low level of --skills RUN (a run of comic train or distill, one of its
checkpoint files, or 'pretrained'), or a baseline of the same size (--baseline scratch|untrained).

--task NAME picks the task (e.g. go_to_target, gaps, walls); its options are among those below.
--resume continues the run in --run-dir as saved. Progress, checkpoints and Ctrl-C are comic
train's."""

EXTRA = (
    (
        "skills",
        Annotated[
            str | None,
            tyro.conf.arg(
                help="The skills: a run directory, a checkpoint of one, or 'pretrained'."
            ),
        ],
        None,
    ),
    (
        "baseline",
        Annotated[
            Literal["scratch", "untrained"] | None,
            tyro.conf.arg(help="Train a baseline instead of the high level over the skills."),
        ],
        None,
    ),
)
"""The options `comic transfer` adds to `comic train`'s."""


def parse_transfer_args(argv: list[str]) -> tuple[TrainConfig, bool, str | None]:
    """The config, the resume flag and the baseline (None: trained skills) of `comic transfer`."""
    skills = peek(argv, "--skills")
    asks_help = "-h" in argv or "--help" in argv
    if peek(argv, "--task") is None and "--resume" not in argv and not asks_help:
        raise OptionError("task", None, "comic transfer needs a task (e.g. --task go_to_target)")
    overrides: dict = {}
    if skills is not None and "--resume" not in argv:
        try:
            saved = open_source(skills)[0].config
        except UserError as e:
            raise OptionError("skills", skills, f"not a run of comic train ({e})") from None
        overrides["network"] = saved.network
    command, config = train_command(
        argv, overrides, EXTRA, "comic transfer", DESCRIPTION, required_task="go_to_target"
    )
    skills, baseline = command.skills, command.baseline
    if command.resume:
        if skills is not None or baseline is not None:
            raise OptionError("resume", True, "continues a run as saved: no --skills or --baseline")
        return config, True, None
    if skills is None and baseline is None:
        raise OptionError(
            "skills", None, "comic transfer needs --skills RUN (a run of comic train)"
        )
    if baseline is None:
        if config.low_level_from is not None:
            raise OptionError(
                "low_level_from", config.low_level_from, "--skills RUN gives the low level"
            )
        config = dataclasses.replace(config, low_level_from=skills, freeze_low_level=True)
    elif config.low_level_from is not None:
        raise OptionError(
            "low_level_from", config.low_level_from, f"--baseline {baseline} trains without it"
        )
    return config, False, baseline


def make_untrained_skills(config: TrainConfig) -> Path:
    """RUN_DIR/untrained_skills: a run of `config`'s task and network whose low level is its
    random initialisation (one update at learning rate 1e-9, which fixes its input statistics from
    the task's first batch). Made once; returns its directory."""
    from comic.agents.train import train

    path = Path(config.run_dir) / UNTRAINED_DIR
    if (path / "config.json").exists():
        return path
    untrained = dataclasses.replace(
        config,
        vmpo=dataclasses.replace(config.vmpo, learning_rate=UNTRAINED_LEARNING_RATE),
        total_steps=1,
        seed=config.seed + 1,
        run_dir=str(path),
        eval_every_steps=0,
        eval_envs=1,
        task_evaluations=False,
        progress=False,
        low_level_from=None,
        cluster=ClusterConfig(),  # one update: in this process, even for a run on Ray
    )
    train(untrained)
    return path


def transfer_cli(argv: list[str]) -> None:
    """`comic transfer ARGV`: as `comic train`, over frozen skills (or a baseline)."""
    config, resume, baseline = parse_transfer_args(argv)
    if not resume and (Path(config.run_dir) / "config.json").exists():
        raise RunExistsError(
            f"--run-dir {config.run_dir}", "already holds a run: pass --resume or another --run-dir"
        )
    if baseline == "untrained":
        skills = make_untrained_skills(config)
        config = dataclasses.replace(config, low_level_from=str(skills), freeze_low_level=True)
    train_cli(argv, parsed=(config, resume), prog="comic transfer")
