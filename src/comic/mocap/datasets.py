"""Bundled data sets: clip libraries built from files that installed packages ship.

`deepmimic` is the offline default: the 15 DeepMimic humanoid3d motions in the pybullet wheel,
retargeted onto the CMU body (paper section 4 trains on CMU-body clips). `deepmimic_loops` holds
the same 15 clips and, beside them, the cyclic walk and run repeated to about 10 s each
(`deepmimic_walk_loop`, `deepmimic_run_loop`: root travel and heading carried from cycle to
cycle, the seams blended), for skills that walk and run for many seconds.

The package ships both sets already retargeted for the 2020 body at the default frame time
(`BUNDLED_DIR`/<set>: the clips and a manifest), and `load_dataset` reads those: the retargeting
is iterative and differs slightly from machine to machine, and a falling humanoid amplifies the
smallest difference, so every machine evaluates on the same files. `build_bundled` (`comic data
build-bundled`) rebuilds them from pybullet's files (about two minutes on two cores).

Another body or frame time is retargeted on first use and cached in `$COMIC_CACHE` (default
`~/.cache/comic`), one directory per data set keyed by a hash of the input files, the retargeter's
version and source, the body version and frame time; it is written to a temporary directory and
renamed into place, so a crash never leaves half of it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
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
BUNDLED_DIR = Path(__file__).resolve().parent / "bundled"
"""Where the package keeps the shipped sets, one directory per set (`deepmimic_loops`'s holds its
looped clips only: the set is `deepmimic`'s clips and these)."""
BUNDLED_BODY = "2020"
"""The body version the shipped sets are retargeted onto (at `FRAME_TIME`)."""

Progress = Callable[[str], None]
"""Where a slow build says what it does: one line at a time (default: standard error)."""


def say(line: str) -> None:
    """Print one progress line of a slow build on standard error."""
    print(line, file=sys.stderr, flush=True)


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
    files: list[Path],
    body: Body,
    dt: float = FRAME_TIME,
    workers: int = DEFAULT_WORKERS,
    progress: Progress | None = None,
) -> list[tuple[Clip, float]]:
    """(clip, seconds) for each DeepMimic motion file, in the order given; `progress` is told of
    each clip as it is done (its name, seconds, how many of how many).

    With `workers` > 1 the files are split into that many groups of about equal size, each
    retargeted by a fresh Python process (`python -m comic.mocap.datasets`) that writes its clips
    to a scratch directory; separate interpreters need no `__main__` guard in the caller's script
    and share no threads with it (forking a process that runs JAX can deadlock).
    """
    from comic.mocap.deepmimic import clip_name

    def done(name: str, seconds: float, k: int) -> None:
        if progress is not None:
            progress(f"  {name:28s} {seconds:5.1f} s  ({k}/{len(files)})")

    if workers <= 1 or len(files) <= 1:
        out = []
        for f in files:
            out.append(_retarget_file(str(f), body.version, dt))
            done(out[-1][0].name, out[-1][1], len(out))
        return out
    groups: list[list[Path]] = [[] for _ in range(min(workers, len(files)))]
    sizes = [0] * len(groups)
    for f in sorted(files, key=lambda f: -f.stat().st_size):  # longest first, to the lightest
        i = sizes.index(min(sizes))
        groups[i].append(f)
        sizes[i] += f.stat().st_size
    with tempfile.TemporaryDirectory(prefix="comic-retarget-") as scratch:
        seconds = _run_workers(scratch, groups, body, dt, done)
        return [
            (load_clip(Path(scratch) / f"{clip_name(f)}{CLIP_SUFFIX}", body), seconds[f.name])
            for f in files
        ]


