"""Skills as an action space any RL library can drive: a frozen low level inside a gymnasium
environment (paper section 3, "Transferring skills", done outside comic's own V-MPO).

`SkillsWrapper(env, skills="pretrained")` over a single comic environment and
`SkillsVectorWrapper(vec, skills)` over a comic vector environment (`comic.tasks.gym`: any
comic/<Task>-v0) put the low level pi_LL(a | s, z) of `skills` (the shipped 'pretrained', a run of
`comic train` or `comic distill`, or a checkpoint file of one) inside the environment:

- the action is the latent z [D], D the skills' `NetworkConfig.latent_size` (60 for 'pretrained');
- each step the low level maps the body's proprioception (the task's groups of role `low`,
  standardised by the skills' own observation statistics) and z to the task's action, as
  `comic transfer` drives a frozen low level (`comic.agents.actor.make_policy_step`): the mean of
  pi_LL (`comic.agents.distributions.mode`: the Gaussian's mean, a mixture's heaviest component's
  mean) or, with `sample=True`, a sample of it (seeded by `seed` and by the seed of `reset`),
  clipped to [-1, 1]. It is jitted, batched over the vector environment's rows; an LSTM low level
  keeps its state per row, zeroed where an episode starts. `last_action` holds the task actions
  [B, A] of the last step;
- the observation is what the task's high level sees: its groups of role `high`, raw (go-to-target:
  proprio and target; gaps and walls: proprio and the image; tracking: proprio and reference).

The scale of z: the skills were learnt with the KL of the encoder's z to the prior N(0, I) as
regulariser (eq. 1), so the prior is z's natural scale: z ~ N(0, I) draws a skill the low level
knows, and a policy whose initial actions have unit standard deviation (SB3's PPO, log_std 0)
starts out drawing skills from the prior. The action space is Box(-z_bound, z_bound, (D,)),
z_bound = 3 prior standard deviations by default (SB3 clips its actions to it); a z beyond it is
passed on as it is, and a non-finite z faults only its row (the task resets that environment).

    import gymnasium as gym, comic.tasks.gym
    from comic.skills.gym import SkillsWrapper
    env = SkillsWrapper(gym.make("comic/Gaps-v0"), skills="pretrained")

The wrapped environment must give the task's observations as they are (wrap observation
normalisers and the like around the skills wrapper, not inside it).
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import VectorEnv, VectorWrapper

from comic.agents import distributions as dists
from comic.agents.checkpoints import restore_tree
from comic.agents.networks import NetworkConfig, Networks, make_networks
from comic.agents.runs import PRETRAINED, open_run
from comic.agents.spec import (
    AgentSpec,
    ObsStats,
    flatten_obs,
    normalize_obs,
    spec_from_tasks,
    stats_key,
)
from comic.errors import RunError
from comic.tasks.gym import BatchedEnv, BatchedVectorEnv
from comic.tasks.types import HIGH, LOW, BatchedTask, obs_shapes

Z_BOUND = 3.0
"""The action space's bound on each coordinate of z: 3 standard deviations of the prior N(0, I)."""


