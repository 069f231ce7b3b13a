"""`comic bench env`: steps/s of our batched tracking task beside dm_control's and the physics limit.

One run, same clips, same body (2020), same control step, same action policy (position targets at
the next reference frame plus noise, so episodes last long enough to be representative):

- dm_control's `MultiClipMocapTracking(reward_type='comic')`, one process, resets included;
- ours (`comic.tasks.tracking.TrackingTask`) with 1, 16, 64 and 256 environments on every core;
- the physics-only limit: `mujoco.rollout` of the same initial states and controls, same substeps
  and threads, all control steps in one open-loop call (no features, rewards or resets);
- ratios (ours / physics at each size; ours per core / dm_control) and memory per environment.

Figures are medians over repeats; the last printed line is a JSON object of named figures.
"""

from __future__ import annotations

import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from comic.bench.common import print_figures

os.environ.setdefault("MUJOCO_GL", "egl")

CMU_2020_DT = 0.03
SIZES = (1, 16, 64, 256)


def bench_library(data: str = "dm_test"):
    """The clips to benchmark on, 2020 body.

    'dm_test': dm_control's two bundled test clips, their joint angles and root path on the 2020 body
    in slow motion (4x frames) at the cmu_2020 frame time (0.03 s); anything else goes to
    `comic.mocap.data.open_library` (e.g. 'deepmimic', a clip directory or an .h5 file).
    """
    from comic.body import load_body

    body = load_body("2020")
    if data != "dm_test":
        from comic.mocap.data import open_library

        return open_library(data, body=body)
    import dm_control

    from comic.mocap.clip import Source, clip_from_states
    from comic.mocap.dm_control_h5 import import_h5
    from comic.mocap.library import ClipLibrary

    path = Path(dm_control.__file__).parent / "locomotion" / "mocap" / "test_trajectories.h5"
    src = import_h5(path, load_body("2019"))
    clips = []
    for c in src.clips:
        t = np.arange(4 * (c.num_frames - 1) + 1) / 4
        i = np.minimum(t.astype(int), c.num_frames - 2)
        w = (t - i)[:, None]
        qpos = (1 - w) * c.qpos[i] + w * c.qpos[i + 1]
        qpos[:, 3:7] /= np.linalg.norm(qpos[:, 3:7], axis=1, keepdims=True)
        clips.append(
            clip_from_states(
                body, c.name, CMU_2020_DT, qpos, None, Source("comic", path.name, c.name)
            )
        )
    return ClipLibrary(tuple(clips))


def _targets(task) -> np.ndarray:
    """[B, nu] position-controller inputs for the reference pose of the next frame."""
    ref, m = task.ref, task.tm.model
    nxt = np.minimum(task.time_step + 1, ref.num_frames[task.clip_index] - 1)
    target = ref.qpos[ref.offset[task.clip_index] + nxt, 7:][:, task.body.actuator_joint_ids]
    lo, hi = m.jnt_range[m.actuator_trnid[:, 0]].T
    return np.clip((2 * target - (hi + lo)) / (hi - lo), -1.0, 1.0)


class OursRunner:
    """Our task at one size, stepped in timed runs; each run is recorded for the physics replay."""

    def __init__(self, library, num_envs: int, noise: float, seed: int = 0, **config):
        from comic.tasks.tracking import TrackingConfig, TrackingTask

        self.task = TrackingTask(library, TrackingConfig(num_envs=num_envs, **config))
        self.rng = np.random.default_rng(seed)
        self.noise = noise
        self.task.reset(seed)
        self.ends = self.steps = 0
        for _ in range(3):  # warm-up
            self.task.step(_targets(self.task))

    def run(self, steps: int) -> tuple[float, np.ndarray, np.ndarray]:
        """Steps/s over `steps` control steps; the start state rows and the controls [B, K, nu]."""
        task, b = self.task, self.task.num_envs
        start = task.sim.state.copy()
        controls = np.empty((b, steps, task.action_size))
        t0 = time.perf_counter()
        for k in range(steps):
            a = np.clip(
                _targets(task) + self.rng.normal(0.0, self.noise, controls[:, k].shape), -1, 1
            )
            ts = task.step(a)
            controls[:, k] = a
            self.ends += int((ts.terminated | ts.truncated).sum())
        rate = b * steps / (time.perf_counter() - t0)
        self.steps += b * steps
        return rate, start, controls


