"""`VMPOConfig.kl_guard`: an update whose step would take the policy past the guard's multiple of
its KL bounds is scaled back to it; one inside it is left as Adam proposed."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from comic.agents import actor as ac
from comic.agents.learner import init_train_state, make_update
from comic.agents.networks import NetworkConfig, make_networks
from comic.agents.spec import init_obs_stats, normalize_obs, spec_from_task
from comic.agents.vmpo import VMPOConfig, policy_kl_ratio
from comic.tasks.toy import ToyTrackingTask


@pytest.fixture(scope="module")
def batch():
    task = ToyTrackingTask(16)
    nets = make_networks(NetworkConfig(width=32, latent_size=4), spec_from_task(task))
    actor = ac.Actor(nets, task)
    params = nets.init(jax.random.key(0))
    traj, _, _ = actor.unroll(params, init_obs_stats(nets.spec), actor.initial_state(0), 16)
    return nets, params, traj


def _ratio_after(nets, params, traj, config):
    """(the guard's step scale, the KL ratio of the updated policy to the target on the batch)."""
    state = init_train_state(nets, config, jax.random.key(0), params=params)
    new, diag = make_update(nets, config)(state, traj)
    stats, spec = new.obs_stats, nets.spec
    normed = traj._replace(
        obs=normalize_obs(traj.obs, stats, spec), next_obs=normalize_obs(traj.next_obs, stats, spec)
    )
    return float(diag.step_scale), float(
        policy_kl_ratio(new.params, new.target_params, normed, nets, config)
    )


def test_guard_scales_a_step_that_would_pass_it(batch):
    nets, params, traj = batch
    # a huge step (Adam moves every weight by 0.05): far past the bounds without the guard
    big = VMPOConfig(learning_rate=0.05, target_period=100, kl_guard=0.0)
    scale, free = _ratio_after(nets, params, traj, big)
    assert scale == 1.0 and free > 20.0
    scale, held = _ratio_after(nets, params, traj, VMPOConfig(**{**big.__dict__, "kl_guard": 4.0}))
    # KL ~ step^2: the scale is sqrt(4 / ratio) of the full step, and the KL lands near 4x
    assert scale == pytest.approx(np.sqrt(4.0 / free), rel=1e-3)
    assert 1.0 < held < 8.0, held


@pytest.mark.slow  # the default run covers the guard: test_guard_scales_a_step_that_would_pass_it
def test_guard_leaves_a_small_step_alone(batch):
    nets, params, traj = batch
    small = VMPOConfig(learning_rate=1e-5, target_period=100, kl_guard=0.0)
    guarded = VMPOConfig(**{**small.__dict__, "kl_guard": 4.0})
    assert _ratio_after(nets, params, traj, guarded) == pytest.approx(
        _ratio_after(nets, params, traj, small)
    )
    assert _ratio_after(nets, params, traj, guarded)[0] == 1.0
