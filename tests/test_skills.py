"""The shipped skills: they load and reach the figures recorded when they were made; the name
`pretrained` works where a run is taken; a checkpoint of another format is refused naming both."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from comic import skills
from comic.agents import checkpoints as ckpt
from comic.agents import runs
from comic.agents.runs import PRETRAINED, open_run

BAND = 2e-3
"""How far the check's reward per step may move from the recorded one, and STEPS how many steps
each clip's survival: floating-point noise of another CPU or BLAS, which a falling body amplifies
by a few steps, and no more. The clips are the shipped files on every machine
(`comic.mocap.datasets`), and two runs here give the recorded figures bit for bit (measured on
2026-12-22: a spread of 0.0); a change of the policy, the observations, the task or the data moves
them far more (an untrained low level survives about half the steps the shipped one does)."""
STEPS = 3


def test_shipped_skills_reach_their_recorded_figures():
    """The package's pretrained checkpoint loads, and its mean policy on the check clips survives
    and scores as recorded (skills.json, written by `comic skills export`)."""
    record = skills.info(PRETRAINED)
    check = record["check"]
    figures = skills.check_figures(PRETRAINED, tuple(check["clips"]), check["steps"])
    assert figures["reward_per_step"] == pytest.approx(
        check["figures"]["reward_per_step"], abs=BAND
    )
    steps = {k: v for k, v in check["figures"].items() if k.endswith("/steps")}
    assert steps and all(abs(figures[k] - v) <= STEPS for k, v in steps.items()), steps
    assert figures["survived"] == pytest.approx(check["figures"]["survived"], abs=0.02)
    made = record["made_by"]
    # made by RL (comic train, env steps > 0) or by distillation (comic plan, then comic distill)
    assert made["env_steps"] > 0 or "comic distill" in made["command"]
    assert made["command"].startswith(("comic train", "comic plan"))
    config = open_run(PRETRAINED).config
    assert config.task.data == made["data"]
    # what it is shipped as: parameters and statistics only, a few MB
    (path,) = open_run(PRETRAINED).checkpoint_files()
    assert path.stat().st_size < 8e6
    assert ckpt.load_checkpoint(path)["train_state"].opt_state is None


def test_transfer_runs_over_the_pretrained_skills(tmp_path, capsys):
    """`comic transfer --skills pretrained` trains a high level over the shipped low level, which
    stays as shipped."""
    from comic.cli import main

    run = tmp_path / "g2t"
    main(["transfer", "--task", "go_to_target", "--skills", "pretrained", "--run-dir", str(run),
          "--num-envs", "4", "--unroll-length", "8", "--steps", "64", "--eval-envs", "2",
          "--eval-every-steps", "0", "--no-progress"])  # fmt: skip
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["updates"] == 2 and np.isfinite(summary["eval/reward_per_step"])
    config = ckpt.run_config(run)
    assert (config.low_level_from, config.freeze_low_level) == ("pretrained", True)
    assert config.network == open_run(PRETRAINED).config.network
    ours = ckpt.load_checkpoint(ckpt.latest_checkpoint(run))["train_state"].params["low_level"]
    (shipped,) = open_run(PRETRAINED).checkpoint_files()
    theirs = ckpt.load_checkpoint(shipped)["train_state"].params["low_level"]
    jax.tree_util.tree_map(np.testing.assert_array_equal, ours, theirs)


@pytest.fixture(scope="module")
def exported(lib2020, tmp_path_factory) -> tuple[Path, Path]:
    """(run, out): a tiny tracking run, and the skills exported from it."""
    from comic.agents.config import TrainConfig
    from comic.agents.networks import NetworkConfig
    from comic.agents.train import train
    from comic.tasks.tracking import TrackingTaskConfig

    root = tmp_path_factory.mktemp("skills")
    lib2020.save(root / "clips")
    config = TrainConfig(
        task=TrackingTaskConfig(data=str(root / "clips")),
        network=NetworkConfig(width=16, latent_size=8),
        num_envs=2,
        unroll_length=8,
        total_steps=32,
        eval_every_steps=16,
        eval_envs=2,
        run_dir=str(root / "run"),
        progress=False,
    )
    train(config)
    skills.export_skills(root / "run", root / "out", "comic train --tiny")
    return root / "run", root / "out"


def test_exported_skills_act_as_the_run_does(exported):
    """The exported directory evaluates as the run's newest checkpoint does, the low level loads
    from it for transfer, it records what made it, and it cannot be resumed."""
    from comic.agents.learner import init_train_state
    from comic.agents.runs import evaluate
    from comic.agents.train import load_low_level
    from comic.errors import RunError

    run, out = exported
    assert evaluate(out) == evaluate(run)
    record = skills.info(out)
    assert record["made_by"]["command"] == "comic train --tiny"
    assert record["made_by"]["env_steps"] == 32 and record["made_by"]["hours"] is not None
    assert record["check"]["figures"] == skills.check_figures(out, tuple(record["check"]["clips"]))
    full = ckpt.load_checkpoint(ckpt.latest_checkpoint(run))
    shipped = ckpt.load_checkpoint(ckpt.latest_checkpoint(out))
    assert shipped["kind"] == ckpt.SKILLS_KIND
    assert ckpt.latest_checkpoint(out).stat().st_size < ckpt.latest_checkpoint(run).stat().st_size
    # a fresh run whose low level comes from the exported skills gets the run's low level
    import dataclasses

    from comic.agents.actor import agent_functions
    from comic.agents.spec import init_obs_stats, spec_from_task
    from comic.tasks import tracking_entry

    config = dataclasses.replace(ckpt.run_config(out), low_level_from=str(out))
    task = tracking_entry.build(config.task, 2)
    fns = agent_functions(config.network, spec_from_task(task, "tracking"), config.vmpo)
    fresh = init_train_state(fns.networks, config.vmpo, jax.random.key(1), True)
    params, _ = load_low_level(
        config, fns.networks.spec, fresh.params, init_obs_stats(fns.networks.spec)
    )
    jax.tree_util.tree_map(
        np.testing.assert_array_equal, params["low_level"], full["train_state"].params["low_level"]
    )
    with pytest.raises(RunError, match="cannot be resumed"):
        from comic.agents.train import train

        train(dataclasses.replace(config, run_dir=str(out), low_level_from=None), resume=True)
    with pytest.raises(RunError, match="exists: pass --overwrite"):
        skills.export_skills(run, out, "again")


def test_overwrite_replaces_only_exported_skills_and_keeps_them_on_failure(
    exported, monkeypatch, tmp_path
):
    """--overwrite never deletes the run it exports or a directory holding others (it replaces
    only a directory with skills.json), and a failure while exporting leaves the old skills whole."""
    import shutil

    from comic.errors import RunError

    run, shipped = exported
    out = tmp_path / "skills"  # a copy: the module's other tests read the exported record
    shutil.copytree(shipped, out)
    before = sorted(p.name for p in run.iterdir())
    with pytest.raises(RunError, match="replaces only exported skills"):
        skills.export_skills(run, run, "x", overwrite=True)
    with pytest.raises(RunError, match="replaces only exported skills"):
        skills.export_skills(run, run.parent, "x", overwrite=True)
    assert sorted(p.name for p in run.iterdir()) == before
    old = (out / skills.INFO).read_text()

    def fail(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(skills, "check_figures", fail)
    with pytest.raises(KeyboardInterrupt):
        skills.export_skills(run, out, "again", overwrite=True)
    assert (out / skills.INFO).read_text() == old
    assert [p.name for p in out.parent.iterdir() if p.name.startswith(".")] == []
    monkeypatch.undo()
    skills.export_skills(run, out, "again", overwrite=True)
    assert skills.info(out)["made_by"]["command"] == "again"
    assert [p.name for p in out.parent.iterdir() if p.name.startswith(".")] == []
    # exported skills that hold something else (here the run itself, and a file of the user's)
    # are not replaced: nothing of either is deleted
    shutil.copytree(run, out / "run")
    (out / "notes.txt").write_text("mine")
    (out / "checkpoints" / "mine.txt").write_text("mine too")
    held = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    with pytest.raises(
        RunError, match=r"holds checkpoints/mine.txt, notes.txt, run, which no export"
    ):
        skills.export_skills(out / "run", out, "x", overwrite=True)
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == held


def test_exported_skills_are_readable_as_the_umask_allows(exported, tmp_path):
    """The export's directory is made by mkdtemp (mode 0700); the skills it becomes take the
    umask's mode, as a directory made by mkdir would (the package's `pretrained` stays readable
    to everyone)."""
    import os

    run, _ = exported
    old = os.umask(0o022)
    try:
        skills.export_skills(run, tmp_path / "skills", "x")
    finally:
        os.umask(old)
    assert (tmp_path / "skills").stat().st_mode & 0o777 == 0o755


def test_a_run_keeps_the_policy_of_its_best_evaluation(exported):
    """checkpoints/best.msgpack holds the policy of the evaluation with the most of the whole
    clips tracked, which evaluates to that figure again; resuming does not look at it."""
    import csv

    from comic.agents.runs import evaluate

    run, _ = exported
    key = "eval/clip/normalised_episode_length"
    with open(run / "metrics.csv") as f:
        evals = [(float(r[key]), int(r["env_steps"])) for r in csv.DictReader(f) if r[key]]
    assert len(evals) == 2
    best = json.loads((run / "checkpoints" / "best.json").read_text())
    value, steps = max(evals, key=lambda e: (e[0], -e[1]))  # the first of equals
    assert (best["value"], best["env_steps"]) == (value, steps)
    path = run / "checkpoints" / "best.msgpack"
    again = evaluate(run, checkpoint=path)
    assert again["clip/normalised_episode_length"] == value and again["env_steps"] == steps
    assert path not in ckpt.checkpoint_files(run)


def test_a_checkpoint_of_another_format_names_both_formats(exported, tmp_path):
    from comic.errors import CheckpointError

    run, _ = exported
    path = ckpt.latest_checkpoint(run)
    data = path.read_bytes()
    newer = tmp_path / "step_000000000032.msgpack"
    newer.write_bytes(data.replace(ckpt.MAGIC, b"comic checkpoint 7\n", 1))
    with pytest.raises(CheckpointError, match="checkpoint format 7, and this comic reads format 1"):
        ckpt.load_checkpoint(newer)
    other = tmp_path / "other.msgpack"
    other.write_bytes(b"PK\x03\x04" + data[20:])
    with pytest.raises(CheckpointError, match="not a comic checkpoint"):
        ckpt.load_checkpoint(other)


def test_comic_skills_show_prints_the_record(exported, capsys):
    from comic.cli import main

    _, out = exported
    main(["skills", "show", str(out)])
    printed = capsys.readouterr().out
    assert "made by: comic train --tiny" in printed
    assert json.loads(printed.strip().splitlines()[-1]) == skills.info(out)


def test_eval_prints_the_headline_that_skills_show_prints(exported, capsys):
    """`comic eval` of a tracking run ends in its headline, then its JSON; the exported skills'
    record (evaluated the same way) gives `comic skills show` the same line."""
    from comic.cli import main

    _, out = exported
    main(["eval", str(out)])
    printed = capsys.readouterr().out.strip().splitlines()
    figures = json.loads(printed[-1])
    clips = (figures["clip/group/clips/tracked"], figures["clip/group/clips/reward_per_step"])
    upright = figures["clip/group/clips/upright"]
    assert printed[-2] == (
        f"2 clips: tracked {clips[0]:.3f}, upright {upright:.3f}, reward per step {clips[1]:.3f}"
    )
    assert "clip/group/loops/count" not in figures  # no loops: no line for them
    assert clips == (figures["clip/normalised_episode_length"], figures["clip/reward_per_step"])
    main(["skills", "show", str(out)])
    assert printed[-2] in capsys.readouterr().out.splitlines()


def test_pretrained_names_the_package_directory(monkeypatch, tmp_path):
    """'pretrained' is the package's skills even where ./pretrained exists (reach that one as
    ./pretrained); without shipped skills the name fails in one line."""
    from comic.errors import UserError

    monkeypatch.chdir(tmp_path)
    (tmp_path / "pretrained").mkdir()
    assert runs.resolve("pretrained") == runs.SHIPPED_DIR / "pretrained"
    assert runs.resolve("./pretrained") == Path("./pretrained")
    monkeypatch.setattr(runs, "SHIPPED_DIR", tmp_path / "nothing")
    with pytest.raises(UserError, match="ships no trained skills"):
        open_run("pretrained")


def test_export_to_a_file_is_one_error_line(exported, tmp_path, capsys):
    """`comic skills export RUN --out FILE --overwrite`: one line naming --out, the file kept."""
    from comic.cli import main

    run, _ = exported
    afile = tmp_path / "afile"
    afile.write_text("mine\n")
    for out, problem in ((afile, "is a file, not a directory"),
                         (afile / "skills", f"{afile} is a file, not a directory")):  # fmt: skip
        for extra in ([], ["--overwrite"]):
            with pytest.raises(SystemExit) as e:
                main(["skills", "export", str(run), "--command", "x", "--out", str(out), *extra])
            err = capsys.readouterr().err
            assert e.value.code == 1 and err == f"error: --out {out}: {problem}\n", err
    assert afile.read_text() == "mine\n"


KILLED_EXPORT = """
import os, signal, sys, json, shutil
from pathlib import Path
from comic import skills
mode, out = sys.argv[1], Path(sys.argv[2])
die = lambda: os.kill(os.getpid(), signal.SIGKILL)
def write(new, *args):  # the new skills, quickly: the old ones with another command
    if mode == "writing":
        (new / "config.json").write_text("{")
        die()
    shutil.copytree(out, new, dirs_exist_ok=True)
    record = json.loads((new / skills.INFO).read_text())
    record["made_by"]["command"] = "new"
    (new / skills.INFO).write_text(json.dumps(record))
    return record
