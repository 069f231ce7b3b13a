"""`comic transfer`: a fresh go-to-target high level over a tracking run's frozen low level, and the
two baselines (scratch: the whole policy trained on the task; untrained: a frozen random low
level); resume; `comic eval` on the run; one-line errors."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from comic.agents import checkpoints as ckpt
from comic.agents import train as tr
from comic.agents.config import TrainConfig
from comic.agents.networks import NetworkConfig, make_networks
from comic.agents.runs import evaluate
from comic.agents.spec import spec_from_tasks
from comic.agents.transfer import UNTRAINED_DIR
from comic.cli import main
from comic.tasks.go_to_target import GoToTargetConfig, GoToTargetTask
from comic.tasks.tracking import TrackingConfig, TrackingTask, TrackingTaskConfig

NETWORK = NetworkConfig(width=16, latent_size=8)
SMALL = ["--num-envs", "4", "--unroll-length", "8", "--eval-every-steps", "0", "--eval-envs", "2"]
SMALL += ["--no-progress", "--nthread", "1"]


@pytest.fixture(scope="module")
def skills(lib2020, tmp_path_factory):
    """A tracking run (two updates) whose low level is reused."""
    run = tmp_path_factory.mktemp("skills") / "tracking"
    task = TrackingTask(lib2020, TrackingConfig(num_envs=4, nthread=1))
    eval_task = TrackingTask(lib2020, TrackingConfig(num_envs=2, nthread=1))
    config = TrainConfig(
        task=TrackingTaskConfig(), network=NETWORK, num_envs=4, unroll_length=8, total_steps=64,
        run_dir=str(run), eval_every_steps=0, eval_envs=2, progress=False,
    )  # fmt: skip
    tr.train(config, task=task, eval_task=eval_task)
    return run


def _state(run):
    return ckpt.load_checkpoint(ckpt.latest_checkpoint(run))["train_state"]


def _equal(a, b) -> bool:
    same = jax.tree_util.tree_map(lambda x, y: np.array_equal(x, y), a, b)
    return all(jax.tree_util.tree_leaves(same))


def test_transfer_over_skills_freezes_them_and_resumes(skills, tmp_path, capsys):
    run = tmp_path / "g2t"
    main(["transfer", "--task", "go_to_target", "--skills", str(skills), "--run-dir", str(run),
          "--steps", "64", *SMALL])  # fmt: skip
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["updates"] == 2 and np.isfinite(summary["eval/reward_per_step"])
    config = ckpt.run_config(run)
    assert config.network == NETWORK and config.low_level_from == str(skills)
    assert not config.train_low_level and isinstance(config.task, GoToTargetConfig)
    ours, theirs = _state(run), _state(skills)
    assert _equal(ours.params["low_level"], theirs.params["low_level"])
    main(["transfer", "--run-dir", str(run), "--resume", "--steps", "128"])
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["updates"] == 4
    resumed = _state(run)
    assert _equal(resumed.params["low_level"], theirs.params["low_level"])
    assert not _equal(resumed.params["high_level"], ours.params["high_level"])
    out = evaluate(run, num_envs=2)
    assert out["env_steps"] == 128 and np.isfinite(out["reward_per_step"])
    main(["render", "--run", str(run), "--width", "64", "--height", "48"])
    assert (run / "videos" / "go_to_target.mp4").stat().st_size > 0


@pytest.mark.slow  # the default run covers baselines: test_scratch_baseline_trains_the_whole_policy_of_the_skills_size
def test_untrained_baseline_freezes_a_random_low_level(skills, tmp_path):
    run = tmp_path / "untrained"
    main(["transfer", "--task", "go_to_target", "--skills", str(skills), "--baseline",
          "untrained", "--run-dir", str(run), "--steps", "32", *SMALL])  # fmt: skip
    config = ckpt.run_config(run)
    assert config.low_level_from == str(run / UNTRAINED_DIR) and not config.train_low_level
    low = _state(run).params["low_level"]
    assert _equal(low, _state(run / UNTRAINED_DIR).params["low_level"])
    nets = make_networks(NETWORK, spec_from_tasks({"go_to_target": GoToTargetTask()}))
    fresh = nets.init(jax.random.key(config.seed + 1))["low_level"]
    gap = jax.tree_util.tree_map(lambda a, b: float(np.abs(a - b).max()), low, fresh)
    assert max(jax.tree_util.tree_leaves(gap)) < 1e-6  # its random initialisation


def test_scratch_baseline_trains_the_whole_policy_of_the_skills_size(skills, tmp_path):
    run = tmp_path / "scratch"
    main(["transfer", "--task", "go_to_target", "--skills", str(skills), "--baseline", "scratch",
          "--run-dir", str(run), "--steps", "32", *SMALL])  # fmt: skip
    config = ckpt.run_config(run)
    assert config.low_level_from is None and config.train_low_level and config.network == NETWORK


@pytest.mark.parametrize(
    "args,message",
    [
        (["--task", "go_to_target"], "error: --skills: comic transfer needs --skills RUN"),
        (["--skills", "x"], "error: --task: comic transfer needs a task"),
        (["--task", "go_to_target", "--skills", "nowhere"], "not a run of comic train"),
        (["--task", "go_to_target", "--baseline", "best"], "invalid choice"),
    ],
)
def test_bad_transfer_arguments_are_clear_errors(args, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["transfer", *args, "--run-dir", str(tmp_path / "r")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_transfer_to_gaps_with_depth_vision(skills, tmp_path, capsys):
    """The corridor with its first-person depth image: the high level (with its conv torso) over
    the frozen skills, one update."""
    run = tmp_path / "gaps"
    main(["transfer", "--task", "gaps", "--skills", str(skills), "--run-dir", str(run),
          "--steps", "32", *SMALL])  # fmt: skip
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["updates"] == 1 and np.isfinite(summary["eval/reward_per_step"])
    params = _state(run).params
    assert "ConvTorso_0" in params["high_level"]["gaps"]
    assert _equal(params["low_level"], _state(skills).params["low_level"])
    assert np.isfinite(evaluate(run, num_envs=2)["reward_per_step"])
    main(["render", "--run", str(run), "--width", "64", "--height", "48"])
    assert (run / "videos" / "gaps.png").stat().st_size > 0
