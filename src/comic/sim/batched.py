"""Batched physics of the walker's tasks (paper section 4).

B environments of one model are rows of state arrays, stepped together on a thread pool with the
GIL released by `mujoco.batch.Batch` (MuJoCo 4's batch API; it suits closed-loop control better
than `mujoco.rollout`, which takes a whole open-loop control sequence per call and does not return
the solver warm-start). Its state rows are `mjSTATE_INTEGRATION`, which holds the solver warm-start
`qacc_warmstart`, so stepping in chunks continues exactly as one long `mj_step` loop does. We carry
the warm-start rather than disable it (`mjDSBL_WARMSTART`): both are exact under chunking; disabling
it was no slower here (`comic bench env`: the Newton solver takes ~6 iterations either way), but only carrying it keeps our trajectories bit-identical to dm_control's, which
keeps the warm-start, and that is what lets the oracle test compare whole episodes.

The features rewards and observations read come back as sensor data: `comic.sim.model.build_model`
adds framepos / framequat / frame axes / subtreecom sensors to the MJCF before compiling, and each control
step ends with the forward stages recomputed at the new state, so no per-environment Python runs on
the hot path. dm_control's task ends a control step with a full `mj_forward` at the new state (its
bindings mark the physics dirty when the action is written, and the first read after the step runs
`forward`), so its accelerometer, touch and torque readings are those of the new state under the
control just applied: `stage=mjSTAGE_ACC` reproduces that exactly; `mjSTAGE_VEL` is cheaper (the
final `mj_forward` is ~15% of a 6-substep control step in a plain loop; the task runs ~8% faster
without it) and leaves those three sensors at the values of the last substep.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np
from mujoco import batch as mj_batch

_STAGE_ACC = int(mujoco.mjtStage.mjSTAGE_ACC)
_DSBL_ACTUATION = int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)


THREADS_ENV = "COMIC_PHYSICS_THREADS"
"""Environment variable that caps the physics threads (set for actors on Ray: their CPUs)."""


def default_threads() -> int:
    """Threads for the batch: the CPUs this process may run on (at most $COMIC_PHYSICS_THREADS)."""
    cap = os.environ.get(THREADS_ENV, "")
    if cap.isdigit() and int(cap) > 0:
        return min(int(cap), _cpus())
    return _cpus()


def _cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class BatchedSim:
    """B simulations of one model as state rows, stepped together on a thread pool.

    State fields (`qpos` [B, nq], `qvel` [B, nv], `act` [B, na], `ctrl` [B, nu], `time` [B]) are
    live views of the rows; `sensordata` [B, nsensordata] is refreshed by every call.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        num_envs: int,
        nthread: int = 0,
        persistent: bool = False,
        max_abs_qvel: float = 1e4,
    ):
        """`nthread` 0: all CPUs this process may use. `max_abs_qvel`: a larger |qvel| is a fault."""
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.model = model
        self.num_envs = num_envs
        self.max_abs_qvel = max_abs_qvel
        nthread = nthread or default_threads()
        self.batch = mj_batch.Batch(
            model, num_envs, nthread=min(nthread, num_envs), persistent=persistent
        )
        b = self.batch
        self.qpos, self.qvel, self.act = b.bind("qpos"), b.bind("qvel"), b.bind("act")
        self.ctrl, self.time = b.bind("ctrl"), b.bind("time")
        self.qacc_warmstart = b.bind("qacc_warmstart")
        self.sensordata = b.bind("sensordata")
        self._flags = b.expand("opt.disableflags")
        self._flags[:] = model.opt.disableflags
        # the state row of a freshly reset MjData (mj_resetData): writing it is a reset, without a
        # call into the batch per reset
        fresh = mujoco.MjData(model)
        self._reset_row = np.empty(b.nstate)
        mujoco.mj_getState(model, fresh, self._reset_row, mujoco.mjtState.mjSTATE_INTEGRATION)
        self.faults_total = 0
        """Simulations found unstable since construction."""

    @property
    def state(self) -> np.ndarray:
        """[B, nstate] the mjSTATE_INTEGRATION rows (a live view)."""
        return self.batch.state

    def reset_to(self, ids: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Start simulations `ids` [n] afresh at qpos [n, nq], qvel [n, nv].

        Time, activations, controls and warm-start are zeroed (`mj_resetData`), then every stage is
        computed with actuation disabled, as dm_control's `Physics.after_reset` does.
        """
        ids = np.asarray(ids, dtype=np.int32)
        if ids.size == 0:
            return
        self.state[ids] = self._reset_row
        self.qpos[ids] = qpos
        self.qvel[ids] = qvel
        self._flags[ids] |= _DSBL_ACTUATION
        try:
            self._call(ids, lambda i: self.batch.forward(i, stage=_STAGE_ACC))
        finally:
            self._flags[ids] &= ~_DSBL_ACTUATION

    def step(self, ctrl: np.ndarray, nstep: int, stage: int = _STAGE_ACC) -> np.ndarray:
        """Apply ctrl [B, nu] for `nstep` physics steps, then compute the forward stages up to
        `stage` (mjtStage) at the new state; returns faults [B] bool.

        A fault is a simulation that raised, warned (MuJoCo's instability checks: bad qacc, ...),
        or ended with a non-finite state or |qvel| > `max_abs_qvel`. Its state is then meaningless:
        the caller must reset it. The others are untouched by it.
        """
        self.ctrl[:] = ctrl
        before = self.batch.warning[..., 1].sum(axis=1)
        failed = self._call(None, lambda i: self.batch.step(i, nstep=nstep, stage=stage))
        faults = self.batch.warning[..., 1].sum(axis=1) > before
        faults[failed] = True
        faults |= ~np.isfinite(self.state).all(axis=1)
        faults |= ~(np.abs(self.qvel) <= self.max_abs_qvel).all(axis=1)
        faults |= ~np.isfinite(self.sensordata).all(axis=1)
        self.faults_total += int(faults.sum())
        return faults

    def _call(self, ids, fn) -> np.ndarray:
        """Run a batch call; returns the ids [k] of simulations that raised (they kept their state)."""
        try:
            fn(ids)
        except mj_batch.SimulationError as e:
            return np.asarray(e.ids, dtype=np.intp)
        return np.zeros(0, dtype=np.intp)

    def memory_bytes(self) -> int:
        """Bytes this batch holds per simulation in its own arrays (state rows and outputs)."""
        return int(self.state.nbytes + self.sensordata.nbytes) // self.num_envs
