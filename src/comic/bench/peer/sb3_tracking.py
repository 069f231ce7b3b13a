"""The usual recipe today: Stable-Baselines3 PPO on dm_control's `MultiClipMocapTracking`.

Runs in the peer's own virtual environment (`src/comic/bench/peer/requirements.txt`), not comic's: it
imports nothing of comic. Trains for a wall-clock budget and evaluates the deterministic policy every
`--eval-every` seconds of training time (evaluation time is not counted), writing one CSV row per
evaluation: training seconds, env steps, tracking reward per step and normalised episode length from
random starts (as in training), and the same from each clip's first frame (whole clips).

    python src/comic/bench/peer/sb3_tracking.py --clips clips.h5 --seconds 3600 --out peer.csv
"""

from __future__ import annotations

import argparse
import csv
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import h5py  # noqa: E402
import numpy as np  # noqa: E402


def make_task(clips_path: str, seed: int, clip_id: str | None = None):
    from dm_control import composer
    from dm_control.locomotion import arenas
    from dm_control.locomotion.tasks.reference_pose import tracking, types
    from dm_control.locomotion.walkers import cmu_humanoid

    with h5py.File(clips_path, "r") as f:
        ids = tuple(sorted(f.keys())) if clip_id is None else (clip_id,)
    task = tracking.MultiClipMocapTracking(
        walker=cmu_humanoid.CMUHumanoidPositionControlledV2020,
        arena=arenas.Floor(),
        ref_path=clips_path,
        dataset=types.ClipCollection(ids=ids),
        ref_steps=(1, 2, 3, 4, 5),
        # Starts never fall in a clip's last 5 + 5 frames: the last-10 exclusion of comic's task.
        min_steps=5,
        reward_type="comic",
        # one clip from its first frame: the whole-clip evaluation
        always_init_at_clip_start=clip_id is not None,
    )
    env = composer.Environment(task=task, random_state=np.random.RandomState(seed))
    return task, env


class DmTracking(gym.Env):
    """dm_control's tracking task as a gymnasium env: all observables flattened in sorted key order."""

    def __init__(self, clips_path: str, seed: int = 0, clip_id: str | None = None):
        self.task, self.env = make_task(clips_path, seed, clip_id)
        ts = self.env.reset()
        self.keys = sorted(ts.observation)
        n = sum(int(np.prod(ts.observation[k].shape)) for k in self.keys)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n,), np.float32)
        a = self.env.action_spec()
        self.action_space = gym.spaces.Box(
            a.minimum.astype(np.float32), a.maximum.astype(np.float32)
        )
        self.available = 1

    def _obs(self, ts):
        return np.concatenate([np.ravel(ts.observation[k]) for k in self.keys]).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        ts = self.env.reset()
        # Steps the episode could last without termination: from the start frame to the clip's end.
        self.available = max(int(self.task._last_step - self.task._time_step), 1)
        return self._obs(ts), {}

    def step(self, action):
        ts = self.env.step(action)
        done = ts.last()
        terminated = done and ts.discount == 0.0
        return self._obs(ts), float(ts.reward), terminated, done and not terminated, {}


def evaluate(model, envs: list[DmTracking], episodes: int) -> tuple[float, float]:
    """Mean tracking reward per step and mean normalised episode length of the deterministic policy,
    over `episodes` episodes of each of `envs`."""
    rewards, lengths = [], []
    for env in [e for e in envs for _ in range(episodes)]:
        obs, _ = env.reset()
        total, steps, done = 0.0, 0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, r, term, trunc, _ = env.step(action)
            total, steps, done = total + r, steps + 1, term or trunc
        rewards.append(total / steps)
        lengths.append(min(steps / env.available, 1.0))
    return float(np.mean(rewards)), float(np.mean(lengths))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clips", required=True, help="dm_control HDF5 clips (comic data export)")
    p.add_argument("--seconds", type=float, default=3600.0, help="training wall-clock budget")
    p.add_argument("--eval-every", type=float, default=120.0, help="training seconds between evals")
    p.add_argument("--eval-episodes", type=int, default=32, help="random-start episodes per eval")
    p.add_argument("--envs", type=int, default=2, help="parallel environments (one process each)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="CSV written as evaluation goes")
    args = p.parse_args()

    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    torch.set_num_threads(1)
    venv = make_vec_env(
        DmTracking,
        n_envs=args.envs,
        seed=args.seed,
        env_kwargs={"clips_path": args.clips},
        vec_env_cls=SubprocVecEnv if args.envs > 1 else None,
    )
    eval_env = DmTracking(args.clips, seed=args.seed + 1000)
    with h5py.File(args.clips, "r") as f:
        # each clip once from its first frame (deterministic policy, deterministic physics)
        clip_envs = [DmTracking(args.clips, args.seed, clip_id=c) for c in sorted(f.keys())]
    model = PPO("MlpPolicy", venv, seed=args.seed, n_steps=1024, batch_size=256, verbose=0)

    with open(args.out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["seconds", "env_steps", "reward_per_step", "normalised_episode_length",
                    "clip_reward_per_step", "clip_normalised_episode_length"])  # fmt: skip

        class Clock(BaseCallback):
            def __init__(self):
                super().__init__()
                self.train_s, self.last = 0.0, time.perf_counter()
                self.next_eval = 0.0

            def _on_step(self) -> bool:
                now = time.perf_counter()
                self.train_s += now - self.last
                if self.train_s >= self.next_eval:
                    r, n = evaluate(model, [eval_env], args.eval_episodes)
                    rc, nc = evaluate(model, clip_envs, 1)
                    w.writerow([f"{self.train_s:.1f}", self.num_timesteps, f"{r:.4f}", f"{n:.4f}",
                                f"{rc:.4f}", f"{nc:.4f}"])  # fmt: skip
                    f.flush()
                    print(f"[peer] {self.train_s:7.0f}s {self.num_timesteps:9d} steps "
                          f"reward/step {r:.3f} norm. ep. length {n:.3f} "
                          f"whole clips {rc:.3f} {nc:.3f}", flush=True)  # fmt: skip
                    self.next_eval = self.train_s + args.eval_every
                self.last = time.perf_counter()
                return self.train_s < args.seconds

        model.learn(total_timesteps=10**10, callback=Clock())


if __name__ == "__main__":
    main()
