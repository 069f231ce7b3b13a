"""The plans of an expert set (`comic plan`'s SET/plans/CLIP.npz) as the tracking task reads them:
the expert as the imitation teacher of a fine-tuning run (`TrackingTaskConfig.experts`).

A clip's plan holds the offsets [steps, nu] the search added to the feedback teacher's action at
each step from the clip's first frame: the expert's action at frame t of the clip is
clip(teacher + offsets[t], -1, 1). `comic.experts.commands` writes the files.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from comic.errors import UserError


class ExpertPath(NamedTuple):
    """The states of the experts' own episodes, one row per step, each planned clip's from its
    first frame (where the replayed plan ends or falls, its rows end)."""

    clip: np.ndarray
    """[n] the clip of each row."""
    frame: np.ndarray
    """[n] its frame."""
    qpos: np.ndarray
    """[n, nq] the body's state before that frame's step: positions, ..."""
    qvel: np.ndarray
    """[n, nv] ... velocities ..."""
    act: np.ndarray
    """[n, na] ... and actuator activations."""


PLANS = "plans"
"""The folder of an expert set that holds one plan file per planned clip."""


def read_plan(path: Path) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """(offsets [steps, nu], rewards [steps], figures) of a clip's plan file."""
    with np.load(path, allow_pickle=False) as f:
        return f["offsets"], f["rewards"], json.loads(str(f["figures"]))


def planned_offsets(directory: str | Path, names: tuple[str, ...]) -> dict[int, np.ndarray]:
    """Index in `names` -> the expert's offsets [steps, nu], for every clip of `names` the set
    planned (none where it holds no plans/)."""
    folder = Path(directory) / PLANS
    return {
        names.index(path.stem): read_plan(path)[0]
        for path in sorted(folder.glob("*.npz"))
        if path.stem in names
    }


def expert_set(directory: str | Path, names: tuple[str, ...]) -> dict[int, np.ndarray]:
    """`planned_offsets` of the expert set a run names (`--experts`), with a clear error where
    `directory` is no set or plans none of `names`."""
    if not (Path(directory) / PLANS).is_dir():
        raise UserError(f"--experts {directory}", "is not an expert set of comic plan (no plans/)")
    planned = planned_offsets(directory, names)
    if not planned:
        raise UserError(f"--experts {directory}", "plans none of the run's clips")
    return planned


def frame_offsets(
    directory: str | Path, names: tuple[str, ...], planned: dict[int, np.ndarray],
    starts: np.ndarray, num_frames: np.ndarray, nu: int,
) -> np.ndarray:  # fmt: skip
    """The expert's offsets frame by frame over clips `names`, clip c's frames being rows
    `starts[c]` to `starts[c] + num_frames[c]` (a `Reference`'s rows) [sum(num_frames), nu]:
    each `planned` clip's plan (`expert_set` of `directory`) from its first frame, zeros past a
    plan's end and on clips the set did not plan (the teacher alone)."""
    out = np.zeros((int(np.sum(num_frames)), nu))  # float64, as planned: the expert exactly
    for c, offsets in planned.items():
        if offsets.ndim != 2 or offsets.shape[1] != nu:
            path = Path(directory) / PLANS / f"{names[c]}.npz"
            raise UserError(
                path, f"holds offsets of shape {offsets.shape}, the body has {nu} actions"
            )
        steps = min(len(offsets), int(num_frames[c]))
        out[starts[c] : starts[c] + steps] = offsets[:steps]
    return out
