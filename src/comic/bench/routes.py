"""The routes to skills against core-hours: `comic bench routes --rl RUN --plan SET --distill RUN
--tune RUN --out routes.png`.

Pure RL (`comic train`), expert -> distillation (`comic plan`, then `comic distill`) and expert ->
distillation -> fine-tuning (then `comic train --init-from`), each route's whole-clip evaluations
(fraction of each clip tracked from its first frame, reward per step) against the core-hours the
route has spent by then: a stage's own wall-clock seconds (every stage ran on one core) after the
stages before it, the planning counted by the core-seconds its set's manifest records. Reads
only the runs' metrics.csv and the set's manifest.json; the last line printed is JSON of each
route's last evaluation and of each stage's share of its core-hours.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

from comic.bench.common import print_figures
from comic.errors import UserError

TRACKED = "eval/clip/normalised_episode_length"
REWARD = "eval/clip/reward_per_step"


def evaluations(run: Path, offset_s: float = 0.0) -> list[dict[str, float]]:
    """A run's evaluation rows: core-hours (its wall_s after `offset_s`), tracked, reward."""
    path = run / "metrics.csv"
    if not path.is_file():
        raise UserError(path, "is missing: not a run directory of comic train or distill")
    with open(path) as f:
        rows = [r for r in csv.DictReader(f) if r.get(TRACKED)]
    if not rows:
        raise UserError(path, "holds no whole-clip evaluation yet")
    return [
        {
            "core_hours": (offset_s + float(r["wall_s"])) / 3600,
            "tracked": float(r[TRACKED]),
            "reward_per_step": float(r[REWARD]),
        }
        for r in rows
    ]


def planning_seconds(expert_set: Path) -> float:
    """The core-seconds `comic plan` spent on a set's clips (its manifest)."""
    path = expert_set / "manifest.json"
    if not path.is_file():
        raise UserError(path, "is missing: not an expert set of comic plan")
    clips = json.loads(path.read_text())["clips"]
    return float(sum(c["core_seconds"] for c in clips.values()))


def routes(rl: Path, plan: Path, distill: Path, tune: Path | None) -> dict[str, list[dict]]:
    """Each route's curve; the distillation starts after the planning, the fine-tuning after both."""
    planned = planning_seconds(plan)
    distilled = evaluations(distill, planned)
    out = {"pure RL": evaluations(rl), "expert -> distillation": distilled}
    if tune is not None:
        out["expert -> distillation -> fine-tuning"] = evaluations(
            tune, distilled[-1]["core_hours"] * 3600
        )
    return out


def plot(curves: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for label, rows in curves.items():
        x = [r["core_hours"] for r in rows]
        for ax, key in zip(axes, ("tracked", "reward_per_step"), strict=True):
            ax.plot(x, [r[key] for r in rows], "o-", label=label)
    axes[0].set_ylabel("fraction of each clip tracked, whole clips")
    axes[1].set_ylabel("tracking reward per step, whole clips")
    for ax in axes:
        ax.set_xlabel("core-hours spent by the route")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    """Entry point of `comic bench routes`: print the table, write the plot, last line JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--rl", required=True, help="a run of comic train (pure RL)")
    p.add_argument("--plan", required=True, help="the expert set the distillation read")
    p.add_argument("--distill", required=True, help="a run of comic distill of that set")
    p.add_argument("--tune", help="a run of comic train --init-from the distillation")
    p.add_argument("--out", default="routes.png", help="the plot (PNG)")
    a = p.parse_args(argv)
    tune = Path(a.tune) if a.tune else None
    curves = routes(Path(a.rl), Path(a.plan), Path(a.distill), tune)
    plan_h = planning_seconds(Path(a.plan)) / 3600
    figures: dict[str, float] = {}
    for label, rows in curves.items():
        last = rows[-1]
        print(
            f"{label:40s} {last['core_hours']:5.2f} core-h: tracked {last['tracked']:.3f}, "
            f"reward per step {last['reward_per_step']:.3f}"
        )
        figures |= {f"{label}/{k}": v for k, v in last.items()}
    distill_h = curves["expert -> distillation"][-1]["core_hours"]
    shares = {"planning": plan_h, "distillation": distill_h - plan_h}
    if tune is not None:
        shares["fine-tuning"] = curves["expert -> distillation -> fine-tuning"][-1]["core_hours"]
        shares["fine-tuning"] -= distill_h
    total = sum(shares.values())
    for stage, hours in shares.items():
        print(f"  {stage:12s} {hours:5.2f} core-h ({hours / total:.0%} of the two-stage route)")
        figures[f"share/{stage}"] = hours / total
    plot(curves, Path(a.out))
    print(f"wrote {a.out}")
    print_figures(figures)


if __name__ == "__main__":
    main()
