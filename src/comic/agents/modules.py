"""The flax modules of the agent's networks (`comic.agents.networks` assembles them): the MLP and
the Gaussian head, the high level, the four low levels (mlp, lstm, mixture of eq. 2, product of
eq. 3) and the value net."""

from __future__ import annotations

import math
from collections.abc import Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from comic.agents.conv import ConvTorso
from comic.agents.distributions import Distribution, Gaussian, Mixture, product_of_gaussians

Carry = tuple[chex.Array, ...]
"""Recurrent state of the low-level policy: (c, h) [..., H] for the LSTM, () otherwise."""


def _softplus_inverse(y: float) -> float:
    return float(math.log(math.expm1(y)))


class MLP(nn.Module):
    """Dense layers with ELU between them (and after the last one if `activate_final`)."""

    widths: Sequence[int]
    activate_final: bool = True

    @nn.compact
    def __call__(self, x: chex.Array) -> chex.Array:
        for i, w in enumerate(self.widths):
            x = nn.Dense(w, kernel_init=nn.initializers.lecun_normal())(x)
            if i < len(self.widths) - 1 or self.activate_final:
                x = nn.elu(x)
        return x


class ComponentDense(nn.Module):
    """C independent dense layers: x [..., in] (shared by all, `shared_input`) or [..., C, in] -> [..., C, out]."""

    num_components: int
    features: int
    shared_input: bool = False
    kernel_scale: float = 1.0

    @nn.compact
    def __call__(self, x: chex.Array) -> chex.Array:
        init = nn.initializers.variance_scaling(
            self.kernel_scale, "fan_in", "truncated_normal", in_axis=1, out_axis=2
        )
        kernel = self.param("kernel", init, (self.num_components, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.num_components, self.features))
        if self.shared_input:
            return jnp.einsum("...i,cio->...co", x, kernel) + bias
        chex.assert_axis_dimension(x, -2, self.num_components)
        return jnp.einsum("...ci,cio->...co", x, kernel) + bias


class GaussianHead(nn.Module):
    """Dense -> (tanh mean, softplus std) over A actions; works per component when given [..., C, h]."""

    action_size: int
    init_std: float
    min_std: float
    num_components: int | None = None

    @nn.compact
    def __call__(self, x: chex.Array) -> Gaussian:
        if self.num_components is None:
            out = nn.Dense(
                2 * self.action_size,
                kernel_init=nn.initializers.variance_scaling(0.01, "fan_in", "truncated_normal"),
            )(x)
        else:
            out = ComponentDense(self.num_components, 2 * self.action_size, kernel_scale=0.01)(x)
        mean_raw, std_raw = jnp.split(out, 2, axis=-1)
        offset = _softplus_inverse(self.init_std - self.min_std)
        return Gaussian(jnp.tanh(mean_raw), jax.nn.softplus(std_raw + offset) + self.min_std)


class HighLevel(nn.Module):
    """pi_HL(z | o): an MLP over the task's high-level groups, concatenated, -> Gaussian over z
    [..., D]. For tracking, o = (proprio, reference): the reference encoder of section 3. Image
    groups (`images`: their (offset, shape) in the concatenated input) go through a `ConvTorso`
    each first (the corridors' first-person view)."""

    widths: Sequence[int]
    latent_size: int
    init_std: float
    min_std: float
    images: tuple[tuple[int, tuple[int, int, int]], ...] = ()

    @nn.compact
    def __call__(self, x: chex.Array) -> Gaussian:
        if self.images:
            x = self._with_conv_features(x)
        h = MLP(self.widths)(x)
        out = nn.Dense(
            2 * self.latent_size,
            kernel_init=nn.initializers.variance_scaling(0.1, "fan_in", "truncated_normal"),
        )(h)
        mean, std_raw = jnp.split(out, 2, axis=-1)
        offset = _softplus_inverse(self.init_std - self.min_std)
        return Gaussian(mean, jax.nn.softplus(std_raw + offset) + self.min_std)

    def _with_conv_features(self, x: chex.Array) -> chex.Array:
        """x [..., size] with each image slice replaced by its conv features."""
        parts, at = [], 0
        for offset, shape in self.images:
            parts.append(x[..., at:offset])
            image = jnp.reshape(
                x[..., offset : offset + int(np.prod(shape))], (*x.shape[:-1], *shape)
            )
            parts.append(ConvTorso(self.widths[0])(image))
            at = offset + int(np.prod(shape))
        parts.append(x[..., at:])
        return jnp.concatenate(parts, axis=-1)


