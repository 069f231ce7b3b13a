"""A planner that may reset the simulator: how much of each clip a search tracks (`comic bench planner`).

The search is the expert of `comic plan` (`comic.experts.planner`: a beam search, or with
`--method cem` a cross-entropy search, over offsets to the feedback teacher's actions, with the
simulator copied into every sample); here without backtracking by default. The fraction of the clip
tracked is the whole-clip normalised episode length of the learning benchmark. It is a lower
bound on what the body can track, not a ceiling: a wider search tracks more.

    comic bench planner                                   # all 15 bundled clips
    comic bench planner --method cem --clips deepmimic_walk --horizon 12
    comic bench planner --data deepmimic_loops --clips deepmimic_walk_loop
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from comic.bench.common import print_figures
from comic.experts.planner import PlannerConfig, plan_clip


def plan_bundled_clips(
    names: list[str] | None = None,
    samples: int = 64,
    config: PlannerConfig | None = None,
    seed: int = 0,
    verbose: bool = False,
    data: str = "deepmimic",
) -> dict[str, float]:
    """`plan_clip` on the clips `names` (default: all) of `data` (a bundled set or a path): each
    name gives the fraction tracked and NAME/reward_per_step the reward per step, with 'mean' and
    'mean/reward_per_step' over the clips."""
    from comic.mocap.data import open_library
    from comic.tasks.tracking import TrackingConfig, TrackingTask

    config = config or PlannerConfig()
    lib = open_library(data)
    names = names or list(lib.names)
    task = TrackingTask(lib, TrackingConfig(num_envs=samples, reference_action=True))
    out: dict[str, float] = {}
    for name in names:
        t0 = time.perf_counter()
        plan = plan_clip(task, lib.index(name), config, seed)
        out[name], out[f"{name}/reward_per_step"] = plan.tracked, plan.reward_per_step
        if verbose:
            print(
                f"{name:28s} tracked {plan.tracked:.2f}  reward per step {plan.reward_per_step:.3f}"
                f"  ({time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
    out["mean"] = float(np.mean([out[n] for n in names]))
    out["mean/reward_per_step"] = float(np.mean([out[f"{n}/reward_per_step"] for n in names]))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--clips", nargs="+", default=None, help="clip names (default: all)")
    p.add_argument("--samples", type=int, default=64, help="samples (environments)")
    p.add_argument("--method", default="beam", choices=("beam", "cem"), help="the search")
    p.add_argument("--beams", type=int, default=PlannerConfig.beams)
    p.add_argument("--window", type=int, default=PlannerConfig.window)
    p.add_argument("--lookahead", type=int, default=PlannerConfig.lookahead)
    p.add_argument("--error-weight", type=float, default=PlannerConfig.error_weight)
    p.add_argument("--horizon", type=int, default=PlannerConfig.horizon, help="CEM's horizon")
    p.add_argument(
        "--sigma",
        type=float,
        default=PlannerConfig.sigma,
        help="offsets' std (CEM was measured at 0.3)",
    )
    p.add_argument("--backtrack", type=int, default=0, help="steps a retry goes back (0: none)")
    p.add_argument("--retries", type=int, default=0, help="retries per backtracking point")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", default="deepmimic", help="the clips' data set (e.g. deepmimic_loops)")
    args = p.parse_args()
    config = PlannerConfig(
        method=args.method,
        beams=args.beams,
        window=args.window,
        lookahead=args.lookahead,
        error_weight=args.error_weight,
        horizon=args.horizon,
        sigma=args.sigma,
        backtrack=args.backtrack,
        retries=args.retries,
    )
    out = plan_bundled_clips(args.clips, args.samples, config, args.seed, True, args.data)
    print(
        f"{'mean over clips':28s} tracked {out['mean']:.3f}  "
        f"reward per step {out['mean/reward_per_step']:.3f}"
    )
    print_figures(out)


if __name__ == "__main__":
    main()
