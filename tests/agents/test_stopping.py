"""Stopping a run: SIGINT (Ctrl-C) or SIGTERM to `comic train` checkpoints at the next update, and
`--resume` continues from there exactly as if the run had never stopped."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from comic.agents import checkpoints as ckpt
from comic.agents import commands
from comic.errors import runnable

TIMING = ("wall_s", "steps_per_s", "time/physics_frac", "time/inference_frac", "time/learn_frac")


def _args(run_dir, steps: int) -> list[str]:
    return ["--task", "toy", "--steps", str(steps), "--num-envs", "8", "--unroll-length", "8",
            "--eval-every-steps", "256", "--log-every-updates", "1", "--seed", "3",
            "--checkpoint-minutes", "60", "--no-progress", "--run-dir", str(run_dir)]  # fmt: skip


def _train_in_background(run_dir) -> subprocess.Popen:
    """`comic train` on the toy task in `run_dir`, in another process, with no end."""
    return subprocess.Popen(
        [sys.executable, "-m", "comic.cli", "train", *_args(run_dir, 10**9)],
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )


def _rows(run_dir) -> list[dict]:
    with open(run_dir / "metrics.csv") as f:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(f)]


@pytest.mark.parametrize(
    "sig", [signal.SIGINT, pytest.param(signal.SIGTERM, marks=pytest.mark.slow)]
)
def test_a_signal_checkpoints_and_resume_continues_exactly(tmp_path, sig):
    run = tmp_path / "run"
    proc = _train_in_background(run)
    deadline = time.monotonic() + 180
    while not (run / "metrics.csv").exists() or len(_rows(run)) < 3:
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        assert time.monotonic() < deadline, "the run wrote no metrics in 180 s"
        time.sleep(0.2)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert f"continue with: {runnable(f'comic train --run-dir {run} --resume')}" in err
    stopped = ckpt.latest_checkpoint(run)
    assert stopped is not None and f"stopped; checkpoint: {stopped}" in err
    at = ckpt.load_checkpoint(stopped)["env_steps"]
    assert at >= 3 * 64 and len(_rows(run)) == at // 64  # every update's row is kept

    target = at + 3 * 64
    commands.train_cli(["--run-dir", str(run), "--resume", "--steps", str(target)])
    straight = tmp_path / "straight"
    commands.train_cli(_args(straight, target))
    resumed, full = (ckpt.load_checkpoint(ckpt.latest_checkpoint(d)) for d in (run, straight))
    assert resumed["env_steps"] == full["env_steps"] == target
    jax.tree_util.tree_map(
        np.testing.assert_array_equal, resumed["train_state"], full["train_state"]
    )
    assert _rows(run) == _rows(straight)


def test_one_request_delivered_twice_is_one_stop():
    """A Ctrl-C that reaches the process twice at once (from the terminal and from `uv run`
    passing it on) asks for the checkpointed stop; a second request later stops at once."""
    from comic.agents.train import SAME_REQUEST_S, stop_on_signals

    before = signal.getsignal(signal.SIGINT)  # SIG_IGN in a job started with '&'
    with stop_on_signals() as stop:
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
        assert stop.is_set()
        time.sleep(SAME_REQUEST_S + 0.1)
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.5)
    assert signal.getsignal(signal.SIGINT) is before


def test_a_held_run_directory_refuses_a_start_and_a_resume_naming_the_holder(
    tmp_path, held_elsewhere
):
    """The lock alone, held by another process: a fresh start and a resume are refused with its
    PID, and nothing is written; once the holder has ended, the directory is free."""
    from comic.errors import RunError

    run = tmp_path / "run"
    with held_elsewhere(run) as proc:
        for extra in (["--resume"], []):
            with pytest.raises(
                RunError, match=f"in use by another comic process \\(PID {proc.pid}\\)"
            ):
                commands.train_cli([*_args(run, 64), *extra])
        assert sorted(p.name for p in run.iterdir()) == [ckpt.LOCK]
    ckpt.check_not_held(run, "--run-dir")  # the kernel let go of the lock with the process


@pytest.mark.slow
def test_a_live_run_is_held_against_a_second_process(tmp_path):
    """While `comic train` runs in a directory, another start or resume there is one error naming
    the live process; once it has ended, the run resumes."""
    from comic.errors import RunError

    run = tmp_path / "run"
    proc = _train_in_background(run)
    try:
        deadline = time.monotonic() + 180
        while not (run / "metrics.csv").exists():
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline, "the run wrote no metrics in 180 s"
            time.sleep(0.2)
        before = (run / "metrics.csv").read_bytes()
        for extra in (["--resume"], []):
            with pytest.raises(
                RunError, match=f"in use by another comic process \\(PID {proc.pid}\\)"
            ):
                commands.train_cli([*_args(run, 10**9), *extra])
        assert (run / "metrics.csv").read_bytes()[: len(before)] == before
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=120)
    at = ckpt.load_checkpoint(ckpt.latest_checkpoint(run))["env_steps"]
    commands.train_cli(["--run-dir", str(run), "--resume", "--steps", str(at + 64)])
    assert ckpt.load_checkpoint(ckpt.latest_checkpoint(run))["env_steps"] == at + 64
