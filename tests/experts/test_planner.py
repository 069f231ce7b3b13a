"""The tracking expert's search (`comic.experts.planner`, also behind `comic bench planner`)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from comic.agents.evaluation import evaluate_actions
from comic.errors import OptionError
from comic.experts.planner import PlannerConfig, broadcast_state, plan_clip
from comic.tasks.tracking import TrackingConfig, TrackingTask
from comic.tasks.tracking_entry import whole_clip_task


@pytest.fixture(scope="module")
def strict_task(lib2020):
    """The test clips under a tight termination threshold, so the teacher alone loses track of
    one of them within a few steps."""
    config = TrackingConfig(
        num_envs=8, nthread=1, reference_action=True, termination_threshold=0.05
    )
    return TrackingTask(lib2020, config)


@pytest.fixture(scope="module")
def stricter_task(lib2020):
    """The test clips under a stricter threshold (0.03): the teacher loses the second one after
    8 of its 31 steps."""
    config = TrackingConfig(
        num_envs=8, nthread=1, reference_action=True, termination_threshold=0.03
    )
    return TrackingTask(lib2020, config)


SMALL_BEAM = PlannerConfig(method="beam", beams=2, window=2, lookahead=4, sigma=0.05)
"""A beam of 8 samples, 2 beams and small offsets: enough to track the second test clip whole."""


def test_planner_without_search_is_the_teacher_alone(strict_task):
    """With no spread (sigma 0) every sample is the teacher: the tracked fractions are the teacher's
    whole-clip evaluation, clip for clip."""
    teacher = evaluate_actions(
        whole_clip_task(strict_task), lambda obs, first: obs["reference_action"], seed=0
    )
    plain = PlannerConfig(method="cem", sigma=0.0, iterations=1)
    plans = [plan_clip(strict_task, c, plain) for c in range(2)]
    tracked = [p.tracked for p in plans]
    assert min(tracked) < 0.5 < max(tracked)  # the threshold makes one clip hard
    assert np.mean(tracked) == pytest.approx(teacher["normalised_episode_length"])
    # the evaluation pools the episodes' steps: its reward per step weights each by its length
    lengths = [p.offsets.shape[0] for p in plans]
    pooled = np.dot(lengths, [p.reward_per_step for p in plans]) / sum(lengths)
    assert pooled == pytest.approx(teacher["reward_per_step"])
    assert plan_clip(strict_task, 0, plain).tracked == tracked[0]
    # with search the fractions are still fractions of the clip
    searched = [
        plan_clip(strict_task, c, PlannerConfig(method="cem", iterations=1)).tracked
        for c in range(2)
    ]
    assert all(0.0 < f <= 1.0 for f in searched)


def test_broadcast_state_copies_one_environment_into_all(strict_task):
    task = strict_task
    task.reset(3)
    task.step(np.zeros((8, task.action_size)))
    snap = task.get_state()
    task.set_state(broadcast_state(snap, 5, 8))
    for group, rows in task.obs.items():
        np.testing.assert_array_equal(rows, np.repeat(snap["obs"][group][5:6], 8, 0), group)
    np.testing.assert_array_equal(task.sim.state, np.repeat(snap["physics"][5:6], 8, 0))
    assert task.get_state()["rng"] == snap["rng"]
    step = task.step(np.zeros((8, task.action_size)))
    np.testing.assert_array_equal(step.reward, step.reward[0])


def test_plan_offsets_are_the_steps_the_planner_took(strict_task):
    """One offset and one reward per step kept; no spread, no offsets."""
    bound = strict_task.ref.num_frames[0] - strict_task.max_ref_step - 1
    tracked, _, offsets, rewards, _ = plan_clip(
        strict_task, 0, PlannerConfig(method="cem", sigma=0.0, iterations=1)
    )
    assert offsets.shape == (round(tracked * bound), strict_task.action_size) == (len(rewards), 56)
    np.testing.assert_array_equal(offsets, 0.0)  # no spread: the teacher's own actions
    bound = strict_task.ref.num_frames[1] - strict_task.max_ref_step - 1
    tracked, _, offsets, _, _ = plan_clip(strict_task, 1, PlannerConfig(method="cem", iterations=2))
    assert len(offsets) == round(tracked * bound) and np.abs(offsets).max() > 0.0


def test_backtracking_keeps_the_longest_episode_and_replays_exactly(strict_task):
    """Where the kept steps end the episode, the search goes back and tries again; the plan is the
    longest episode found, so never shorter than the same search without retries (whose steps it
    repeats until the first fall), and its offsets on the teacher replay its rewards exactly."""
    plain = PlannerConfig(method="cem", iterations=1, horizon=4)
    clip = int(np.argmin([plan_clip(strict_task, c, plain).tracked for c in range(2)]))
    once = plan_clip(strict_task, clip, plain)
    again = plan_clip(strict_task, clip, dataclasses.replace(plain, backtrack=2, retries=2))
    assert once.retries == 0 and again.retries > 0
    assert (again.tracked, again.rewards.sum()) >= (once.tracked, once.rewards.sum())
    task = strict_task
    task.reset(0)
    task.reset_to(np.arange(8), np.full(8, clip), np.zeros(8, np.int64))
    rewards = []
    for offset in again.offsets:
        rewards.append(task.step(np.clip(task.obs["reference_action"] + offset, -1, 1)).reward[0])
    np.testing.assert_allclose(rewards, again.rewards, rtol=1e-6)


@pytest.mark.slow
def test_the_expert_tracks_more_of_the_walk_than_the_teacher_alone():
    """On the bundled walk the feedback teacher alone falls after 31 of its 37 steps; the search
    over offsets to it (64 samples, its default options; about 20 s) goes further."""
    from comic.mocap.data import open_library

    lib = open_library("deepmimic").select(["deepmimic_walk"])
    task = TrackingTask(lib, TrackingConfig(num_envs=64, nthread=1, reference_action=True))
    teacher = plan_clip(task, 0, PlannerConfig(method="cem", sigma=0.0, iterations=1))
    assert teacher.tracked < 0.9
    for method in ("cem", "beam"):
        expert = plan_clip(task, 0, PlannerConfig(method=method))  # type: ignore[arg-type]
        assert expert.tracked > teacher.tracked, (method, teacher.tracked, expert.tracked)


def _replay(task, clip, offsets):
    """The rewards of row 0 stepping the teacher plus `offsets` from the clip's first frame."""
    b = task.num_envs
    task.reset(0)
    task.reset_to(np.arange(b), np.full(b, clip), np.zeros(b, np.int64))
    return [
        task.step(np.clip(task.obs["reference_action"] + offset, -1, 1)).reward[0]
        for offset in offsets
    ]


