"""The `comic` command's entry point: `comic.cli.main`, with a Ctrl-C while the CLI itself is
imported (a second or so) ending it as a Ctrl-C later does: one line and exit 130."""

from __future__ import annotations

import sys

from comic import interrupts


def main() -> None:
    interrupts.install(defer=True)  # the heavy imports' time: comic.cli arms it
    try:
        from comic.cli import main as cli
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    except Exception:
        if not interrupts.requested.is_set():
            raise
        print("interrupted", file=sys.stderr)  # what an extension's import made of the Ctrl-C
        sys.exit(130)
    cli()
