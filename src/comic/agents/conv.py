"""The high level's conv torso for image observations (the corridors' first-person view, paper
section 5): which groups are images, and the small convolutional network they go through."""

from __future__ import annotations

import chex
import flax.linen as nn
import jax.numpy as jnp

from comic.agents.spec import TaskSpec
from comic.tasks.types import HIGH


class ConvTorso(nn.Module):
    """An image [..., H, W, C] -> features [..., width]: two stride-2 3x3 convolutions (16, 32
    channels, ELU), then a dense layer."""

    width: int

    @nn.compact
    def __call__(self, x: chex.Array) -> chex.Array:
        lead = x.shape[:-3]
        h = jnp.reshape(x, (-1, *x.shape[-3:]))
        for channels in (16, 32):
            h = nn.elu(nn.Conv(channels, (3, 3), strides=(2, 2))(h))
        h = nn.elu(nn.Dense(self.width)(jnp.reshape(h, (h.shape[0], -1))))
        return jnp.reshape(h, (*lead, self.width))


def image_layout(task: TaskSpec) -> tuple[tuple[int, tuple[int, int, int]], ...]:
    """(offset, shape) in the high level's input of each image group (3-d shape) of `task`."""
    out: list[tuple[int, tuple[int, int, int]]] = []
    at = 0
    for _, gs in task.groups:
        if HIGH not in gs.roles:
            continue
        if len(gs.shape) == 3 and not gs.onehot:
            h, w, c = (int(n) for n in gs.shape)
            out.append((at, (h, w, c)))
        at += gs.size
    return tuple(out)
