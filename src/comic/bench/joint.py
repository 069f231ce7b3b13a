"""Joint training against tracking alone (paper section 5.5, figure 8), at a scale this machine
allows (`comic bench joint`).

Four runs, each at a fixed budget of environment steps (fair under a shared machine's noise):

1. tracking alone, `--steps` env steps;
2. joint training: tracking with get-up taking `--fraction` of the environments (the paper's 10%),
   the same budget (so tracking itself gets 1 - fraction of it);
3. and 4. transfer to get-up: a fresh high level over each run's frozen low level, `--transfer-steps`.

It prints, for each low level, the tracking figures (whole clips, reward per step and the fraction
tracked) and the get-up reward per step its fresh high level reached (the mean policy, 8 episodes
from the task's starts), plus the get-up reward of the joint run's own get-up high level.

    comic bench joint --steps 300000 --transfer-steps 100000 --out bench_out/joint
    comic bench joint --steps 50000000 --transfer-steps 5000000   # the scale to aim for
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from comic.bench.common import print_figures


def run(config, label: str) -> dict:
    """Train `config` (resuming a finished or stopped run in its directory) and return its summary."""
    from comic.agents.train import train

    t0 = time.perf_counter()
    resume = (Path(config.run_dir) / "config.json").exists()
    out = train(config, resume=resume)
    print(f"[{label}] {out['env_steps']} env steps in {time.perf_counter() - t0:.0f} s", flush=True)
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=300_000, help="env steps of each skill run")
    p.add_argument("--transfer-steps", type=int, default=100_000, help="env steps of each transfer")
    p.add_argument("--fraction", type=float, default=0.1, help="get-up's share in joint training")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="bench_out/joint")
    args = p.parse_args(argv)

    from comic.agents.config import TrainConfig
    from comic.tasks.get_up import GetUpConfig

    out = Path(args.out)
    common = dict(seed=args.seed, eval_every_steps=0, progress=False, checkpoint_minutes=2.0)
    skills = {
        "tracking": TrainConfig(run_dir=str(out / "tracking"), total_steps=args.steps, **common),
        "joint": TrainConfig(
            run_dir=str(out / "joint"), total_steps=args.steps, joint=(f"get_up={args.fraction}",),
            **common,
        ),
    }  # fmt: skip
    figures: dict = {}
    for name, config in skills.items():
        s = run(config, name)
        tracking = "eval/" if name == "tracking" else "eval/tracking/"
        figures[f"{name}/clip_reward_per_step"] = s[f"{tracking}clip/reward_per_step"]
        figures[f"{name}/clip_tracked"] = s[f"{tracking}clip/normalised_episode_length"]
        if name == "joint":
            figures["joint/own_get_up_reward_per_step"] = s["eval/get_up/reward_per_step"]
        transfer = TrainConfig(
            task=GetUpConfig(), run_dir=str(out / f"get_up_over_{name}"),
            total_steps=args.transfer_steps, low_level_from=config.run_dir, eval_envs=8, **common,
        )  # fmt: skip
        t = run(transfer, f"get_up over {name}")
        figures[f"get_up_over_{name}/reward_per_step"] = t["eval/reward_per_step"]
    for k, v in figures.items():
        print(f"{k:45s} {v:.4f}")
    print_figures({"steps": args.steps, "transfer_steps": args.transfer_steps, **figures})


if __name__ == "__main__":
    main()
