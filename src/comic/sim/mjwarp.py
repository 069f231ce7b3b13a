"""Batched physics on a device with MuJoCo Warp (the GPU path).

`WarpSim` is `comic.sim.batched.BatchedSim`'s counterpart: B worlds of one model stepped together
by `mujoco_warp` on a warp device (a CUDA GPU, or warp's CPU device where there is none), state and
sensors kept on the device and handed to JAX without copies (DLPack: `state()` gives JAX views).
It keeps BatchedSim's semantics: a control step is `nstep` physics steps and then the forward
stages at the new state (so accelerometer, touch and torque read as dm_control's do), and a reset
is `mj_resetData` followed by a forward pass with actuation disabled.

What differs from the CPU simulator (the physics is validated against it, not assumed equal):
- float32 throughout (MuJoCo's C code is float64);
- the model's options are MuJoCo's (Newton, elliptic cones, 100 iterations, noslip 5 in the exact
  task) but the constraint Jacobian is sparse (MuJoCo Warp allows dense only up to nv 60; the body
  has 62 dofs) and contacts and constraints live in fixed-size buffers (`nconmax`, `njmax` per
  world); a world that overflows them is a fault;
- no per-world warnings: a fault is a world with a non-finite state, |qvel| > max_abs_qvel, or an
  overflow.
"""

from __future__ import annotations

import importlib.util
import os
from typing import Any, NamedTuple

import mujoco

from comic.errors import UserError

NCONMAX = 64
"""Contacts per world in the buffers (the standing body has ~8, a fallen one up to ~40)."""
NJMAX = 256
"""Constraint rows per world (contacts with elliptic cones take 3 to 4 rows each, plus limits)."""


def available() -> bool:
    """Whether `mujoco_warp` and `warp` can be imported."""
    return all(importlib.util.find_spec(m) is not None for m in ("warp", "mujoco_warp"))


def require(option: str = "--backend warp") -> None:
    """Raise a one-line UserError naming `option` when MuJoCo Warp is not installed."""
    if not available():
        raise UserError(option, "needs the packages mujoco-warp and warp-lang (pip install them)")


_device: list[str] = []
"""The device `init` chose (once set, `init(None)` keeps it)."""


def init(device: str | None = None) -> str:
    """Initialise warp quietly on `device` ('cpu', 'cuda:0'; None: the device chosen before, else
    a GPU where there is one, else the CPU); returns the device's name. Kernels compile once into
    warp's kernel cache (`warp.config.kernel_cache_dir`, by default in the user's cache directory)
    and load from it afterwards."""
    import warp as wp

    setattr(wp.config, "quiet", True)  # noqa: B010 (not in warp's type stubs)
    wp.init()
    if device is None:
        device = _device[0] if _device else "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"
    if device.startswith("cuda"):
        # JAX takes 75% of a GPU's memory at its start by default: leave warp its share (this
        # works if JAX has not started on the GPU yet; else set the variable before the run)
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    wp.set_device(device)
    _device[:] = [device]
    return device


class State(NamedTuple):
    """The worlds' state and sensors as JAX arrays on the device, float32 [B, ...]."""

    qpos: Any
    qvel: Any
    act: Any
    time: Any
    sensordata: Any


def faults(s: State, overflow: Any, max_abs_qvel: float) -> Any:
    """[B] bool (JAX): worlds whose state `s` is unusable: non-finite, |qvel| > `max_abs_qvel`,
    or overflowed buffers (`overflow` [B], `WarpSim.overflow`)."""
    import jax.numpy as jnp

    bad = ~jnp.isfinite(s.qpos).all(1) | ~jnp.isfinite(s.qvel).all(1)
    bad |= ~jnp.isfinite(s.act).all(1) | ~jnp.isfinite(s.sensordata).all(1)
    return bad | ~(jnp.abs(s.qvel) <= max_abs_qvel).all(1) | (overflow != 0)


