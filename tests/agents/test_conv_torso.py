"""The high level's conv torso: image groups (3-d shapes) go through it, the rest is concatenated."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from comic.agents.conv import image_layout
from comic.agents.networks import NetworkConfig, make_networks
from comic.agents.spec import spec_from_tasks
from comic.tasks.types import HIGH, LOW, VALUE, ObsGroup


class _Task:
    """A task that only declares its groups (the networks read nothing else)."""

    def __init__(self, groups):
        self.num_envs, self.action_size = 2, 3
        self.obs_spec = groups
        self.reward_terms = ("r",)


GROUPS = {
    "proprio": ObsGroup((5,), (HIGH, LOW, VALUE)),
    "depth": ObsGroup((8, 8, 1), (HIGH,)),
    "goal": ObsGroup((2,), (HIGH, VALUE)),
}


def test_image_groups_are_located_in_the_high_level_input():
    spec = spec_from_tasks({"t": _Task(GROUPS)})
    assert image_layout(spec.task("t")) == ((5, (8, 8, 1)),)


def test_the_high_level_sees_images_through_convolutions():
    spec = spec_from_tasks({"t": _Task(GROUPS)})
    nets = make_networks(NetworkConfig(width=16, latent_size=4), spec)
    params = nets.init(jax.random.key(0))
    assert "ConvTorso_0" in params["high_level"]["t"]
    rng = np.random.default_rng(0)
    image = rng.normal(size=(1, 8, 8, 1)).astype(np.float32)
    obs = {"proprio": jnp.zeros((1, 5)), "goal": jnp.zeros((1, 2))}
    a = nets.encode(params, "t", {**obs, "depth": image.reshape(1, 64)}).mean
    # the same pixels in another arrangement give another z: the image is not a bag of numbers
    b = nets.encode(params, "t", {**obs, "depth": image[:, ::-1].reshape(1, 64)}).mean
    assert a.shape == (1, 4) and not np.allclose(a, b)
    # and a task without images keeps the plain MLP
    plain = spec_from_tasks({"t": _Task({k: v for k, v in GROUPS.items() if k != "depth"})})
    p2 = make_networks(NetworkConfig(width=16, latent_size=4), plain).init(jax.random.key(0))
    assert set(p2["high_level"]["t"]) == {"MLP_0", "Dense_0"}
