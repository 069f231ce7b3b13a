"""Helpers for oracle tests of walker tasks against dm_control's locomotion tasks."""

from __future__ import annotations

import numpy as np

from comic.tasks.walker import PROPRIOCEPTION, WalkerTask

TOL = 1e-6


def proprio_layout(task: WalkerTask) -> dict[str, slice]:
    """Observable name -> its slice of the task's 'proprio' group."""
    out, at = {}, 0
    for name in task.config.proprio:
        size = PROPRIOCEPTION[name].size(task.tm)
        out[name] = slice(at, at + size)
        at += size
    return out


def record(errs: dict, key: str, value) -> None:
    errs[key] = max(errs.get(key, 0.0), float(value))


def compare_walker_obs(
    proprio_row: np.ndarray,
    dm_obs: dict,
    layout: dict[str, slice],
    errs: dict,
    task_keys: tuple[str, ...] = (),
) -> None:
    """Record |ours - dm_control| of each of dm_control's walker observables; every non-empty one
    must be in our 'proprio' or be one of `task_keys` (the caller compares those)."""
    for key, value in dm_obs.items():
        theirs = np.asarray(value, dtype=np.float64).ravel()
        if key in task_keys or theirs.size == 0:
            continue
        name = key.removeprefix("walker/")
        assert name in layout, f"dm_control observes {key}, ours does not"
        ours = proprio_row[layout[name]]
        assert ours.shape == theirs.shape, f"{name}: shape {ours.shape} vs {theirs.shape}"
        record(errs, name, np.max(np.abs(ours - theirs), initial=0.0))


def assert_close(errs: dict) -> None:
    worst = max(errs, key=errs.get)
    print(
        f"max errors (worst {worst} {errs[worst]:.2e}):", {k: f"{v:.1e}" for k, v in errs.items()}
    )
    bad = {k: v for k, v in errs.items() if not v <= TOL}
    assert not bad, f"differ from dm_control by more than {TOL}: {bad}"


def oracle_actions(
    rng: np.random.Generator, hold: np.ndarray, noise: float | None, num_envs: int, row: int
) -> tuple[np.ndarray, np.ndarray]:
    """(dm_control's action [A], our batch's actions [B, A]) of one oracle step: uniform in
    [-1, 1], or with `noise` the action `hold` (the start pose) plus Gaussian noise of that scale;
    our other rows act at random, row `row` as dm_control's."""
    size = hold.shape[-1]
    if noise is None:
        action = rng.uniform(-1, 1, size)
    else:
        action = np.clip(hold + noise * rng.normal(size=size), -1, 1)
    batch = rng.uniform(-1, 1, (num_envs, size))
    batch[row] = action
    return action, batch
