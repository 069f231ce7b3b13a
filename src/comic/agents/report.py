"""`comic report RUN`: how a run's learner behaved, read from its metrics.csv and config.json.

V-MPO (paper section 3; Song et al. 2020) keeps each policy update inside a trust region: the
KL of the policy to its target network, of the mean and of the covariance (and, for the mixture
low level, of the weights), under bounds epsilon that Lagrange multipliers alpha enforce. A run
whose KLs sit far above their bounds, or whose multipliers climb without holding them, is a run
that may forget what it learnt; so the report puts every KL beside its bound, and the evaluation's
best beside what the run kept of it after its peak. It reads only the files, so it can report on
a run while it trains.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import NamedTuple

from comic.errors import UserError

KL_BOUNDS = (
    ("kl_mean", "epsilon_mean", "mean"),
    ("kl_cov", "epsilon_cov", "covariance"),
    ("kl_weights", "epsilon_weights", "mixture weights"),
)
"""(metrics.csv column under learner/, its VMPOConfig bound, what it constrains)."""

MEAN_GOAL, ROW_GOAL = 2.0, 10.0
"""What a held trust region means here: each KL's mean over the run within twice its bound, and
no logged row (a mean over `log_every_updates` updates) above ten times it."""


class KLSummary(NamedTuple):
    """One KL over a run, in multiples of its bound."""

    name: str
    bound: float
    mean_ratio: float
    """The mean over the logged rows, over the bound."""
    max_ratio: float
    """The largest logged row, over the bound."""

    @property
    def held(self) -> bool:
        return self.mean_ratio <= MEAN_GOAL and self.max_ratio <= ROW_GOAL


class EvalSummary(NamedTuple):
    """The run's periodic evaluations of one figure."""

    key: str
    best: float
    best_steps: int
    worst_after_best: float
    """The lowest evaluation from the best one on (the best included)."""
    last: float

    @property
    def held_fraction(self) -> float:
        """What the run kept of its best: the worst evaluation after the best, over the best."""
        return self.worst_after_best / self.best if self.best > 0 else math.nan


def read_run(run: Path) -> tuple[dict, list[dict[str, str]]]:
    """(config.json as a dict, metrics.csv's rows) of run directory `run`."""
    for name in ("config.json", "metrics.csv"):
        if not (run / name).is_file():
            raise UserError(run, f"no {name} here: is it a run directory of comic train?")
    with open(run / "config.json") as f:
        config = json.load(f)
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise UserError(run / "metrics.csv", "has no rows yet")
    return config, rows


def column(rows: list[dict[str, str]], key: str) -> tuple[list[int], list[float]]:
    """(env steps, values) of the rows where `key` holds a finite number."""
    steps, values = [], []
    for r in rows:
        v = r.get(key, "")
        if v not in ("", None) and math.isfinite(float(v)):
            steps.append(int(float(r["env_steps"])))
            values.append(float(v))
    return steps, values


def kl_summaries(config: dict, rows: list[dict[str, str]]) -> list[KLSummary]:
    """Each KL that the run constrains, beside its bound (the weights' only for the mixture)."""
    vmpo = config.get("vmpo", {})
    mixture = config.get("network", {}).get("architecture") == "mixture"
    out = []
    for key, bound_name, label in KL_BOUNDS:
        if key == "kl_weights" and not mixture:
            continue
        _, kls = column(rows, f"learner/{key}")
        if not kls or bound_name not in vmpo:
            continue
        bound = float(vmpo[bound_name])
        out.append(KLSummary(label, bound, sum(kls) / len(kls) / bound, max(kls) / bound))
    return out


def eval_summary(rows: list[dict[str, str]], key: str) -> EvalSummary | None:
    """The best of the periodic evaluations of `key` and what followed it (None: no evaluation)."""
    steps, values = column(rows, key)
    if not values:
        return None
    i = max(range(len(values)), key=values.__getitem__)
    return EvalSummary(key, values[i], steps[i], min(values[i:]), values[-1])


