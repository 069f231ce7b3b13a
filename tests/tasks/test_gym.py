"""Gymnasium adapters: the env checker passes; vector env shapes, spaces and same-step autoreset."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import comic.tasks.gym as cgym


@pytest.mark.filterwarnings("ignore:.*Box observation space m")  # unbounded by nature
def test_single_env_passes_gymnasiums_checker(lib2020):
    env = cgym.TrackingEnv(lib2020, nthread=1)
    check_env(env, skip_render_check=True)


def test_registered_single_env_runs_an_episode(lib2020):
    env = gymnasium.make(cgym.ENV_ID, library=lib2020, nthread=1, termination_threshold=0.05)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    rng = np.random.default_rng(0)
    for _ in range(100):
        obs, reward, terminated, truncated, info = env.step(
            rng.uniform(-1, 1, 56).astype(np.float32)
        )
        assert env.observation_space.contains(obs) and np.isfinite(reward)
        assert set(info) >= {"reward/termination", "termination_error", "faults"}
        if terminated or truncated:
            break
    assert terminated or truncated
    with pytest.raises(RuntimeError, match="reset"):
        env.unwrapped.step(np.zeros(56, np.float32))
    obs, _ = env.reset()  # the next episode, begun by the task when the last one ended
    assert env.observation_space.contains(obs)
    env.step(np.zeros(56, np.float32))


def test_vector_env_same_step_autoreset(lib2020):
    env = gymnasium.make_vec(
        cgym.ENV_ID,
        num_envs=4,
        vectorization_mode="vector_entry_point",
        library=lib2020,
        nthread=2,
        termination_threshold=0.05,
    )
    assert env.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.SAME_STEP
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    obs2, _ = env.reset(seed=1)
    np.testing.assert_array_equal(obs["proprio"], obs2["proprio"])
    rng = np.random.default_rng(0)
    seen_end = False
    for _ in range(30):
        obs, rew, term, trunc, info = env.step(rng.uniform(-1, 1, (4, 56)))
        assert rew.shape == (4,) and env.observation_space.contains(obs)
        done = term | trunc
        if done.any():
            seen_end = True
            mask = info["_final_obs"]
            np.testing.assert_array_equal(mask, done)
            final = info["final_obs_batched"]
            assert not np.array_equal(final["proprio"][mask], obs["proprio"][mask])
            np.testing.assert_array_equal(final["proprio"][~mask], obs["proprio"][~mask])
            for i, row in enumerate(info["final_obs"]):
                assert (row is None) == (not mask[i])
                if row is not None:
                    assert env.single_observation_space.contains(row)
                    np.testing.assert_array_equal(row["proprio"], final["proprio"][i])
    assert seen_end
    np.testing.assert_allclose(
        rew, sum(info[f"reward/{k}"] for k in env.unwrapped.task.reward_terms)
    )


# ---------------------------------------------------------------------------------------------
# Every registered task.
# ---------------------------------------------------------------------------------------------

WALKER_TASKS = ("go_to_target", "gaps", "walls", "get_up", "catch")


@pytest.fixture(scope="module")
def clips_dir(lib2020, tmp_path_factory):
    """lib2020 saved as a `--data` directory (get-up and catch take their poses from clips)."""
    path = tmp_path_factory.mktemp("gym") / "clips"
    lib2020.save(path)
    return str(path)


@pytest.fixture
def options(clips_dir, tmp_path, monkeypatch):
    """Cheap options of each task, by name: one physics thread, clips from lib2020."""
    monkeypatch.setenv("COMIC_CACHE", str(tmp_path / "cache"))  # get-up's bank of lying states
    clips = {"data": clips_dir, "nthread": 1}
    return {
        "go_to_target": {"nthread": 1},
        "gaps": {"nthread": 1},
        "walls": {"nthread": 1, "vision": "rgb"},  # the rendered camera image
        "get_up": {**clips, "bank_size": 2, "episode_steps": 20},
        "catch": clips,
        "toy": {},
    }


def test_every_registered_task_has_an_id():
    from comic.tasks import registry

    ids = {cgym.env_id(name) for name in registry.names()}
    assert {
        "comic/Tracking-v0", "comic/GoToTarget-v0", "comic/Gaps-v0", "comic/Walls-v0",
        "comic/GetUp-v0", "comic/Catch-v0", "comic/Toy-v0",
    } <= ids  # fmt: skip
    assert ids <= set(gymnasium.registry)


def test_a_task_registered_later_gets_an_environment():
    from comic.tasks import registry, toy

    registry.register(registry.TaskEntry("gym_test_toy", toy.ToyTaskConfig, toy.build))
    try:
        assert cgym.register() == ["comic/GymTestToy-v0"] and cgym.register() == []
        env = gymnasium.make("comic/GymTestToy-v0", num_clips=2)
        obs, _ = env.reset(seed=0)
        assert obs["clip_id"].shape == (2,)
        env.step(np.zeros(2, np.float32))
    finally:
        registry._TASKS.pop("gym_test_toy")
        gymnasium.registry.pop("comic/GymTestToy-v0", None)


def test_unknown_options_are_refused():
    from comic.errors import OptionError

    with pytest.raises(OptionError, match="no option"):
        cgym.TaskEnv("toy", nthread=1)


@pytest.mark.filterwarnings("ignore:.*Box observation space m")  # unbounded by nature
@pytest.mark.parametrize("task", [*WALKER_TASKS, "toy"])
def test_single_env_of_every_task_passes_gymnasiums_checker(task, options):
    env = gymnasium.make(cgym.env_id(task), **options[task])
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=4)
    again, _ = env.reset(seed=4)
    for k in obs:
        np.testing.assert_array_equal(obs[k], again[k])


@pytest.mark.parametrize("task", WALKER_TASKS)
def test_vector_env_reproduces_seeds_and_a_nan_action_faults_only_its_row(task, options):
    env = gymnasium.make_vec(cgym.env_id(task), num_envs=3, **options[task])
    assert isinstance(env.unwrapped, cgym.TaskVectorEnv)
    assert env.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.SAME_STEP
    actions = np.random.default_rng(0).uniform(-0.2, 0.2, (3, 3, env.unwrapped.task.action_size))

    def run(nan_row: int | None):
        obs, _ = env.reset(seed=7)
        assert env.observation_space.contains(obs)
        out = [obs]
        for t, a in enumerate(actions):
            if nan_row is not None and t == 2:
                a = a.copy()
                a[nan_row] = np.nan
            obs, reward, term, trunc, info = env.step(a)
            out.append(obs)
        return out, reward, term, info

    first, _, _, _ = run(None)
    second, reward, _, _ = run(None)
    for a, b in zip(first, second, strict=True):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    faulted, f_reward, f_term, f_info = run(1)
    np.testing.assert_array_equal(f_info["faults"], [False, True, False])
    assert f_term[1] and f_reward[1] == 0.0 and f_info["_final_obs"][1]
    assert env.observation_space.contains(faulted[-1])  # finite: the row restarted
    for k in first[-1]:
        np.testing.assert_array_equal(faulted[-1][k][[0, 2]], first[-1][k][[0, 2]])
    np.testing.assert_array_equal(f_reward[[0, 2]], reward[[0, 2]])
