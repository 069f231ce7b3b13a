"""One array namespace for numpy and JAX, so that the task math runs on either backend.

The reward, feature and observation functions (`comic.tasks.rewards`, `comic.tasks.walker`, the
quaternion helpers of `comic.mocap.rotations`) are written once: they take `xp = namespace(...)` of
their inputs and call `xp.exp`, `xp.where`, ... The CPU task calls them on float64 numpy arrays;
the `warp` backend calls the same functions on float32 JAX arrays inside `jax.jit`.
"""

from __future__ import annotations

import sys
from types import ModuleType
from typing import Any

import numpy as np


def namespace(*arrays: Any) -> ModuleType:
    """`jax.numpy` when any of `arrays` is a JAX array (traced or not), else `numpy`."""
    jax = sys.modules.get("jax")  # no JAX array can exist before jax is imported
    if jax is not None and any(isinstance(a, jax.Array) for a in arrays):
        return jax.numpy
    return np


def as_float(a: Any) -> Any:
    """`a` as a float array: numpy's float64 (as before), JAX arrays keep their float dtype."""
    xp = namespace(a)
    return xp.asarray(a, np.float64) if xp is np else xp.asarray(a, xp.result_type(float))
