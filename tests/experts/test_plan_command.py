"""`comic plan`: an expert set written clip by clip, resumed without planning a finished clip
again, refused when its options differ."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from comic.errors import UserError
from comic.experts import commands as cmd
from comic.experts.planner import PlannerConfig
from comic.mocap.data import open_library

SEARCH = PlannerConfig(method="cem", horizon=2, commit=1, iterations=1, elites=2)


def test_plan_writes_and_resumes_an_expert_set(tmp_path, lib2020, monkeypatch, capsys):
    lib2020.save(tmp_path / "clips")
    config = cmd.PlanConfig(
        data=str(tmp_path / "clips"),
        out=str(tmp_path / "set"),
        samples=4,
        search=SEARCH,
        rollouts=3,
    )
    cmd.plan(config)
    manifest = json.loads((tmp_path / "set" / cmd.MANIFEST).read_text())
    assert manifest["planned"] == 2 and set(manifest["clips"]) == set(lib2020.names)
    for name in lib2020.names:
        offsets, rewards, figures = cmd.read_plan(tmp_path / "set" / cmd.PLANS / f"{name}.npz")
        assert offsets.shape == (figures["steps"], 56) and rewards.shape == (figures["steps"],)
        assert figures == manifest["clips"][name]
        assert figures["reward_per_step"] == pytest.approx(float(np.mean(rewards)))
        assert figures["core_seconds_per_clip_second"] > 0
        # the plan replayed: its steps before the root left the reference's height
        replayed = cmd._replayed(cmd._replay_task(open_library(config.data)), name, offsets)
        assert figures["upright"] == replayed.upright <= figures["tracked"] + 1e-9
        ro = cmd.read_rollouts(tmp_path / "set" / cmd.ROLLOUTS / f"{name}.npz")
        assert ro.label.shape == (3, figures["steps"], 56) and "proprio" in ro.obs
        np.testing.assert_allclose(ro.reward[0][ro.alive[0]], rewards, rtol=1e-5)
    # a stop after the first clip: the second's plan is missing; a resume plans it alone
    first, second = lib2020.names
    (tmp_path / "set" / cmd.PLANS / f"{second}.npz").unlink()
    planned = []
    real = cmd.plan_clip
    monkeypatch.setattr(
        cmd, "plan_clip", lambda task, c, *a: planned.append(c) or real(task, c, *a)
    )
    cmd.plan(config)
    assert planned == [lib2020.index(second)]
    assert json.loads((tmp_path / "set" / cmd.MANIFEST).read_text())["planned"] == 2
    # a set planned before a search option existed resumes: the option's default is its value
    path = tmp_path / "set" / cmd.MANIFEST
    older = json.loads(path.read_text())
    del older["search"]["lookahead_draws"]
    path.write_text(json.dumps(older))
    (tmp_path / "set" / cmd.PLANS / f"{second}.npz").unlink()
    cmd.plan(config)
    assert planned == [lib2020.index(second)] * 2
    # comic data experts SET shows each clip's figures
    capsys.readouterr()
    cmd.show_set(config.out)
    shown = capsys.readouterr().out
    assert "2 of 2 clips" in shown and all(n in shown for n in lib2020.names)
    assert f"{manifest['clips'][first]['tracked']:.3f}" in shown
    assert f"upright {manifest['mean']['upright']:.3f}" in shown
    # other options on the same set are refused, and nothing is written
    before = (tmp_path / "set" / cmd.MANIFEST).read_text()
    with pytest.raises(UserError, match="other options"):
        cmd.plan(dataclasses.replace(config, samples=5))
    assert (tmp_path / "set" / cmd.MANIFEST).read_text() == before


def test_plan_refuses_an_unknown_clip_before_writing(tmp_path, lib2020):
    lib2020.save(tmp_path / "clips")
    with pytest.raises(Exception, match="nope"):
        cmd.plan(
            cmd.PlanConfig(data=str(tmp_path / "clips"), clips=("nope",), out=str(tmp_path / "s"))
        )
    assert not (tmp_path / "s").exists()


def test_show_set_names_what_is_not_a_set(tmp_path):
    with pytest.raises(UserError, match="not an expert set"):
        cmd.show_set(str(tmp_path))


def test_a_plan_stopped_within_a_clip_goes_on_from_where_it_was(tmp_path, lib2020, monkeypatch,
                                                                capsys):  # fmt: skip
    """A Ctrl-C while a clip is searched leaves its search in SET/plans/CLIP.partial; the next
    `comic plan` goes on from that step, and the set's plans are those of a run never stopped."""
    lib2020.save(tmp_path / "clips")
    beam = PlannerConfig(method="beam", beams=2, window=2, lookahead=4, sigma=0.05)
    config = cmd.PlanConfig(
        data=str(tmp_path / "clips"), out=str(tmp_path / "set"), samples=8, search=beam,
        rollouts=0,
    )  # fmt: skip
    cmd.plan(dataclasses.replace(config, out=str(tmp_path / "straight")))
    real = cmd.plan_clip

    def stopped_at_the_fifth_window(task, c, search, seed, progress, saved, save):
        windows = []

        def save_then_stop(snapshot):
            save(snapshot)
            windows.append(snapshot["done"])
            if len(windows) == 5:
                raise KeyboardInterrupt

        return real(task, c, search, seed, progress, saved, save_then_stop)

    monkeypatch.setattr(cmd, "plan_clip", stopped_at_the_fifth_window)
    with pytest.raises(KeyboardInterrupt):
        cmd.plan(config)
    first = lib2020.names[0]
    partial = tmp_path / "set" / cmd.PLANS / f"{first}{cmd.PARTIAL}"
    assert partial.is_file() and not (tmp_path / "set" / cmd.PLANS / f"{first}.npz").exists()
    monkeypatch.setattr(cmd, "plan_clip", real)
    capsys.readouterr()
    cmd.plan(config)
    assert f"{first:28s} goes on from step 8" in capsys.readouterr().out
    assert not partial.exists()
    for name in lib2020.names:
        got, want = (cmd.read_plan(tmp_path / d / cmd.PLANS / f"{name}.npz")
                     for d in ("set", "straight"))  # fmt: skip
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])


