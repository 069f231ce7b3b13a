"""Multi-clip tracking on a device: the `warp` backend of `comic.tasks.tracking`.

`WarpTrackingTask` is `TrackingTask` with its physics in MuJoCo Warp (`comic.sim.mjwarp.WarpSim`)
and everything else on the same device in JAX: features read from the sensors, the observation
groups, the reward terms, termination and truncation, the automatic resets and the random episode
starts (a JAX key, not numpy's generator: the same distribution as the CPU task, not the same
draws). The math is the CPU task's own functions (`comic.tasks.reference`, `comic.tasks.walker`'s
observables table, `comic.tasks.rewards`) called on float32 JAX arrays inside `jax.jit`; the
observation spec, layout and clip bookkeeping come from a one-environment CPU twin, so the two
backends cannot drift apart. Steps return JAX arrays on the device: nothing is copied to the host
but one count per step (whether any environment restarts), so `comic.agents.actor.DeviceActor`
keeps a training unroll on the device. `get_state`/`set_state` snapshot the worlds, the episodes
and the key for checkpoints: a resumed run continues exactly.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from comic.errors import OptionError
from comic.mocap.library import ClipLibrary
from comic.sim import mjwarp
from comic.sim.mjwarp import State, WarpSim
from comic.tasks import rewards
from comic.tasks.reference import (
    reference_observables,
    root_drop,
    teacher_actions,
    tracking_terms,
)
from comic.tasks.tracking import TrackingConfig, TrackingTask
from comic.tasks.types import TimeStep
from comic.tasks.walker import (
    Inputs,
    PreviousStep,
    WalkerFeatures,
    holding_actions,
    proprioception,
    walker_model,
)


class Episodes(NamedTuple):
    """What the task keeps per environment on the device, [B, ...] (a JAX pytree)."""

    clip_index: Any
    time_step: Any
    start_step: Any
    prev: tuple[Any, Any, Any]
    """The previous control step's root position, root quaternion, joint angles."""
    obs: dict[str, Any]
    key: Any


