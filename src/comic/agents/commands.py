"""`comic train` and `comic eval`: the command-line faces of `train` and `evaluate`.

`comic train`'s options are generated from `TrainConfig` and the task's options dataclass (tyro,
prefixes left out: `--beta`, `--latent-size`, `--teacher-kp`, ...), so each default is declared
once, in its dataclass. Two options are read before the rest: `--task NAME` picks the task (and so
the options that follow), `--resume` continues the run in `--run-dir` from its newest checkpoint,
with its saved config as the defaults (only `--steps` and the other run-control fields may change).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from tyro.conf import OmitArgPrefixes, Positional

from comic.agents.checkpoints import json_safe, latest_checkpoint, run_config
from comic.agents.config import TrainConfig
from comic.agents.evaluation import evaluate
from comic.errors import OptionError, Stopped, runnable
from comic.tasks import registry

DESCRIPTION = """Learn a skill space by V-MPO (paper section 3): by default, by tracking motion capture.

--task NAME picks the task ({tasks}; default {default}); its options are among those below.
--resume continues the run in --run-dir from its newest checkpoint, as if never stopped.
Ctrl-C (or SIGTERM) stops after the current update and writes a checkpoint; a second Ctrl-C stops
at once."""


def _pop(argv: list[str], option: str, has_value: bool) -> str | bool | None:
    """Remove `option` (and its value) from argv; its value, True for a flag, None if absent."""
    for i, a in enumerate(argv):
        if a == option:
            if not has_value:
                del argv[i]
                return True
            if i + 1 >= len(argv):
                raise SystemExit(f"error: {option} needs a value")
            value = argv[i + 1]
            del argv[i : i + 2]
            return value
        if has_value and a.startswith(option + "="):
            del argv[i]
            return a.split("=", 1)[1]
    return None


def _peek(argv: list[str], option: str) -> str | None:
    return _pop(list(argv), option, True)  # type: ignore[return-value]


def parse_train_args(
    argv: list[str], overrides: dict[str, Any] | None = None
) -> tuple[TrainConfig, bool]:
    """The config and the resume flag of `comic train ARGV`; `overrides` replace TrainConfig's
    defaults for a new run (`comic transfer`: the skills' network and low level)."""
    import tyro

    argv = list(argv)
    resume = bool(_pop(argv, "--resume", False))
    name = _pop(argv, "--task", True)
    run_dir = str(_peek(argv, "--run-dir") or TrainConfig.__dataclass_fields__["run_dir"].default)
    if resume and (Path(run_dir) / "config.json").exists():
        default: TrainConfig = dataclasses.replace(run_config(run_dir), run_dir=str(run_dir))
        if name is not None and name != default.task_name:
            raise SystemExit(
                f"error: --task {name}: the run in {run_dir} is a {default.task_name!r} run"
            )
    else:
        entry = registry.get(str(name or registry.DEFAULT_TASK))
        default = TrainConfig(task=entry.config_type(), **(overrides or {}))
    entry = registry.entry_of(default.task)
    description = DESCRIPTION.format(
        tasks=", ".join(registry.names()), default=registry.DEFAULT_TASK
    )
    config: TrainConfig = tyro.cli(
        OmitArgPrefixes[TrainConfig[entry.config_type]],  # type: ignore[name-defined,misc]
        default=default,
        args=argv,
        prog="comic train",
        description=description,
    )
    if not entry.teacher and config.vmpo.imitation_weight > 0:
        # the task observes no teacher: say so in the saved config rather than keep a dead weight
        config = dataclasses.replace(
            config, vmpo=dataclasses.replace(config.vmpo, imitation_weight=0.0)
        )
    return config, resume


def train_cli(
    argv: list[str],
    parsed: tuple[TrainConfig, bool] | None = None,
    prog: str = "comic train",
) -> None:
    """`comic train ARGV`: train, print the final evaluation as JSON; on Ctrl-C, say how to resume.
    `parsed` (config, resume) replaces what ARGV gives (`comic transfer` parses its own)."""
    from comic.agents.train import Interrupted, train

    config, resume = parse_train_args(argv) if parsed is None else parsed
    resume_cmd = runnable(f"{prog} --run-dir {config.run_dir} --resume")
    try:
        summary = train(config, resume=resume)
    except Interrupted as e:
        raise Stopped(f"stopped; checkpoint: {e.checkpoint}; continue with: {resume_cmd}") from None
    except KeyboardInterrupt:
        newest = latest_checkpoint(Path(config.run_dir))
        if newest is None:
            raise Stopped("interrupted before the run saved a checkpoint") from None
        raise Stopped(
            f"interrupted; newest checkpoint: {newest}; continue with: {resume_cmd}"
        ) from None
    print(json.dumps(json_safe(summary)))


def eval_cli(
    run: Positional[str],
    checkpoint: str | None = None,
    num_envs: int | None = None,
    seed: int = 12345,
    per_clip: bool = True,
    hold_start_pose: bool | None = None,
) -> None:
    """Evaluate a run's mean policy; the last line printed is a JSON object of the figures.

    Args:
      run: the run directory.
      checkpoint: a checkpoint file of the run (default: the newest).
      num_envs: evaluation environments, one episode each (default: the run's eval_envs).
      seed: seed of the evaluation episodes' starts.
      per_clip: also each clip's tracked fraction and reward per step from its first frame
        (the task's fixed evaluations, environment by environment: clip/<name>/...).
      hold_start_pose: evaluate with the walker's start activations holding the start pose
        (True) or at zero, as dm_control (False), whatever the run trained with (default: as it
        trained).
    """
    if num_envs is not None and num_envs < 1:
        raise OptionError("num_envs", num_envs, "must be >= 1")
    out = evaluate(
        run,
        checkpoint=checkpoint,
        num_envs=num_envs,
        seed=seed,
        per_clip=per_clip,
        hold_start_pose=hold_start_pose,
    )
    for k, v in out.items():
        print(f"{k:32s} {v:.4f}")
    print(json.dumps(json_safe(out)))
