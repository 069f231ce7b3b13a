"""Shared fixtures: real small data shipped by installed packages."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", help="also run tests marked slow")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def dm_test_file() -> Path:
    """dm_control's bundled mocap test file (2019 body, two 10-frame clips at dt 0.05)."""
    import dm_control

    return Path(dm_control.__file__).parent / "locomotion" / "mocap" / "test_trajectories.h5"


@pytest.fixture(scope="session")
def body2019():
    from comic.body import load_body

    return load_body("2019")


@pytest.fixture(scope="session")
def body2020():
    from comic.body import load_body

    return load_body("2020")


CMU_2020_DT = 0.03
"""Frame time of the cmu_2020 data (6 physics steps per control step)."""


def slow_motion(qpos: np.ndarray, factor: int) -> np.ndarray:
    """[factor * (T - 1) + 1, nq] qpos linearly interpolated between frames (quaternions renormalised)."""
    t = np.arange(factor * (len(qpos) - 1) + 1) / factor
    i = np.minimum(t.astype(int), len(qpos) - 2)
    w = (t - i)[:, None]
    out = (1 - w) * qpos[i] + w * qpos[i + 1]
    out[:, 3:7] /= np.linalg.norm(out[:, 3:7], axis=1, keepdims=True)
    return out


@pytest.fixture(scope="session")
def lib2019(dm_test_file, body2019):
    """dm_control's two test clips (10 frames at 0.05 s) on the 2019 body."""
    from comic.mocap.dm_control_h5 import import_h5

    return import_h5(dm_test_file, body2019)


@pytest.fixture(scope="session")
def lib2020(lib2019, body2020):
    """Two 2020-body clips of 37 frames at 0.03 s: the test clips' joint angles and root path in
    slow motion (x4 frames), velocities by finite differences."""
    from comic.mocap.clip import Source, clip_from_states
    from comic.mocap.library import ClipLibrary

    clips = [
        clip_from_states(
            body2020,
            c.name,
            CMU_2020_DT,
            slow_motion(c.qpos, 4),
            None,
            Source("comic", "test", c.name),
        )
        for c in lib2019.clips
    ]
    return ClipLibrary(tuple(clips))


@contextlib.contextmanager
def _held_elsewhere(run_dir):
    """Another process holding run directory `run_dir`'s lock (`hold_run_dir`) while inside;
    yields that process (its `pid` is what the refusals name)."""
    hold = "import sys, time; from pathlib import Path; from comic.agents.checkpoints import "
    hold += "hold_run_dir; hold_run_dir(Path(sys.argv[1]), 'x'); print('held', flush=True); time.sleep(600)"
    proc = subprocess.Popen(
        [sys.executable, "-c", hold, str(run_dir)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline() == "held\n"
        yield proc
    finally:
        proc.kill()
        proc.wait()


@pytest.fixture
def held_elsewhere():
    """`with held_elsewhere(run_dir) as proc`: another process holds the run directory."""
    return _held_elsewhere