def report_lines(run: Path, config: dict, rows: list[dict[str, str]]) -> list[str]:
    """The report as printed: the KLs against their bounds, the multipliers, the evaluations."""
    last = rows[-1]
    lines = [f"{run}: {int(float(last['env_steps'])):,} env steps, {len(rows)} rows"]
    lines.append(f"  {'KL to the target':22s} {'bound':>8s} {'run mean':>10s} {'worst row':>10s}")
    for s in kl_summaries(config, rows):
        verdict = (
            "held" if s.held else f"OVER (goal: mean <= {MEAN_GOAL:g}x, rows <= {ROW_GOAL:g}x)"
        )
        lines.append(
            f"  {s.name:22s} {s.bound:8.2g} {s.mean_ratio:9.2f}x {s.max_ratio:9.1f}x  {verdict}"
        )
    for key in ("temperature", "alpha_mean", "alpha_cov", "entropy", "explained_variance"):
        _, xs = column(rows, f"learner/{key}")
        if xs:
            lines.append(f"  {key:22s} first {xs[0]:9.3g}  last {xs[-1]:9.3g}  max {max(xs):9.3g}")
    for key in ("eval/clip/normalised_episode_length", "eval/reward_per_step"):
        e = eval_summary(rows, key)
        if e is not None:
            lines.append(
                f"  {key}: best {e.best:.3f} at {e.best_steps:,} steps, worst after it "
                f"{e.worst_after_best:.3f} (kept {e.held_fraction:.3f} of the best), last {e.last:.3f}"
            )
    return lines


PANELS = (
    (
        "reward per step (and whole clips tracked)",
        (
            "reward_per_step",
            "eval/reward_per_step",
            "eval/clip/reward_per_step",
            "eval/clip/normalised_episode_length",
        ),
    ),
    ("KL / its bound", ()),
    ("multipliers", ("learner/temperature", "learner/alpha_mean", "learner/alpha_cov")),
    ("policy entropy (nats)", ("learner/entropy",)),
    ("value: explained variance", ("learner/explained_variance",)),
    ("latent KL to N(0, I)", ("learner/latent_kl",)),
)


def plot_report(config: dict, rows: list[dict[str, str]], path: Path, title: str) -> None:
    """Six panels over env steps: reward (training and evaluations), each KL over its bound (log
    scale, the bound at 1 and the row goal dashed), the multipliers (log), the entropy, the value's
    explained variance and the latent KL."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(14, 7))
    for ax, (label, keys) in zip(axes.flat, PANELS, strict=True):
        if label.startswith("KL"):
            vmpo = config.get("vmpo", {})
            for key, bound_name, name in KL_BOUNDS:
                steps, xs = column(rows, f"learner/{key}")
                if xs and bound_name in vmpo and max(xs) > 0:
                    b = float(vmpo[bound_name])
                    ax.plot([s / 1e6 for s in steps], [max(x / b, 1e-4) for x in xs], label=name)
            ax.axhline(1.0, color="k", lw=1, label="bound")
            ax.axhline(ROW_GOAL, color="gray", ls="--", lw=1, label=f"{ROW_GOAL:g}x")
            ax.set_yscale("log")
        for key in keys:
            steps, xs = column(rows, key)
            if xs:
                style = {"marker": "o", "ms": 3} if key.startswith("eval/") else {"lw": 1}
                ax.plot([s / 1e6 for s in steps], xs, label=key.removeprefix("learner/"), **style)
        if label == "multipliers":
            ax.set_yscale("log")
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("env steps (millions)", fontsize=8)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def report(run: str, /, out: str | None = None) -> None:
    """Report how a run's learner behaved: each V-MPO KL beside its bound (the run's mean and its
    worst logged row, in multiples of the bound), the multipliers, entropy and value fit, and the
    best evaluation beside what the run kept of it; and a plot of them over env steps.

    Args:
        run: A run directory of comic train or comic transfer.
        out: The plot's PNG path (default: RUN/report.png).
    """
    from comic.errors import check_output_file

    path = Path(run)
    config, rows = read_run(path)
    png = Path(out) if out else path / "report.png"
    check_output_file(png, "--out")
    for line in report_lines(path, config, rows):
        print(line)
    plot_report(config, rows, png, f"{path.name}: the learner over the run")
    print(f"wrote {png}")