def test_beam_search_without_spread_is_the_teacher_alone(strict_task):
    """With sigma 0 every branch is the teacher, so the beam tracks what the teacher does."""
    cem = PlannerConfig(method="cem", sigma=0.0, iterations=1)
    beam = PlannerConfig(method="beam", sigma=0.0, beams=2, window=2, lookahead=2)
    for clip in range(2):
        teacher, plan = plan_clip(strict_task, clip, cem), plan_clip(strict_task, clip, beam)
        assert plan.tracked == teacher.tracked
        np.testing.assert_allclose(plan.rewards, teacher.rewards, rtol=1e-6)
        np.testing.assert_array_equal(plan.offsets, 0.0)


def test_beam_search_tracks_further_than_the_teacher_and_replays_exactly(stricter_task):
    """Under a stricter threshold (0.03) the teacher loses the second test clip after 8 of its 31
    steps; the beam (8 samples, 2 beams, small offsets) tracks it whole, its offsets on the
    teacher replay its rewards from the first frame, and with backtracking it is never shorter."""
    task, clip = stricter_task, 1
    teacher = plan_clip(task, clip, PlannerConfig(method="cem", sigma=0.0, iterations=1))
    plan = plan_clip(task, clip, SMALL_BEAM)
    assert teacher.tracked < 0.5 < plan.tracked, (teacher.tracked, plan.tracked)
    assert np.abs(plan.offsets).max() > 0
    np.testing.assert_allclose(_replay(task, clip, plan.offsets), plan.rewards, rtol=1e-6)
    again = plan_clip(task, clip, dataclasses.replace(SMALL_BEAM, backtrack=2, retries=2))
    assert again.tracked >= plan.tracked
    np.testing.assert_allclose(_replay(task, clip, again.offsets), again.rewards, rtol=1e-6)


def test_a_noisy_lookahead_ranks_otherwise_and_its_plan_replays_exactly(stricter_task):
    """Noise on the lookahead's actions only scores the branches: the plan it finds (other
    offsets than the clean lookahead's) still replays its rewards from the first frame."""
    task, clip = stricter_task, 1
    clean = plan_clip(task, clip, SMALL_BEAM)
    noisy = plan_clip(task, clip, dataclasses.replace(SMALL_BEAM, lookahead_noise=0.3))
    assert not np.array_equal(clean.offsets, noisy.offsets)
    np.testing.assert_allclose(_replay(task, clip, noisy.offsets), noisy.rewards, rtol=1e-6)


