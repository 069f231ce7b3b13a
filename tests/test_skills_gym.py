"""The skills as a gymnasium action space: the wrapped environments pass gymnasium's checker,
reproduce seeds and fault only the row of a NaN z; their actions are those comic's own transfer
path computes for the same z and observations (the shipped MLP skills; a stateful LSTM low level
across per-row episode ends)."""

from __future__ import annotations

import json

import gymnasium
import jax
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import comic.tasks.gym  # noqa: F401  (registers the environments)
from comic.agents.runs import PRETRAINED, open_run
from comic.skills.gym import Z_BOUND, SkillsVectorWrapper, SkillsWrapper

LATENT = open_run(PRETRAINED).config.network.latent_size


def transfer_policy(skills, task, name: str):
    """`act(obs, z, carry, first) -> (action, carry)`: comic transfer's acting path over the
    frozen low level of `skills` (`load_low_level`, then the deterministic policy step of
    `agent_functions`), with a high level made to output z: its last layer's kernel zero and the
    mean half of its bias z (so z is the same for every row)."""
    from comic.agents.actor import agent_functions, policy_groups
    from comic.agents.config import TrainConfig
    from comic.agents.spec import flatten_obs, init_obs_stats, spec_from_tasks
    from comic.agents.train import load_low_level
    from comic.tasks import registry

    network = open_run(skills).config.network
    config = TrainConfig(
        task=registry.get(name).config_type(), network=network, low_level_from=str(skills)
    )
    spec = spec_from_tasks({name: task})
    fns = agent_functions(network, spec, None)
    template = jax.eval_shape(fns.networks.init, jax.random.key(0))
    fresh = jax.tree_util.tree_map(lambda t: np.zeros(t.shape, t.dtype), template)
    params, stats = load_low_level(config, spec, fresh, init_obs_stats(spec))
    groups, shapes = policy_groups(spec)[name], task.obs_shapes

    def act(obs, z, carry, first):
        dense = dict(params["high_level"][name]["Dense_0"])
        dense["kernel"] = np.zeros(dense["kernel"].shape, np.float32)
        dense["bias"] = np.concatenate([z, np.zeros_like(z)]).astype(np.float32)
        high = {**params["high_level"], name: {**params["high_level"][name], "Dense_0": dense}}
        flat = flatten_obs({g: obs[g] for g in groups}, shapes)
        action, _, z_used, carry, _ = fns.act_mean(
            {**params, "high_level": high}, stats, {name: flat}, carry, first, jax.random.key(0)
        )
        np.testing.assert_array_equal(np.asarray(z_used)[0], z)
        return np.clip(np.asarray(action, np.float64), -1.0, 1.0), carry

    return act, fns.networks.initial_carry(task.num_envs)


@pytest.mark.filterwarnings("ignore:.*Box observation space m")  # unbounded by nature
@pytest.mark.filterwarnings("ignore:.*recommend using a symmetric and normalized")  # z's prior
@pytest.mark.filterwarnings("ignore:.*different from the unwrapped")  # we check the wrapper
def test_wrapped_single_env_passes_gymnasiums_checker():
    env = SkillsWrapper(gymnasium.make("comic/Gaps-v0", nthread=1), skills=PRETRAINED)
    assert env.action_space == gymnasium.spaces.Box(-Z_BOUND, Z_BOUND, (LATENT,), np.float32)
    assert set(env.observation_space.spaces) == {"proprio", "depth"}  # what the high level sees
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    obs, reward, *_ = env.step(np.zeros(LATENT, np.float32))
    assert env.observation_space.contains(obs) and np.isfinite(reward)
    assert env.last_action.shape == (56,) and np.all(np.abs(env.last_action) <= 1)


def test_wrapped_vector_env_reproduces_seeds_and_a_nan_z_faults_only_its_row():
    vec = SkillsVectorWrapper(
        gymnasium.make_vec("comic/GoToTarget-v0", num_envs=3, nthread=1), PRETRAINED
    )
    assert vec.single_action_space.shape == (LATENT,)
    assert set(vec.single_observation_space.spaces) == {"proprio", "target"}
    zs = np.random.default_rng(0).standard_normal((4, 3, LATENT)).astype(np.float32)

    def run(nan_row: int | None):
        obs, _ = vec.reset(seed=11)
        out = [obs]
        for t, z in enumerate(zs):
            if nan_row is not None and t == 3:
                z = z.copy()
                z[nan_row] = np.nan
            obs, reward, term, trunc, info = vec.step(z)
            assert vec.observation_space.contains(obs) or nan_row is not None
            out.append(obs)
        return out, reward, term, info

    first, reward, _, _ = run(None)
    second, _, _, _ = run(None)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a["proprio"], b["proprio"])
    faulted, f_reward, f_term, info = run(1)
    np.testing.assert_array_equal(info["faults"], [False, True, False])
    assert f_term[1] and set(info["final_obs"][1]) == {"proprio", "target"}
    assert vec.observation_space.contains(faulted[-1])  # the row restarted, finite
    for k in first[-1]:
        np.testing.assert_array_equal(faulted[-1][k][[0, 2]], first[-1][k][[0, 2]])
    np.testing.assert_array_equal(f_reward[[0, 2]], reward[[0, 2]])