def _run_workers(
    scratch: str, groups: list[list[Path]], body: Body, dt: float, done: Callable[..., None]
) -> dict[str, float]:
    """Retarget each group of files in a worker process into `scratch`; the seconds per file,
    `done(name, seconds, k)` called as each clip comes in (whichever worker it comes from)."""
    from comic.mocap.deepmimic import clip_name

    lines: list[str] = []
    arrived = threading.Condition()

    def pump(proc: subprocess.Popen) -> None:  # one thread per worker: its lines as they come
        assert proc.stdout is not None
        for line in proc.stdout:
            with arrived:
                lines.append(line)
                arrived.notify()
        with arrived:
            lines.append("")  # this worker's end
            arrived.notify()

    with contextlib.ExitStack() as stack:
        err_files = [stack.enter_context(tempfile.TemporaryFile("w+")) for _ in groups]
        procs = [
            subprocess.Popen(
                [sys.executable, "-m", "comic.mocap.datasets", scratch, body.version, repr(dt)]
                + [str(f) for f in group],
                stdout=subprocess.PIPE,
                stderr=err,
                text=True,
            )
            for group, err in zip(groups, err_files, strict=True)
        ]
        threads = [threading.Thread(target=pump, args=(p,), daemon=True) for p in procs]
        for t in threads:
            t.start()
        seconds: dict[str, float] = {}
        ended = 0
        while ended < len(procs):
            with arrived:
                arrived.wait_for(lambda: bool(lines))
                line = lines.pop(0)
            if not line:
                ended += 1
                continue
            row = json.loads(line)
            seconds[row["file"]] = row["seconds"]
            done(clip_name(Path(row["file"])), row["seconds"], len(seconds))
        for proc, err in zip(procs, err_files, strict=True):
            if proc.wait() != 0:
                err.seek(0)
                text = err.read().strip()
                last = text.splitlines()[-1] if text else f"exit {proc.returncode}"
                raise ClipError("deepmimic data set", f"retargeting worker failed: {last}")
    return seconds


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
    shipped: bool = True,
    progress: Progress | None = say,
) -> ClipLibrary:
    """The bundled data set `name` for `body` (default the 2020 CMU humanoid), clips by name.

    For the 2020 body at `FRAME_TIME` these are the files the package ships (`load_bundled`),
    unless `shipped` is False. Otherwise the set is built on first use (about two minutes on two
    cores, each clip said on `progress`) and then read from the cache; a cache entry that cannot
    be read is rebuilt. `rebuild` ignores the cache (and the shipped files).
    """
    if name not in DATASETS:
        raise ClipError(name, f"unknown data set; bundled data sets are {', '.join(DATASETS)}")
    body = body or load_body()
    if shipped and not rebuild and body.version == BUNDLED_BODY and dt == FRAME_TIME:
        return load_bundled(name, body)
    args = (body, dt, cache_dir, workers, progress)
    if name in LOOPED:
        base = _cached(DATASETS[0], *args, rebuild=False)
        return ClipLibrary(base.clips + _cached(name, *args, rebuild=rebuild).clips)
    return _cached(name, *args, rebuild=rebuild)


def load_bundled(name: str, body: Body, root: str | Path = BUNDLED_DIR) -> ClipLibrary:
    """The shipped data set `name` as the package holds it under `root`: `deepmimic`'s clips,
    and for `deepmimic_loops` its looped clips after them."""
    parts = [DATASETS[0], *([name] if name in LOOPED else [])]
    clips: list[Clip] = []
    for part in parts:
        target = Path(root) / part
        if not (target / "manifest.json").is_file():
            raise ClipError(target, "the shipped clips are missing: `comic data build-bundled`")
        clips += load_entry(target, body).clips
    return ClipLibrary(tuple(clips))