def test_lookahead_draws_average_from_the_branches_own_states(stricter_task):
    """Without noise every draw of the lookahead is the same future, so two draws rank the
    branches as one does (each draw starts again from the branches' states: the same plan);
    with noise the average of two draws ranks otherwise than one draw."""
    task, clip = stricter_task, 1
    one = plan_clip(task, clip, SMALL_BEAM)
    two = plan_clip(task, clip, dataclasses.replace(SMALL_BEAM, lookahead_draws=2))
    np.testing.assert_array_equal(one.offsets, two.offsets)
    noisy = dataclasses.replace(SMALL_BEAM, lookahead_noise=0.3)
    once = plan_clip(task, clip, noisy)
    twice = plan_clip(task, clip, dataclasses.replace(noisy, lookahead_draws=2))
    assert not np.array_equal(once.offsets, twice.offsets)
    np.testing.assert_allclose(_replay(task, clip, twice.offsets), twice.rewards, rtol=1e-6)


def test_planner_config_is_checked():
    with pytest.raises(OptionError, match="method"):
        PlannerConfig(method="mppi")  # type: ignore[arg-type]
    with pytest.raises(OptionError, match="commit"):
        PlannerConfig(horizon=2, commit=3)
    with pytest.raises(OptionError, match="retries"):
        PlannerConfig(retries=-1)
    with pytest.raises(OptionError, match="lookahead_noise"):
        PlannerConfig(lookahead_noise=-0.1)
    with pytest.raises(OptionError, match="lookahead_draws"):
        PlannerConfig(lookahead_draws=0)


def test_rollouts_label_the_clean_expert_action_at_each_rows_own_state(strict_task):
    """Row 0 is the expert itself (its executed actions are its labels and it replays the plan's
    rewards); the noisy rows execute other actions than their labels, and each label is the
    teacher at that row's own state plus the plan's offset for the step."""
    from comic.experts.planner import expert_rollouts

    plan = plan_clip(strict_task, 1, PlannerConfig(method="cem", iterations=1))
    ro = expert_rollouts(strict_task, 1, plan.offsets, noise=0.2, seed=3)
    steps = len(plan.offsets)
    assert ro.label.shape == ro.executed.shape == (8, steps, 56) and ro.alive.shape == (8, steps)
    np.testing.assert_array_equal(ro.executed[0], ro.label[0])
    np.testing.assert_allclose(ro.reward[0][ro.alive[0]], plan.rewards, rtol=1e-6)
    noisy = ro.alive[1:]
    assert np.abs(ro.executed[1:] - ro.label[1:])[noisy].max() > 0.1
    teacher = ro.obs["reference_action"]
    expected = np.clip(teacher + plan.offsets[None], -1, 1)
    np.testing.assert_allclose(ro.label[ro.alive], expected[ro.alive], atol=1e-6)
    # the rows see their own states: the noisy rows' teachers differ from the expert's
    assert np.abs(teacher[1:, 1:] - teacher[:1, 1:])[noisy[:, 1:]].max() > 0


def test_noise_in_bursts_leaves_the_expert_alone_around_them(strict_task):
    """`noise_steps`: each noisy row's noise in one burst, the bursts spread from the clip's first
    step to its last; outside its burst a row executes the expert's own (labelled) action."""
    from comic.experts.planner import expert_rollouts

    plan = plan_clip(strict_task, 1, PlannerConfig(method="cem", iterations=1))
    steps, burst = len(plan.offsets), 3
    ro = expert_rollouts(strict_task, 1, plan.offsets, noise=0.2, seed=3, noise_steps=burst)
    starts = np.round(np.linspace(0, steps - burst, 7)).astype(int)
    np.testing.assert_array_equal(ro.executed[0], ro.label[0])
    for row, start in enumerate(starts, 1):
        inside = np.zeros(steps, bool)
        inside[start : start + burst] = True
        alive = ro.alive[row]
        gap = np.abs(ro.executed[row] - ro.label[row]).max(axis=-1)
        assert gap[alive & ~inside].max(initial=0.0) == 0.0
        assert gap[alive & inside].max() > 0.05


def _teacher_from(task, clip, frame, steps):
    """The snapshot after the teacher alone ran `frame` steps of `clip` from its first frame, and
    the teacher's rewards over the next `steps` (row 0)."""
    from comic.experts.planner import take_row

    b = task.num_envs
    task.reset(0)
    task.reset_to(np.arange(b), np.full(b, clip), np.zeros(b, np.int64))
    for _ in range(frame):
        task.step(np.clip(task.obs["reference_action"], -1, 1))
    snap = take_row(task.get_state(), 0, b)
    rewards = [task.step(np.clip(task.obs["reference_action"], -1, 1)).reward[0]
               for _ in range(steps)]  # fmt: skip
    return snap, rewards


