"""The built wheel, installed in a fresh virtual environment, run from outside the checkout:
`comic bench` and `comic eval pretrained` need nothing of the checkout.

The wheel goes in with --no-deps; its dependencies come from this (the project's) environment
through a `.pth` line naming its site-packages directory. A plain path line is not scanned for
`.pth` files, so the project's editable install of comic (a `.pth` there) stays out: comic is
the wheel's.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SHIPPED = (
    "comic/cli.py",
    "comic/bench/__init__.py",
    "comic/bench/env.py",
    "comic/bench/train.py",
    "comic/bench/peer/setup.sh",
    "comic/bench/peer/requirements.txt",
    "comic/bench/peer/sb3_tracking.py",
    "comic/skills/pretrained/config.json",
    "comic/skills/pretrained/skills.json",
    "comic/mocap/bundled/deepmimic/manifest.json",
    "comic/mocap/bundled/deepmimic/deepmimic_walk.npz",
    "comic/mocap/bundled/deepmimic_loops/manifest.json",
    "comic/mocap/bundled/deepmimic_loops/deepmimic_run_loop.npz",
)
"""Files the wheel must carry: the benchmarks with their peer, the shipped skills that
`comic eval pretrained` reads, and the shipped clips it evaluates them on (retargeted from
pybullet_data's, a dependency, by `comic data build-bundled`)."""


def _run(cmd: list[str], cwd: Path, env: dict[str, str] | None = None, timeout: float = 600):
    return subprocess.run(
        [str(c) for c in cmd],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _check(out: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert out.returncode == 0, f"{out.args}\nstdout:\n{out.stdout}\nstderr:\n{out.stderr}"
    return out


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, Path, Path, Path]:
    """(the wheel, the fresh environment's python and its site-packages, a working directory
    outside the checkout)."""
    uv = os.environ.get("UV") or shutil.which("uv")
    if uv is None:
        pytest.skip("uv is not on the PATH")
    tmp = tmp_path_factory.mktemp("wheel")
    assert ROOT not in tmp.parents
    dist = tmp / "dist"
    build = [uv, "build", "--wheel", "--out-dir", dist, ROOT]
    if _run([*build, "--offline"], cwd=tmp).returncode != 0:  # hatchling from uv's cache, or
        _check(_run(build, cwd=tmp))  # from the index
    (wheel,) = dist.glob("comic-*.whl")
    venv = tmp / "venv"
    _check(_run([uv, "venv", "--python", sys.executable, venv], cwd=tmp))
    python = venv / "bin" / "python"
    _check(_run([uv, "pip", "install", "--offline", "--python", python, "--no-deps", wheel], tmp))
    purelib = "import sysconfig; print(sysconfig.get_path('purelib'))"
    site = Path(_check(_run([python, "-c", purelib], tmp)).stdout.strip())
    ours = sysconfig.get_path("purelib")
    assert site != Path(ours)
    (site / "project_deps.pth").write_text(ours + "\n")
    work = tmp / "elsewhere"
    work.mkdir()
    return wheel, python, site, work


def _env(python: Path) -> dict[str, str]:
    """This environment without what points into the checkout or its virtual environment."""
    drop = {"VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME", "UV_PROJECT_ENVIRONMENT"}
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env["PATH"] = os.pathsep.join([str(python.parent), env.get("PATH", "")])
    env["MUJOCO_GL"] = "egl"
    return env


def test_the_installed_wheel_runs_bench_and_eval_outside_the_checkout(installed):
    wheel, python, site, work = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    assert not [f for f in SHIPPED if f not in names], sorted(names)
    assert any(n.startswith("comic/skills/pretrained/checkpoints/") for n in names)
    assert not [n for n in names if n.startswith("benchmarks/") or "__pycache__" in n]
    env = _env(python)
    comic = python.parent / "comic"

    where = _check(
        _run([python, "-c", "import comic.bench; print(comic.bench.__file__)"], work, env)
    )
    module = Path(where.stdout.strip())
    assert module == site / "comic" / "bench" / "__init__.py", module  # the wheel's
    assert ROOT not in module.parents, module

    bench = _check(_run([comic, "bench", "env", "--help"], work, env))
    assert bench.stdout.startswith("usage: comic bench env"), bench.stdout
    assert "error:" not in bench.stdout + bench.stderr

    against = _run([comic, "bench", "train", "--against", "HEAD"], work, env)
    assert against.returncode == 1 and "runs from a git checkout of comic" in against.stderr

    cache = work.parent / "cache"  # the shipped clips are read as they are: no cache written
    env_cache = {**env, "COMIC_CACHE": str(cache)}
    ev = _run([comic, "eval", "pretrained", "--num-envs", "2", "--no-per-clip"], work, env_cache)
    _check(ev)
    assert not cache.exists()
    figures = json.loads(ev.stdout.strip().splitlines()[-1])
    assert figures["episodes"] == 2 and 0 < figures["normalised_episode_length"] <= 1, figures
    assert not list(work.iterdir())  # nothing written where it ran