skills._write_skills = write
replace = os.replace
def swap(a, b):  # kill -9 just before or just after the new skills move in
    if Path(b) == out and mode == "before":
        die()
    replace(a, b)
    if Path(b) == out and mode == "after":
        die()
skills.os.replace = swap
from comic.cli import main
main(["skills", "export", sys.argv[3], "--command", "new", "--out", str(out), "--overwrite"])
"""


def _quick_write(new, config, ck, run, command):
    """`_write_skills` without the evaluations: the skills of `new`'s sibling 'skills' again."""
    import shutil

    shutil.copytree(new.parent / "skills", new, dirs_exist_ok=True)
    record = {**skills.info(new), "made_by": {**skills.info(new)["made_by"], "command": command}}
    (new / skills.INFO).write_text(json.dumps(record))
    return record


@pytest.mark.parametrize(
    "mode", ["writing", *(pytest.param(m, marks=pytest.mark.slow) for m in ("before", "after"))]
)
def test_kill_9_during_an_export_loses_no_skills(exported, tmp_path, capsys, monkeypatch, mode):
    """`kill -9` of `comic skills export --overwrite` while it writes the new skills, just before
    they move in (the old ones moved aside) and just after: `comic skills show` then finds the
    old skills, or the new ones, or names where the old ones are; the next export says what it
    found and put right, and leaves nothing beside the skills."""
    import os
    import shutil
    import signal
    import subprocess
    import sys

    from comic.cli import main

    run, shipped = exported
    out = tmp_path / "skills"
    shutil.copytree(shipped, out)
    old = (out / skills.INFO).read_text()
    proc = subprocess.Popen(
        [sys.executable, "-c", KILLED_EXPORT, mode, str(out), str(run)],
        env={**os.environ, "JAX_PLATFORMS": "cpu"}, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == -signal.SIGKILL, stderr
    writing = f".skills.{proc.pid}."  # the directory it wrote the new skills in
    left = {n if not n.startswith(writing) else writing for n in os.listdir(tmp_path)} - {"skills"}
    assert left == {"writing": {writing}, "before": {writing, ".skills.old"},
                    "after": {".skills.old"}}[mode]  # fmt: skip
    capsys.readouterr()
    if mode == "before":  # the old skills are whole, moved aside: show says where
        with pytest.raises(SystemExit):
            main(["skills", "show", str(out)])
        assert capsys.readouterr().err == (
            f"error: {out}: an export into it was stopped: its skills are in "
            f"{tmp_path / '.skills.old'}; `comic skills export` puts them back\n"
        )
        assert (tmp_path / ".skills.old" / skills.INFO).read_text() == old
    else:
        main(["skills", "show", str(out)])
        command = skills.info(out)["made_by"]["command"]
        assert command == ("new" if mode == "after" else "comic train --tiny")
    monkeypatch.setattr(skills, "_write_skills", _quick_write)
    main(["skills", "export", str(run), "--command", "again", "--out", str(out), "--overwrite"])
    err = capsys.readouterr().err
    notes = {
        "writing": [f"note: deleted {tmp_path / writing}"],
        "before": [f"note: put back {out}, which an interrupted export had moved aside",
                   f"note: deleted {tmp_path / writing}"],
        "after": [f"note: deleted {tmp_path / '.skills.old'}, the skills an interrupted export "
                  "replaced"],
    }[mode]  # fmt: skip
    for note in notes:
        assert note in err, err
    assert skills.info(out)["made_by"]["command"] == "again"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_export_of_a_live_run_is_refused_naming_its_process(exported, tmp_path, held_elsewhere):
    """A run that another process holds (training, resuming) is not exported: one error naming
    that process, and nothing is written."""
    import shutil

    from comic.errors import RunError

    run = tmp_path / "run"  # a copy: this process holds the fixture's run, which it trained
    shutil.copytree(exported[0], run, ignore=shutil.ignore_patterns(".lock"))
    with held_elsewhere(run) as proc:
        with pytest.raises(RunError, match=f"in use by another comic process \\(PID {proc.pid}\\)"):
            skills.export_skills(run, tmp_path / "skills", "x")
        assert not (tmp_path / "skills").exists()
