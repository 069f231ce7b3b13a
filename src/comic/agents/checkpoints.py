"""A run directory: its config.json, its checkpoints, and reading them back.

    config.json        the TrainConfig (`comic.agents.config`)
    checkpoints/       step_<env steps>.pkl, written atomically, the newest `keep` kept

A checkpoint holds the learner state, the actor's RNG key, recurrent state and pending
observation, and each task (its `get_state()`, or the task pickled: simulator state and RNG), so
that a resumed run is the uninterrupted run, update for update.
"""

from __future__ import annotations

import json
import math
import os
import pickle
from pathlib import Path
from typing import Any

import jax

from comic.agents.config import TrainConfig, config_from_dict
from comic.tasks.types import BatchedTask


def atomic_write(path: Path, data: bytes) -> None:
    """Write `path` whole or not at all (a temporary file, then a rename)."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_checkpoint(run_dir: Path, payload: dict[str, Any], keep: int) -> Path:
    """Write checkpoints/step_<env_steps>.pkl atomically and delete all but the newest `keep`."""
    ckpt_dir = Path(run_dir) / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    path = ckpt_dir / f"step_{payload['env_steps']:012d}.pkl"
    atomic_write(path, pickle.dumps(jax.device_get(payload), protocol=pickle.HIGHEST_PROTOCOL))
    for old in sorted(ckpt_dir.glob("step_*.pkl"))[:-keep]:
        old.unlink()
    return path


def task_snapshot(task: BatchedTask) -> tuple[str, Any]:
    """What a checkpoint keeps of the task: ('state', task.get_state()) if the task offers
    get_state/set_state, else ('pickle', bytes) if it pickles, else ('none', None)."""
    if hasattr(task, "get_state") and hasattr(task, "set_state"):
        return ("state", task.get_state())
    try:
        return ("pickle", pickle.dumps(task, protocol=pickle.HIGHEST_PROTOCOL))
    except (TypeError, AttributeError, pickle.PicklingError):
        return ("none", None)


def restore_task(task: BatchedTask, snapshot: tuple[str, Any]) -> BatchedTask:
    """The task as `task_snapshot` saw it (for 'none', `task` unchanged: the caller resets it)."""
    kind, data = snapshot
    if kind == "state":
        task.set_state(data)  # type: ignore[attr-defined]
        return task
    if kind == "pickle":
        return pickle.loads(data)
    return task


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The newest checkpoint of a run, or None."""
    found = sorted((Path(run_dir) / "checkpoints").glob("step_*.pkl"))
    return found[-1] if found else None


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by `save_checkpoint` (a pickle: load only your own runs)."""
    with open(path, "rb") as f:
        return pickle.load(f)


def run_config(run_dir: str | Path) -> TrainConfig:
    """The config saved in the run directory `run_dir` (its config.json)."""
    cfg_path = Path(run_dir) / "config.json"
    if not cfg_path.exists():
        raise FileNotFoundError(f"{run_dir}: no config.json, not a comic run directory")
    return config_from_dict(json.loads(cfg_path.read_text()))


def load_run(
    run_dir: str | Path, checkpoint: str | Path | None = None
) -> tuple[TrainConfig, dict[str, Any]]:
    """The config of the run in `run_dir` and its newest (or the given) checkpoint."""
    run_dir = Path(run_dir)
    config = run_config(run_dir)
    path = Path(checkpoint) if checkpoint is not None else latest_checkpoint(run_dir)
    if path is None or not path.exists():
        raise FileNotFoundError(f"{path or run_dir}: no checkpoint to load")
    return config, load_checkpoint(path)


def json_safe(d: dict[str, Any]) -> dict[str, Any]:
    """NaN and infinities as null, so the output is strict JSON."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}
