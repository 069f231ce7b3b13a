"""The plans of an expert set (`comic plan`'s SET/plans/CLIP.npz) as the tracking task reads them:
the expert as the imitation teacher of a fine-tuning run (`TrackingTaskConfig.experts`).

A clip's plan holds the offsets [steps, nu] the search added to the feedback teacher's action at
each step from the clip's first frame: the expert's action at frame t of the clip is
clip(teacher + offsets[t], -1, 1). `comic.experts.commands` writes the files.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from comic.errors import UserError

PLANS = "plans"
"""The folder of an expert set that holds one plan file per planned clip."""


def read_plan(path: Path) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """(offsets [steps, nu], rewards [steps], figures) of a clip's plan file."""
    with np.load(path, allow_pickle=False) as f:
        return f["offsets"], f["rewards"], json.loads(str(f["figures"]))


def frame_offsets(
    directory: str | Path, names: tuple[str, ...], num_frames: np.ndarray, nu: int
) -> np.ndarray:
    """The expert's offsets frame by frame over clips `names` of `num_frames` frames each, laid
    end to end [sum(num_frames), nu] (a `Reference`'s rows): each planned clip's plan from its
    first frame, zeros past a plan's end and on clips the set did not plan (the teacher alone)."""
    folder = Path(directory) / PLANS
    if not folder.is_dir():
        raise UserError(f"--experts {directory}", "is not an expert set of comic plan (no plans/)")
    starts = np.concatenate([[0], np.cumsum(num_frames)[:-1]]).astype(int)
    out = np.zeros((int(np.sum(num_frames)), nu), np.float32)
    found = 0
    for start, n, name in zip(starts, num_frames, names, strict=True):
        path = folder / f"{name}.npz"
        if not path.is_file():
            continue
        offsets = read_plan(path)[0]
        if offsets.ndim != 2 or offsets.shape[1] != nu:
            raise UserError(
                path, f"holds offsets of shape {offsets.shape}, the body has {nu} actions"
            )
        steps = min(len(offsets), int(n))
        out[start : start + steps] = offsets[:steps]
        found += 1
    if found == 0:
        raise UserError(f"--experts {directory}", "plans none of the run's clips")
    return out
