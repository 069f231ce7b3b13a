"""`comic train` and `comic eval`: the command-line faces of `train` and `evaluate`.

`comic train`'s options are generated from `TrainConfig` and the task's options dataclass (tyro,
prefixes left out: `--beta`, `--latent-size`, `--teacher-kp`, ...), so each default is declared
once, in its dataclass. `--task NAME` is a typed choice, and it picks the options that follow, so
it is looked at before tyro parses the whole line (as are `--resume` and `--run-dir`: a resumed
run's saved config gives the defaults, and only `--steps` and the other run-control fields may
change). `comic transfer` adds its options to the same command (`train_command`).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro
from tyro.conf import FlagCreatePairsOff, OmitArgPrefixes, Positional

from comic.agents.checkpoints import json_safe, latest_checkpoint, run_config
from comic.agents.config import TrainConfig
from comic.agents.runs import evaluate, headlines
from comic.errors import OptionError, Stopped, runnable
from comic.tasks import registry

DESCRIPTION = """Learn a skill space by V-MPO (paper section 3): by default, by tracking motion capture.

--task NAME picks the task ({tasks}; default {default}); its options are among those below.
--resume continues the run in --run-dir from its newest checkpoint, as if never stopped.
Ctrl-C (or SIGTERM) stops after the current update and writes a checkpoint; a second Ctrl-C stops
at once."""

TaskName = Literal[registry.names()]  # type: ignore[misc,valid-type]


def peek(argv: list[str], option: str) -> str | None:
    """The value of `option` in argv (its last `--option VALUE` or `--option=VALUE`), or None."""
    value = None
    for i, a in enumerate(argv):
        if a == option and i + 1 < len(argv):
            value = argv[i + 1]
        elif a.startswith(option + "="):
            value = a.split("=", 1)[1]
    return value


def train_command(
    argv: list[str],
    overrides: dict[str, Any] | None = None,
    extra: tuple[tuple[str, Any, Any], ...] = (),
    prog: str = "comic train",
    description: str | None = None,
    required_task: str | None = None,
) -> tuple[Any, TrainConfig]:
    """The parsed command line of `comic train ARGV` (fields `task`, `resume`, `config` and the
    `extra` ones, each (name, annotated type, default)) and its config. `overrides` replace
    TrainConfig's defaults for a new run (`comic transfer`: the skills' network). With
    `required_task`, a new run must name its --task, and the options shown without one are that
    task's."""
    resume = "--resume" in argv
    name = peek(argv, "--task")
    run_dir = str(peek(argv, "--run-dir") or TrainConfig.__dataclass_fields__["run_dir"].default)
    if resume and (Path(run_dir) / "config.json").exists():
        default: TrainConfig = dataclasses.replace(run_config(run_dir), run_dir=run_dir)
        if name is not None and name != default.task_name:
            raise OptionError("task", name, f"the run in {run_dir} is a {default.task_name!r} run")
    else:  # an unknown --task NAME: tyro refuses it, naming the choices
        shown = name or required_task or registry.DEFAULT_TASK
        entry = registry.find(shown) or registry.get(registry.DEFAULT_TASK)
        default = TrainConfig(task=entry.config_type(), **(overrides or {}))
    config_type: Any = TrainConfig[registry.entry_of(default.task).config_type]  # type: ignore[misc,name-defined]
    command_type: Any = dataclasses.make_dataclass(
        "TrainCommand",
        [
            ("config", OmitArgPrefixes[config_type], dataclasses.field(default=default)),  # type: ignore[misc,valid-type]
            (
                "task",
                Annotated[TaskName, tyro.conf.arg(help="The task; its options are among these.")],
                dataclasses.field(
                    default=tyro.MISSING if required_task and not resume else default.task_name
                ),
            ),
            (
                "resume",
                Annotated[
                    bool,
                    FlagCreatePairsOff,
                    tyro.conf.arg(help="Continue the run in --run-dir from its newest checkpoint."),
                ],
                dataclasses.field(default=False),
            ),
            *((n, t, dataclasses.field(default=d)) for n, t, d in extra),
        ],
    )
    if description is None:
        tasks = ", ".join(registry.names())
        description = DESCRIPTION.format(tasks=tasks, default=registry.DEFAULT_TASK)
    command: Any = tyro.cli(command_type, args=argv, prog=prog, description=description)
    config: TrainConfig = command.config
    entry = registry.entry_of(config.task)
    if not entry.teacher and config.vmpo.imitation_weight > 0:
        # the task observes no teacher: say so in the saved config rather than keep a dead weight
        config = dataclasses.replace(
            config, vmpo=dataclasses.replace(config.vmpo, imitation_weight=0.0)
        )
    return command, config


def parse_train_args(
    argv: list[str], overrides: dict[str, Any] | None = None
) -> tuple[TrainConfig, bool]:
    """The config and the resume flag of `comic train ARGV` (`train_command`)."""
    command, config = train_command(argv, overrides)
    return config, command.resume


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
    """Evaluate a run's mean policy; the last line printed is a JSON object of the figures, the
    lines before it a tracking run's headline (its clips' and its loops' whole-clip figures).

    Args:
      run: the run directory.
      checkpoint: a checkpoint file of the run (default: the newest).
      num_envs: evaluation environments, one episode each (default: the run's eval_envs).
      seed: seed of the evaluation episodes' starts.
      per_clip: also each clip's tracked fraction and reward per step from its first frame
        (the task's fixed evaluations, environment by environment: clip/<name>/...), and the
        headline before the JSON line: the clips' whole-clip figures and, on their own line,
        the loops' (clip/group/...: '15 clips: tracked 0.853, reward per step 0.378').
      hold_start_pose: evaluate with the walker's start activations holding the start pose
        (True) or at zero, as dm_control (False), whatever the run trained with (default: as it
        trained).
    """
    from comic.agents.config import MAX_ENVS

    if num_envs is not None and num_envs > MAX_ENVS:  # (< 1: the evaluation's own check)
        raise OptionError("num_envs", num_envs, f"must be at most {MAX_ENVS}")
    # on stdout, where the figures follow: stderr stays one line where the run cannot be read
    print(f"evaluating the mean policy of {run}, on each of its tasks and their fixed "
          "evaluations (a tracking run: every clip from its first frame)...", flush=True)  # fmt: skip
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
    for line in headlines(out):
        print(line)
    print(json.dumps(json_safe(out)))