def test_a_set_planned_with_fall_termination_is_another_set(tmp_path, lib2020):
    """The search and its rollouts run in a task that ends where the body fell; a resume without
    the option is refused, as any other option, and a set made before it resumes as it was."""
    lib2020.save(tmp_path / "clips")
    config = cmd.PlanConfig(data=str(tmp_path / "clips"), out=str(tmp_path / "set"), samples=4,
                            search=SEARCH, rollouts=2, clips=(lib2020.names[0],),
                            fall_termination=True)  # fmt: skip
    assert cmd._task_config(config, 4).fall_termination
    assert not cmd._task_config(
        dataclasses.replace(config, fall_termination=False), 4
    ).fall_termination
    cmd.plan(config)
    manifest = json.loads((tmp_path / "set" / cmd.MANIFEST).read_text())
    assert manifest["fall_termination"] is True and manifest["planned"] == 1
    with pytest.raises(UserError, match="other options"):
        cmd.plan(dataclasses.replace(config, fall_termination=False))
    assert "fall_termination" not in cmd._identity(
        dataclasses.replace(config, fall_termination=False)
    )


def test_a_lookahead_through_falls_needs_the_fall_termination(tmp_path):
    """`--lookahead-through-falls` without `--fall-termination` would change nothing: an error
    naming both; with it, the option is part of the set's identity."""
    from comic.errors import OptionError

    through = dataclasses.replace(SEARCH, lookahead_through_falls=True)
    with pytest.raises(OptionError, match="fall-termination"):
        cmd.PlanConfig(out=str(tmp_path / "set"), search=through)
    config = cmd.PlanConfig(out=str(tmp_path / "set"), search=through, fall_termination=True)
    assert cmd._identity(config)["search"]["lookahead_through_falls"] is True
    assert cmd._identity(dataclasses.replace(config, search=SEARCH)) != cmd._identity(config)
