"""Errors that users see: each names the file or option and what is wrong with it. `comic.cli.main`
prints any of them as one line, `error: <what> <where>: <why>`, and exits with `status`."""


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


class OptionError(UserError, ValueError):
    """A configuration value out of its range: `where` is the field's name (the command line's
    option names it `--field-name`), `value` its value."""

    status = 2

    def __init__(self, field: str, value: object, problem: str):
        self.field, self.value = field, value
        super().__init__(field, problem)

    def __str__(self) -> str:
        return f"{self.field} {self.problem}, got {self.value!r}"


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
