"""What every benchmark's entry point shares."""

from __future__ import annotations

import json


def print_figures(figures: dict) -> None:
    """Print the named figures as the last line: one JSON object, floats rounded to 4 places."""
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in figures.items()}))
