"""Trained skills shipped in the package: the name `pretrained`, accepted wherever a run is (the
run room, `comic.agents.runs`, resolves it).

`comic/skills/pretrained/` is a run directory of its own kind: its config.json, one checkpoint
holding the learned parameters and observation statistics only (no optimiser state: it can be
evaluated, rendered, viewed and transferred from, not resumed), and skills.json, which records how
it was made (command, commit, data, env steps, hours) and the figures it reached, among them a
short check that the test suite recomputes on every commit (`check_figures`).

`comic skills export RUN` makes such a directory from a run of `comic train`
(`export_skills`); `comic skills show` prints skills.json.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from comic.agents.checkpoints import strip_checkpoint
from comic.agents.runs import PRETRAINED, open_run, resolve
from comic.errors import RunError, UserError, check_output_dir

INFO = "skills.json"

LOOPED_DATA = "deepmimic_loops"
"""The bundled set with the looped walk and run; skills trained on it are also evaluated on the
15 clips alone (`DEFAULT_DATA`)."""

CHECK_CLIPS = ("deepmimic_walk", "deepmimic_run", "deepmimic_kick", "deepmimic_crawl")
CHECK_STEPS = 40
"""The check the test suite repeats: the mean policy on these clips from their first frame for at
most this many control steps (about a second and a quarter)."""


def info(run: str | Path = PRETRAINED) -> dict[str, Any]:
    """skills.json of shipped skills (how they were made, what they reach)."""
    path = resolve(run) / INFO
    if not path.is_file():
        if _moved_aside(path.parent).is_dir() and not path.parent.exists():
            raise UserError(
                path.parent, f"an export into it was stopped: its skills are in "
                f"{_moved_aside(path.parent)}; `comic skills export` puts them back"
            )  # fmt: skip
        raise UserError(path, "no skills.json: not a directory written by `comic skills export`")
    return json.loads(path.read_text())


def check_figures(
    run: str | Path, clips: tuple[str, ...] = CHECK_CLIPS, steps: int = CHECK_STEPS
) -> dict[str, float]:
    """The mean policy of `run` on `clips` from their first frames, at most `steps` steps each:
    the mean of the steps survived over `steps`, the reward per step, and each clip's steps."""
    import numpy as np

    from comic.viz.rollouts import rollout_clips

    rollouts = rollout_clips(run, clips, max_steps=steps)
    survived = np.array([len(r.reward) for r in rollouts])
    rewards = np.concatenate([r.reward for r in rollouts])
    out = {"survived": float(survived.mean() / steps), "reward_per_step": float(rewards.mean())}
    for r in rollouts:
        out[f"{r.clip}/steps"] = float(len(r.reward))
    return out


def check_clips(run: str | Path) -> tuple[str, ...]:
    """`CHECK_CLIPS` where the run's data holds them all, else its first four usable clips."""
    task = open_run(run).tracking_task()
    names = tuple(task.library.names[c] for c in task.usable_clips)
    return CHECK_CLIPS if set(CHECK_CLIPS) <= set(names) else names[:4]


# ---------------------------------------------------------------------------------------------
# Making a shipped directory.
# ---------------------------------------------------------------------------------------------


def _commit() -> str:
    """The commit of this checkout (its short hash), or 'unknown' outside a git checkout."""
    root = Path(__file__).resolve().parents[3]
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"],
            capture_output=True, text=True, check=True,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head


def _moved_aside(out: Path) -> Path:
    """Where an export keeps the skills it replaces in `out` while it moves the new ones in."""
    return out.with_name(f".{out.name}.old")


def _writing(out: Path, pid: int | str = "*") -> str:
    """The name pattern of the directories process `pid` writes new skills for `out` in."""
    return f".{out.name}.{pid}.*.tmp"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's
        return True
    return True


def recover_export(out: Path) -> None:
    """Put right what an export into `out` that was killed (kill -9, a power cut) left beside
    it, saying so: its old skills, moved aside, back where no new ones took their place (else
    deleted), and the directories a process no longer alive was writing them in deleted."""
    old = _moved_aside(out)
    if old.is_dir() and not out.exists():
        os.replace(old, out)
        print(f"note: put back {out}, which an interrupted export had moved aside", file=sys.stderr)
    elif old.is_dir():
        shutil.rmtree(old)
        print(f"note: deleted {old}, the skills an interrupted export replaced", file=sys.stderr)
    for tmp in sorted(out.parent.glob(_writing(out))) if out.parent.is_dir() else ():
        pid = tmp.name.removeprefix(f".{out.name}.").split(".")[0]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(tmp, ignore_errors=True)
            print(f"note: deleted {tmp}, left by an interrupted export", file=sys.stderr)


def _not_exported(out: Path) -> list[str]:
    """What directory `out` holds besides an export's own files (skills.json, config.json and
    checkpoint files in checkpoints/), as paths relative to it."""
    from comic.agents.checkpoints import SUFFIX

    others: list[str] = []
    for path in sorted(out.rglob("*")):
        rel = path.relative_to(out)
        if rel.parts in ((INFO,), ("config.json",), ("checkpoints",)):
            continue
        if len(rel.parts) == 2 and rel.parts[0] == "checkpoints" and path.is_file():
            if path.name.startswith("step_") and path.name.endswith(SUFFIX):
                continue
        if not any(str(rel).startswith(f"{o}/") for o in others):
            others.append(str(rel))
    return others