class PhysicsRunner:
    """The physics-only limit: open-loop `mujoco.rollout` of given starts and controls, all control
    steps in one call, same substeps and threads, the solver warm-start carried in."""

    def __init__(self, model, n_sub: int, nthread: int):
        self.model, self.n_sub = model, n_sub
        self.nthread = nthread
        self._pools: dict = {}

    def _pool(self, nthread: int):
        """A rollout pool of `nthread` threads (0: the calling thread) and one MjData per thread."""
        import mujoco
        from mujoco import rollout

        if nthread not in self._pools:
            datas = [mujoco.MjData(self.model) for _ in range(max(nthread, 1))]
            self._pools[nthread] = (rollout.Rollout(nthread=nthread if nthread > 1 else 0), datas)
        return self._pools[nthread]

    def run(self, states: np.ndarray, controls: np.ndarray) -> float:
        import mujoco

        model = self.model
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        b, k = controls.shape[:2]
        init = np.empty((b, mujoco.mj_stateSize(model, spec)))
        warm = np.empty((b, model.nv))
        d = mujoco.MjData(model)
        for i, row in enumerate(states):
            mujoco.mj_setState(model, d, row, mujoco.mjtState.mjSTATE_INTEGRATION)
            mujoco.mj_getState(model, d, init[i], spec)
            warm[i] = d.qacc_warmstart
        ctrl = np.ascontiguousarray(np.repeat(controls, self.n_sub, axis=1))
        pool, datas = self._pool(min(self.nthread, b))
        t0 = time.perf_counter()
        pool.rollout(model, datas, init, ctrl, initial_warmstart=warm)
        return b * k / (time.perf_counter() - t0)


class DmControlRunner:
    """dm_control's task on the same clips (exported to its format), one process."""

    def __init__(self, library, noise: float, seed: int = 0):
        from dm_control import composer
        from dm_control.locomotion import arenas
        from dm_control.locomotion.tasks.reference_pose import tracking, types
        from dm_control.locomotion.walkers import cmu_humanoid

        from comic.body import load_body
        from comic.mocap.dm_control_h5 import export_h5
        from comic.tasks.tracking import TrackingConfig

        self._tmp = tempfile.TemporaryDirectory()
        path = export_h5(library, Path(self._tmp.name) / "clips.h5", load_body("2020"))
        self.task = tracking.MultiClipMocapTracking(
            walker=cmu_humanoid.CMUHumanoidPositionControlledV2020,
            arena=arenas.Floor(),
            ref_path=str(path),
            dataset=types.ClipCollection(ids=library.names),
            ref_steps=TrackingConfig().ref_steps,
            min_steps=TrackingConfig().min_steps,
            reward_type="comic",
        )
        self.library = library
        self.env = composer.Environment(task=self.task, random_state=seed)
        self.rng = np.random.default_rng(seed)
        self.noise = noise
        self.env.reset()
        self.step_time = self.reset_time = 0.0
        self.steps = self.resets = 0

    def run(self, steps: int) -> None:
        task, walker = self.task, self.task._walker
        for _ in range(steps):
            clip = self.library[task._current_clip_index]
            target = clip.joints[min(task._time_step + 1, clip.num_frames - 1)]
            a = np.clip(
                walker.cmu_pose_to_actuation(target) + self.rng.normal(0, self.noise, 56), -1, 1
            )
            t0 = time.perf_counter()
            ts = self.env.step(a)
            self.step_time += time.perf_counter() - t0
            self.steps += 1
            if ts.last():
                t0 = time.perf_counter()
                self.env.reset()
                self.reset_time += time.perf_counter() - t0
                self.resets += 1

    def figures(self) -> dict:
        return {
            "steps_per_s": self.steps / (self.step_time + self.reset_time),
            "steps_per_s_excl_resets": self.steps / self.step_time,
            "reset_ms": 1e3 * self.reset_time / max(self.resets, 1),
            "episode_ends_per_step": self.resets / max(self.steps, 1),
        }


