"""Errors that users see: each names the file or option and what is wrong with it. `comic.cli.main`
prints any of them as one line, `error: <what> <where>: <why>`, and exits with `status`."""

from __future__ import annotations

from pathlib import Path


class Stopped(Exception):
    """A run that stopped on request (Ctrl-C, SIGTERM) with its work saved: `comic.cli.main` prints
    the message (where it was saved and how to continue) and exits 130, the shell's status of a
    stop by Ctrl-C."""

    status = 130


def runnable(command: str) -> str:
    """`command` (starting with `comic`) as a user can paste it: `uv run comic ...` where this
    process was started by `uv run` (whose PATH, not the user's shell's, holds `comic`) or where
    `comic` is not on the PATH."""
    import os
    import shutil

    under_uv = "UV_RUN_RECURSION_DEPTH" in os.environ
    return f"uv run {command}" if under_uv or not shutil.which("comic") else command


class UserError(Exception):
    """A mistake of the user's (a bad option, path, run directory or checkpoint), not a bug."""

    status = 1

    def __init__(self, where: object, problem: str):
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{self.where}: {problem}")


class ClipError(UserError, ValueError):
    """A clip file or clip argument is unusable: missing, truncated, corrupt, wrong shape, NaN, unknown id."""

    def __init__(self, source: object, problem: str):
        super().__init__(source, problem)
        self.source = self.where


class CheckpointError(UserError, ValueError):
    """A checkpoint file or run directory cannot be read: missing, truncated, corrupt, a pickle."""


class OptionError(UserError):
    """A configuration value out of its range: `where` is the field's name (the command line's
    option names it `--field-name`), `value` its value. No ValueError, which tyro would catch
    and draw as a box of its own."""

    status = 2

    def __init__(self, field: str, value: object, problem: str):
        self.field, self.value = field, value
        super().__init__(field, problem)

    def __str__(self) -> str:
        return f"{self.field} {self.problem}, got {self.value!r}"

    @property
    def option(self) -> str:
        """The command-line option of the field (`total_steps` is `--steps`)."""
        return "--" + {"total_steps": "steps"}.get(self.field, self.field).strip("_").replace(
            "_", "-"
        )


def error_line(e: UserError) -> str:
    """The line a command prints for `e`: `error: <what> <where>: <why>`."""
    if isinstance(e, OptionError):
        value = "" if e.value is None else f" {e.value}"
        return f"error: {e.option}{value}: {e.problem}"
    return f"error: {e}"


def require_finite(options: object) -> None:
    """Refuse NaN and infinite float fields of the dataclass `options` (NaN passes every range
    check written `x < bound`)."""
    import dataclasses
    import math

    for f in dataclasses.fields(options):  # type: ignore[arg-type]
        value = getattr(options, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise OptionError(f.name, value, "must be a finite number")


class RunError(UserError, ValueError):
    """A run directory that cannot be used as asked: nothing to resume, another run's options."""


class RunExistsError(UserError, FileExistsError):
    """A fresh run asked for in a directory that holds a run's checkpoints (they would be lost)."""


def _check_writable_dir(directory: Path, where: str) -> None:
    """Refuse unless files can be created in `directory` (or in the ancestor it would be made in)."""
    import tempfile

    existing = directory
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise UserError(where, f"{existing} is a file, not a directory")
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as e:
        raise UserError(where, f"cannot write in {existing} ({e.strerror})") from None


def check_output_file(path: str | Path, option: str) -> None:
    """Refuse an output file `path` (the value of `option`) that is a directory or unwritable."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{option} {path}", "is a directory, not a file")
    _check_writable_dir(path.parent, f"{option} {path}")


def check_output_dir(path: str | Path, option: str) -> None:
    """Refuse an output directory `path` (the value of `option`) that is a file or unwritable."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{option} {path}", "is a file, not a directory")
    _check_writable_dir(path, f"{option} {path}")