def export_skills(
    run: str | Path,
    out: str | Path,
    command: str,
    checkpoint: str | Path | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Write shipped skills made from run `run` (its newest or the given checkpoint) to `out`:
    config.json, checkpoints/step_N.msgpack (parameters and statistics only) and skills.json with
    `command`, this checkout's commit, the data, the run's figures per clip and `check_figures`."""
    out = Path(out)
    check_output_dir(out, "--out")  # a file, or a directory nothing can be written in
    recover_export(out)
    if Path(run).is_dir():  # a live run's newest checkpoint is a moving target
        from comic.agents.checkpoints import check_not_held

        check_not_held(Path(run), "skills export")
    source = open_run(run)
    config, ck = source.config, source.checkpoint(checkpoint)
    if config.task_name != "tracking":
        raise RunError(run, f"a {config.task_name} run: shipped skills come from a tracking run")
    if out.exists():
        if not overwrite:
            raise RunError(out, "exists: pass --overwrite to replace it")
        if not (out / INFO).is_file():
            # --overwrite replaces shipped skills, never a run or a directory that holds others
            raise RunError(out, f"has no {INFO}: --overwrite replaces only exported skills")
        others = _not_exported(out)
        if others:
            raise RunError(out, f"holds {', '.join(others[:3])}{' ...' if len(others) > 3 else ''}, "
                           "which no export writes: --overwrite replaces only exported skills "
                           "(move them out, or export elsewhere)")  # fmt: skip
    # everything is written beside `out` first and moved into place at the end, so a stop or an
    # error leaves the old skills whole
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        prefix, suffix = _writing(out, os.getpid()).split("*")
        new = Path(tempfile.mkdtemp(prefix=prefix, suffix=suffix, dir=out.parent))
        umask = os.umask(0)
        os.umask(umask)
        new.chmod(0o777 & ~umask)  # mkdtemp's 0700 would make the skills private to their writer
    except OSError as e:
        raise UserError(f"--out {out}", f"cannot write there ({e.strerror or e})") from None
    old = _moved_aside(out)
    try:
        record = _write_skills(new, config, ck, Path(run), command)
        shutil.rmtree(old, ignore_errors=True)
        if out.exists():
            os.replace(out, old)
        os.replace(new, out)
        shutil.rmtree(old, ignore_errors=True)
    except OSError as e:  # a full disk: the old skills, if any, stay as they were
        if old.exists() and not out.exists():
            os.replace(old, out)
        raise UserError(f"--out {out}", f"cannot write the skills ({e.strerror or e})") from None
    finally:
        shutil.rmtree(new, ignore_errors=True)
    return record


def _write_skills(out: Path, config: Any, ck: dict, run: Path, command: str) -> dict[str, Any]:
    """The files of shipped skills made from a run's config and checkpoint, into `out`."""
    from comic.agents.checkpoints import SUFFIX, write_checkpoint_file
    from comic.agents.config import config_to_dict
    from comic.agents.runs import evaluate
    from comic.mocap.data import DEFAULT_DATA
    from comic.tasks import tracking_entry

    (out / "checkpoints").mkdir(parents=True)
    saved = dataclasses.replace(config, run_dir=PRETRAINED)
    (out / "config.json").write_text(json.dumps(config_to_dict(saved), indent=2) + "\n")
    write_checkpoint_file(
        out / "checkpoints" / f"step_{int(ck['env_steps']):012d}{SUFFIX}", strip_checkpoint(ck)
    )
    figures = evaluate(out, per_clip=True)
    if config.task.data == LOOPED_DATA:  # also the 15 clips alone, which the goal is set on
        alone = dataclasses.replace(config.task, data=DEFAULT_DATA)
        clips_alone = evaluate(out, task=tracking_entry.build(alone, config.eval_envs))
        figures |= {f"{DEFAULT_DATA}/{k}": v for k, v in clips_alone.items() if k != "env_steps"}
    wall = _run_hours(run, int(ck["env_steps"]))
    made = {
        "command": command,
        "commit": _commit(),
        "data": config.task.data,
        "env_steps": int(ck["env_steps"]),
        "hours": wall,
    }
    clips = check_clips(out)
    check = {"clips": list(clips), "steps": CHECK_STEPS, "figures": check_figures(out, clips)}
    record = {"made_by": made, "figures": figures, "check": check}
    (out / INFO).write_text(json.dumps(record, indent=2) + "\n")
    return record


def _run_hours(run: Path, env_steps: int) -> float | None:
    """Wall-clock hours of the run up to `env_steps`, from the wall_s of its metrics.csv's last
    row at or before them (a `comic distill` run: its last row; None if unknown)."""
    import csv

    path = run / "metrics.csv"
    if not path.is_file():
        return None
    last = None
    with open(path) as f:
        for row in csv.DictReader(f):
            # a distillation's rows count gradient steps, no env steps: all of them count
            if row.get("wall_s") and int(row.get("env_steps") or 0) <= env_steps:
                last = row["wall_s"]
    return None if last is None else round(float(last) / 3600, 2)