def bench_warmstart(
    runner: OursRunner, steps: int, repeats: int, falling: bool = False
) -> tuple[float, float]:
    """Physics steps/s of the batch carrying the solver warm-start vs with mjDSBL_WARMSTART.

    Both replay the same starts and controls, one control step per call, interleaved: recorded runs
    of our task, or (`falling`) the default pose dropped from 1 m under uniform random controls.
    """
    import copy

    import mujoco
    from mujoco import batch as mj_batch

    model = runner.task.tm.model
    cold = copy.copy(model)
    cold.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_WARMSTART)
    b = runner.task.num_envs
    nthread = runner.task.sim.batch.nthread
    batches = {"warm": mj_batch.Batch(model, b, nthread), "cold": mj_batch.Batch(cold, b, nthread)}
    rng = np.random.default_rng(0)
    rates: dict[str, list[float]] = {"warm": [], "cold": []}
    for _ in range(repeats):
        if falling:
            d = mujoco.MjData(model)
            d.qpos[2] = 1.0
            row = np.empty(batches["warm"].nstate)
            mujoco.mj_getState(model, d, row, mujoco.mjtState.mjSTATE_INTEGRATION)
            start = np.tile(row, (b, 1))
            controls = rng.uniform(-1, 1, (b, steps, model.nu))
        else:
            _, start, controls = runner.run(steps)
        for name, bt in batches.items():
            bt.state[:] = start
            ctrl = bt.ctrl
            t0 = time.perf_counter()
            for k in range(steps):
                ctrl[:] = controls[:, k]
                bt.step(nstep=runner.task.n_substeps)
            rates[name].append(b * steps / (time.perf_counter() - t0))
    return statistics.median(rates["warm"]), statistics.median(rates["cold"])


def rss_per_env(data: str, small: int = 16, large: int = 256) -> float:
    """Resident memory per environment, bytes: the RSS difference of two fresh processes that build
    the task with `small` and `large` environments and step it."""
    import subprocess
    import sys

    code = (
        "import resource, sys; sys.path.insert(0, {root!r}); "
        "from comic.bench.env import _targets, bench_library; "
        "from comic.tasks.tracking import TrackingConfig, TrackingTask; "
        "t = TrackingTask(bench_library({data!r}), TrackingConfig(num_envs={n})); t.reset(0); "
        "[t.step(_targets(t)) for _ in range(5)]; "
        "print(int(open('/proc/self/statm').read().split()[1]) * resource.getpagesize())"
    )
    root = str(Path(__file__).resolve().parents[2])  # the directory holding this comic package

    def rss(n: int) -> int:
        run = subprocess.run(
            [sys.executable, "-c", code.format(root=root, data=data, n=n)],
            capture_output=True,
            text=True,
            check=True,
        )
        return int(run.stdout.strip().splitlines()[-1])

    return (rss(large) - rss(small)) / (large - small)


