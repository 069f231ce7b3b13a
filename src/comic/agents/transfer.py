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

from comic.agents.checkpoints import run_config
from comic.agents.commands import _pop, parse_train_args, train_cli
from comic.agents.config import ClusterConfig, TrainConfig
from comic.errors import UserError
from comic.skills import resolve_run

BASELINES = ("scratch", "untrained")
"""What `--baseline` may name (without it: the high level over the trained skills)."""
UNTRAINED_DIR = "untrained_skills"
"""Where, inside the run directory, the untrained baseline keeps its untrained low level."""
UNTRAINED_LEARNING_RATE = 1e-9
"""The learning rate of the untrained low level's single update (its weights stay random)."""


def parse_transfer_args(argv: list[str]) -> tuple[TrainConfig, bool, str | None]:
    """The config, the resume flag and the baseline (None: trained skills) of `comic transfer`."""
    argv = list(argv)
    skills = _pop(argv, "--skills", True)
    baseline = _pop(argv, "--baseline", True)
    if "--resume" in argv:
        if skills is not None or baseline is not None:
            raise SystemExit("error: --resume continues a run as saved: no --skills or --baseline")
        config, resume = parse_train_args(argv)
        return config, resume, None
    if baseline is not None and baseline not in BASELINES:
        raise SystemExit(
            f"error: --baseline must be one of {', '.join(BASELINES)}, got {baseline!r}"
        )
    if "--task" not in argv and not any(a.startswith("--task=") for a in argv):
        raise SystemExit("error: comic transfer needs --task NAME (e.g. go_to_target)")
    if skills is None and baseline is None:
        raise SystemExit("error: comic transfer needs --skills RUN (a run of comic train)")
    overrides: dict = {}
    if skills is not None:
        try:
            source = resolve_run(str(skills))
            if not source.exists():
                raise FileNotFoundError("no such file or directory")
            saved = run_config(source if source.is_dir() else source.parent.parent)
        except (FileNotFoundError, UserError) as e:
            raise SystemExit(f"error: --skills {skills}: not a run of comic train ({e})") from None
        overrides["network"] = saved.network
        if baseline is None:
            overrides |= {"low_level_from": str(skills), "freeze_low_level": True}
    config, resume = parse_train_args(argv, overrides)
    if baseline is None and config.low_level_from != str(skills):
        raise SystemExit("error: --skills RUN gives the low level: no --low-level-from")
    if baseline is not None and config.low_level_from is not None:
        raise SystemExit(f"error: --baseline {baseline} trains without --low-level-from")
    return config, resume, baseline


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
        raise SystemExit(
            f"error: {config.run_dir} already holds a run: pass --resume or another --run-dir"
        )
    if baseline == "untrained":
        skills = make_untrained_skills(config)
        config = dataclasses.replace(config, low_level_from=str(skills), freeze_low_level=True)
    train_cli(argv, parsed=(config, resume), prog="comic transfer")
