"""The rows of metrics.csv: the updates since the last row (a "window") summed up into one row of
train, learner, timing and evaluation columns, and, where the actors run on Ray, the columns of
their queues (`comic.agents.distributed`)."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from comic.agents.actor import UnrollStats
from comic.agents.checkpoints import atomic_write
from comic.agents.vmpo import Diagnostics

Summarise = Callable[[list[dict[str, float]], float], dict[str, float]]
"""(per-update figures of the actors' source, window seconds) -> its columns of the row."""


def metric_columns(
    terms: tuple[str, ...], eval_keys: list[str], source_columns: tuple[str, ...] = ()
) -> list[str]:
    """The columns of metrics.csv: train, learner and timing columns, the actors' source's own
    (none in one process), then the evaluation's."""
    train = [
        "env_steps",
        "updates",
        "wall_s",
        "steps_per_s",
        "reward_per_step",
        "episode_length",
        "episode_return",
        "episodes",
    ]
    train += [f"reward/{k}" for k in terms]
    train += [f"learner/{f}" for f in Diagnostics._fields]
    train += ["time/physics_frac", "time/inference_frac", "time/learn_frac"]
    return train + list(source_columns) + [f"eval/{k}" for k in eval_keys]


def truncate_csv(path: Path, rows: int, columns: list[str]) -> None:
    """Keep the first `rows` rows (those the checkpoint had seen) under the header `columns`; a
    fresh file gets the header. Rows are kept by column name, so a run written before a column
    was added resumes with that column empty in its earlier rows."""
    import csv
    import io
    from itertools import islice

    kept: list[dict[str, str]] = []
    if path.exists():
        with open(path, newline="") as f:
            kept = list(islice(csv.DictReader(f), rows))
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=columns, restval="", extrasaction="ignore")
    writer.writeheader()
    writer.writerows(kept)
    atomic_write(path, out.getvalue().encode())


def new_window(with_source: bool = False) -> dict[str, Any]:
    """An empty window; `with_source` keeps the per-update figures of the actors' source too."""
    window: dict[str, Any] = {"stats": [], "diag": [], "learn_s": 0.0, "t0": time.perf_counter()}
    if with_source:
        window["source"] = []
    return window


def window_from(window: dict[str, Any] | None) -> dict[str, Any] | None:
    """The metrics window of a checkpoint (the updates since the last metrics row)."""
    if window is None:
        return None
    out = {
        "stats": [UnrollStats(**s) for s in window["stats"]],
        "diag": [Diagnostics(**d) for d in window["diag"]],
        "learn_s": float(window["learn_s"]),
    }
    if "source" in window:
        out["source"] = [dict(f) for f in window["source"]]
    return out


def accumulate(
    window: dict[str, Any],
    stats: UnrollStats,
    diag: Diagnostics,
    t_learn: float,
    source: dict[str, float] | None = None,
) -> None:
    window["stats"].append(stats)
    window["diag"].append(diag)
    window["learn_s"] += t_learn
    if "source" in window:
        window["source"].append(source or {})


def read_figures(stats: list[UnrollStats]) -> list[UnrollStats]:
    """`stats` with their figures as host floats: a device unroll's sums (JAX scalars on the
    device, `DeviceActor`) are read here, all of a window's in one transfer; a host unroll's are
    floats already and stay as they are."""
    read = jax.device_get([(s.reward_sum, s.term_sums, s.episode_totals) for s in stats])
    out = []
    for s, (reward, terms, totals) in zip(stats, read, strict=True):
        if totals is not None:
            count, returns, lengths = (float(x) for x in totals)
            totals = (count, returns, lengths)
        terms = {k: float(v) for k, v in terms.items()}
        out.append(
            dataclasses.replace(s, reward_sum=float(reward), term_sums=terms, episode_totals=totals)
        )
    return out


def _episode_mean(listed: list[float], total: float, counted: float) -> float:
    """The mean over the episodes a host unroll listed and those a device unroll only counted
    (`counted` of them, summing to `total`); NaN for none."""
    if not counted:  # the host path's figure, exactly as it always was
        return float(np.mean(listed)) if listed else math.nan
    return (sum(listed) + total) / (len(listed) + counted)


def window_row(
    window: dict[str, Any],
    terms: tuple[str, ...],
    columns: list[str],
    env_steps: int,
    updates: int,
    wall: float,
    eval_metrics: dict[str, float],
    summarise: Summarise | None = None,
) -> dict[str, Any]:
    """One row of metrics.csv from the updates of `window`."""
    stats = read_figures(window["stats"])
    steps = sum(s.steps for s in stats)
    lengths = [x for s in stats for x in s.episode_lengths]
    returns = [x for s in stats for x in s.episode_returns]
    totals = [s.episode_totals for s in stats if s.episode_totals is not None]
    counted = sum(t[0] for t in totals)
    elapsed = max(time.perf_counter() - window["t0"], 1e-9)
    physics, inference = sum(s.physics_s for s in stats), sum(s.inference_s for s in stats)
    row: dict[str, Any] = {
        "env_steps": env_steps,
        "updates": updates,
        "wall_s": wall,
        "steps_per_s": steps / elapsed,
        "reward_per_step": sum(s.reward_sum for s in stats) / max(steps, 1),
        "episode_length": _episode_mean(lengths, sum(t[2] for t in totals), counted),
        "episode_return": _episode_mean(returns, sum(t[1] for t in totals), counted),
        "episodes": len(lengths) + int(counted),
        "time/physics_frac": physics / elapsed,
        "time/inference_frac": inference / elapsed,
        "time/learn_frac": window["learn_s"] / elapsed,
    }
    for k in terms:
        row[f"reward/{k}"] = sum(s.term_sums[k] for s in stats) / max(steps, 1)
    for f in Diagnostics._fields:
        row[f"learner/{f}"] = float(np.mean([getattr(d, f) for d in window["diag"]]))
    if summarise is not None:
        row.update(summarise(window["source"], elapsed))
    for c in columns:
        if c.startswith("eval/"):
            row[c] = eval_metrics.get(c[len("eval/") :], "")
    return row