def test_actions_are_the_low_levels_mean_as_comic_transfer_computes_it():
    """The shipped skills on go-to-target: for the same z and observation, the wrapper's task
    action is the mean action of comic's own transfer path."""
    vec = SkillsVectorWrapper(gymnasium.make_vec("comic/GoToTarget-v0", num_envs=3, nthread=1))
    task = vec.unwrapped.task
    act, carry = transfer_policy(PRETRAINED, task, "go_to_target")
    obs, _ = vec.reset(seed=2)  # what the high level sees: proprioception and the target
    rng = np.random.default_rng(1)
    for _ in range(4):
        z = rng.standard_normal(LATENT).astype(np.float32)
        expected, carry = act(obs, z, carry, np.zeros(3, bool))
        obs, *_ = vec.step(np.tile(z, (3, 1)))
        np.testing.assert_array_equal(vec.last_action, expected)


@pytest.fixture(scope="module")
def lstm_skills(tmp_path_factory):
    """A skills directory of a fresh LSTM low level over the toy task's proprioception, with
    observation statistics far from the identity (so normalisation shows)."""
    from flax import serialization

    from comic.agents.checkpoints import SKILLS_KIND, write_checkpoint_file
    from comic.agents.config import TrainConfig, config_to_dict
    from comic.agents.networks import NetworkConfig, make_networks
    from comic.agents.spec import spec_from_tasks
    from comic.tasks.toy import ToyTaskConfig, ToyTrackingTask

    root = tmp_path_factory.mktemp("lstm_skills")
    network = NetworkConfig(architecture="lstm", width=16, latent_size=8)
    config = TrainConfig(task=ToyTaskConfig(), network=network, run_dir=str(root))
    (root / "config.json").write_text(json.dumps(config_to_dict(config)))
    nets = make_networks(network, spec_from_tasks({"toy": ToyTrackingTask(1)}))
    rng = np.random.default_rng(0)
    stats = {
        "mean": {"proprio": rng.normal(0, 0.3, 4).astype(np.float32)},
        "m2": {"proprio": rng.uniform(0.5, 4.0, 4).astype(np.float32)},
        "counts": {"proprio": np.float32(100.0)},
    }
    # random weights of the right structure (an LSTM's orthogonal initialiser compiles slowly)
    template = jax.eval_shape(nets.init, jax.random.key(1))
    params = jax.tree_util.tree_map(lambda t: rng.normal(0, 0.5, t.shape).astype(t.dtype), template)
    state = {"params": serialization.to_state_dict(params), "step": 0}
    (root / "checkpoints").mkdir()
    write_checkpoint_file(
        root / "checkpoints" / "step_000000000064.msgpack",
        {"kind": SKILLS_KIND, "env_steps": 64, "updates": 1,
         "train_state": {**state, "obs_stats": stats}},
    )  # fmt: skip
    return root


def test_an_lstm_low_level_keeps_its_state_per_row_and_restarts_it_with_episodes(lstm_skills):
    vec = SkillsVectorWrapper(gymnasium.make_vec("comic/Toy-v0", num_envs=4), lstm_skills)
    task = vec.unwrapped.task
    act, carry = transfer_policy(lstm_skills, task, "toy")
    obs, _ = vec.reset(seed=0)
    rng = np.random.default_rng(2)
    first = np.ones(4, bool)
    partial = False
    for _ in range(40):
        z = (2 * rng.standard_normal(8)).astype(np.float32)
        expected, carry = act(obs, z, carry, first)
        obs, _, term, trunc, _ = vec.step(np.tile(z, (4, 1)))
        np.testing.assert_array_equal(vec.last_action, expected)
        first = term | trunc
        partial |= bool(first.any() and not first.all())
    assert partial  # some rows began new episodes while others went on


def test_sampled_actions_reproduce_by_seed_and_differ_from_the_mean(lstm_skills):
    def actions(sample: bool, seed: int):
        vec = SkillsVectorWrapper(
            gymnasium.make_vec("comic/Toy-v0", num_envs=2), lstm_skills, sample=sample
        )
        vec.reset(seed=seed)
        vec.step(np.zeros((2, 8), np.float32))
        return vec.last_action

    np.testing.assert_array_equal(actions(True, 5), actions(True, 5))
    assert not np.array_equal(actions(True, 5), actions(True, 6))
    assert not np.array_equal(actions(True, 5), actions(False, 5))