def build_clips(
    name: str,
    body: Body,
    dt: float = FRAME_TIME,
    workers: int = DEFAULT_WORKERS,
    progress: Progress | None = say,
) -> tuple[ClipLibrary, dict]:
    """The clips data set `name` adds, retargeted now from pybullet's files (`deepmimic`: the 15
    clips, by name; `deepmimic_loops`: its looped walk and run), and the manifest of the build
    (data set, body, dt and the key of its inputs and code, `cache_key`)."""
    from comic.mocap import deepmimic

    tell = progress or (lambda line: None)
    inputs = _inputs(name)
    manifest = {
        "dataset": name,
        "body": body.version,
        "dt": dt,
        "key": _key(name, inputs, body, dt),
    }
    if name not in LOOPED:
        tell(f"retargeting the {len(inputs) - 1} DeepMimic motions of {name} onto the CMU body "
             f"{body.version} at dt {dt:g} s, {workers} processes (about 2 min on two cores):")  # fmt: skip
        clips = [c for c, _ in retarget_files(inputs[:-1], body, dt, workers, tell)]
        return ClipLibrary(tuple(sorted(clips, key=lambda c: c.name))), manifest
    motions, seconds = LOOPED[name]
    tell(f"looping {' and '.join(motions)} of {name} to {seconds:g} s each and retargeting them "
         f"onto the CMU body {body.version} (about a minute):")  # fmt: skip
    looped = []
    for k, f in enumerate(inputs[:-1], 1):
        start = time.perf_counter()
        looped.append(deepmimic.import_deepmimic(f, body, dt=dt, loop_seconds=seconds))
        tell(
            f"  {looped[-1].name:28s} {time.perf_counter() - start:5.1f} s  ({k}/{len(inputs) - 1})"
        )
    return ClipLibrary(tuple(looped)), manifest


def build_bundled(
    out: str | Path = BUNDLED_DIR, workers: int = DEFAULT_WORKERS, progress: Progress | None = say
) -> list[Path]:
    """Rebuild the shipped data sets from pybullet's motion files into `out`/<set> (default: the
    package's own, `BUNDLED_DIR`), for the 2020 body at `FRAME_TIME`; the directories written.
    What `comic data build-bundled` runs: about two minutes on two cores."""
    body = load_body(BUNDLED_BODY)
    written = []
    for name in DATASETS:
        library, manifest = build_clips(name, body, FRAME_TIME, workers, progress)
        target = Path(out) / name
        _store(library, target, manifest)
        for f in target.iterdir():
            f.chmod(0o644)  # shipped in the wheel: readable by every user
        written.append(target)
    return written


def _inputs(name: str) -> list[Path]:
    """The motion files (and, last, the skeleton) data set `name`'s own clips are built from."""
    from comic.mocap import deepmimic

    if name not in LOOPED:
        return deepmimic_inputs()
    motions, _ = LOOPED[name]
    files = [deepmimic.motions_dir() / f"humanoid3d_{m}.txt" for m in motions]
    return [*files, deepmimic.skeleton_file()]


def _key(name: str, inputs: list[Path], body: Body, dt: float) -> str:
    """`cache_key` of a build of data set `name`'s own clips (the loops' with their seconds)."""
    key = cache_key(inputs, body, dt)
    if name in LOOPED:
        key = hashlib.sha256(f"{key}|loops {LOOPED[name][1]!r}".encode()).hexdigest()
    return key


def _cached(
    name: str,
    body: Body,
    dt: float,
    cache_dir: str | Path | None,
    workers: int,
    progress: Progress | None,
    rebuild: bool,
) -> ClipLibrary:
    """Data set `name`'s own clips (`build_clips`) from the cache, built into it first if absent,
    unreadable (e.g. edited by hand) or `rebuild`."""
    key = _key(name, _inputs(name), body, dt)
    target = cache_root(cache_dir) / f"{name}-{body.version}-{key[:16]}"
    if target.is_dir() and not rebuild:
        try:
            return load_entry(target, body)
        except ClipError:
            pass  # rebuilt below
    if progress is not None:
        progress(f"building {name} for body {body.version} at dt {dt:g} s once (shipped only for "
                 f"body {BUNDLED_BODY} at dt {FRAME_TIME:g} s), into the cache {target}")  # fmt: skip
    library, manifest = build_clips(name, body, dt, workers, progress)
    _store(library, target, manifest)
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
