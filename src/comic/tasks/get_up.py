"""Getting up and standing (paper section 4, "complementary tasks"; no dm_control task exists).

Episodes start in one of two ways: with probability `lying_fraction` (the paper's 5%) lying on the
ground in a pose from a bank of rest states, otherwise floating `float_height` above the ground in
a standing pose from the clips' frames, at rest, so that the body falls in many ways. The reward is
exp(-(h - h_target)^2) of the head height h, h_target the median head height of the clips'
standing frames; episodes last `episode_steps` control steps and do not end early. The task sees
proprioception only.

The bank of lying states (`lying_bank`) is made once and cached, as ASE and PHC do: the body is
dropped from clip poses with random root orientations and stepped under random actions until it
lies at rest; the final states are kept, with the lying frames of the clips themselves (the first
frames of the get-up clips).
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from comic.body import Body
from comic.errors import OptionError
from comic.mocap.data import DEFAULT_DATA, open_library
from comic.mocap.datasets import cache_root
from comic.mocap.library import ClipLibrary
from comic.mocap.rotations import quat_mul
from comic.tasks import registry
from comic.tasks.types import HIGH, LOW, VALUE, ObsGroup
from comic.tasks.walker import (
    CONTROL_TIMESTEP,
    Transition,
    WalkerConfig,
    WalkerFeatures,
    WalkerTask,
)

FEET = ("lfoot", "rfoot", "ltoes", "rtoes")


@dataclass(frozen=True)
class GetUpConfig:
    """Options of the get-up task."""

    data: str = DEFAULT_DATA
    """The clips whose frames give the standing poses, the standing head height and lying poses."""
    lying_fraction: float = 0.05
    """Probability that an episode starts lying on the ground (else floating, standing)."""
    float_height: float = 0.2
    """Metres above its standing height a standing start floats."""
    episode_steps: int = 300
    """Control steps per episode (9 s at 0.03 s)."""
    bank_size: int = 128
    """Lying states dropped under random actions for the bank (besides the clips' lying frames)."""
    walker: WalkerConfig = WalkerConfig()
    """The walker's physics and proprioception."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.lying_fraction <= 1.0:
            raise OptionError("lying_fraction", self.lying_fraction, "must be in [0, 1]")
        if self.float_height < 0:
            raise OptionError("float_height", self.float_height, "must be >= 0")
        for name in ("episode_steps", "bank_size"):
            if getattr(self, name) < 1:
                raise OptionError(name, getattr(self, name), "must be >= 1")


def head_heights(library: ClipLibrary, body: Body) -> np.ndarray:
    """[F] the head height of every frame of every clip."""
    h = body.body_names.index("head")
    return np.concatenate([c.body_pos_world[:, h, 2] for c in library.clips])


def standing_mask(library: ClipLibrary, body: Body) -> np.ndarray:
    """[F] the clips' frames of a standing body: the head within 10 cm of the 95th percentile of
    the head heights and a foot within 15 cm of the ground."""
    feet = [body.body_names.index(n) for n in FEET]
    pos = np.concatenate([c.body_pos_world for c in library.clips])
    head = head_heights(library, body)
    keep = (head > np.quantile(head, 0.95) - 0.1) & (pos[:, feet, 2].min(axis=1) < 0.15)
    if not keep.any():
        raise ValueError("the clips hold no standing frame (head high, feet on the ground)")
    return keep


def standing_frames(library: ClipLibrary, body: Body) -> np.ndarray:
    """[n, nq] the clips' standing frames (`standing_mask`)."""
    return np.concatenate([c.qpos for c in library.clips])[standing_mask(library, body)]


def standing_height(library: ClipLibrary, body: Body) -> float:
    """The median head height of the clips' standing frames (`standing_mask`), metres."""
    return float(np.median(head_heights(library, body)[standing_mask(library, body)]))


def lying_frames(library: ClipLibrary, body: Body) -> np.ndarray:
    """[n, nq] the clips' frames of a body lying on the ground (head below 0.3 m)."""
    qpos = np.concatenate([c.qpos for c in library.clips])
    return qpos[head_heights(library, body) < 0.3]


def random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    """[n, 4] uniformly random unit quaternions (w, x, y, z)."""
    q = rng.standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def drop_states(
    standing: np.ndarray,
    n: int,
    seed: int = 0,
    seconds: float = 3.0,
    nthread: int = 0,
    progress: bool = False,
) -> np.ndarray:
    """[n, nq] rest states of the body dropped from `standing` poses with random root orientations,
    1 m above the ground, under uniformly random actions for `seconds`; `progress` shows a bar of
    the control steps on a terminal."""
    from tqdm import tqdm

    rng = np.random.default_rng(seed)
    task = _Drop(WalkerConfig(num_envs=n, nthread=nthread))
    qpos = standing[rng.integers(0, len(standing), n)].copy()
    qpos[:, 3:7] = quat_mul(random_quats(rng, n), qpos[:, 3:7])
    qpos[:, 2] = 1.0
    task._place(np.arange(n), qpos, np.zeros((n, task.body.nv)))
    steps = range(int(round(seconds / task.control_timestep)))
    for _ in tqdm(steps, "dropping bodies", unit="step", leave=False, disable=not progress or None):
        task.sim.step(rng.uniform(-1, 1, (n, task.action_size)), task.n_substeps)
    return task.sim.qpos[:, : task.body.nq].copy()


class _Drop(WalkerTask):
    """The bare walker, to drop bodies for the bank."""

    def __init__(self, config: WalkerConfig):
        super().__init__(config, control_timestep=CONTROL_TIMESTEP)

    def _observe(self, f: WalkerFeatures, rows: np.ndarray | None) -> dict[str, np.ndarray]:
        return {}


def lying_bank(
    library: ClipLibrary, body: Body, size: int, cache: Path | None = None
) -> np.ndarray:
    """[n, nq] lying states: `size` dropped bodies (cached under $COMIC_CACHE, keyed by the clips'
    standing poses and `size`) and the clips' own lying frames."""
    standing = standing_frames(library, body)
    key = hashlib.sha256(standing.tobytes() + str(size).encode()).hexdigest()[:16]
    path = (cache or cache_root()) / "get_up" / f"lying_{key}.npy"
    if path.exists():
        dropped = np.load(path)
    else:
        print(f"get_up: making its bank of {size} lying states, once: bodies dropped from standing "
              f"poses, 3 s under random actions each, cached in {path}", file=sys.stderr)  # fmt: skip
        start = time.perf_counter()
        dropped = drop_states(standing, size, progress=True)
        print(f"get_up: bank made in {time.perf_counter() - start:.0f} s", file=sys.stderr)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npy")
        np.save(tmp, dropped)
        tmp.replace(path)
    return np.concatenate([dropped, lying_frames(library, body)])


class GetUpTask(WalkerTask):
    """B environments of getting up and standing (a `BatchedTask`; see the module docstring).

    `info` holds 'head_height' [B] and 'lying_start' [B] (the episode started lying)."""

    name = "get_up"
    reward_terms: tuple[str, ...] = ("head_height",)
    _state_arrays = ("steps", "lying_start")

    def __init__(
        self,
        num_envs: int,
        options: GetUpConfig,
        standing: np.ndarray,
        lying: np.ndarray,
        target_height: float,
    ):
        config = dataclasses.replace(options.walker, num_envs=num_envs)
        super().__init__(config, control_timestep=CONTROL_TIMESTEP)
        self.options = options
        self.standing, self.lying = standing, lying
        self.target_height = float(target_height)
        self.head = self.body.body_names.index("head")
        self.steps = np.zeros(num_envs, np.int64)
        self.lying_start = np.zeros(num_envs, bool)
        self.obs_spec = {
            "proprio": ObsGroup((self.proprio_size,), (HIGH, LOW, VALUE), normalize=True)
        }

    def _start(self, envs: np.ndarray) -> None:
        n = envs.size
        lie = self._rng.random(n) < self.options.lying_fraction
        qpos = np.where(
            lie[:, None],
            self.lying[self._rng.integers(0, len(self.lying), n)],
            self.standing[self._rng.integers(0, len(self.standing), n)],
        )
        qpos[~lie, 2] += self.options.float_height
        self.steps[envs] = 0
        self.lying_start[envs] = lie
        self._place(envs, qpos, np.zeros((n, self.body.nv)))

    def _reset_info(self) -> dict[str, np.ndarray]:
        return {"lying_start": self.lying_start.copy()}

    def _transition(self, f: WalkerFeatures, faults: np.ndarray) -> Transition:
        self.steps += 1
        h = f.body_pos_world[:, self.head, 2]
        terms = {"head_height": stand_reward(h, self.target_height)}
        truncated = self.steps >= self.options.episode_steps
        info = {"head_height": h, "lying_start": self.lying_start.copy()}
        return Transition(terms, np.zeros(self.num_envs, bool), truncated, info)

    def _observe(self, f: WalkerFeatures, rows: np.ndarray | None) -> dict[str, np.ndarray]:
        return {"proprio": self.proprioception(f, rows)}


def stand_reward(head_height: np.ndarray, target: float) -> np.ndarray:
    """exp(-(h - target)^2) of the head height h [B] (metres)."""
    return np.exp(-((head_height - target) ** 2))


def build(options: GetUpConfig, num_envs: int, learner_groups: bool = False) -> GetUpTask:
    """The get-up task of a run: standing and lying poses from `options.data`'s clips."""
    from comic.body import load_body

    library = open_library(options.data)
    body = load_body(library.body_version)
    return GetUpTask(
        num_envs,
        options,
        standing_frames(library, body),
        lying_bank(library, body, options.bank_size),
        standing_height(library, body),
    )


registry.register(registry.TaskEntry("get_up", GetUpConfig, build))
