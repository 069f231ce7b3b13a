"""Go-to-target beyond the oracle: registry, options, snapshots."""

from __future__ import annotations

import numpy as np
import pytest

from comic.errors import OptionError
from comic.tasks import registry
from comic.tasks.go_to_target import GoToTargetConfig, GoToTargetTask, nonfoot_ground_contacts


def test_registered_and_built_with_its_groups():
    task = registry.build_task(GoToTargetConfig(), num_envs=2)
    assert isinstance(task, GoToTargetTask) and task.num_envs == 2
    ts = task.reset(0)
    assert set(ts.obs) == set(task.obs_spec) == {"proprio", "target"}
    assert ts.obs["target"].shape == (2, 3) and task.reward_terms == ("at_target",)


@pytest.mark.parametrize(
    "field,value",
    [("floor_size", 0.0), ("distance_tolerance", -1.0), ("steps_before_moving_target", 0)],
)
def test_bad_options_are_one_line_errors(field, value):
    with pytest.raises(OptionError, match=field):
        GoToTargetConfig(**{field: value})


def test_nonfoot_contacts_are_all_minus_feet():
    counts = np.array([[[5, 2, 3]], [[6, 2, 3]], [[0, 0, 0]]])
    np.testing.assert_array_equal(nonfoot_ground_contacts(counts), [0, 1, 0])
    two_sets = np.array([[[5, 2, 3], [1, 0, 0]]])
    np.testing.assert_array_equal(nonfoot_ground_contacts(two_sets), [1])


def test_snapshot_continues_exactly():
    task = GoToTargetTask(GoToTargetConfig(num_envs=3, nthread=1, steps_before_moving_target=2))
    task.reset(1)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.3, 0.3, (30, 3, task.action_size))
    for a in actions[:10]:
        task.step(a)
    state = task.get_state()
    first = [task.step(a) for a in actions[10:]]
    other = GoToTargetTask(GoToTargetConfig(num_envs=3, nthread=1, steps_before_moving_target=2))
    other.set_state(state)
    second = [other.step(a) for a in actions[10:]]
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a.reward, b.reward)
        np.testing.assert_array_equal(a.obs["target"], b.obs["target"])
        np.testing.assert_array_equal(a.terminated, b.terminated)
    assert any(ts.terminated.any() for ts in first)