class LowLevel:
    """The frozen low level of skills `skills` over the rows of `task` (registry name
    `task_name`): `act(obs, z)` -> the task's actions [B, A]."""

    def __init__(
        self,
        skills: str | Path,
        task: BatchedTask,
        task_name: str,
        checkpoint: str | Path | None = None,
        sample: bool = False,
        seed: int = 0,
    ):
        run = open_run(skills)
        where = f"skills {skills}"
        self.network = run.config.network
        self.latent_size = self.network.latent_size
        spec = spec_from_tasks({task_name: task})
        nets = make_networks(self.network, spec)
        state = run.checkpoint(checkpoint)["train_state"]
        # the low level, checked against the structure this task's networks give it
        template = jax.eval_shape(nets.init, jax.random.key(0))["low_level"]
        low = restore_tree(template, state.params.get("low_level"), where)
        self.params = {"low_level": jax.tree_util.tree_map(jnp.asarray, low)}
        self.stats = low_level_stats(nets, task_name, state.obs_stats, where)
        self.groups = spec.task(task_name).of_role(LOW)
        self.shapes = obs_shapes(task)
        self.num_envs = task.num_envs
        self._step = _low_level_step(self.network, spec, task_name, sample)
        self._carry = nets.initial_carry(task.num_envs)
        self._first = np.ones(task.num_envs, bool)
        self._key = jax.random.key(seed)
        self.last_action: np.ndarray | None = None
        """[B, A] the task actions of the last `act`."""

    def begin(self, rows: np.ndarray, seed: int | None = None) -> None:
        """Episodes start in `rows` [B] bool: their recurrent state is zeroed at the next `act`;
        `seed` re-seeds the sampling."""
        self._first = self._first | rows
        if seed is not None:
            self._key = jax.random.key(seed)

    def act(self, obs: dict[str, np.ndarray], z: np.ndarray) -> np.ndarray:
        """The task's actions [B, A] (float64, clipped to [-1, 1]) for its observations obs
        (group -> [B, ...]) and z [B, D]."""
        z = np.asarray(z, np.float32)
        if z.shape != (self.num_envs, self.latent_size):
            raise ValueError(f"z must be [{self.num_envs}, {self.latent_size}], got {z.shape}")
        low = flatten_obs({g: obs[g] for g in self.groups}, self.shapes)
        action, self._carry, self._key = self._step(
            self.params, self.stats, low, z, self._carry, self._first, self._key
        )
        self._first = np.zeros(self.num_envs, bool)
        self.last_action = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        return self.last_action


def low_level_stats(nets: Networks, task_name: str, theirs: ObsStats, where: str) -> ObsStats:
    """The statistics the low level's normalised groups are standardised by, from the skills'
    (`comic.agents.train.load_low_level` takes the same); an error where they lack one."""
    mean, m2, counts = {}, {}, {}
    for g, gs in nets.spec.task(task_name).groups:
        if LOW not in gs.roles or not gs.normalize:
            continue
        key = stats_key(task_name, g, gs)
        if key not in theirs.mean or np.shape(theirs.mean[key]) != (gs.size,):
            raise RunError(where, f"its low level saw no '{key}' of size {gs.size}")
        mean[key], m2[key] = jnp.asarray(theirs.mean[key]), jnp.asarray(theirs.m2[key])
        counts[key] = jnp.asarray(theirs.counts[key])
    return ObsStats(mean, m2, counts)


@functools.lru_cache(maxsize=8)
def _low_level_step(network: NetworkConfig, spec: AgentSpec, task_name: str, sample: bool) -> Any:
    """Jitted `(params, stats, obs, z, carry, first, key) -> (action, carry, key)`, built once
    per configuration (the environments of a `DummyVecEnv` compile it once)."""
    nets = make_networks(network, spec)

    def step(params, stats, obs, z, carry, first, key):
        obs = normalize_obs({task_name: obs}, stats, nets.spec)[task_name]
        # where, not a product: a row whose z was NaN must not carry NaN into its next episode
        carry = tuple(jnp.where(first[:, None], 0.0, c) for c in carry)
        dist, carry = nets.low_level_step(params, nets.inputs(task_name, LOW, obs), z, carry)
        key, k = jax.random.split(key)
        action = dists.sample(dist, k) if sample else dists.mode(dist)
        return action, carry, key

    return jax.jit(step)


def _z_space(latent_size: int, z_bound: float) -> spaces.Box:
    return spaces.Box(-z_bound, z_bound, (latent_size,), np.float32)


def _high_groups(task: BatchedTask) -> tuple[str, ...]:
    return tuple(g for g, spec in task.obs_spec.items() if HIGH in spec.roles)


def _only(obs: dict[str, Any], groups: tuple[str, ...]) -> dict[str, Any]:
    return {g: obs[g] for g in groups}


