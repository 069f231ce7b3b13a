"""`comic study NAME`: one of the paper's experiments, run as a grid of ordinary runs."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Literal

from tyro.conf import Positional

from comic.errors import OptionError, UserError
from comic.studies import grid

StudyName = Literal["latent-kl", "architectures", "value-heads", "joint", "two-stage"]


def study(
    name: Positional[StudyName],
    scale: Literal["mini", "paper"] = "mini",
    steps: int | None = None,
    transfer_steps: int | None = None,
    seeds: int = 1,
    cpus: int = 2,
    cpus_per_run: int = 1,
    ray: str | None = None,
    out: str | None = None,
    cmu: str | None = None,
    list_runs: bool = False,
) -> None:
    """Run one of the paper's experiments (section 5) as a grid of ordinary run directories on Ray
    Tune, then write its report (`comic report STUDY`). A finished run is never run again: run the
    same command to resume a stopped study; a run that fails is retried once, then reported.

    Args:
        name: latent-kl (table 1, figure 6, tables 2-3), architectures (figure 7, tables 4-6),
            value-heads (figure 5), joint (figure 8) or two-stage (experts, distilled and
            fine-tuned, against one-stage RL).
        scale: 'mini' (a few minutes a run on a 2-core machine; its tables say tiny scale) or
            'paper' (the paper's transition counts, for a cluster).
        steps: Env steps of each tracking run, replacing the scale's.
        transfer_steps: Env steps of each transfer run, replacing the scale's.
        seeds: Seeds of every setting (0, 1, ...).
        cpus: CPUs of this machine the study may use (with --ray: CPUs of the cluster it asks
            for at once).
        cpus_per_run: CPUs each run reserves (its physics threads).
        ray: A Ray cluster to run on (HOST:PORT; the study directory on a shared file system);
            default: Ray started on this machine within --cpus.
        out: The study's directory (default studies/NAME-SCALE).
        cmu: dm_control's cmu_2020.h5: the paper's data regimes (walk_tiny, run_jump_tiny,
            locomotion_small, all) instead of the bundled clips.
        list_runs: Print the grid's command lines and exit.
    """
    from comic.studies.report import write_report
    from comic.studies.runner import read_status, run_grid, summary, write_manifest

    options = _options(scale, steps, transfer_steps, seeds, cpus, cpus_per_run, cmu)
    runs = grid.build(name, options)
    study_dir = Path(out or f"studies/{name}-{scale}")
    if list_runs:
        for r in runs:
            print(f"comic {' '.join(r.argv(str(study_dir)))}")
        return
    saved = {"scale": options.scale.__dict__, "seeds": seeds, "cmu": cmu}
    write_manifest(study_dir, name, saved, runs)
    print(f"comic study {name}: {len(runs)} runs in {study_dir} ({scale} scale)", file=sys.stderr)
    states = run_grid(study_dir, runs, cpus, ray, cpus_per_run)
    status = read_status(study_dir)
    for state in ("failed", "skipped"):
        for run in states[state]:
            print(f"{state}: {run}: {status.get(run, {}).get('error', '')}", file=sys.stderr)
    path = write_report(study_dir)
    print(
        json.dumps({k: len(v) for k, v in summary(study_dir, runs).items()} | {"report": str(path)})
    )
    if states["failed"] or states["skipped"]:
        raise UserError(
            f"comic study {name}",
            f"{len(states['failed'])} runs failed and {len(states['skipped'])} were skipped "
            f"(logs in {study_dir / 'logs'}); run the same command to try them again",
        )


def _options(
    scale: str,
    steps: int | None,
    transfer_steps: int | None,
    seeds: int,
    cpus: int,
    cpus_per_run: int,
    cmu: str | None,
) -> grid.Options:
    """The grid's options from `comic study`'s, each checked."""
    for option, value in (("seeds", seeds), ("cpus", cpus), ("cpus_per_run", cpus_per_run)):
        if value < 1:
            raise OptionError(option, value, "must be >= 1")
    if cpus_per_run > cpus:
        raise OptionError("cpus_per_run", cpus_per_run, f"exceeds --cpus {cpus}")
    for option, given in (("steps", steps), ("transfer_steps", transfer_steps)):
        if given is not None and given < 1:
            raise OptionError(option, given, "must be >= 1")
    if cmu is not None and not Path(cmu).is_file():
        raise OptionError("cmu", cmu, "no such file (dm_control's cmu_2020.h5)")
    base = grid.SCALES[scale]
    chosen = grid.Scale(
        **{
            **base.__dict__,
            "tracking_steps": steps or base.tracking_steps,
            "transfer_steps": transfer_steps or base.transfer_steps,
        }
    )
    return grid.Options(chosen, tuple(range(seeds)), cmu)
