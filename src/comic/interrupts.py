"""A Ctrl-C at any moment of a command stops it: one line and exit 130, never a traceback, never
ignored.

Python turns SIGINT into a KeyboardInterrupt raised wherever the interpreter is, and an exception
raised inside a garbage-collector callback (JAX has one) is printed as "Exception ignored" and
dropped: a Ctrl-C while a run sets itself up could be lost and the run train to its end. So
`install` makes SIGINT also set `requested`, which `raise_if_requested` turns back into the
KeyboardInterrupt at the next boundary of a long loop (`comic.agents.train.stop_on_signals`)."""

from __future__ import annotations

import signal
import threading
from typing import Any

requested = threading.Event()
"""Set by every SIGINT since `install`."""


def _handler(signum: int, frame: Any) -> None:
    requested.set()
    raise KeyboardInterrupt


def install() -> None:
    """Make SIGINT remembered as well as raised (the main thread only sets handlers)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _handler)


def raise_if_requested() -> None:
    """Raise the KeyboardInterrupt of a SIGINT that something swallowed."""
    if requested.is_set():
        raise KeyboardInterrupt
