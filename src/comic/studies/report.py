"""`comic report STUDY`: a study's tables in the paper's form, the paper's numbers beside ours.

Each table is one comparison of the paper (`TABLES`): its rows are settings (D and beta, an
architecture and a data regime, ...), ours is the mean ± standard error of a metrics.csv column
over the logged rows of the last `window` of each run (the paper's tables average "the logged
rewards" over the last 1/30 to 1/20 of a run), averaged over seeds where there are several (the
error then the standard error over the seeds). Tracking tables add the final evaluation's fraction
of whole clips tracked. Under each table, which setting won and whether its lead is larger than
twice the standard error of the difference; beside it, the learning curves of the comparison.
"""

from __future__ import annotations

import base64
import csv
import html
import json
import math
import platform
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import date
from pathlib import Path

from comic.studies import paper
from comic.studies.grid import RunSpec
from comic.studies.runner import finished, read_manifest, summary


@dataclass(frozen=True)
class Table:
    """One comparison: the runs of `kind` whose factors match `select`, one row per `keys`."""

    title: str
    kind: str
    keys: tuple[str, ...]
    select: dict[str, str] = field(default_factory=dict)
    paper: dict[tuple[str, ...], tuple] | None = None
    paper_note: str = ""
    """Where the paper's figure is when it gives no numbers (a plot), or what its numbers are."""

    @property
    def column(self) -> str:
        """What ours is: the tracking reward per tracking step, or the episode return."""
        return "tracking reward per step" if self.kind == "tracking" else "episode return"

    @property
    def slug(self) -> str:
        return "".join(c if c.isalnum() else "_" for c in self.title.lower()).strip("_")[:60]


def _transfer_tables(
    keys: tuple[str, ...], refs: tuple[tuple[str, str, dict | None], ...]
) -> list[Table]:
    return [
        Table(title, "transfer", keys, {"task": task}, numbers, "" if numbers else "a plot")
        for title, task, numbers in refs
    ]


TABLES: dict[str, list[Table]] = {
    "latent-kl": [
        Table("Table 1: tracking reward per step", "tracking", ("D", "beta"), {}, paper.TABLE_1),
        *_transfer_tables(
            ("D", "beta"),
            (
                ("Figure 6: go-to-target return", "go_to_target", None),
                ("Table 2: gaps return", "gaps", paper.TABLE_2),
                ("Table 3: walls return", "walls", paper.TABLE_3),
            ),
        ),
    ],
    "architectures": [
        Table("Figure 7: tracking reward per step", "tracking", ("architecture", "data"),
              paper_note="a plot"),
        *_transfer_tables(
            ("architecture", "data"),
            (
                ("Table 4: go-to-target return", "go_to_target", paper.TABLE_4),
                ("Table 5: gaps return", "gaps", paper.TABLE_5),
                ("Table 6: walls return", "walls", paper.TABLE_6),
            ),
        ),
    ],
    "value-heads": [
        Table("Figure 5: tracking reward per step", "tracking", ("value heads", "clip id"),
              paper_note="a plot: per-term heads learn faster, the same in the end"),
    ],
    "joint": [
        Table("Tracking reward per step with and without joint training", "tracking",
              ("trained with",), paper_note="in the text: joint training slightly degrades it"),
        *_transfer_tables(
            ("trained with",),
            (("Figure 8: get-up return", "get_up", None), ("Figure 8: catch return", "catch", None)),
        ),
    ],
    "two-stage": [
        Table("Tracking reward per step, one stage against two", "tracking", ("route",),
              paper_note="not measured in the paper (section 6 argues one stage is simpler)"),
        *_transfer_tables(("route",), (("Go-to-target return over each", "go_to_target", None),)),
    ],
}  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Figures of one run, and of the runs of one setting.
# ---------------------------------------------------------------------------------------------


def read_rows(path: Path) -> list[dict[str, str]]:
    """A run's metrics.csv rows ([] when it has none yet)."""
    csv_path = path / "metrics.csv"
    if not csv_path.is_file():
        return []
    with open(csv_path, newline="") as f:
        return list(csv.DictReader(f))


