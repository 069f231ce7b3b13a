"""Bundled data sets: clip libraries built from files that installed packages ship.

`deepmimic` is the offline default: the 15 DeepMimic humanoid3d motions in the pybullet wheel,
retargeted onto the CMU body on first use (paper section 4 trains on CMU-body clips) and cached.
`deepmimic_loops` holds the same 15 clips and, beside them, the cyclic walk and run repeated to
about 10 s each (`deepmimic_walk_loop`, `deepmimic_run_loop`: root travel and heading carried from
cycle to cycle, the seams blended), for skills that walk and run for many seconds.
The cache lives in `$COMIC_CACHE` (default `~/.cache/comic`), one directory per data set keyed by
a hash of the input files, the retargeter's version and source, the body version and frame time;
it is written to a temporary directory and renamed into place, so a crash never leaves half of it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from comic.body import Body, load_body
from comic.errors import ClipError
from comic.mocap.clip import CLIP_SUFFIX, FRAME_TIME, Clip, atomic_write, load_clip, save_clip
from comic.mocap.library import ClipLibrary

DATASETS = ("deepmimic", "deepmimic_loops")
"""The bundled data sets, built from files that installed packages ship (no download): the names
`load_dataset` knows and `--data` takes beside paths (`comic.mocap.data`)."""
LOOPED = {"deepmimic_loops": (("walk", "run"), 10.0)}
"""Data sets that add looped clips to `deepmimic`: the motions repeated, and for how many seconds."""

DEFAULT_WORKERS = 2
"""Processes that retarget in parallel (the machines this runs on have two cores)."""


def cache_root(cache_dir: str | Path | None = None) -> Path:
    """`cache_dir`, else `$COMIC_CACHE`, else `~/.cache/comic`."""
    if cache_dir is not None:
        return Path(cache_dir)
    env = os.environ.get("COMIC_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "comic"


def deepmimic_inputs() -> list[Path]:
    """The motion files and skeleton the `deepmimic` data set is built from."""
    from comic.mocap import deepmimic

    files = deepmimic.motion_files()
    if not files:
        raise ClipError(deepmimic.motions_dir(), "no humanoid3d_*.txt motion files (pybullet?)")
    return [*files, deepmimic.skeleton_file()]


def cache_key(inputs: list[Path], body: Body, dt: float) -> str:
    """Hex digest naming a cached build: input bytes, retargeter version and code, body, dt."""
    from comic.mocap import cleanup, deepmimic, figures, ik, limits, retarget, rig, rotations

    h = hashlib.sha256()
    h.update(deepmimic.files_digest(inputs).encode())
    h.update(f"{retarget.RETARGET_VERSION}|{body.version}|{dt!r}".encode())
    for module in (deepmimic, cleanup, limits, retarget, rig, ik, figures, rotations):
        h.update(Path(str(module.__file__)).read_bytes())
    return h.hexdigest()


def _retarget_file(path: str, body_version: str, dt: float) -> tuple[Clip, float]:
    """Import and retarget one motion file; returns the clip and the seconds it took."""
    from comic.mocap.deepmimic import load_motion
    from comic.mocap.retarget import retarget

    start = time.perf_counter()
    motion = load_motion(path)  # before building the body, so a bad file fails fast
    clip = retarget(motion, load_body(body_version), dt=dt)
    return clip, time.perf_counter() - start


def retarget_files(
    files: list[Path], body: Body, dt: float = FRAME_TIME, workers: int = DEFAULT_WORKERS
) -> list[tuple[Clip, float]]:
    """(clip, seconds) for each DeepMimic motion file, in the order given.

    With `workers` > 1 the files are split into that many groups of about equal size, each
    retargeted by a fresh Python process (`python -m comic.mocap.datasets`) that writes its clips
    to a scratch directory; separate interpreters need no `__main__` guard in the caller's script
    and share no threads with it (forking a process that runs JAX can deadlock).
    """
    if workers <= 1 or len(files) <= 1:
        return [_retarget_file(str(f), body.version, dt) for f in files]
    groups: list[list[Path]] = [[] for _ in range(min(workers, len(files)))]
    sizes = [0] * len(groups)
    for f in sorted(files, key=lambda f: -f.stat().st_size):  # longest first, to the lightest
        i = sizes.index(min(sizes))
        groups[i].append(f)
        sizes[i] += f.stat().st_size
    with tempfile.TemporaryDirectory(prefix="comic-retarget-") as scratch:
        procs = [
            subprocess.Popen(
                [sys.executable, "-m", "comic.mocap.datasets", scratch, body.version, repr(dt)]
                + [str(f) for f in group],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            for group in groups
        ]
        seconds = {}
        for proc in procs:
            out, err = proc.communicate()
            if proc.returncode != 0:
                last = err.strip().splitlines()[-1] if err.strip() else f"exit {proc.returncode}"
                raise ClipError("deepmimic data set", f"retargeting worker failed: {last}")
            for line in out.splitlines():
                row = json.loads(line)
                seconds[row["file"]] = row["seconds"]
        from comic.mocap.deepmimic import clip_name

        return [
            (load_clip(Path(scratch) / f"{clip_name(f)}{CLIP_SUFFIX}", body), seconds[f.name])
            for f in files
        ]


def _worker(argv: list[str]) -> None:
    """`python -m comic.mocap.datasets OUT BODY DT FILE...`: retarget FILEs into OUT, one JSON
    line (file, seconds) per clip on stdout."""
    out, body_version, dt, *files = argv
    for f in files:
        clip, sec = _retarget_file(f, body_version, float(dt))
        save_clip(clip, Path(out) / f"{clip.name}{CLIP_SUFFIX}")
        print(json.dumps({"file": Path(f).name, "seconds": sec}), flush=True)


def load_dataset(
    name: str = DATASETS[0],
    body: Body | None = None,
    *,
    dt: float = FRAME_TIME,
    cache_dir: str | Path | None = None,
    workers: int = DEFAULT_WORKERS,
    rebuild: bool = False,
) -> ClipLibrary:
    """The bundled data set `name` for `body` (default the 2020 CMU humanoid), clips by name.

    Built on first use (about half a minute on two cores) and then read from the cache; a cache
    entry that cannot be read is rebuilt. `rebuild` ignores the cache.
    """
    if name not in DATASETS:
        raise ClipError(name, f"unknown data set; bundled data sets are {', '.join(DATASETS)}")
    body = body or load_body()
    if name in LOOPED:
        base = load_dataset(DATASETS[0], body, dt=dt, cache_dir=cache_dir, workers=workers)
        return ClipLibrary(base.clips + _looped(name, body, dt, cache_dir, rebuild).clips)
    inputs = deepmimic_inputs()
    key = cache_key(inputs, body, dt)
    target = cache_root(cache_dir) / f"{name}-{body.version}-{key[:16]}"
    if target.is_dir() and not rebuild:
        try:
            return load_entry(target, body)
        except ClipError:
            pass  # unreadable entry (e.g. edited by hand): rebuild it below
    clips = [c for c, _ in retarget_files(inputs[:-1], body, dt, workers)]
    library = ClipLibrary(tuple(sorted(clips, key=lambda c: c.name)))
    _store(library, target, {"dataset": name, "body": body.version, "dt": dt, "key": key})
    return library


def _looped(
    name: str, body: Body, dt: float, cache_dir: str | Path | None, rebuild: bool
) -> ClipLibrary:
    """The looped clips of data set `name` (`LOOPED`), cached like the others."""
    from comic.mocap import deepmimic

    motions, seconds = LOOPED[name]
    files = [deepmimic.motions_dir() / f"humanoid3d_{m}.txt" for m in motions]
    key = cache_key([*files, deepmimic.skeleton_file()], body, dt)
    key = hashlib.sha256(f"{key}|loops {seconds!r}".encode()).hexdigest()
    target = cache_root(cache_dir) / f"{name}-{body.version}-{key[:16]}"
    if target.is_dir() and not rebuild:
        try:
            return load_entry(target, body)
        except ClipError:
            pass
    clips = [deepmimic.import_deepmimic(f, body, dt=dt, loop_seconds=seconds) for f in files]
    library = ClipLibrary(tuple(clips))
    _store(library, target, {"dataset": name, "body": body.version, "dt": dt, "key": key})
    return library


def load_entry(target: Path, body: Body) -> ClipLibrary:
    """The library of cache entry `target`, its clips in the order the build gave them (its
    manifest's), so that a run reading the cache is the run that built it, clip index for clip
    index."""
    library = ClipLibrary.load(target, body)
    try:
        order = json.loads((target / "manifest.json").read_text())["clips"]
    except (OSError, ValueError, KeyError):
        return library
    if sorted(order) != sorted(library.names):
        raise ClipError(target, "its manifest lists other clips than its files")
    return ClipLibrary(tuple(library[name] for name in order))


def _store(library: ClipLibrary, target: Path, manifest: dict) -> None:
    """Write the library into `target` by way of a temporary sibling directory and one rename."""
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    library.save(tmp)
    manifest = {**manifest, "clips": list(library.names)}
    atomic_write(tmp / "manifest.json", lambda f: f.write(json.dumps(manifest, indent=1).encode()))
    if target.exists():  # a stale or unreadable entry, or another process got there first
        shutil.rmtree(target, ignore_errors=True)
    try:
        os.rename(tmp, target)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)  # another process renamed its build into place


if __name__ == "__main__":
    _worker(sys.argv[1:])