def _inner(env: Any, kind: type) -> Any:
    inner = env.unwrapped
    if not isinstance(inner, kind):
        raise TypeError(
            f"the skills wrapper needs a comic environment ({kind.__name__}), got {inner}"
        )
    return inner


class SkillsVectorWrapper(VectorWrapper):
    """A comic vector environment whose action is z (see the module docstring)."""

    def __init__(
        self,
        env: VectorEnv,
        skills: str | Path = PRETRAINED,
        checkpoint: str | Path | None = None,
        sample: bool = False,
        z_bound: float = Z_BOUND,
        seed: int = 0,
    ):
        """`skills`: 'pretrained', a run directory or a checkpoint file (`checkpoint` picks one
        of the run's); `sample`: sample pi_LL rather than take its mean."""
        super().__init__(env)
        inner = _inner(env, BatchedVectorEnv)
        self.low = LowLevel(skills, inner.task, inner.task_name, checkpoint, sample, seed)
        self.groups = _high_groups(inner.task)
        self.single_action_space = _z_space(self.low.latent_size, z_bound)
        self.action_space = gymnasium.vector.utils.batch_space(
            self.single_action_space, self.num_envs
        )
        self.single_observation_space = spaces.Dict(
            _only(dict(inner.single_observation_space.spaces), self.groups)
        )
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, self.num_envs
        )
        self._obs: dict[str, np.ndarray] | None = None

    @property
    def last_action(self) -> np.ndarray | None:
        """[B, A] the task actions the low level gave in the last step."""
        return self.low.last_action

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.low.begin(np.ones(self.num_envs, bool), seed)
        self._obs = obs
        return _only(obs, self.groups), info

    def step(self, actions):
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        obs, reward, terminated, truncated, info = self.env.step(self.low.act(self._obs, actions))
        self.low.begin(terminated | truncated)  # same-step autoreset: obs begin new episodes
        self._obs = obs
        if "final_obs" in info:
            final = np.full(self.num_envs, None, dtype=object)
            for i, o in enumerate(info["final_obs"]):
                final[i] = None if o is None else _only(o, self.groups)
            info["final_obs"] = final
            info["final_obs_batched"] = _only(info["final_obs_batched"], self.groups)
        return _only(obs, self.groups), reward, terminated, truncated, info


class SkillsWrapper(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """A single comic environment whose action is z (see the module docstring)."""

    def __init__(
        self,
        env: gymnasium.Env,
        skills: str | Path = PRETRAINED,
        checkpoint: str | Path | None = None,
        sample: bool = False,
        z_bound: float = Z_BOUND,
        seed: int = 0,
    ):
        """`skills`: 'pretrained', a run directory or a checkpoint file (`checkpoint` picks one
        of the run's); `sample`: sample pi_LL rather than take its mean."""
        gymnasium.utils.RecordConstructorArgs.__init__(
            self, skills=skills, checkpoint=checkpoint, sample=sample, z_bound=z_bound, seed=seed
        )
        gymnasium.Wrapper.__init__(self, env)
        inner = _inner(env, BatchedEnv)
        self.low = LowLevel(skills, inner.task, inner.task_name, checkpoint, sample, seed)
        self.groups = _high_groups(inner.task)
        self.action_space = _z_space(self.low.latent_size, z_bound)
        self.observation_space = spaces.Dict(
            _only(dict(inner.observation_space.spaces), self.groups)
        )
        self._obs: dict[str, np.ndarray] | None = None

    @property
    def last_action(self) -> np.ndarray | None:
        """[A] the task action the low level gave in the last step."""
        return None if self.low.last_action is None else self.low.last_action[0]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.low.begin(np.ones(1, bool), seed)
        self._obs = obs
        return _only(obs, self.groups), info

    def step(self, action):
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        batch = {g: np.asarray(v)[None] for g, v in self._obs.items()}
        task_action = self.low.act(batch, np.asarray(action)[None])[0]
        obs, reward, terminated, truncated, info = self.env.step(task_action)
        self._obs = obs
        return _only(obs, self.groups), reward, terminated, truncated, info