class LowLevelMLP(nn.Module):
    """pi_LL(a | s, z) as an MLP on (s, z)."""

    widths: Sequence[int]
    action_size: int
    init_std: float
    min_std: float

    @nn.compact
    def __call__(
        self, proprio: chex.Array, z: chex.Array, carry: Carry
    ) -> tuple[Distribution, Carry]:
        h = MLP(self.widths)(jnp.concatenate([proprio, z], axis=-1))
        return GaussianHead(self.action_size, self.init_std, self.min_std)(h), carry


class LowLevelLSTM(nn.Module):
    """pi_LL(a | s, z, h): Dense on (s, z), one LSTM layer of `lstm_size`, Gaussian head."""

    width: int
    lstm_size: int
    action_size: int
    init_std: float
    min_std: float

    @nn.compact
    def __call__(
        self, proprio: chex.Array, z: chex.Array, carry: Carry
    ) -> tuple[Distribution, Carry]:
        x = nn.elu(nn.Dense(self.width)(jnp.concatenate([proprio, z], axis=-1)))
        (c, h), y = nn.OptimizedLSTMCell(self.lstm_size)((carry[0], carry[1]), x)
        return GaussianHead(self.action_size, self.init_std, self.min_std)(y), (c, h)


class _ComponentTorso(nn.Module):
    """Shared torso on s, C one-hidden-layer component heads blind to z, and a weight net on (torso(s), z)."""

    torso_widths: Sequence[int]
    head_width: int
    weight_width: int
    num_components: int
    action_size: int
    init_std: float
    min_std: float

    @nn.compact
    def __call__(self, proprio: chex.Array, z: chex.Array) -> tuple[chex.Array, Gaussian]:
        feat = MLP(self.torso_widths)(proprio)
        hid = nn.elu(
            ComponentDense(self.num_components, self.head_width, shared_input=True)(feat)
        )  # [..., C, h]
        comps = GaussianHead(self.action_size, self.init_std, self.min_std, self.num_components)(
            hid
        )
        w = MLP((self.weight_width, self.num_components), activate_final=False)(
            jnp.concatenate([feat, z], axis=-1)
        )
        return w, comps


class LowLevelMixture(nn.Module):
    """pi_LL(a | s, z) = sum_i w_i(s, z) N(a | mu_i(s), s_i(s)) (eq. 2)."""

    torso_widths: Sequence[int]
    head_width: int
    weight_width: int
    num_components: int
    action_size: int
    init_std: float
    min_std: float

    @nn.compact
    def __call__(
        self, proprio: chex.Array, z: chex.Array, carry: Carry
    ) -> tuple[Distribution, Carry]:
        logits, comps = _ComponentTorso(
            self.torso_widths,
            self.head_width,
            self.weight_width,
            self.num_components,
            self.action_size,
            self.init_std,
            self.min_std,
        )(proprio, z)
        return Mixture(logits, comps.mean, comps.std), carry


class LowLevelProduct(nn.Module):
    """pi_LL(a | s, z) proportional to prod_i N(a | mu_i(s), s_i(s))^{w_i(s, z)} (eq. 3).

    Exponents w_i in [min_weight, 1] (a sigmoid, as in multiplicative compositional policies); each
    component is initialised with std `init_std * sqrt(C/2)` so the product starts near `init_std`.
    """

    torso_widths: Sequence[int]
    head_width: int
    weight_width: int
    num_components: int
    action_size: int
    init_std: float
    min_std: float
    min_weight: float

    @nn.compact
    def __call__(
        self, proprio: chex.Array, z: chex.Array, carry: Carry
    ) -> tuple[Distribution, Carry]:
        # With all w_i = 1/2 at init, precision = C / (2 s^2): scale s so the product std is init_std.
        comp_std = self.init_std * math.sqrt(self.num_components / 2.0)
        logits, comps = _ComponentTorso(
            self.torso_widths,
            self.head_width,
            self.weight_width,
            self.num_components,
            self.action_size,
            comp_std,
            self.min_std,
        )(proprio, z)
        w = self.min_weight + (1.0 - self.min_weight) * jax.nn.sigmoid(logits)
        return product_of_gaussians(w, comps.mean, comps.std), carry


class ValueNet(nn.Module):
    """V_k(s, s_ref, clip) for each reward term k: [..., in] -> [..., K]."""

    widths: Sequence[int]
    num_terms: int

    @nn.compact
    def __call__(self, x: chex.Array) -> chex.Array:
        return MLP((*self.widths, self.num_terms), activate_final=False)(x)