def curve(rows: list[dict[str, str]], column: str) -> tuple[list[float], list[float]]:
    """(env steps, values) of the rows where `column` is a finite number."""
    steps, values = [], []
    for row in rows:
        try:
            x, s = float(row.get(column) or "nan"), float(row["env_steps"])
        except (KeyError, ValueError):
            continue
        if math.isfinite(x):
            steps.append(s)
            values.append(x)
    return steps, values


def tracking_curve(path: Path, rows: list[dict[str, str]]) -> tuple[list[float], list[float]]:
    """(env steps, tracking reward per tracking step): `reward_per_step`, or in a joint run
    (whose `reward_per_step` mixes its tasks) the sum of its `reward/tracking/*` terms, which are
    shares of all the environments' steps, over the tracking task's share of the environments."""
    terms = [k for k in (rows[0] if rows else {}) if k.startswith("reward/tracking/")]
    if not terms:
        return curve(rows, "reward_per_step")
    config = json.loads((path / "config.json").read_text())
    envs = int(config["num_envs"])
    fractions = [float(j.partition("=")[2]) for j in config.get("joint", [])]
    share = (envs - sum(max(1, round(f * envs)) for f in fractions)) / envs
    steps, values = [], []
    for row in rows:
        try:
            x = sum(float(row[k]) for k in terms) / share
        except (KeyError, ValueError):
            continue
        if math.isfinite(x):
            steps.append(float(row["env_steps"]))
            values.append(x)
    return steps, values


def run_curve(path: Path, table_kind: str) -> tuple[list[float], list[float]]:
    """The curve a table reads from the run in `path`."""
    rows = read_rows(path)
    if table_kind == "tracking":
        return tracking_curve(path, rows)
    return curve(rows, "episode_return")


def whole_clips_tracked(path: Path) -> float | None:
    """The final evaluation's fraction of whole clips tracked (a joint run's tracking task's)."""
    final = path / "final_eval.json"
    if not final.is_file():
        return None
    figures = json.loads(final.read_text())
    for key in (
        "eval/clip/normalised_episode_length",
        "eval/tracking/clip/normalised_episode_length",
    ):
        if key in figures:
            return float(figures[key])
    return None


def mean_se(xs: list[float]) -> tuple[float, float]:
    """The mean and its standard error (sample standard deviation over sqrt(n); 0 for one)."""
    n = len(xs)
    mean = sum(xs) / n
    if n < 2:
        return mean, 0.0
    var = sum((x - mean) ** 2 for x in xs) / (n - 1)
    return mean, math.sqrt(var / n)


def window_values(steps: list[float], values: list[float], window: float) -> list[float]:
    """The values logged in the last `window` of the run's steps (at least the last one)."""
    if not steps:
        return []
    start = steps[-1] - window * steps[-1]
    kept = [v for s, v in zip(steps, values, strict=True) if s >= start]
    return kept or values[-1:]


def combine(per_run: list[tuple[float, float]]) -> tuple[float, float]:
    """One setting over its runs (seeds): a run's own (mean, s.e.); several runs, the mean of
    their means and the standard error over them."""
    if len(per_run) == 1:
        return per_run[0]
    return mean_se([m for m, _ in per_run])


@dataclass(frozen=True)
class Row:
    key: tuple[str, ...]
    mean: float
    se: float
    runs: int
    tracked: float | None = None
    """Tracking: the final evaluation's fraction of whole clips tracked (mean over the runs)."""


def table_rows(study_dir: Path, runs: list[RunSpec], table: Table, window: float) -> list[Row]:
    """Ours, one row per setting that has finished runs, in the grid's order."""
    groups: dict[tuple[str, ...], list[RunSpec]] = {}
    for r in runs:
        if r.kind != table.kind or any(r.factors.get(k) != v for k, v in table.select.items()):
            continue
        if finished(study_dir, r):
            groups.setdefault(tuple(r.factors.get(k, "") for k in table.keys), []).append(r)
    out = []
    for key, members in groups.items():
        per_run, tracked = [], []
        for r in members:
            path = study_dir / r.name
            values = window_values(*run_curve(path, table.kind), window)
            if values:
                per_run.append(mean_se(values))
            t = whole_clips_tracked(path) if table.kind == "tracking" else None
            if t is not None:
                tracked.append(t)
        if per_run:
            m, se = combine(per_run)
            t_mean = sum(tracked) / len(tracked) if tracked else None
            out.append(Row(key, m, se, len(per_run), t_mean))
    return out


