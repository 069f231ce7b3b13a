"""The studies' grids expand to exactly the runs their paper sections declare."""

from __future__ import annotations

import itertools

import pytest

from comic.errors import OptionError
from comic.studies import grid
from comic.studies.runner import command_line

MINI = grid.Options(grid.SCALES["mini"])


def _arg(run: grid.RunSpec, option: str) -> str:
    return run.args[run.args.index(option) + 1]


def test_latent_kl_is_d_by_beta_then_three_transfers_each():
    runs = grid.build("latent-kl", MINI)
    tracking = [r for r in runs if r.command == "train"]
    transfer = [r for r in runs if r.command == "transfer"]
    assert len(runs) == 12 * 4
    assert {(_arg(r, "--latent-size"), _arg(r, "--beta")) for r in tracking} == {
        (str(d), f"{b:g}") for d, b in itertools.product((20, 40, 60), (1e-5, 1e-4, 2e-4, 5e-4))
    }
    for r in transfer:  # each transfer stands on its tracking run's frozen low level
        (skills,) = r.after
        assert _arg(r, "--skills") == f"{{study}}/{skills}"
        assert r.factors["D"] == skills.split("D")[1].split("_")[0]
    assert sorted(r.factors["task"] for r in transfer) == sorted(grid.TRANSFER_TASKS * 12)
    assert {_arg(r, "--steps") for r in tracking} == {"100000"}
    assert {_arg(r, "--steps") for r in transfer} == {"60000"}
    rounds = grid.levels(runs)
    assert [len(x) for x in rounds] == [12, 36]


def test_the_other_studies_and_seeds():
    two_seeds = grid.Options(grid.SCALES["mini"], seeds=(0, 1))
    assert len(grid.build("architectures", MINI)) == 16 * 4
    assert len(grid.build("architectures", two_seeds)) == 2 * 16 * 4
    heads = grid.build("value-heads", MINI)
    assert {(r.factors["value heads"], r.factors["clip id"]) for r in heads} == {
        ("per_term", "yes"),
        ("per_term", "no"),
        ("single", "yes"),
        ("single", "no"),
    }
    assert sum("--no-value-clip-id" in r.args for r in heads) == 2
    joint = grid.build("joint", MINI)
    assert sorted(r.name for r in joint if r.command == "train") == [
        "tracking/alone_seed0",
        "tracking/catch_seed0",
        "tracking/get_up_seed0",
    ]
    assert {_arg(r, "--joint") for r in joint if "--joint" in r.args} == {"get_up=0.1", "catch=0.2"}
    assert len([r for r in joint if r.command == "transfer"]) == 6
    two = grid.build("two-stage", MINI)
    assert [r.command for r in two] == ["train", "plan", "distill", "train", "transfer", "transfer"]
    assert [len(x) for x in grid.levels(two)] == [2, 2, 1, 1]


def test_data_regimes():
    assert grid.data_args("walking", MINI) == (
        "--data", "deepmimic_loops", "--subset", "deepmimic_walk,deepmimic_walk_loop"
    )  # fmt: skip
    assert grid.data_args("large", MINI) == ("--data", "deepmimic_loops")
    cmu = grid.Options(grid.SCALES["mini"], cmu="cmu_2020.h5")
    assert grid.data_args("running", cmu) == ("--data", "cmu_2020.h5", "--subset", "run_jump_tiny")
    assert grid.data_args("large", cmu) == ("--data", "cmu_2020.h5")


def test_unknown_study_names_the_choices():
    with pytest.raises(OptionError, match="latent-kl"):
        grid.build("latent_kl", MINI)


def test_a_started_run_resumes(tmp_path):
    train, transfer = grid.build("latent-kl", MINI)[:2]
    assert "--resume" not in command_line(tmp_path, transfer)
    for r in (train, transfer):
        (tmp_path / r.name / "checkpoints").mkdir(parents=True)
        (tmp_path / r.name / "config.json").write_text("{}")
    assert "--resume" not in command_line(tmp_path, train)  # stopped before its first checkpoint
    for r in (train, transfer):
        (tmp_path / r.name / "checkpoints" / "step_256.msgpack").write_bytes(b"")
    assert command_line(tmp_path, train)[-1] == "--resume"
    resumed = command_line(tmp_path, transfer)
    assert resumed[-1] == "--resume" and "--skills" not in resumed  # it keeps its saved skills
    assert f"{tmp_path}/{transfer.name}" in resumed
