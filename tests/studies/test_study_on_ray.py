"""A tiny study of toy-task runs on a local Ray: stopped part-way it resumes without running a
finished run again; a run that fails is retried once, reported, and the run after it skipped."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from comic.studies.grid import RunSpec
from comic.studies.runner import DONE, log_path, read_status, run_grid

pytestmark = pytest.mark.slow  # two Ray starts and four short runs: about two minutes


def toy(name: str, *extra: str, after: tuple[str, ...] = ()) -> RunSpec:
    args = ("--task", "toy", "--steps", "512", "--num-envs", "8", "--eval-every-steps", "0",
            "--eval-envs", "4", "--run-dir", "{study}/" + name, "--no-progress", *extra)  # fmt: skip
    return RunSpec(name, "train", args, {"seed": "0"}, after)


RUNS = [
    toy("a/first"),
    toy("a/second", "--seed", "1"),
    toy("a/bad", "--beta", "-1"),
    toy("b/after_first", after=("a/first",)),
    toy("b/after_bad", after=("a/bad",)),
]
DRIVER = """
import sys
from pathlib import Path
from tests.studies.test_study_on_ray import RUNS
from comic.studies.runner import run_grid
run_grid(Path(sys.argv[1]), RUNS, cpus=1)
"""


def commands_run(study: Path, run: RunSpec) -> int:
    path = log_path(study, run)
    return path.read_text().count("$ comic ") if path.is_file() else 0


def test_a_stopped_study_resumes_and_reports_its_failures(tmp_path):
    root = Path(__file__).resolve().parents[2]
    driver = subprocess.Popen(
        [sys.executable, "-c", DRIVER, str(tmp_path)], cwd=root, start_new_session=True,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    first = tmp_path / "a/first" / DONE
    deadline = time.time() + 240
    while not first.is_file() and time.time() < deadline and driver.poll() is None:
        time.sleep(0.5)
    assert first.is_file(), "the first run did not finish"
    os.killpg(driver.pid, signal.SIGINT)  # Ctrl-C, part-way through the grid
    assert driver.wait(timeout=120) != 0
    assert not (tmp_path / "b/after_first" / DONE).is_file()

    states = run_grid(tmp_path, RUNS, cpus=1)
    assert sorted(states["finished"]) == ["a/first", "a/second", "b/after_first"]
    assert states["failed"] == ["a/bad"] and states["skipped"] == ["b/after_bad"]
    assert commands_run(tmp_path, RUNS[0]) == 1  # finished before the stop: not run again
    assert commands_run(tmp_path, RUNS[2]) == 2  # tried, and tried once more
    status = read_status(tmp_path)
    assert "--beta -1.0: must be >= 0" in status["a/bad"]["error"]
    assert status["b/after_bad"]["error"] == "needs a/bad"
    final = json.loads((tmp_path / "b/after_first" / "final_eval.json").read_text())
    assert final["env_steps"] >= 512