def verdict(rows: list[Row], keys: tuple[str, ...]) -> str:
    """Which setting won, and whether its lead over the next is larger than twice the standard
    error of the difference."""
    if len(rows) < 2:
        return "Fewer than two settings have finished: no comparison yet."
    best, second = sorted(rows, key=lambda r: r.mean, reverse=True)[:2]
    diff, err = best.mean - second.mean, math.hypot(best.se, second.se)
    larger = diff > 2 * err
    return (
        f"Best: {_label(keys, best.key)} at {_pm(best.mean, best.se)}, ahead of "
        f"{_label(keys, second.key)} at {_pm(second.mean, second.se)} by {_num(diff, best.mean)}: "
        f"{'larger' if larger else 'not larger'} than twice the difference's standard error "
        f"({_num(2 * err, best.mean)})."
    )


def _label(keys: tuple[str, ...], key: tuple[str, ...]) -> str:
    return ", ".join(f"{k}={v}" for k, v in zip(keys, key, strict=True))


def _decimals(x: float) -> int:
    return 0 if abs(x) >= 100 else 1 if abs(x) >= 10 else 3


def _num(x: float, like: float | None = None) -> str:
    """`x` to the decimals that `like` (default `x`) deserves: returns in the hundreds whole, a
    reward per step to three places."""
    return f"{x:.{_decimals(x if like is None else like)}f}"


def _pm(mean: float, se: float) -> str:
    return f"{_num(mean)} ± {_num(se, mean)}"


def _paper_cell(table: Table, key: tuple[str, ...]) -> str:
    if table.paper is None:
        return table.paper_note or "—"
    value = table.paper.get(key)
    if value is None:
        return "—"
    return " ± ".join(f"{v:g}" for v in value)  # as the paper prints them


