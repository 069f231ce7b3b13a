"""`comic eval`'s headline: a tracking run's clips and its loops, each group's whole-clip figures
on a line of its own, in the form `comic skills show` and the README use."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from comic.agents.evaluation import Episodes
from comic.agents.runs import headlines
from comic.tasks.tracking_entry import clip_groups

FIGURES = {
    "clip/normalised_episode_length": 0.7644,
    "clip/group/clips/tracked": 0.85286,
    "clip/group/clips/reward_per_step": 0.37812,
    "clip/group/clips/count": 15.0,
    "clip/group/loops/tracked": 0.10118,
    "clip/group/loops/reward_per_step": 0.28331,
    "clip/group/loops/count": 2.0,
}


def test_the_headline_has_a_line_for_the_clips_and_one_for_the_loops():
    assert headlines(FIGURES) == [
        "15 clips: tracked 0.853, reward per step 0.378",
        "2 loops: tracked 0.101, reward per step 0.283",
    ]
    clips_only = {k: v for k, v in FIGURES.items() if "loops" not in k}
    assert headlines(clips_only) == ["15 clips: tracked 0.853, reward per step 0.378"]
    one = {
        "clip/group/loops/tracked": 0.25,
        "clip/group/loops/reward_per_step": 0.2,
        "clip/group/loops/count": 1.0,
    }
    assert headlines(one) == ["1 loop: tracked 0.250, reward per step 0.200"]
    joint = {f"tracking/{k}": v for k, v in FIGURES.items()} | {"get_up/reward_per_step": 0.9}
    assert headlines(joint)[0] == "tracking 15 clips: tracked 0.853, reward per step 0.378"
    assert headlines({"reward_per_step": 0.3, "clip/normalised_episode_length": 0.5}) == []


def test_the_headline_gives_the_upright_fraction_where_the_evaluation_counted_it():
    upright = FIGURES | {"clip/group/clips/upright": 0.8123, "clip/group/loops/upright": 0.0712}
    assert headlines(upright) == [
        "15 clips: tracked 0.853, upright 0.812, reward per step 0.378",
        "2 loops: tracked 0.101, upright 0.071, reward per step 0.283",
    ]


def test_a_group_counts_its_episodes_as_the_whole_evaluation_counts_all():
    """Its tracked fraction is the mean over its episodes, its reward per step over their steps."""
    episodes = Episodes(
        length=np.array([10.0, 30.0, 20.0]),
        normalised_length=np.array([1.0, 0.5, 0.25]),
        normalised_upright=np.array([1.0, 0.25, 0.25]),
        reward_sum=np.array([5.0, 3.0, 2.0]),
        term_sums={"a": np.array([1.0, 2.0, 3.0])},
        body_pos_error_sum=np.array([0.1, 0.2, 0.3]),
        finished=np.array([True, True, False]),
    )
    part = episodes.subset((0, 2)).figures()
    assert part["normalised_episode_length"] == pytest.approx(0.625)
    assert part["normalised_upright_length"] == pytest.approx(0.625)
    assert episodes.figures()["normalised_upright_length"] == pytest.approx(0.5)
    assert part["reward_per_step"] == pytest.approx(7.0 / 30.0)
    assert part["reward/a"] == pytest.approx(4.0 / 30.0) and part["episodes"] == 1.0
    assert episodes.subset((0, 1, 2)).figures() == episodes.figures()


def test_the_loops_are_the_clips_repeated_cycle_after_cycle():
    clips = [SimpleNamespace(report=r) for r in ({}, {"loop_cycles": 8.0}, {"loop_cycles": 1.0})]
    task = SimpleNamespace(library=SimpleNamespace(clips=clips), usable_clips=np.array([0, 1, 2]))
    assert clip_groups(task) == (("clips", (0, 2)), ("loops", (1,)))  # type: ignore[arg-type]
    task.usable_clips = np.array([2, 0])
    assert clip_groups(task) == (("clips", (0, 1)),)  # type: ignore[arg-type]
