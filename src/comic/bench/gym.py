"""The skills wrapper's cost per step: `comic bench gym [--steps N] [--repeats K]`.

Side by side in one run, each task's gymnasium vector environment (16 environments in one batch)
and single environment, raw (56 position targets) and under `SkillsWrapper` /
`SkillsVectorWrapper` of the shipped skills (z of 60), zero actions, one physics thread: env
steps per second of wall-clock and of this process's CPU time (the honest figure on a shared
machine), medians of the repeats, and their ratios; then the low level alone per call.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np

from comic.bench.common import print_figures

TASKS = ("GoToTarget", "Gaps")


def rate(env: Any, action: np.ndarray, steps: int, batch: int) -> tuple[float, float]:
    """(wall, cpu) env steps per second of `steps` steps of `action` after 10 of warm-up."""
    env.reset(seed=0)

    def step() -> None:
        _, _, term, trunc, _ = env.step(action)
        if batch == 1 and (term or trunc):
            env.reset()

    for _ in range(10):
        step()
    t, c = time.perf_counter(), time.process_time()
    for _ in range(steps):
        step()
    return steps * batch / (time.perf_counter() - t), steps * batch / (time.process_time() - c)


def median_pair(rounds: list[tuple[float, float]]) -> tuple[float, float]:
    return statistics.median(r[0] for r in rounds), statistics.median(r[1] for r in rounds)


def bench_gym(steps: int, repeats: int) -> dict[str, float]:
    import gymnasium

    import comic.tasks.gym  # noqa: F401  (registers the environments)
    from comic.skills.gym import SkillsVectorWrapper, SkillsWrapper

    out: dict[str, float] = {}
    for task in TASKS:
        cases: dict[str, tuple[Any, Any, int]] = {
            "vec16": (
                gymnasium.make_vec(f"comic/{task}-v0", num_envs=16, nthread=1),
                SkillsVectorWrapper(gymnasium.make_vec(f"comic/{task}-v0", num_envs=16, nthread=1)),
                16,
            ),
            "single": (
                gymnasium.make(f"comic/{task}-v0", nthread=1),
                SkillsWrapper(gymnasium.make(f"comic/{task}-v0", nthread=1)),
                1,
            ),
        }
        for case, (raw, wrapped, b) in cases.items():
            shape = (b,) if b > 1 else ()
            a = np.zeros((*shape, raw.action_space.shape[-1]), np.float32)
            z = np.zeros((*shape, wrapped.action_space.shape[-1]), np.float32)
            r, w = [], []
            for _ in range(repeats):  # interleaved, so both see the same load
                r.append(rate(raw, a, steps, b))
                w.append(rate(wrapped, z, steps, b))
            (rw, rc), (ww, wc) = median_pair(r), median_pair(w)
            print(f"{task} {case:6s} wall: raw {rw:6.0f} wrapped {ww:6.0f} ({ww / rw:.2f}) | "
                  f"cpu: raw {rc:6.0f} wrapped {wc:6.0f} ({wc / rc:.2f}) env steps/s", flush=True)  # fmt: skip
            out |= {f"{task}/{case}/raw_cpu_steps_per_s": rc, f"{task}/{case}/wrapped_cpu_steps_per_s": wc,
                    f"{task}/{case}/cpu_ratio": wc / rc, f"{task}/{case}/wall_ratio": ww / rw}  # fmt: skip
    return out


def main() -> None:
    """Entry point of `comic bench gym`: print the figures, last line JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--steps", type=int, default=300, help="measured steps per round")
    p.add_argument("--repeats", type=int, default=7, help="rounds; figures are medians")
    a = p.parse_args()
    print_figures(bench_gym(a.steps, a.repeats))


if __name__ == "__main__":
    main()
