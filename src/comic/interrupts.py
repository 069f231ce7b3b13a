"""A Ctrl-C at any moment of a command stops it: one line and exit 130, never a traceback, never
ignored.

Python turns SIGINT into a KeyboardInterrupt raised wherever the interpreter is. Raised while a
compiled extension initialises (numpy, jaxlib, MuJoCo), it can become another error or crash the
interpreter; raised inside a garbage-collector callback (JAX has one), it is printed as
"Exception ignored" and dropped, and a run setting itself up would train to its end. So:

- `install(defer=True)` (the entry point, before the heavy imports): a SIGINT only sets
  `requested` (a second one raises); `arm()` (once the command's modules are imported; for
  `comic train` and `transfer`, where their loop starts, after the set-up's compilation) raises
  it then, and from then on a SIGINT raises at once, as Python's own handler does, and sets
  `requested` as well;
- `raise_if_requested` raises a SIGINT that something swallowed, at the boundary of a long loop
  (`comic.agents.train.stop_on_signals`); a swallowed one is not printed (`sys.unraisablehook`).
"""

from __future__ import annotations

import signal
import sys
import threading
from typing import Any

requested = threading.Event()
"""Set by every SIGINT since `install`."""


def _defer(signum: int, frame: Any) -> None:
    if requested.is_set():  # a second Ctrl-C: stop now
        raise KeyboardInterrupt
    requested.set()


def _raise(signum: int, frame: Any) -> None:
    requested.set()
    raise KeyboardInterrupt


def _unraisable(hook: Any) -> Any:
    def unraisable(info: Any) -> None:
        if not isinstance(info.exc_value, KeyboardInterrupt):  # those count through `requested`
            hook(info)

    return unraisable


def install(defer: bool = False) -> None:
    """Make SIGINT remembered as well as raised, or with `defer` remembered only (until `arm`).
    Only the main thread sets handlers."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _defer if defer else _raise)
        if not getattr(sys.unraisablehook, "comic", False):
            sys.unraisablehook = _unraisable(sys.unraisablehook)
            sys.unraisablehook.comic = True  # type: ignore[attr-defined]


def arm() -> None:
    """From now on a SIGINT raises; one that came while deferred raises now."""
    install()
    raise_if_requested()


def deferred() -> bool:
    """Whether a SIGINT is now only noted (`install(defer=True)`, not yet `arm`ed)."""
    return signal.getsignal(signal.SIGINT) is _defer


def raise_if_requested() -> None:
    """Raise the KeyboardInterrupt of a SIGINT that something swallowed or deferred."""
    if requested.is_set():
        raise KeyboardInterrupt
