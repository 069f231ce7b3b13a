"""The imitation teacher alone, no learning, by its parameters (`comic bench teacher`).

Each teacher (`TrackingConfig` teacher_lookahead, teacher_kp, teacher_kd) drives the tracking task
on the bundled deepmimic clips: every clip once from its first frame (whole clips) and 32 episodes
from random starts, the figures of the learning benchmark (`benchmarks.learning.FIGURES`). The
open-loop teacher (1, 0, 0) is the baseline of the printed ratios.

    comic bench teacher                       # the default grid, about a minute on one core
    comic bench teacher --teachers 1,0,0 2,1,1
"""

from __future__ import annotations

import argparse

from benchmarks.common import print_figures
from benchmarks.learning import FIGURES, teacher_figures

GRID = ("1,0,0", "1,0.5,0", "2,0.5,0", "2,1,0", "2,0.5,1", "2,1,1", "2,1,2", "3,1,1")
"""lookahead,kp,kd of the default sweep; (2, 1, 1) is `TrackingConfig`'s default."""


def parse_teacher(text: str) -> dict[str, float]:
    """'lookahead,kp,kd' -> TrackingConfig fields; a clear error naming the bad value."""
    try:
        lookahead, kp, kd = text.split(",")
        fields = {
            "teacher_lookahead": int(lookahead),
            "teacher_kp": float(kp),
            "teacher_kd": float(kd),
        }
    except ValueError:
        raise SystemExit(
            f"error: --teachers {text!r}: expected lookahead,kp,kd (e.g. 2,1,1)"
        ) from None
    return fields


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--teachers", nargs="+", default=list(GRID), help="lookahead,kp,kd each")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    teachers = [(t, parse_teacher(t)) for t in args.teachers]
    print(f"{'teacher':>12} " + " ".join(f"{name:>24}" for name, _ in FIGURES))
    out: dict[str, float] = {}
    base = None
    for text, fields in teachers:
        figures = teacher_figures(args.seed, **fields)
        base = base or (figures if text == "1,0,0" else None)
        ratio = f"  x{figures[-1] / base[-1]:.2f} of open loop" if base else ""
        print(f"{text:>12} " + " ".join(f"{v:24.3f}" for v in figures) + ratio, flush=True)
        out |= {f"{text}/{name}": v for (name, _), v in zip(FIGURES, figures, strict=True)}
    print_figures(out)


if __name__ == "__main__":
    main()