def table_lines(table: Table, rows: list[Row]) -> list[str]:
    """The table in markdown: a row per setting, ours beside the paper's."""
    tracking = table.kind == "tracking"
    head = [*table.keys, f"ours: {table.column}", "runs"]
    head += ["whole clips tracked (final eval)"] if tracking else []
    head += ["paper"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        cells = [*row.key, _pm(row.mean, row.se), str(row.runs)]
        if tracking:
            cells.append("—" if row.tracked is None else f"{row.tracked:.3f}")
        cells.append(_paper_cell(table, row.key))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def plot_curves(
    study_dir: Path, runs: list[RunSpec], table: Table, path: Path, window: float
) -> bool:
    """The comparison's learning curves (each run's `column` over env steps, a colour per
    setting, the reported window shaded); False when no run has rows yet."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    colours: dict[tuple[str, ...], str] = {}
    drawn, last = False, 0.0
    for r in runs:
        if r.kind != table.kind or any(r.factors.get(k) != v for k, v in table.select.items()):
            continue
        steps, values = run_curve(study_dir / r.name, table.kind)
        if not steps:
            continue
        key = tuple(r.factors.get(k, "") for k in table.keys)
        first = key not in colours
        colours.setdefault(key, f"C{len(colours) % 10}")
        ax.plot([s / 1e6 for s in steps], values, color=colours[key], lw=1,
                label=_label(table.keys, key) if first else None)  # fmt: skip
        drawn, last = True, max(last, steps[-1])
    if drawn:
        ax.axvspan((1 - window) * last / 1e6, last / 1e6, color="0.9", zorder=0)
        ax.set_xlabel("env steps (millions)")
        ax.set_ylabel(table.column)
        ax.set_title(table.title, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
        fig.tight_layout()
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=90)
    plt.close(fig)
    return drawn


def _machine() -> str:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import os

    return f"{os.cpu_count()} CPUs{f' ({model})' if model else ''}, {platform.system()}"


def header_lines(name: str, options: dict, states: dict[str, list[str]]) -> list[str]:
    """Title, scale (tiny scale said at the top), the command, the date and the machine."""
    scale = options["scale"]
    command = f"comic study {name} --scale {scale['name']} --seeds {options['seeds']}"
    command += f" --steps {scale['tracking_steps']} --transfer-steps {scale['transfer_steps']}"
    command += f" --cmu {options['cmu']}" if options.get("cmu") else ""
    lines = [f"# Study {name}", ""]
    if scale["name"] != "paper":
        lines += [
            f"**Tiny scale** ({scale['name']}): {scale['tracking_steps']:,} env steps per tracking "
            f"run and {scale['transfer_steps']:,} per transfer run, against the paper's 6e9 and "
            "1e9-3e9, and networks of the 'cpu' preset. These figures show the pipeline and its "
            "first trends, not the paper's claims.",
            "",
        ]
    lines += [
        f"Command: `{command}`; report of {date.today().isoformat()}, on {_machine()}.",
        f"The paper's scale: `comic study {name} --scale paper --ray HOST:PORT --cpus N`.",
        f"Ours: mean ± standard error over the logged rows of the last {scale['window']:.0%} "
        "of each run (over seeds where there are several).",
        "",
        "Runs: " + ", ".join(f"{len(v)} {k}" for k, v in states.items()) + ".",
        "",
    ]
    return lines


def write_report(study_dir: Path, html_too: bool = False) -> Path:
    """STUDY/report.md (and report.html, with the figures inside) from the study's finished
    runs; figures in STUDY/figures. Returns the markdown's path."""
    name, options, runs = read_manifest(study_dir)
    window = float(options["scale"]["window"])
    states = summary(study_dir, runs)
    lines = header_lines(name, options, states)
    for table in TABLES[name]:
        rows = table_rows(study_dir, runs, table, window)
        lines += [f"## {table.title}", ""]
        lines += table_lines(table, rows) if rows else ["No finished run yet."]
        lines += ["", verdict(rows, table.keys), ""]
        png = study_dir / "figures" / f"{table.slug}.png"
        if plot_curves(study_dir, runs, table, png, window):
            lines += [f"![{table.title}](figures/{png.name})", ""]
    if states["failed"] or states["skipped"]:
        lines += ["## Runs that did not finish", ""]
        lines += [f"- {state}: {r}" for state in ("failed", "skipped") for r in states[state]]
    path = study_dir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    if html_too:
        (study_dir / "report.html").write_text(to_html(lines, study_dir))
    return path


def to_html(lines: Iterable[str], base: Path) -> str:
    """The report's markdown as one HTML page (headings, tables, paragraphs, images inline)."""
    out = ["<!doctype html><meta charset='utf-8'><title>comic study</title>",
           "<style>body{font-family:sans-serif;max-width:60em;margin:2em auto}"
           "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 8px}</style>"]  # fmt: skip
    in_table = False
    for line in lines:
        if line.startswith("|"):
            if line.startswith("|---"):
                continue
            tag = "th" if not in_table else "td"
            out += [] if in_table else ["<table>"]
            in_table = True
            cells = [html.escape(c.strip()) for c in line.strip("|").split("|")]
            out.append("<tr>" + "".join(f"<{tag}>{c}</{tag}>" for c in cells) + "</tr>")
            continue
        if in_table:
            out.append("</table>")
            in_table = False
        if line.startswith("!["):
            src = line[line.index("(") + 1 : -1]
            data = base64.b64encode((base / src).read_bytes()).decode()
            out.append(f"<p><img src='data:image/png;base64,{data}'></p>")
        elif line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            out.append(f"<h{level}>{html.escape(line.lstrip('# '))}</h{level}>")
        elif line.strip():
            text = html.escape(line).replace("**", "")
            out.append(f"<p>{text.replace('`', '')}</p>")
    out += ["</table>"] if in_table else []
    return "\n".join(out) + "\n"