def _size_figures(
    ours: dict, rates: dict, d: dict, control_steps: int, repeats: int
) -> dict[str, float]:
    """Each batch size's medians (printed as they come), and the warm-start trial at B=64."""
    out: dict[str, float] = {}
    for b, runner in ours.items():
        med = {k: statistics.median(v) for k, v in rates[b].items()}
        per_core = med["ours"] / runner.task.sim.batch.nthread / d["steps_per_s"]
        ends = ours[b].ends / max(ours[b].steps, 1)
        print(
            f"ours B={b:>12}: {med['ours']:7.0f} steps/s | physics-only {med['physics']:7.0f} | "
            f"ours/physics {med['ratio']:.2f} | per core vs dm_control {per_core:.1f}x | "
            f"{ends:.3f} ends/step",
            flush=True,
        )
        out[f"ours_B{b}_steps_per_s"] = med["ours"]
        out[f"physics_B{b}_steps_per_s"] = med["physics"]
        out[f"ours_over_physics_B{b}"] = med["ratio"]
        out[f"ours_per_core_over_dm_control_B{b}"] = per_core
    if "64" in ours:
        for falling in (False, True):
            warm, cold = bench_warmstart(ours["64"], max(8, control_steps // 64), repeats, falling)
            case = "falling" if falling else "tracking"
            print(
                f"warm-start, B=64 physics, {case}: carried {warm:.0f} steps/s, disabled "
                f"{cold:.0f} (carrying: {warm / cold:.2f}x the speed)",
                flush=True,
            )
            out[f"physics_B64_{case}_warmstart_carried_steps_per_s"] = warm
            out[f"physics_B64_{case}_warmstart_disabled_steps_per_s"] = cold
    return out


def bench_env(
    data: str = "dm_test",
    sizes: tuple[int, ...] = SIZES,
    control_steps: int = 2000,
    repeats: int = 3,
    dm_steps: int = 300,
    noise: float = 0.1,
) -> dict:
    """Run every measurement; returns the named figures (also printed as they come).

    Each repeat at each size times a run of ours, then the physics-only replay of exactly that run
    (same starts, same controls), so a ratio compares two runs under the same load; dm_control's steps
    are spread over the repeats likewise. `control_steps`: env steps per run across all envs (each
    size runs control_steps / B steps, at least 8). `noise`: std added to the reference-target
    actions.
    """
    from comic.sim.batched import default_threads

    lib = bench_library(data)
    cores = default_threads()
    print(
        f"clips: {len(lib)} ({lib.total_duration:.1f} s), dt {lib.dt} s; cores: {cores}", flush=True
    )
    out: dict = {
        "machine": f"{platform.machine()} {cores} cores, {platform.python_version()}",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "cores": cores,
        "clips": len(lib),
    }
    dm = DmControlRunner(lib, noise)
    ours: dict = {str(b): OursRunner(lib, b, noise) for b in sizes}
    if 64 in sizes:
        # one thread: per-core figures free of the other processes on a shared machine; and the
        # cheaper sensor stage (acceleration sensors from the last substep, persistent batch)
        ours["64_1thread"] = OursRunner(lib, 64, noise, nthread=1)
        ours["64_vel_stage"] = OursRunner(
            lib, 64, noise, acc_sensors_at_new_state=False, persistent=True
        )
    any_task = ours[str(sizes[0])].task
    phys = PhysicsRunner(any_task.tm.model, any_task.n_substeps, any_task.sim.batch.nthread)
    rates: dict = {b: {"ours": [], "physics": [], "ratio": []} for b in ours}
    for _ in range(repeats):
        for b, runner in ours.items():
            dm.run(max(1, dm_steps // (repeats * len(ours))))
            phys.nthread = runner.task.sim.batch.nthread
            n = runner.task.num_envs
            r_ours, start, controls = runner.run(max(8, control_steps // n))
            r_phys = phys.run(start, controls)
            rates[b]["ours"].append(r_ours)
            rates[b]["physics"].append(r_phys)
            rates[b]["ratio"].append(r_ours / r_phys)
    d = dm.figures()
    print(
        f"dm_control: {d['steps_per_s']:.0f} steps/s incl. resets ({d['steps_per_s_excl_resets']:.0f} "
        f"excl.; reset {d['reset_ms']:.0f} ms; {d['episode_ends_per_step']:.3f} ends/step)",
        flush=True,
    )
    out["dm_control_steps_per_s"] = d["steps_per_s"]
    out["dm_control_steps_per_s_excl_resets"] = d["steps_per_s_excl_resets"]
    out["dm_control_reset_ms"] = d["reset_ms"]
    out |= _size_figures(ours, rates, d, control_steps, repeats)
    out["state_bytes_per_env"] = any_task.sim.memory_bytes()
    del ours
    out["rss_bytes_per_env"] = rss_per_env(data)
    print(
        f"memory per env: {out['state_bytes_per_env'] / 1e3:.1f} kB state rows, "
        f"{out['rss_bytes_per_env'] / 1e3:.0f} kB resident",
        flush=True,
    )
    return out


def main() -> None:
    """Entry point of `comic bench env`: print the figures, last line JSON."""
    import argparse

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", default="dm_test", help="the clips (dm_test: dm_control's test file)")
    p.add_argument("--sizes", type=int, nargs="+", default=list(SIZES), help="environment counts")
    p.add_argument("--control-steps", type=int, default=2000, help="env steps per timed run")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per size (median)")
    args = p.parse_args()
    print_figures(bench_env(args.data, tuple(args.sizes), args.control_steps, args.repeats))


if __name__ == "__main__":
    main()
