"""`comic skills show | export`: the shipped skills, and making them from a run."""

from __future__ import annotations

import json

from tyro.conf import Positional

from comic.agents.runs import PRETRAINED, SHIPPED_DIR, headline, headlines
from comic.mocap.data import DEFAULT_DATA
from comic.skills import export_skills, info


def show(run: Positional[str] = PRETRAINED) -> None:
    """Print how the shipped skills were made and what they reach (their skills.json).

    Args:
      run: 'pretrained' (the shipped skills) or a directory written by `comic skills export`.
    """
    record = info(run)
    made, figures = record["made_by"], record["figures"]
    print(f"made by: {made['command']}")
    print(f"commit {made['commit']}, data {made['data']}, {made['env_steps']:,} env steps, "
          f"{made['hours']} h")  # fmt: skip
    for line in headlines(figures) or _older_headlines(figures):
        print(line)
    for key in sorted(figures):
        if key.startswith("clip/") and key.endswith("/tracked") and key.count("/") == 2:
            clip = key.split("/")[1]
            reward = figures.get(f"clip/{clip}/reward_per_step", float("nan"))
            upright = figures.get(f"clip/{clip}/upright")  # skills made before it have none
            up = "" if upright is None else f"  upright {upright:.2f}"
            print(f"  {clip:28s} tracked {figures[key]:.2f}{up}  reward per step {reward:.3f}")
    print(json.dumps(record))


def _older_headlines(figures: dict[str, float]) -> list[str]:
    """The headline of a record made before evaluations counted the clips and the loops apart:
    the 15 clips evaluated alone (a run on the loops), and all its clips together."""
    clips = [k for k in figures if k.startswith("clip/") and k.endswith("/tracked")]
    loops = [k for k in clips if k.endswith("_loop/tracked")]
    lines = []
    for prefix, n in ((f"{DEFAULT_DATA}/", len(clips) - len(loops)), ("", len(clips))):
        if f"{prefix}clip/normalised_episode_length" in figures:
            label = f"{n} clips" if prefix or not loops else f"{n} clips and loops"
            tracked = figures[f"{prefix}clip/normalised_episode_length"]
            lines.append(headline(label, tracked, figures[f"{prefix}clip/reward_per_step"]))
    return lines


def export(
    run: Positional[str],
    command: str,
    out: str = str(SHIPPED_DIR / PRETRAINED),
    checkpoint: str | None = None,
    overwrite: bool = False,
) -> None:
    """Make shipped skills from a tracking run: its parameters and observation statistics (no
    optimiser state), its config, and skills.json with the figures and how the run was made.

    Args:
      run: the run directory of `comic train`.
      command: the command that made the run (recorded in skills.json).
      out: the directory to write (default: the package's pretrained skills).
      checkpoint: a checkpoint file of the run (default: the newest).
      overwrite: replace `out` if it exists.
    """
    record = export_skills(run, out, command, checkpoint, overwrite)
    print(json.dumps(record["made_by"]))
    print(f"wrote {out}")
