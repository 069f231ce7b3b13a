"""One way to name clip data everywhere (`--data`): a bundled data set, a clip directory, or a file.

`open_library("deepmimic")` is the bundled default; a directory holds `.npz` clips written by
`comic data import`; a `.h5` file is read as dm_control's format (optionally with a subset name or
clip ids); a single `.npz` is one clip. `open_clip` names one clip: a clip file, or a name in `--data`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from comic.body import Body, load_body
from comic.errors import ClipError
from comic.mocap.clip import CLIP_SUFFIX, Clip, load_clip
from comic.mocap.datasets import DATASETS, load_dataset
from comic.mocap.library import ClipLibrary

DEFAULT_DATA = DATASETS[0]
"""The data set every command takes when given no `--data`."""


def open_library(
    data: str | Path = DEFAULT_DATA,
    subset: str | Sequence[str] | None = None,
    body: Body | None = None,
) -> ClipLibrary:
    """The clips named by `data`, restricted to `subset` (a subset name for .h5 files, or clip ids:
    a sequence, or one string of them joined by commas)."""
    body = body or load_body()
    if isinstance(subset, str) and "," in subset:
        subset = [s.strip() for s in subset.split(",") if s.strip()]
    if str(data) in DATASETS:
        lib = load_dataset(str(data), body)
        return (
            lib if subset is None else lib.select([subset] if isinstance(subset, str) else subset)
        )
    path = Path(data)
    if path.is_dir():
        lib = ClipLibrary.load(path, body)
        return (
            lib if subset is None else lib.select([subset] if isinstance(subset, str) else subset)
        )
    if path.suffix in (".h5", ".hdf5"):
        from comic.mocap.dm_control_h5 import import_h5

        return import_h5(path, body, ids=subset)
    if path.suffix == CLIP_SUFFIX:
        return ClipLibrary((load_clip(path, body),))
    if not path.exists():
        raise ClipError(path, f"no such file or directory, and not a bundled data set {DATASETS}")
    raise ClipError(
        path, f"unknown data kind; expected a directory, .h5, {CLIP_SUFFIX} or {DATASETS}"
    )


def open_clip(
    clip: str | Path,
    data: str | Path = DEFAULT_DATA,
    subset: str | Sequence[str] | None = None,
    body: Body | None = None,
) -> Clip:
    """One clip: `clip` is a clip file (a path ending in .npz, read whatever `data` says) or the
    name of a clip in the data `data` names."""
    if str(clip).endswith(CLIP_SUFFIX):
        return load_clip(clip, body or load_body())
    return open_library(data, subset, body)[str(clip)]