def test_beam_search_from_a_snapshot_continues_from_that_state(lib2020):
    """Under the stricter threshold the teacher loses the second test clip after 8 steps. From its
    state one step in, the beam without spread is the teacher's own continuation, step for step,
    and falls with it; with spread it holds all ten steps asked for, its offsets replaying its
    rewards from the snapshot. A snapshot of another clip is refused."""
    from comic.experts.planner import broadcast_row, plan_clip_beam

    config = TrackingConfig(
        num_envs=8, nthread=1, reference_action=True, termination_threshold=0.03
    )
    task = TrackingTask(lib2020, config)
    snap, teacher = _teacher_from(task, 1, 1, 3)
    still = PlannerConfig(method="beam", beams=2, window=2, lookahead=4, sigma=0.0)
    short = plan_clip_beam(task, 1, still, start=snap, steps=3)
    assert short.offsets.shape == (3, task.action_size) and short.tracked == 1.0
    np.testing.assert_allclose(short.rewards, teacher, rtol=1e-6)
    alone = plan_clip_beam(task, 1, still, start=snap, steps=10)
    moving = plan_clip_beam(task, 1, dataclasses.replace(still, sigma=0.05), start=snap, steps=10)
    assert alone.tracked < 1.0 == moving.tracked, (alone.tracked, moving.tracked)
    task.set_state(broadcast_row(snap, 8))
    replay = [task.step(np.clip(task.obs["reference_action"] + o, -1, 1)).reward[0]
              for o in moving.offsets]  # fmt: skip
    np.testing.assert_allclose(replay, moving.rewards, rtol=1e-6)
    with pytest.raises(ValueError, match="not 0"):
        plan_clip_beam(task, 0, still, start=snap, steps=5)


def test_a_beam_search_goes_on_exactly_from_its_saved_state(stricter_task):
    """The search's snapshot, written as a file holds it (msgpack of plain data) and read back,
    goes on to the plan the search makes without a stop: from the middle, and from a snapshot
    taken after a fall sent it back (its retry counts and longest episode kept)."""
    from flax import serialization

    from comic.agents.checkpoints import plain, unplain

    task, clip = stricter_task, 1
    search = dataclasses.replace(SMALL_BEAM, sigma=0.06, backtrack=2, retries=3)
    snapshots: list[dict] = []
    whole = plan_clip(task, clip, search, seed=2, save=snapshots.append)
    assert whole.retries == 1 and whole.tracked == 1.0  # it fell once, went back, and passed
    after_a_fall = next(i for i, s in enumerate(snapshots) if s["frontier_level_retries"][2] > 0)
    for i in (len(snapshots) // 2, after_a_fall):
        saved = unplain(serialization.msgpack_restore(serialization.msgpack_serialize(
            plain(snapshots[i]))))  # fmt: skip
        again = plan_clip(task, clip, search, seed=2, saved=saved)
        np.testing.assert_array_equal(again.offsets, whole.offsets)
        np.testing.assert_array_equal(again.rewards, whole.rewards)
        assert again.retries == whole.retries


def test_a_lookahead_through_falls_scores_the_future_after_a_fall():
    """`lookahead_through_falls`: in a task whose falls end episodes, the lookahead's scores are
    those of a task where they do not, and the task ends episodes at falls again after it."""
    from comic.experts.planner import _lookaheads
    from comic.mocap.data import open_library

    lib = open_library("deepmimic")
    roll = lib.index("deepmimic_roll")  # the teacher alone is on the floor within a second

    def scores(fall_termination: bool, through: bool) -> tuple[np.ndarray, bool]:
        config = TrackingConfig(num_envs=2, nthread=1, reference_action=True,
                                fall_termination=fall_termination)  # fmt: skip
        task = TrackingTask(lib, config)
        task.reset(0)
        task.reset_to(np.arange(2), np.full(2, roll), np.zeros(2, np.int64))
        search = PlannerConfig(lookahead=40, lookahead_through_falls=through)
        got = _lookaheads(task, task.get_state(), 40, search, np.random.default_rng(0))
        return got, task.config.fall_termination

    free, _ = scores(False, False)
    stopped, _ = scores(True, False)
    through, still = scores(True, True)
    assert (stopped < free).all()  # the fall ends the lookahead's future early
    np.testing.assert_array_equal(through, free)
    assert still
