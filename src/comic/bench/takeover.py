"""Whether an expert's labels can correct a distilled policy: the expert takes over from the
policy's own states (`comic bench takeover`).

DAgger labels the states a policy reaches with the expert's action there. Those labels correct
the policy only if the expert, acting from such a state, carries on along the clip. This
benchmark measures it: the run's mean policy (plus small noise, so that the environments differ)
drives a planned clip from its first frame for k steps; from the states it reached, the expert of
the set (the teacher plus the plan's offset of that step, as `policy_states` labels them) drives
on to the clip's end, and, beside it from the same states, the policy itself goes on. Printed for
each k: the steps each lasted after the switch (median over the environments still up at k) and
the ratio expert / policy. A ratio below 1 says that the expert's labels at the policy's states
lead sooner to a fall than the policy does.

    comic bench takeover --run runs/distill_walk --experts experts/walk --clip deepmimic_walk_loop
    comic bench takeover --run RUN --experts SET --clip CLIP --at 10 20 40 --envs 16
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from comic.bench.common import print_figures
from comic.errors import UserError


def takeover(
    task: Any, act: Any, clip: int, offsets: np.ndarray, at: int, who: str, noise: float,
    seed: int,
) -> np.ndarray:  # fmt: skip
    """Steps [n] each environment of `task` lasted after step `at` of clip `clip` (-1: it fell
    before). `who` 'policy': the policy `act` drives throughout; 'expert': the policy drives
    before `at`, the expert of plan `offsets` [T, nu] after; 'expert alone': the expert drives
    throughout. Whoever drives before `at` has N(0, noise^2) added to its actions."""
    from comic.agents.spec import flatten_obs
    from comic.experts.planner import expert_action

    n = task.num_envs
    rng = np.random.default_rng(seed)
    task.reset(seed)
    task.reset_to(np.arange(n), np.full(n, clip), np.zeros(n, np.int64))
    alive, first = np.ones(n, bool), np.ones(n, bool)
    after = np.zeros(n, np.int64)
    up_at_switch = alive.copy()
    for t in range(len(offsets)):
        if t == at:
            up_at_switch = alive.copy()
        if who == "expert alone" or (who == "expert" and t >= at):
            action = expert_action(task, np.broadcast_to(offsets[t], (n, task.action_size)))
        else:
            action = act(flatten_obs(task.obs, task.obs_shapes), first)
        action = action + noise * rng.standard_normal(action.shape) * (t < at)
        first[:] = False
        step = task.step(np.clip(action, -1.0, 1.0))
        after += alive & (t >= at)
        alive &= ~(np.asarray(step.terminated) | np.asarray(step.truncated))
        if not alive.any():
            break
    return np.where(up_at_switch, after, -1)


WHO = ("policy", "expert", "expert alone")
"""Who drives after the switch (and, for 'expert alone', before it): `takeover`'s `who`."""


def measure(
    run_dir: str, experts: str, clip_name: str, at: list[int], envs: int, noise: float, seed: int
) -> dict[str, float]:
    """The figures of the module's docstring, printed as they come."""
    from comic.agents.runs import open_run
    from comic.tasks.expert_plans import PLANS, read_plan
    from comic.tasks.tracking import TrackingTask

    run = open_run(run_dir)
    base = run.tracking_task(1)
    names = base.library.names
    if clip_name not in names:
        raise UserError(f"--clip {clip_name}", f"is not a clip of the run ({', '.join(names)})")
    try:
        offsets = read_plan(Path(experts) / PLANS / f"{clip_name}.npz")[0]
    except FileNotFoundError:
        raise UserError(f"--experts {experts}", f"holds no plan of {clip_name}") from None
    options = dataclasses.replace(base.config, reference_action=True, num_envs=envs)
    task = TrackingTask(base.library, options)
    act = run.policy(task).act(envs, seed)
    for k in at:  # all checked before any is measured
        if not 0 < k < len(offsets):
            raise UserError(f"--at {k}", f"must be within 1..{len(offsets) - 1} (the plan's steps)")
    clip, out = names.index(clip_name), {}
    for k in at:
        lasted = {}
        for who in WHO:
            got = takeover(task, act, clip, offsets, k, who, noise, seed)
            up = got[got >= 0]
            lasted[who] = float(np.median(up)) if len(up) else float("nan")
            out[f"at_{k}/{who.replace(' ', '_')}_steps"] = lasted[who]
            if who == "policy":
                out[f"at_{k}/up"] = float(len(up))
        out[f"at_{k}/ratio"] = lasted["expert"] / lasted["policy"] if lasted["policy"] else np.nan
        print(
            f"from step {k:4d} ({out[f'at_{k}/up']:.0f} of {envs} up): the policy goes on "
            f"{lasted['policy']:.0f} steps, the expert from the policy's states "
            f"{lasted['expert']:.0f}, the expert noisy before and alone "
            f"{lasted['expert alone']:.0f} (of {len(offsets) - k}); "
            f"expert / policy {out[f'at_{k}/ratio']:.2f}",
            flush=True,
        )
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--run", required=True, help="a tracking run directory (comic distill's)")
    p.add_argument("--experts", required=True, help="the expert set of comic plan")
    p.add_argument("--clip", default="deepmimic_walk_loop", help="a planned clip of the run")
    p.add_argument("--at", type=int, nargs="+", default=[10, 20, 40, 60], help="switch steps")
    p.add_argument("--envs", type=int, default=8, help="environments (episodes per figure)")
    p.add_argument("--noise", type=float, default=0.02, help="std of the policy's noise")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    print_figures(
        measure(args.run, args.experts, args.clip, args.at, args.envs, args.noise, args.seed)
    )


if __name__ == "__main__":
    main()