class WarpTrackingTask:
    """B environments of multi-clip tracking on a warp device (a `BatchedTask` whose arrays are
    JAX arrays); `TrackingTask`'s observations, reward terms, info and episode rules."""

    name = "tracking"
    backend = "warp"
    on_device = True
    """Steps take and return JAX arrays on the device (`comic.agents.actor.on_device`)."""
    reward_terms: tuple[str, ...] = rewards.REWARD_TERMS

    def __init__(
        self,
        library: ClipLibrary,
        config: TrackingConfig,
        device: str | None = None,
    ):
        if config.fall_termination:
            raise OptionError("fall_termination", True, "the warp backend does not have it yet")
        self.config = config
        self.library = library
        self.twin = TrackingTask(library, dataclasses.replace(config, num_envs=1, nthread=1))
        """A one-environment CPU task: the spec, layout and clip bookkeeping of this one."""
        t = self.twin
        self.num_envs, self.action_size = config.num_envs, t.action_size
        self.obs_spec, self.obs_layout = t.obs_spec, t.obs_layout
        self.control_timestep, self.n_substeps = t.control_timestep, t.n_substeps
        self.tm = walker_model(config, library.body_version)
        self.body = self.tm.body
        self.sim = WarpSim(self.tm.model, config.num_envs, device, config.max_abs_qvel)
        self.ref = t.ref.to_device()
        self._last_step = jnp.asarray(t._last_step, jnp.int32)
        self._counts = jnp.asarray(t._start_counts, jnp.int32)
        self._usable = jnp.asarray(t.usable_clips, jnp.int32)
        self._dtype = jnp.dtype(config.obs_dtype)
        if self._dtype == jnp.float64 and not jax.config.read("jax_enable_x64"):
            self._dtype = jnp.dtype(jnp.float32)
        self.faults_total = 0
        self._ep: Episodes | None = None
        self._after_step = jax.jit(self._after_step_fn)
        self._after_reset = jax.jit(self._after_reset_fn)

    @property
    def usable_clips(self) -> np.ndarray:
        return self.twin.usable_clips

    @property
    def obs_shapes(self) -> dict[str, tuple[int, ...]]:
        return {g: spec.shape for g, spec in self.obs_spec.items()}

    @property
    def obs(self) -> dict[str, Any]:
        if self._ep is None:
            raise RuntimeError("call reset(seed) first")
        return self._ep.obs

    # ------------------------------------------------------------------------------ episodes

    def _draw(self, key: Any, n: int) -> tuple[Any, Any]:
        """`n` random starts (clip [n], frame [n]) under the configured start rule (JAX)."""
        if self.config.start_at_clip_start:
            pick = jax.random.randint(key, (n,), 0, self._usable.size)
            return self._usable[pick], jnp.zeros(n, jnp.int32)
        cum = jnp.cumsum(self._counts)
        flat = jax.random.randint(key, (n,), 0, cum[-1])
        clip = jnp.searchsorted(cum, flat, side="right").astype(jnp.int32)
        return clip, (flat - (cum - self._counts)[clip]).astype(jnp.int32)

    def reset(self, seed: int) -> TimeStep:
        """Start every environment afresh (seeded)."""
        key, draw = jax.random.split(jax.random.key(seed))
        b = self.num_envs
        if self.config.start_at_clip_start:
            usable = self.twin.usable_clips
            clip, frame = usable[np.arange(b) % usable.size], np.zeros(b, np.int64)
        else:
            clip, frame = (np.asarray(a) for a in self._draw(draw, b))
        self._ep = None
        self.reset_to(np.arange(b), clip, frame, key=key)
        ep = self._ep
        assert ep is not None
        zeros: Any = jnp.zeros(b)
        no: Any = jnp.zeros(b, bool)
        info = {
            "termination_error": zeros,
            "body_pos_error": zeros,
            "root_drop": zeros,
            "max_episode_length": self._last_step[ep.clip_index] - ep.start_step,
        }
        terms = {k: zeros for k in self.reward_terms}
        return TimeStep(ep.obs, zeros, terms, no, no, ep.obs, self._info(info, no))

    def reset_to(
        self, envs: Any, clip: Any, frame: Any, qpos: Any = None, qvel: Any = None, key: Any = None
    ) -> None:
        """Start environments `envs` [n] at frame `frame` [n] of clip `clip` [n], with the
        reference pose and velocity of that frame or `qpos` [n, nq] / `qvel` [n, nv] (as
        `TrackingTask.reset_to`)."""
        envs, clip, frame = (np.asarray(a, np.int64) for a in (envs, clip, frame))
        if envs.size == 0:
            return
        if np.any(frame < 0) or np.any(frame > self.twin._last_step[clip] - 1):
            raise ValueError("start frame leaves no step before the reference runs out")
        b = self.num_envs
        ep = self._ep or self._empty(key if key is not None else jax.random.key(0))
        mask = np.zeros(b, bool)
        mask[envs] = True
        c, f = np.zeros(b, np.int64), np.zeros(b, np.int64)
        c[envs], f[envs] = clip, frame
        g = self.twin.ref.offset[c] + f
        q, v = self.twin.ref.qpos[g], self.twin.ref.qvel[g]
        if qpos is not None:
            q[envs] = qpos
        if qvel is not None:
            v[envs] = qvel
        m, cj, fj = jnp.asarray(mask), jnp.asarray(c, jnp.int32), jnp.asarray(f, jnp.int32)
        ep = ep._replace(
            clip_index=jnp.where(m, cj, ep.clip_index),
            time_step=jnp.where(m, fj, ep.time_step),
            start_step=jnp.where(m, fj, ep.start_step),
        )
        self._ep = self._restart(ep, m, jnp.asarray(q, jnp.float32), jnp.asarray(v, jnp.float32))

    def _empty(self, key: Any) -> Episodes:
        b, nu = self.num_envs, self.body.nu
        zi = jnp.zeros(b, jnp.int32)
        prev = (jnp.zeros((b, 3)), jnp.zeros((b, 4)), jnp.zeros((b, nu)))
        obs = {g: jnp.zeros((b, *s.shape), jnp.int32 if g == "clip_id" else self._dtype)
               for g, s in self.obs_spec.items()}  # fmt: skip
        return Episodes(zi, zi, zi, prev, obs, key)

    def _restart(self, ep: Episodes, mask: Any, qpos: Any, qvel: Any) -> Episodes:
        """Reset the physics of the worlds in `mask` and observe them."""
        act = holding_actions(self.twin.tm.model, qpos) if self.config.hold_start_pose else None
        self.sim.reset(mask, qpos, qvel, act)
        return self._after_reset(ep, self.sim.state(), mask)

    # ------------------------------------------------------------------------------ snapshots

    def get_state(self) -> dict:
        """Everything the next steps depend on, as numpy arrays: the worlds' physics (qpos, qvel,
        act, time and the solver warm-start), the episodes (clip, step, start, previous-step
        features, observations) and the JAX key of the restarts. `set_state` on a task built from
        the same config continues exactly."""
        if self._ep is None:
            raise RuntimeError("call reset(seed) first")
        s, ep = self.sim.state(), self._ep
        pos, quat, joints = ep.prev
        physics = {"qpos": s.qpos, "qvel": s.qvel, "act": s.act, "time": s.time,
                   "warmstart": self.sim.warmstart()}  # fmt: skip
        episodes = {"clip_index": ep.clip_index, "time_step": ep.time_step,
                    "start_step": ep.start_step, "prev_root_pos": pos, "prev_root_quat": quat,
                    "prev_joints": joints, "key": jax.random.key_data(ep.key)}  # fmt: skip
        return {
            "physics": jax.device_get(physics),
            "episodes": jax.device_get(episodes),
            "obs": jax.device_get(ep.obs),
            "faults_total": self.faults_total,
        }

    def set_state(self, state: dict) -> None:
        """Continue from a `get_state` snapshot."""
        physics, episodes = state["physics"], state["episodes"]
        if np.shape(physics["qpos"]) != (self.num_envs, self.body.nq):
            raise ValueError(
                f"snapshot holds {np.shape(physics['qpos'])[0]} environments; this task has "
                f"{self.num_envs}"
            )
        p = {k: jnp.asarray(v) for k, v in physics.items()}
        self.sim.set_state(p["qpos"], p["qvel"], p["act"], p["time"], p["warmstart"])
        e = {k: jnp.asarray(v) for k, v in episodes.items()}
        self._ep = Episodes(
            clip_index=e["clip_index"],
            time_step=e["time_step"],
            start_step=e["start_step"],
            prev=(e["prev_root_pos"], e["prev_root_quat"], e["prev_joints"]),
            obs={g: jnp.asarray(v) for g, v in state["obs"].items()},
            key=jax.random.wrap_key_data(e["key"]),
        )
        self.faults_total = int(state["faults_total"])

    # ---------------------------------------------------------------------------------- steps

    def step(self, action: Any) -> TimeStep:
        """Apply `action` [B, nu] (position targets in [-1, 1]) for one control step."""
        if self._ep is None:
            raise RuntimeError("call reset(seed) before step()")
        action = jnp.asarray(action, jnp.float32)
        if action.shape != (self.num_envs, self.action_size):
            raise ValueError(
                f"action must be [{self.num_envs}, {self.action_size}], got {action.shape}"
            )
        self.sim.step(action, self.n_substeps)
        ep, out, restart = self._after_step(self._ep, self.sim.state(), self.sim.overflow())
        done, qpos, qvel, counts = restart
        # the only values read on the host (allowed where a test forbids every other transfer)
        with jax.transfer_guard_device_to_host("allow"):
            n_done, n_faults = np.asarray(counts)
        if n_done:
            ep = self._restart(ep, done, qpos, qvel)
        self._ep = ep
        obs, reward, terms, terminated, truncated, final_obs, info = out
        self.faults_total += int(n_faults)
        info = self._info(info, info["faults"])
        return TimeStep(ep.obs, reward, terms, terminated, truncated, final_obs, info)

    def _info(self, info: dict[str, Any], faults: Any) -> dict[str, Any]:
        ep = self._ep
        assert ep is not None
        return {**info, "clip_index": ep.clip_index, "time_step": ep.time_step, "faults": faults}

    def _features(self, s: State) -> WalkerFeatures:
        return WalkerFeatures(s, self.tm)  # type: ignore[arg-type]

    def _observe(self, f: WalkerFeatures, ep: Episodes, s: State) -> dict[str, Any]:
        """Every observation group of all environments from their features (under jit)."""
        c, dt = self.config, self.control_timestep
        prev = PreviousStep(*ep.prev)
        x = Inputs(f, prev, self.body.actuator_joint_ids, dt)
        named = reference_observables(
            self.ref, f, ep.clip_index, ep.time_step, jnp.asarray(c.ref_steps),
            self.body.actuator_joint_ids, c.reference,
        )  # fmt: skip
        n = self.num_envs
        ref_parts = [named[name].reshape(n, -1) for name, _ in self.obs_layout["reference"]]
        clip = ep.clip_index
        out = {
            "proprio": proprioception(x, c.proprio, self._dtype),
            "reference": jnp.concatenate(ref_parts, axis=1, dtype=self._dtype),
            "clip_id": clip[:, None],
            "time_in_clip": ((ep.start_step * dt + s.time) / self.ref.duration[clip])[
                :, None
            ].astype(self._dtype),
        }
        if c.reference_action:
            frame = jnp.minimum(ep.time_step + c.teacher_lookahead, self.ref.num_frames[clip] - 1)
            g = self.ref.offset[clip] + frame
            nq, nv = self.body.nq, self.body.nv
            out["reference_action"] = teacher_actions(
                self.tm.model, self.ref.qpos[g], self.ref.qvel[g], s.qpos[:, :nq],
                s.qvel[:, :nv], c.teacher_kp, c.teacher_kd, dt,
            ).astype(self._dtype)  # fmt: skip
        return out

    def _after_reset_fn(self, ep: Episodes, s: State, mask: Any) -> Episodes:
        """The episodes after the worlds in `mask` restarted at state `s`: their previous-step
        features and observations are those of the start (jitted)."""
        f = self._features(s)
        m = mask[:, None]
        pos, quat, joints = ep.prev
        prev = (
            jnp.where(m, f.root_pos, pos),
            jnp.where(m, f.root_quat, quat),
            jnp.where(m, f.joints, joints),
        )
        ep = ep._replace(prev=prev)
        obs = self._observe(f, ep, s)
        return ep._replace(obs={g: jnp.where(m, obs[g], ep.obs[g]) for g in obs})

    def _after_step_fn(self, ep: Episodes, s: State, overflow: Any) -> tuple:
        """What one control step leading to state `s` is worth and observes, the new episode
        state, and the restarts it asks for: (done [B], qpos [B, nq], qvel [B, nv], counts [2]:
        restarts and faults) (jitted)."""
        faults = mjwarp.faults(s, overflow, self.config.max_abs_qvel)
        f = self._features(s)
        c = self.config
        t = ep.time_step + 1
        clip = ep.clip_index
        terms, err, body_err = tracking_terms(self.ref, f, clip, t, c)
        terminated = err > c.termination_threshold
        truncated = (t >= self._last_step[clip]) & ~terminated
        info = {
            "termination_error": jnp.where(faults, jnp.inf, err),
            "body_pos_error": jnp.where(faults, jnp.inf, body_err),
            "root_drop": jnp.where(faults, jnp.inf, root_drop(self.ref, f, clip, t)),
            "max_episode_length": self._last_step[clip] - ep.start_step,
        }
        ep = ep._replace(time_step=t)
        obs = self._observe(f, ep, s)
        # as the CPU task on a physics fault: no reward, over without bootstrap, last observation
        terms = {k: jnp.where(faults, 0.0, v) for k, v in terms.items()}
        terminated, truncated = terminated | faults, truncated & ~faults
        obs = {g: jnp.where(faults.reshape(-1, *[1] * (v.ndim - 1)), ep.obs[g], v)
               for g, v in obs.items()}  # fmt: skip
        reward = sum(terms.values())
        done = terminated | truncated
        key, draw = jax.random.split(ep.key)
        new_clip, new_frame = self._draw(draw, self.num_envs)
        g = self.ref.offset[new_clip] + new_frame
        ep = Episodes(
            clip_index=jnp.where(done, new_clip, clip),
            time_step=jnp.where(done, new_frame, t),
            start_step=jnp.where(done, new_frame, ep.start_step),
            prev=(f.root_pos, f.root_quat, f.joints),
            obs=obs,
            key=key,
        )
        out = (obs, reward, terms, terminated, truncated, obs, {**info, "faults": faults})
        counts = jnp.stack([done.sum(), faults.sum()])
        return ep, out, (done, self.ref.qpos[g], self.ref.qvel[g], counts)
