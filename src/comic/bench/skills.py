"""Learning curves of tracking runs: `comic bench skills RUN[=LABEL] ... --out curves.png`.

For each run directory (of `comic train`), the whole-clip figures of its periodic evaluations
(fraction of each clip tracked from its first frame, and reward per step) against wall-clock
hours and against env steps, in one 2 x 2 figure; the last line printed is a JSON object of each
run's last and best evaluation. Reads only metrics.csv, so it can plot a run while it trains.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from comic.bench.common import print_figures
from comic.errors import UserError

FIGURES = (
    ("eval/clip/normalised_episode_length", "fraction of each clip tracked, whole clips"),
    ("eval/clip/reward_per_step", "tracking reward per step, whole clips"),
)


def read_evaluations(run: Path) -> list[dict[str, float]]:
    """The rows of a run's metrics.csv that hold an evaluation: env_steps, wall_s and FIGURES."""
    rows = []
    with open(run / "metrics.csv") as f:
        for r in csv.DictReader(f):
            if r.get(FIGURES[0][0]):
                keys = ("env_steps", "wall_s", *(k for k, _ in FIGURES))
                rows.append({k: float(r[k]) for k in keys})
    return rows


def plot(curves: dict[str, list[dict[str, float]]], path: Path, goals: tuple[float, float]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharey="row")
    for row, ((key, label), goal) in enumerate(zip(FIGURES, goals, strict=True)):
        for col, (x, xlabel, scale) in enumerate(
            (("wall_s", "wall-clock hours", 3600.0), ("env_steps", "env steps (millions)", 1e6))
        ):
            ax = axes[row, col]
            for name, rows in curves.items():
                ax.plot(
                    [r[x] / scale for r in rows], [r[key] for r in rows], marker=".", label=name
                )
            ax.axhline(goal, color="gray", ls="--", label="goal")
            ax.set_xlabel(xlabel)
            ax.grid(alpha=0.3)
        axes[row, 0].set_ylabel(label, fontsize=9)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Tracking the bundled clips: the mean policy from every clip's first frame")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="comic bench skills", description=__doc__)
    parser.add_argument("runs", nargs="+", help="run directories, each RUN or RUN=LABEL")
    parser.add_argument("--out", type=Path, default=Path("bench_out/skills.png"))
    parser.add_argument("--goals", type=float, nargs=2, default=(0.85, 0.5))
    args = parser.parse_args(argv)
    curves = {}
    for spec in args.runs:
        run, _, label = spec.partition("=")
        rows = read_evaluations(Path(run))
        if not rows:
            raise UserError(run, "no evaluation in its metrics.csv yet")
        curves[label or Path(run).name] = rows
    plot(curves, args.out, tuple(args.goals))
    print(f"wrote {args.out}")
    figures: dict[str, float] = {}
    for name, rows in curves.items():
        last = rows[-1]
        figures[f"{name}/env_steps"] = last["env_steps"]
        figures[f"{name}/hours"] = last["wall_s"] / 3600
        for key, _ in FIGURES:
            short = key.rsplit("/", 1)[-1]
            figures[f"{name}/last/{short}"] = last[key]
            figures[f"{name}/best/{short}"] = max(r[key] for r in rows)
    print_figures(figures)


if __name__ == "__main__":
    main()
