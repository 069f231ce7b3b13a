"""Actors on Ray feeding one learner (`comic.agents.distributed`), on a local Ray cluster on
127.0.0.1 with two actors: learning the toy task, an actor killed mid-run, a learner stopped and
resumed; and the options' errors, which need no cluster."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from comic.agents import distributed as dist
from comic.agents import train as tr
from comic.agents.config import ClusterConfig, TrainConfig
from comic.agents.networks import NetworkConfig
from comic.agents.vmpo import VMPOConfig
from comic.errors import OptionError, RunError
from comic.tasks.toy import ToyTaskConfig

FAST_VMPO = VMPOConfig(
    discount=0.9, learning_rate=1e-3, epsilon_mean=0.05, epsilon_cov=1e-3, target_period=5
)
"""The learner of the one-process learning test (tests/agents/test_train.py)."""
TWO_ACTORS = ClusterConfig(ray="local", actors=2)


def _config(tmp_path, name="run", **kw) -> TrainConfig:
    base = dict(
        task=ToyTaskConfig(),
        network=NetworkConfig(width=32, latent_size=4),
        vmpo=FAST_VMPO,
        num_envs=8,
        unroll_length=8,
        total_steps=20 * 64,
        seed=3,
        run_dir=str(tmp_path / name),
        eval_every_steps=0,
        eval_envs=4,
        log_every_updates=1,
        progress=False,
        cluster=TWO_ACTORS,
    )
    base.update(kw)
    return TrainConfig(**base)


def _rows(run_dir) -> list[dict[str, str]]:
    return list(csv.DictReader(open(run_dir / "metrics.csv")))


def test_cluster_options_refused_with_their_names():
    with pytest.raises(OptionError, match="actors") as e:
        ClusterConfig(ray="local", actors=0)
    assert e.value.option == "--actors"
    with pytest.raises(OptionError, match="needs --ray"):
        ClusterConfig(actors=2)
    with pytest.raises(OptionError, match="HOST:PORT") as e:
        ClusterConfig(ray="nowhere")
    assert e.value.option == "--ray"
    with pytest.raises(OptionError, match="raise it or lower --queue-depth"):
        ClusterConfig(ray="local", actors=4, queue_depth=2, max_staleness=6)
    assert ClusterConfig(ray="10.0.0.1:6379", actors=4, queue_depth=2).max_staleness == 8


def test_bad_cluster_options_on_the_command_line(tmp_path, capsys):
    """`--actors 0` is one line naming the option (status 2); `comic transfer` takes --ray too."""
    from comic.agents.transfer import parse_transfer_args
    from comic.cli import main

    with pytest.raises(SystemExit) as e:
        main(["train", "--task", "toy", "--ray", "local", "--actors", "0"])
    assert e.value.code == 2
    assert capsys.readouterr().err.strip() == "error: --actors 0: must be >= 1"
    argv = ["--task", "toy", "--baseline", "scratch", "--ray", "local", "--actors", "2"]
    config, _, _ = parse_transfer_args([*argv, "--run-dir", str(tmp_path / "t")])
    assert config.cluster == TWO_ACTORS


def test_unreachable_cluster_is_one_line(tmp_path, capsys):
    """A --ray address where nothing listens: `comic train` says so in one line, exit status 1,
    and leaves no run directory."""
    from comic.cli import main

    if dist._ray().is_initialized():
        pytest.skip("a Ray connection of this process is already up")
    argv = ["train", "--task", "toy", "--ray", "127.0.0.1:9", "--run-dir", str(tmp_path / "r")]
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 1
    assert (
        capsys.readouterr()
        .err.strip()
        .splitlines()[-1]
        .startswith("error: --ray 127.0.0.1:9: no Ray cluster answers there")
    )
    assert not (tmp_path / "r").exists()


def test_one_process_imports_no_ray():
    """Without --ray nothing of Ray is imported: the modules of `comic train` and `comic
    transfer`, in a fresh process, and their options parsed (the loop imports Ray only on the
    --ray branch, which the tests above take)."""
    code = (
        "import sys; import comic.cli, comic.agents.train, comic.agents.transfer, "
        "comic.agents.evaluation; from comic.agents.commands import parse_train_args; "
        "config, _ = parse_train_args(['--task', 'toy']); assert config.cluster.ray is None; "
        "assert 'ray' not in sys.modules, 'ray imported'"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]


def test_summarise_hand_numbers():
    source = dist.RayActors.__new__(dist.RayActors)
    source.workers = [None, None]
    figures = [
        {"dropped": 0.0, "lost": 0.0, "restarts": 0.0, "staleness": 1.0, "wait_s": 0.5},
        {"dropped": 1.0, "lost": 2.0, "restarts": 1.0, "staleness": 3.0, "wait_s": 1.5},
    ]
    out = source.summarise(figures, elapsed=4.0)
    assert out == {
        "ray/staleness": 2.0,
        "ray/staleness_max": 3.0,
        "ray/dropped": 1.0,
        "ray/lost": 2.0,
        "ray/restarts": 1.0,
        "ray/actors": 2.0,
        "ray/learner_wait_frac": 0.5,
    }
    assert set(out) == set(dist.COLUMNS)


@pytest.fixture(scope="module")
def ray_cluster():
    """One local Ray instance on loopback for the module (starting one costs ~10 s)."""
    assert dist.connect(TWO_ACTORS)
    ray = dist._ray()
    yield ray
    dist.disconnect_ray()
    assert dist._reaper is None  # told Ray ended: it exits without killing anything


@pytest.fixture
def each_batch(monkeypatch):
    """Call hooks[i](source, version) after the learner receives each batch; records the
    sources and the batch numbers learnt from."""
    hooks: list = []
    seen: dict = {"sources": [], "versions": []}
    original = dist.RayActors.next

    def next_batch(self, learner, version):
        out = original(self, learner, version)
        if self not in seen["sources"]:
            seen["sources"].append(self)
        seen["versions"].append(version)
        for hook in hooks:
            hook(self, version)
        return out

    monkeypatch.setattr(dist.RayActors, "next", next_batch)
    return hooks, seen


@pytest.mark.slow  # the default run covers Ray actors learning: test_stopped_learner_resumes_with_new_actors
def test_two_ray_actors_learn_the_toy_task_through_a_killed_actor(
    tmp_path, ray_cluster, each_batch
):
    """The one-process learning test's thresholds (tests/agents/test_train.py), the batches coming
    from two actors, one of them killed (SIGKILL to its process) early in the run: its queued
    batches are lost, never learnt from, a new actor takes its place, and the run makes the
    updates it would have made, each from a batch of its own."""
    hooks, seen = each_batch
    killed = []

    def kill_actor_0(source, version):
        if version == 12:
            pid = ray_cluster.get(source.workers[0].pid.remote())
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    hooks.append(kill_actor_0)
    cfg = _config(
        tmp_path, num_envs=32, unroll_length=16, total_steps=100_000, eval_envs=32,
        log_every_updates=14,
    )  # fmt: skip
    out = tr.train(cfg)
    assert killed and out["updates"] == 196 and out["env_steps"] == 196 * 512
    assert out["eval/reward_per_step"] > 0.8, out
    assert out["eval/normalised_episode_length"] > 0.85, out
    assert out["eval/body_pos_error_cm"] < 6.0, out
    rows = _rows(tmp_path / "run")
    assert [int(r["updates"]) for r in rows] == list(range(14, 197, 14))
    assert all(0 <= float(r["ray/staleness_max"]) <= cfg.cluster.max_staleness for r in rows)
    assert sum(float(r["ray/restarts"]) for r in rows) >= 1
    assert sum(float(r["ray/lost"]) for r in rows) >= 1
    (source,) = seen["sources"]
    assert len(source.used) == 196  # as many distinct batches
    assert source.workers == []  # closed


def test_stopped_learner_resumes_with_new_actors(tmp_path, ray_cluster, each_batch):
    """SIGTERM to the learner stops it after an update with a checkpoint; the resumed learner
    starts new actors from that checkpoint and finishes the run, row for row."""
    hooks, seen = each_batch

    def stop_learner(source, version):
        if version == 4:
            os.kill(os.getpid(), signal.SIGTERM)

    hooks.append(stop_learner)
    cfg = _config(tmp_path, total_steps=12 * 64)
    with pytest.raises(tr.Interrupted) as stopped:
        tr.train(cfg)
    assert stopped.value.checkpoint.name == f"step_{5 * 64:012d}.msgpack"
    hooks.clear()
    out = tr.train(cfg, resume=True)
    assert out["updates"] == 12
    rows = _rows(tmp_path / "run")
    assert [int(r["env_steps"]) for r in rows] == [64 * u for u in range(1, 13)]
    first, second = seen["sources"]
    assert first.first_update == 0 and second.first_update == 5
    assert seen["versions"] == list(range(12))
    with pytest.raises(RunError, match="resume it the same way"):
        tr.train(dataclasses.replace(cfg, cluster=ClusterConfig()), resume=True)


@pytest.mark.slow
def test_killed_learner_resumes_from_its_checkpoint(tmp_path):
    """SIGKILL to a `comic train --ray local` process once it has a checkpoint; `--resume` takes
    the newest checkpoint, starts new actors and finishes the run with all its updates."""
    run = tmp_path / "run"
    argv = ["train", "--task", "toy", "--ray", "local", "--actors", "2", "--steps", str(40 * 64),
            "--num-envs", "8", "--width", "32", "--latent-size", "4", "--eval-envs", "2",
            "--eval-every-steps", "0", "--log-every-updates", "1", "--checkpoint-minutes", "0.001",
            "--keep-checkpoints", "100", "--run-dir", str(run), "--no-progress"]  # fmt: skip
    code = "import sys; from comic.cli import main; main(sys.argv[1:])"
    learner = subprocess.Popen([sys.executable, "-c", code, *argv], start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while len(list(run.glob("checkpoints/step_*.msgpack"))) < 3:
            assert learner.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        os.killpg(learner.pid, signal.SIGKILL)  # the learner and the Ray it started
    finally:
        learner.wait()
    saved = sorted(run.glob("checkpoints/step_*.msgpack"))
    assert learner.returncode == -signal.SIGKILL and int(saved[-1].stem[5:]) < 40 * 64
    argv = ["train", "--run-dir", str(run), "--resume", "--ray", "local", "--actors", "2"]
    done = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads(done.stdout.strip().splitlines()[-1])["updates"] == 40
    assert [int(r["updates"]) for r in _rows(run)] == list(range(1, 41))


def _ray_in_session(sid: int) -> list[int]:
    """PIDs of the processes of session `sid` whose command line names ray."""
    out = []
    for d in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{d}/stat") as f:
                session = int(f.read().rsplit(")", 1)[1].split()[3])
            with open(f"/proc/{d}/cmdline", "rb") as f:
                ray = b"ray" in f.read()
        except (OSError, IndexError, ValueError):
            continue
        if session == sid and ray:
            out.append(int(d))
    return out


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the reaper reads /proc")
def test_ray_does_not_outlive_a_killed_learner(tmp_path):
    """SIGKILL to the learner alone (as the out-of-memory killer sends it): the local Ray it
    started (GCS, raylet, agents, actors) is gone within seconds, not the minute or two that
    Ray's own polling for its driver takes."""
    run = tmp_path / "run"
    argv = ["train", "--task", "toy", "--ray", "local", "--actors", "2", "--steps", str(10**6),
            "--num-envs", "8", "--width", "32", "--latent-size", "4", "--eval-envs", "2",
            "--eval-every-steps", "0", "--run-dir", str(run), "--no-progress"]  # fmt: skip
    code = "import sys; from comic.cli import main; main(sys.argv[1:])"
    learner = subprocess.Popen([sys.executable, "-c", code, *argv], start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while not (run / "metrics.csv").exists() or len(_ray_in_session(learner.pid)) < 4:
            assert learner.poll() is None and time.monotonic() < deadline
            time.sleep(0.5)
        assert len(_ray_in_session(learner.pid)) >= 4  # GCS, raylet and two actors at least
        learner.kill()
        learner.wait()
        deadline = time.monotonic() + 20
        while _ray_in_session(learner.pid) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert _ray_in_session(learner.pid) == []
    finally:
        if learner.poll() is None:
            os.killpg(learner.pid, signal.SIGKILL)
        for pid in _ray_in_session(learner.pid):
            os.kill(pid, signal.SIGKILL)