class WarpSim:
    """B worlds of one model on a warp device; fields `qpos` [B, nq], `qvel` [B, nv], `act`
    [B, na], `ctrl` [B, nu], `time` [B], `sensordata` [B, nsensordata] are the warp arrays."""

    def __init__(
        self,
        model: mujoco.MjModel,
        num_envs: int,
        device: str | None = None,
        max_abs_qvel: float = 1e4,
        nconmax: int = NCONMAX,
        njmax: int = NJMAX,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        import mujoco_warp as mjw
        import warp as wp

        self.device = init(device)
        self._wp, self._mjw = wp, mjw
        self.model = model
        self.num_envs = num_envs
        self.max_abs_qvel = max_abs_qvel
        self.m = mjw.put_model(model)
        self.m.opt.warn_overflow = 0  # overflows are faults (read per world), not printed
        fresh = mujoco.MjData(model)
        mujoco.mj_forward(model, fresh)
        self.d = mjw.put_data(model, fresh, nworld=num_envs, nconmax=nconmax, njmax=njmax)
        d = self.d
        self.qpos, self.qvel, self.act, self.ctrl = d.qpos, d.qvel, d.act, d.ctrl
        self.time, self.sensordata = d.time, d.sensordata
        self._graphs: dict[int, Any] = {}

    # ------------------------------------------------------------------------------- JAX views

    def state(self) -> State:
        """The current state and sensors as JAX arrays (copies on the device, so that later steps
        do not change them)."""
        import jax
        import jax.numpy as jnp

        self._wp.synchronize_device(self.device)
        to = self._wp.to_jax
        arrays = (self.qpos, self.qvel, self.act, self.time, self.sensordata)
        # the copies must be done before warp writes these arrays again
        return jax.block_until_ready(State(*(jnp.array(to(a)) for a in arrays)))

    def _write(self, dst: Any, value: Any) -> None:
        """Copy the JAX array `value` into the warp array `dst` (on the device)."""
        value.block_until_ready()
        self._wp.copy(dst, self._wp.from_jax(value))

    # ------------------------------------------------------------------------------- stepping

    def step(self, ctrl: Any, nstep: int) -> None:
        """Apply ctrl [B, nu] (a JAX array on the device) for `nstep` physics steps, then compute
        every forward stage at the new state. On a GPU the steps are one captured CUDA graph."""
        self._write(self.ctrl, ctrl)
        wp = self._wp
        if not wp.get_device(self.device).is_cuda:
            self._steps(nstep)
            return
        if nstep not in self._graphs:
            # every kernel must be loaded before a capture: run the steps once and undo them
            s, warm, ctrl = self.state(), self.warmstart(), self._wp.to_jax(self.ctrl).copy()
            self._steps(nstep)
            self.set_state(s.qpos, s.qvel, s.act, s.time, warm)
            self._write(self.ctrl, ctrl)
            with wp.ScopedCapture(device=self.device) as capture:
                self._steps(nstep)
            self._graphs[nstep] = capture.graph
        wp.capture_launch(self._graphs[nstep])

    def _steps(self, nstep: int) -> None:
        for _ in range(nstep):
            self._mjw.step(self.m, self.d)
        self._mjw.forward(self.m, self.d)

    def overflow(self) -> Any:
        """[B] int32 (JAX copy): nonzero where a world overflowed its contact or constraint
        buffers in the last step."""
        import jax.numpy as jnp

        return jnp.array(self._wp.to_jax(self.d.overflow))

    def reset(self, mask: Any, qpos: Any, qvel: Any, act: Any = None) -> None:
        """Start the worlds where `mask` [B] (JAX bool) is set afresh at qpos [B, nq], qvel [B, nv]
        (JAX; rows elsewhere are ignored): `mj_resetData` (time, activations, controls and the
        solver warm-start zeroed; the activations then set to `act` [B, na] where given), then
        every stage with actuation disabled, as dm_control's
        `after_reset`. The other worlds keep their state (qpos, qvel, act, time, warm-start), but
        their sensors and derived fields are recomputed with actuation off too: read `state()`
        before a reset for theirs."""
        import jax.numpy as jnp

        wp = self._wp
        mask_i = mask.astype(jnp.int32).block_until_ready()
        self._mjw.reset_data(self.m, self.d, wp.from_jax(mask_i))
        keep = self.state()
        self._write(self.qpos, jnp.where(mask[:, None], qpos, keep.qpos).astype(jnp.float32))
        self._write(self.qvel, jnp.where(mask[:, None], qvel, keep.qvel).astype(jnp.float32))
        if act is not None:
            self._write(self.act, jnp.where(mask[:, None], act, keep.act).astype(jnp.float32))
        flags = self.m.opt.disableflags
        self.m.opt.disableflags = flags | int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
        try:
            self._mjw.forward(self.m, self.d)
        finally:
            self.m.opt.disableflags = flags

    def set_state(self, qpos: Any, qvel: Any, act: Any, time: Any, warmstart: Any) -> None:
        """Overwrite every world's integration state (JAX or numpy arrays), then run forward."""
        import jax.numpy as jnp

        d = self.d
        for dst, v in (
            (d.qpos, qpos),
            (d.qvel, qvel),
            (d.act, act),
            (d.time, time),
            (d.qacc_warmstart, warmstart),
        ):
            self._write(dst, jnp.asarray(v, jnp.float32))
        self._mjw.forward(self.m, self.d)

    def warmstart(self) -> Any:
        """[B, nv] the solver warm-start (JAX copy)."""
        import jax.numpy as jnp

        return jnp.array(self._wp.to_jax(self.d.qacc_warmstart))
