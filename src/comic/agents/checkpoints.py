"""A run directory: its config.json, its checkpoints, and reading them back.

    config.json        the TrainConfig (`comic.agents.config`)
    checkpoints/       step_<env steps>.msgpack, written atomically, the newest `keep` kept

A checkpoint holds the learner state, the actor's RNG key, recurrent state and pending
observation, each task's `get_state()` (simulator state and RNG), the counters and the metrics
rows in progress, so that a resumed run is the uninterrupted run, update for update.

It holds only arrays and plain data: a header, the SHA-256 of the body, and the body, msgpack
(`flax.serialization`) of nested dicts and lists of arrays, numbers, strings and None; integers
beyond 64 bits (PCG64 generator states) as {"__int__": "<digits>"}. Reading one executes nothing
from the file; the learner and actor state get their structure from a template our code builds
(`restore_tree`). Checkpoints of earlier versions were pickles (step_*.pkl): they are refused, and
`comic checkpoint convert RUN --trust-pickle` rewrites those of a run one trusts.
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import hashlib
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization
from tyro.conf import Positional

from comic.agents.checkpoint_checks import (
    check_contents,
    check_task_indices,
    check_task_snapshots,
    option_differences,
)
from comic.agents.config import TrainConfig, config_from_dict, config_to_dict
from comic.errors import CheckpointError, RunError, RunExistsError, UserError
from comic.tasks.types import BatchedTask

FORMAT = 1
"""The checkpoint format this comic writes and reads."""
HEADER = b"comic checkpoint "
MAGIC = HEADER + b"%d\n" % FORMAT
"""The first bytes of a checkpoint file (its format's number), then 32 bytes of SHA-256, then
the body."""
SUFFIX = ".msgpack"
OLD_SUFFIX = ".pkl"
CONVERT_HINT = "if you trust it, convert the run's checkpoints with: comic checkpoint convert {run} --trust-pickle"
INT64 = 2**63


RUN_CONTROL_FIELDS = (
    "total_steps",
    "progress",
    "checkpoint_minutes",
    "keep_checkpoints",
    "run_dir",
    "cluster",
)
"""Config fields a resumed run may change (the run directory may have moved, the cluster and its
actors may be others); any other difference is an error, and so is a resume that moves a run
between one process and Ray (their checkpoints hold different actor state)."""


def atomic_write(path: Path, data: bytes, note: str = "") -> None:
    """Write `path` whole or not at all (a temporary file, then a rename); a failed write (a full
    disk, no permission) is a `UserError` naming the file (with `note` added), the file as it was."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise UserError(path, f"cannot write it ({e.strerror or e}){note}") from None


LOCK = ".lock"
"""RUN/.lock: locked (flock) by the process that trains in RUN, for as long as it lives; it holds
that process's PID, emptied as the process lets go or exits (a PID left in an unlocked file is
that of a process that was killed or crashed)."""
_HELD: dict[str, Any] = {}


def _let_go(f: Any) -> None:
    """Empty a held lock file (it names no holder any more) and close it, which unlocks it."""
    with contextlib.suppress(OSError, ValueError):
        f.truncate(0)
    f.close()


def _let_go_all() -> None:
    """At exit: let go of every run directory this process holds."""
    while _HELD:
        _let_go(_HELD.popitem()[1])


atexit.register(_let_go_all)


def hold_run_dir(run_dir: Path, flag: str) -> None:
    """Lock `run_dir` (made if missing) for the life of this process, so that no other comic
    process trains, resumes or distils in it meanwhile; the kernel releases the lock when the
    process ends, however it ends. A directory another process holds is a `RunError` naming its
    PID; one whose last holder was killed (its PID left in the lock) is taken over, saying so.
    Holding one this process holds already is a no-op."""
    import fcntl

    key = str(Path(run_dir).resolve())
    if key in _HELD:
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    f = open(run_dir / LOCK, "a+")  # noqa: SIM115 (held open for the life of the process)
    _lock(f, fcntl.LOCK_EX, run_dir, flag)
    f.seek(0)
    last = f.read().strip()
    if last and last != str(os.getpid()):
        print(
            f"note: {run_dir} was held by PID {last}, which ended without letting go of it "
            "(killed, or it crashed): taking it over",
            file=sys.stderr,
        )
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    _HELD[key] = f


def release_run_dir(run_dir: Path) -> None:
    """Let go of a `hold_run_dir` lock before this process ends."""
    f = _HELD.pop(str(Path(run_dir).resolve()), None)
    if f is not None:
        _let_go(f)


def _lock(f: Any, how: int, run_dir: Path, flag: str) -> None:
    """flock the open lock file `f` (`how`: exclusive or shared); a `RunError` naming the PID in
    it if another process holds it."""
    import fcntl

    try:
        fcntl.flock(f, how | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "unknown"
        f.close()
        raise RunError(
            f"{flag} {run_dir}",
            f"is in use by another comic process (PID {holder}): wait for it to end, or stop "
            "it (Ctrl-C or kill PID checkpoints it), then try again",
        ) from None


def check_not_held(run_dir: Path, flag: str) -> None:
    """A `RunError` if another process holds `run_dir` (`hold_run_dir`); nothing is kept held,
    nothing written."""
    import fcntl

    if not (run_dir / LOCK).is_file() or str(Path(run_dir).resolve()) in _HELD:
        return
    with open(run_dir / LOCK) as f:
        _lock(f, fcntl.LOCK_SH, run_dir, flag)


def clean_tmp(run_dir: str | Path) -> list[Path]:
    """Delete the temporary files an interrupted `atomic_write` left in a run directory."""
    run_dir = Path(run_dir)
    stale = [*run_dir.glob("*.tmp"), *(run_dir / "checkpoints").glob("*.tmp")]
    for p in stale:
        p.unlink()
    return stale


# ---------------------------------------------------------------------------------------------
# Plain data.
# ---------------------------------------------------------------------------------------------


def plain(x: Any) -> Any:
    """`x` as msgpack-able plain data: NamedTuples and dataclasses as dicts of their fields,
    tuples as lists, jax arrays as numpy, big integers tagged."""
    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, tuple) and hasattr(x, "_fields"):
        return {k: plain(getattr(x, k)) for k in x._fields}
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: plain(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, list | tuple):
        return [plain(v) for v in x]
    if isinstance(x, jax.Array):
        return np.asarray(x)
    if isinstance(x, bool | float | str | bytes | np.ndarray | np.generic) or x is None:
        return x
    if isinstance(x, int):
        return x if -INT64 <= x < INT64 else {"__int__": str(x)}
    raise TypeError(f"a checkpoint holds arrays and plain data, not {type(x).__name__}")


def unplain(x: Any) -> Any:
    """Inverse of `plain` for what it tags (big integers); lists stay lists."""
    if isinstance(x, dict):
        if set(x) == {"__int__"} and isinstance(x["__int__"], str):
            return int(x["__int__"])
        return {k: unplain(v) for k, v in x.items()}
    if isinstance(x, list):
        return [unplain(v) for v in x]
    return x


def restore_tree(template: Any, state: Any, what: str, check_dtype: bool = True) -> Any:
    """`template`'s structure (a pytree of our own, e.g. from `jax.eval_shape`) filled with the
    arrays of `state` (its `serialization.to_state_dict` form); every leaf's shape (and dtype)
    must match the template's."""
    try:
        tree = serialization.from_state_dict(template, state)
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(what, f"does not match this run: {e}") from None

    def leaf(path: Any, want: Any, got: Any) -> np.ndarray:
        ok = isinstance(got, np.ndarray | np.generic) and np.shape(got) == np.shape(want)
        if ok and check_dtype:
            ok = np.asarray(got).dtype == want.dtype
        if not ok:
            found = f"{np.shape(got)} {getattr(got, 'dtype', type(got).__name__)}"
            raise CheckpointError(
                what,
                f"{jax.tree_util.keystr(path)} is {found}, this run expects "
                f"{np.shape(want)} {want.dtype}",
            )
        return np.array(got)  # a writable copy

    return jax.tree_util.tree_map_with_path(leaf, template, tree)


# ---------------------------------------------------------------------------------------------
# Files.
# ---------------------------------------------------------------------------------------------


def write_checkpoint_file(path: Path, tree: dict[str, Any]) -> None:
    """Write checkpoint `path` whole or not at all; a failed write (a full disk, no permission)
    is a `UserError` naming the file, with the checkpoints written before it intact."""
    body = serialization.msgpack_serialize(plain(tree))
    note = "; the checkpoints written before it are intact"
    atomic_write(path, MAGIC + hashlib.sha256(body).digest() + body, note)


def read_checkpoint_file(path: str | Path) -> dict[str, Any]:
    """The plain data of checkpoint `path`; CheckpointError if it is missing, truncated, corrupt
    or no checkpoint of ours (an old pickle: never unpickled)."""
    path = Path(path)
    run = path.parent.parent
    if path.suffix == OLD_SUFFIX:
        raise CheckpointError(
            path, "a pickle checkpoint of an earlier comic (loading it could run code in it); "
            + CONVERT_HINT.format(run=run)
        )  # fmt: skip
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(path, "no such checkpoint file") from None
    except IsADirectoryError:
        raise CheckpointError(path, "a directory, not a checkpoint file") from None
    except OSError as e:
        raise CheckpointError(path, f"cannot read it ({e.strerror or e})") from None
    head, digest, body = (
        data[: len(MAGIC)],
        data[len(MAGIC) : len(MAGIC) + 32],
        data[len(MAGIC) + 32 :],
    )
    if head != MAGIC:
        raise CheckpointError(path, _header_problem(data))
    if hashlib.sha256(body).digest() != digest:
        raise CheckpointError(path, f"truncated or corrupt ({len(data)} bytes; checksum mismatch)")
    try:
        tree = unplain(serialization.msgpack_restore(body))
    except Exception as e:  # whatever a crafted body makes the decoder raise (deep nesting...)
        # the reason only: Python's advice after ';' (raise a limit) is not the user's to take
        why = str(e).split(";")[0][:200]
        raise CheckpointError(path, f"corrupt ({type(e).__name__}: {why})") from None
    if not isinstance(tree, dict) or not {"train_state", "env_steps"} <= set(tree):
        raise CheckpointError(path, "holds no learner state")
    try:
        check_contents(tree, path)
    except RecursionError:
        raise CheckpointError(path, "corrupt (nested too deep)") from None
    return tree


def _header_problem(data: bytes) -> str:
    """Why a file's first bytes are not this format's header."""
    if not data.startswith(HEADER):
        return "not a comic checkpoint (its first bytes are not the header)"
    line = data[len(HEADER) : len(HEADER) + 12].split(b"\n")[0]
    if not line.isdigit() or int(line) == FORMAT:
        return (
            f"its header line is damaged ({(HEADER + line)!r}): the file was changed after it was "
            "written (a copy in text mode turns its line end into CRLF); copy it again in binary "
            "mode, or resume from an earlier checkpoint"
        )
    version = line.decode()
    return (
        f"checkpoint format {version}, and this comic reads format {FORMAT} only "
        "(written by another version of comic: use that version, or retrain)"
    )


def checkpoint_files(run_dir: str | Path, suffix: str = SUFFIX) -> list[Path]:
    """A run's checkpoint files, oldest first."""
    return sorted((Path(run_dir) / "checkpoints").glob(f"step_*{suffix}"))


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The newest checkpoint of a run, or None."""
    found = checkpoint_files(run_dir)
    return found[-1] if found else None


def has_checkpoints(run_dir: str | Path) -> bool:
    """Whether the run saved any checkpoint (of this format or an earlier one)."""
    return bool(checkpoint_files(run_dir) or checkpoint_files(run_dir, OLD_SUFFIX))


# ---------------------------------------------------------------------------------------------
# What a checkpoint holds.
# ---------------------------------------------------------------------------------------------


def save_checkpoint(run_dir: Path, payload: dict[str, Any], keep: int) -> Path:
    """Write checkpoints/step_<env_steps>.msgpack atomically and delete all but the newest `keep`.
    `payload`: train_state (TrainState), actor (ActorState, or None for actors on Ray), tasks
    ({name: `task_snapshot`}), and plain data (counters, the metrics window)."""
    ckpt_dir = Path(run_dir) / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    path = ckpt_dir / f"step_{payload['env_steps']:012d}{SUFFIX}"
    actor = payload["actor"]
    tree = {
        **payload,
        "train_state": serialization.to_state_dict(jax.device_get(payload["train_state"])),
        # None where the actors are elsewhere (Ray): a resume starts them afresh
        "actor": None
        if actor is None
        else serialization.to_state_dict(
            {f.name: getattr(actor, f.name) for f in dataclasses.fields(actor)}
        ),
    }
    write_checkpoint_file(path, tree)
    for old in checkpoint_files(run_dir)[:-keep]:
        old.unlink()
    return path


SKILLS_KIND = "skills"
"""The 'kind' of a checkpoint that holds parameters and statistics only (`strip_checkpoint`)."""


def strip_checkpoint(ck: dict[str, Any]) -> dict[str, Any]:
    """The part of checkpoint `ck` (`load_checkpoint`'s dict) that acting needs: parameters,
    observation statistics and counters; kind 'skills'."""
    ts = ck["train_state"]
    return {
        "kind": SKILLS_KIND,
        "env_steps": int(ck["env_steps"]),
        "updates": int(ck.get("updates", 0)),
        "train_state": {
            "params": ts.params,
            "obs_stats": ts.obs_stats._asdict(),
            "step": ts.step,
        },
    }


BEST = "best"
"""checkpoints/best.msgpack: the policy (parameters and statistics, `SKILLS_KIND`) of the
run's best evaluation so far; best.json beside it says which and how good."""


def save_best(
    run_dir: Path, state: Any, env_steps: int, updates: int, figure: str, value: float
) -> Path:
    """Write the policy of `state` as the run's best, with best.json (figure, value, steps)."""
    ckpt_dir = Path(run_dir) / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    ck = {"train_state": jax.device_get(state), "env_steps": env_steps, "updates": updates}
    path = ckpt_dir / f"{BEST}{SUFFIX}"
    write_checkpoint_file(path, strip_checkpoint(ck))
    record = {"figure": figure, "value": value, "env_steps": env_steps, "checkpoint": path.name}
    atomic_write(ckpt_dir / f"{BEST}.json", json.dumps(record, indent=2).encode())
    return path


def best_so_far(run_dir: str | Path) -> float | None:
    """The figure of the run's best evaluation so far (None before any)."""
    path = Path(run_dir) / "checkpoints" / f"{BEST}.json"
    try:
        return float(json.loads(path.read_text())["value"])
    except (OSError, ValueError, KeyError):
        return None


def task_snapshot(task: BatchedTask) -> tuple[str, Any]:
    """What a checkpoint keeps of the task: ('state', task.get_state()) if the task offers
    get_state/set_state, else ('none', None) (the task is reset on resume)."""
    if hasattr(task, "get_state") and hasattr(task, "set_state"):
        return ("state", task.get_state())
    return ("none", None)


def restore_task(task: BatchedTask, snapshot: Any) -> bool:
    """Give `task` the state of `snapshot`; False if the checkpoint kept none (reset it)."""
    kind, data = snapshot
    if kind != "state" or not hasattr(task, "set_state"):
        return False
    check_task_indices(task, data)
    task.set_state(data)
    return True


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """The data of a checkpoint: 'train_state' a `TrainState` of its plain data (params and
    obs_stats usable as they are; `restore_tree` gives the exact state of a run), 'actor' a state
    dict, 'tasks' {name: (kind, state)}, 'env_steps', 'updates', ... and 'window'."""
    from comic.agents.spec import ObsStats
    from comic.agents.vmpo import TrainState

    ck = read_checkpoint_file(path)
    try:
        ts = ck["train_state"]
        if ck.get("kind") is not None:  # skills, distill: parameters and statistics only
            ts = {field: ts.get(field) for field in TrainState._fields}
        ck["train_state"] = TrainState(**{**ts, "obs_stats": ObsStats(**ts["obs_stats"])})
        ck["tasks"] = {n: tuple(s) for n, s in ck.get("tasks", {}).items()}
        ck["path"] = str(path)
    except (TypeError, KeyError, AttributeError, ValueError) as e:
        raise CheckpointError(path, f"holds no learner state of this comic ({e!r})") from None
    return ck


def policy_of(ck: dict[str, Any], networks: Any) -> tuple[Any, Any]:
    """(params, obs_stats) of checkpoint `ck` as jax arrays, checked against the structure and
    shapes `networks` (built from the run's config) give them: what acting with its policy needs.
    The value heads are zeros where the checkpoint's do not fit (a task of other clips)."""
    from comic.agents.spec import init_obs_stats

    where = ck.get("path", "checkpoint")
    ts = ck["train_state"]
    template = jax.eval_shape(networks.init, jax.random.key(0))
    acting = {k: v for k, v in template.items() if k != "value"}
    params = restore_tree(acting, {k: ts.params.get(k) for k in acting}, where)
    try:  # the value heads, which acting does not use, where they fit this task's inputs
        params["value"] = restore_tree(template["value"], ts.params.get("value"), where)
    except CheckpointError:  # e.g. another number of clips in the value's clip one-hot
        params["value"] = jax.tree_util.tree_map(
            lambda t: np.zeros(t.shape, t.dtype), template["value"]
        )
    stats = restore_tree(
        init_obs_stats(networks.spec), serialization.to_state_dict(ts.obs_stats), where, False
    )
    return jax.tree_util.tree_map(jnp.asarray, (params, stats))


def run_config(run_dir: str | Path) -> TrainConfig:
    """The config saved in the run directory `run_dir` (its config.json)."""
    run_dir = Path(run_dir)
    where = f"run directory {run_dir}"
    if not run_dir.exists():
        raise UserError(where, "does not exist")
    if not run_dir.is_dir():
        raise UserError(where, "is a file")
    cfg_path = run_dir / "config.json"
    if not cfg_path.exists():
        raise UserError(where, "holds no config.json (not a comic run directory)")
    try:
        return config_from_dict(json.loads(cfg_path.read_text()))
    except (ValueError, TypeError, UserError) as e:
        raise UserError(cfg_path, f"unreadable ({e})") from None


def load_newest(
    run_dir: str | Path, tasks: dict[str, BatchedTask] | None = None
) -> tuple[Path, dict[str, Any]]:
    """The newest readable checkpoint of a run; an unreadable newer one is passed over, saying so.
    With `tasks` (those the run resumes with), one whose task snapshots do not fit them
    (`check_task_snapshots`) is unreadable too."""
    run_dir = Path(run_dir)
    found = checkpoint_files(run_dir)
    if not found:
        if checkpoint_files(run_dir, OLD_SUFFIX):
            read_checkpoint_file(checkpoint_files(run_dir, OLD_SUFFIX)[-1])  # raises, with the hint
        best = run_dir / "checkpoints" / f"{BEST}{SUFFIX}"
        hint = f"; its best policy is {best}, which a run may start from" if best.is_file() else ""
        raise CheckpointError(
            f"run directory {run_dir}", f"holds no checkpoint (the run saved none){hint}"
        )
    for i, path in enumerate(reversed(found)):
        try:
            ck = load_checkpoint(path)
            if tasks is not None:
                check_task_snapshots(ck, tasks)
            return path, ck
        except CheckpointError as e:
            older = found[-2 - i] if i + 1 < len(found) else None
            if older is None:
                raise
            print(f"warning: {e}; using the previous checkpoint {older.name}", file=sys.stderr)
    raise AssertionError("unreachable")


def check_run_dir(run_dir: Path, config: TrainConfig, resume: bool) -> None:
    """Refuse a run directory that would lose work or mix two runs: a fresh start where a run
    saved checkpoints, a resume with nothing to resume or with other options."""
    if run_dir.exists() and not run_dir.is_dir():
        raise RunError(f"--run-dir {run_dir}", "a file, not a directory")
    has_config = (run_dir / "config.json").exists()
    if resume:
        if not has_config:
            raise RunError(f"--resume {run_dir}", "no run there to resume (no config.json)")
        a, b = config_to_dict(run_config(run_dir)), config_to_dict(config)
        keys = [k for k in a if k not in RUN_CONTROL_FIELDS]
        diff = option_differences({k: a[k] for k in keys}, {k: b.get(k) for k in keys})
        if diff:
            raise RunError(
                f"--resume {run_dir}",
                "options differ from the run's config.json: " + "; ".join(diff)
                + " (resume with the run's own options, or start a new --run-dir)",
            )  # fmt: skip
        was, now = a["cluster"]["ray"], b["cluster"]["ray"]
        if (was is None) != (now is None):
            raise RunError(
                f"--ray {now}", f"the run in {run_dir} ran {'on Ray' if now is None else 'in one process'}"
                + (f" (--ray {was})" if was else "") + ": resume it the same way"
            )  # fmt: skip
        if not has_checkpoints(run_dir):
            raise RunError(
                f"--resume {run_dir}",
                "the run saved no checkpoint to resume from; start it again without --resume",
            )
    elif has_checkpoints(run_dir):
        raise RunExistsError(
            f"--run-dir {run_dir}",
            "already holds a run: continue it with --resume, or choose another --run-dir",
        )
    elif has_config:
        print(
            f"note: {run_dir} holds a run that saved no checkpoint: starting afresh",
            file=sys.stderr,
        )


def json_safe(d: dict[str, Any]) -> dict[str, Any]:
    """NaN and infinities as null, so the output is strict JSON."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def convert_checkpoints(run: Positional[str], trust_pickle: bool = False) -> None:
    """Rewrite the pickle checkpoints (step_*.pkl) of an earlier comic in a run directory as
    checkpoints of this format, beside them. Unpickling runs whatever code a file holds: convert
    only checkpoints you made yourself or trust.

    Args:
      run: the run directory.
      trust_pickle: required: you trust the pickles (they are loaded with `pickle.load`).
    """
    import pickle

    run_config(run)
    old = checkpoint_files(run, OLD_SUFFIX)
    if not old:
        raise CheckpointError(run, "no pickle checkpoints (step_*.pkl) to convert")
    if not trust_pickle:
        raise CheckpointError(
            run, "loading pickle checkpoints runs any code they hold: pass --trust-pickle if "
            "you trust them"
        )  # fmt: skip
    for path in old:
        with open(path, "rb") as f:
            payload = pickle.load(f)  # trusted by the user's --trust-pickle
        for name, (kind, data) in list(payload["tasks"].items()):
            if kind == "pickle":
                task = pickle.loads(data)
                payload["tasks"][name] = task_snapshot(task)
        new = save_checkpoint(Path(run), payload, keep=len(old) + len(checkpoint_files(run)))
        print(f"converted {path} -> {new}")
    print(f"the .pkl files are no longer read; delete them once {run} resumes")
