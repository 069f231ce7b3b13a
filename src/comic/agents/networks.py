"""Networks of the CoMic agent (paper sections 3, 5.2 and 5.4; flax).

The policy is a high level, one per task, giving a Gaussian over the latent z, then one low level
over proprioception and z that every task shares. Each task's `obs_spec` says which observation
groups each network reads (`comic.tasks.types`); nothing here names a task.

- High level pi_HL(z | o): an MLP over the task's high-level groups to a diagonal Gaussian over z
  (size D); for tracking o = (s, s_ref), the reference encoder. Its KL to N(0, I), weighted by
  beta, is the regulariser of eq. 1 (see `vmpo.latent_kl_loss`).
- Low-level policy pi_LL(a | s, z), four kinds of similar parameter count:
  `mlp`, `lstm`, `mixture` (eq. 2) and `product` (eq. 3). The mixture and product have a torso on
  s shared by C components, one hidden layer per component head, components that do not see z, and
  weights computed from (torso(s), z).
- Value: one per task, one output per reward term (their sum is the value of the total reward;
  `value_heads='single'`: one output, for the total reward),
  fed the task's value groups (tracking: proprioception, reference, the clip id one-hot and the
  time in clip, section 5.2).

Observation groups arrive flattened to [..., size] (`flatten_obs`) and, by default, standardised
by running statistics (`ObsStats`, `normalize_obs`) that the learner updates and checkpoints; the
low level's groups share one set of statistics across tasks. Every module works on any leading
shape (`[B]` in the actor, `[T, B]` in the learner); the LSTM is stepped with `low_level_step` and
unrolled over `[T, B]` with `low_level_unroll`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from comic.agents.conv import image_layout
from comic.agents.distributions import Distribution, Gaussian
from comic.agents.modules import (
    Carry,
    HighLevel,
    LowLevelLSTM,
    LowLevelMixture,
    LowLevelMLP,
    LowLevelProduct,
    ValueNet,
    _softplus_inverse,
)
from comic.agents.spec import AgentSpec, Obs
from comic.errors import OptionError, require_finite
from comic.tasks.types import HIGH, VALUE

Architecture = Literal["mlp", "lstm", "mixture", "product"]
Preset = Literal["paper", "cpu"]
ValueHeads = Literal["per_term", "single"]
ARCHITECTURES: tuple[str, ...] = ("mlp", "lstm", "mixture", "product")
PRESET_WIDTH: dict[str, int] = {"paper": 1024, "cpu": 128}
"""Hidden width of every network for each size preset."""
MAX_WIDTH = 8192
"""The widest --width: eight times the paper's 1024 (a layer of it is 64M parameters, 256 MB)."""

Params = Any


@dataclass(frozen=True)
class NetworkConfig:
    """Architecture and sizes of the agent's networks."""

    architecture: Architecture = "mlp"
    """Low-level policy kind: 'mlp', 'lstm', 'mixture' (eq. 2) or 'product' (eq. 3)."""
    latent_size: int = 60
    """D, the size of the latent skill embedding z."""
    preset: Preset = "cpu"
    """Size preset: 'paper' (1024 wide) or 'cpu' (128 wide, for 2-core machines)."""
    width: int | None = None
    """Hidden width overriding the preset (tests use tiny widths); None takes the preset's."""
    num_components: int = 4
    """C, the number of mixture components or product factors."""
    init_action_std: float = 0.3
    """Action standard deviation at initialisation."""
    min_action_std: float = 0.01
    """Floor on the action standard deviation."""
    init_latent_std: float = 0.5
    """Standard deviation of the encoder's z at initialisation."""
    min_latent_std: float = 1e-3
    """Floor on the encoder's standard deviation."""
    min_product_weight: float = 0.01
    """Floor on each product exponent w_i in (min, 1], so the product precision stays positive."""
    value_heads: ValueHeads = "per_term"
    """'per_term': one value head per reward term, their sum the value of the total reward (section
    5.2); 'single': one head for the total reward (figure 5's comparison)."""
    normalize_observations: bool = True
    """Standardise the groups the task marks `normalize` (tracking: 'proprio' and 'reference') by
    running mean and variance (`ObsStats`)."""

    def __post_init__(self) -> None:
        require_finite(self)
        if self.architecture not in ARCHITECTURES:
            raise OptionError("architecture", self.architecture, f"must be one of {ARCHITECTURES}")
        if self.value_heads not in ("per_term", "single"):
            raise OptionError("value_heads", self.value_heads, "must be 'per_term' or 'single'")
        if self.preset not in PRESET_WIDTH:
            raise OptionError("preset", self.preset, f"must be one of {tuple(PRESET_WIDTH)}")
        if self.latent_size < 1:
            raise OptionError("latent_size", self.latent_size, "must be >= 1")
        if self.width is not None and not 4 <= self.width <= MAX_WIDTH:
            raise OptionError("width", self.width, f"must be 4..{MAX_WIDTH}")
        if self.num_components < 1:
            raise OptionError("num_components", self.num_components, "must be >= 1")
        for name in ("init_action_std", "min_action_std", "init_latent_std", "min_latent_std"):
            if not getattr(self, name) > 0:
                raise OptionError(name, getattr(self, name), "must be > 0")
        if (
            self.init_action_std <= self.min_action_std
            or self.init_latent_std <= self.min_latent_std
        ):
            raise ValueError("initial standard deviations must exceed their floors")
        if not 0 < self.min_product_weight < 1:
            raise OptionError("min_product_weight", self.min_product_weight, "must be in (0, 1)")

    @property
    def hidden(self) -> int:
        """The hidden width in use."""
        return self.width if self.width is not None else PRESET_WIDTH[self.preset]


def _dense_params(sizes: Sequence[int]) -> int:
    return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:], strict=True))


@dataclass(frozen=True)
class Networks:
    """The agent's modules, built by `make_networks`, with pure apply functions.

    Parameters: {'high_level': {task: ...}, 'low_level': ..., 'value': {task: ...}}: a high level
    and a value per task of the batch, one low level that all tasks share."""

    config: NetworkConfig
    spec: AgentSpec
    high_level: HighLevel
    low_level: nn.Module
    value_nets: dict[str, ValueNet]
    lstm_size: int = 0
    """Hidden size of the LSTM (0 for feed-forward low levels)."""
    widths: dict[str, int] = field(default_factory=dict)
    """The chosen widths of the parts that were sized to match the MLP's parameter count."""

    # -- parameters ------------------------------------------------------------------------------
    def init(self, key: chex.PRNGKey) -> Params:
        """Fresh parameters {'high_level': {task}, 'low_level', 'value': {task}}."""
        spec, d = self.spec, self.config.latent_size
        k1, k2, k3 = jax.random.split(key, 3)
        n = len(spec.tasks)
        k_high = [k1] if n == 1 else list(jax.random.split(k1, n))
        k_value = [k3] if n == 1 else list(jax.random.split(k3, n))
        low = jnp.zeros((1, spec.low_size))
        return {
            "high_level": {
                t.name: self.high(t.name).init(k, jnp.zeros((1, t.size(HIGH))))["params"]
                for t, k in zip(spec.tasks, k_high, strict=True)
            },
            "low_level": self.low_level.init(k2, low, jnp.zeros((1, d)), self.initial_carry(1))[
                "params"
            ],
            "value": {
                t.name: self.value_nets[t.name].init(k, jnp.zeros((1, t.size(VALUE))))["params"]
                for t, k in zip(spec.tasks, k_value, strict=True)
            },
        }

    def high(self, task: str) -> HighLevel:
        """The high-level module of `task` (with conv torsos where it observes images)."""
        images = image_layout(self.spec.task(task))
        return self.high_level.clone(images=images) if images else self.high_level

    def initial_carry(self, batch: int) -> Carry:
        """Zero recurrent state for `batch` environments: ((c, h) [B, H]) for the LSTM, else ()."""
        if self.lstm_size == 0:
            return ()
        z = jnp.zeros((batch, self.lstm_size), jnp.float32)
        return (z, z)

    # -- apply -----------------------------------------------------------------------------------
    def inputs(self, task: str, role: str, obs: Obs) -> chex.Array:
        """The groups of `task` that `role` reads, concatenated: obs [..., *] -> [..., size]."""
        spec = self.spec.task(task)
        groups = dict(spec.groups)
        names = spec.of_role(role)
        lead = obs[names[0]].shape[: obs[names[0]].ndim - 1]
        parts = []
        for g in names:
            x = obs[g]
            if groups[g].onehot:
                parts.append(
                    jax.nn.one_hot(jnp.reshape(x, lead).astype(jnp.int32), groups[g].onehot)
                )
            else:
                parts.append(jnp.reshape(x, (*lead, groups[g].size)).astype(jnp.float32))
        return parts[0] if len(parts) == 1 else jnp.concatenate(parts, axis=-1)

    def encode(self, params: Params, task: str, obs: Obs) -> Gaussian:
        """pi_HL(z | o) of `task` for obs [..., *] -> Gaussian [..., D]."""
        return self.high(task).apply(  # type: ignore[return-value]
            {"params": params["high_level"][task]}, self.inputs(task, HIGH, obs)
        )

    def low_level_step(
        self, params: Params, proprio: chex.Array, z: chex.Array, carry: Carry
    ) -> tuple[Distribution, Carry]:
        """One step of pi_LL: proprio [..., S], z [..., D], carry -> (action distribution [..., A], carry)."""
        return self.low_level.apply(  # type: ignore[return-value]
            {"params": params["low_level"]}, proprio, z, carry
        )

    def low_level_unroll(
        self, params: Params, proprio: chex.Array, z: chex.Array, first: chex.Array, carry: Carry
    ) -> Distribution:
        """pi_LL over a trajectory: proprio [T, B, S], z [T, B, D], first [T, B] (episode starts, where
        the recurrent state resets to zero), carry at t=0 [B, H] -> distribution [T, B, A]."""
        if self.lstm_size == 0:
            return self.low_level_step(params, proprio, z, ())[0]

        def body(
            c: Carry, xs: tuple[chex.Array, chex.Array, chex.Array]
        ) -> tuple[Carry, Distribution]:
            p_t, z_t, first_t = xs
            c = reset_carry(c, first_t)
            dist, c = self.low_level_step(params, p_t, z_t, c)
            return c, dist

        _, dists = jax.lax.scan(body, carry, (proprio, z, first))
        return dists

    def value(self, params: Params, task: str, obs: Obs) -> chex.Array:
        """Per-term values of `task` [..., K]; their sum over K is the value of the total reward."""
        return self.value_nets[task].apply(
            {"params": params["value"][task]}, self.inputs(task, VALUE, obs)
        )


def reset_carry(carry: Carry, first: chex.Array) -> Carry:
    """Zero the recurrent state of environments whose episode starts: first [B] (bool or 0/1)."""
    keep = 1.0 - jnp.asarray(first, jnp.float32)
    return tuple(c * keep[..., None] for c in carry)


def _solve_width(count: Callable[[int], int], target: int, lo: int = 4, hi: int = 8192) -> int:
    """The width in [lo, hi] whose parameter count is closest to target (count increases with width)."""
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if count(mid) <= target:
            lo = mid
        else:
            hi = mid
    return lo if abs(count(lo) - target) <= abs(count(hi) - target) else hi


def make_networks(config: NetworkConfig, spec: AgentSpec) -> Networks:
    """Build the modules; the LSTM size and the component head width are chosen so the low level
    has about as many parameters as the MLP low level of the same preset."""
    w, s, d, a, c = (
        config.hidden,
        spec.low_size,
        config.latent_size,
        spec.action_size,
        config.num_components,
    )
    high = HighLevel((w, w), d, config.init_latent_std, config.min_latent_std)
    heads = {
        t.name: len(t.reward_terms) if config.value_heads == "per_term" else 1 for t in spec.tasks
    }
    values = {t.name: ValueNet((w, w), heads[t.name]) for t in spec.tasks}
    mlp_widths = (w, w, w)
    target = _dense_params((s + d, *mlp_widths, 2 * a))
    std, min_std = config.init_action_std, config.min_action_std
    lstm_size, widths = 0, {}
    low: nn.Module
    if config.architecture == "mlp":
        low = LowLevelMLP(mlp_widths, a, std, min_std)
    elif config.architecture == "lstm":

        def lstm_count(h: int) -> int:
            return _dense_params((s + d, w)) + 4 * (w * h + h * h + h) + _dense_params((h, 2 * a))

        lstm_size = _solve_width(lstm_count, target)
        widths = {"lstm_size": lstm_size}
        low = LowLevelLSTM(w, lstm_size, a, std, min_std)
    else:
        torso, ww = (w, w), max(8, w // 2)
        fixed = _dense_params((s, *torso)) + _dense_params((w + d, ww, c))

        def comp_count(h: int) -> int:
            return fixed + c * _dense_params((w, h, 2 * a))

        head = _solve_width(comp_count, target)
        widths = {"component_head": head, "weight_hidden": ww}
        if config.architecture == "mixture":
            low = LowLevelMixture(torso, head, ww, c, a, std, min_std)
        else:
            low = LowLevelProduct(torso, head, ww, c, a, std, min_std, config.min_product_weight)
    return Networks(config, spec, high, low, values, lstm_size, widths)


def with_action_std(params: Params, config: NetworkConfig, std: float) -> Params:
    """`params` with the low level's action std `std` in every state and component: the std half
    of each action head's output layer given zero weights and the bias that softplus(bias +
    offset) + min_action_std = std; the mean untouched (except a product's, which weighs its
    factors by their stds)."""
    offset = _softplus_inverse(config.init_action_std - config.min_action_std)
    bias = _softplus_inverse(std - config.min_action_std) - offset
    return with_constant_head_half(params, "std", bias)


def with_constant_head_half(params: Params, half: Literal["mean", "std"], bias: float) -> Params:
    """`params` with one half ('mean' or 'std') of each low-level action head's output layer
    (`GaussianHead`, the last axis [mean | std]) given zero weights and the bias `bias`, so that
    half of the head's output is the same in every state; the other half untouched."""

    def reset(tree: Any, in_head: bool = False) -> Any:
        if not isinstance(tree, dict):
            return tree
        if in_head and set(tree) == {"kernel", "bias"}:
            a = tree["bias"].shape[-1] // 2
            part = slice(a, None) if half == "std" else slice(None, a)
            return {
                "kernel": jnp.asarray(tree["kernel"]).at[..., part].set(0.0),
                "bias": jnp.asarray(tree["bias"]).at[..., part].set(bias),
            }
        return {k: reset(v, in_head or k.startswith("GaussianHead")) for k, v in tree.items()}

    return {**params, "low_level": reset(params["low_level"])}


def param_counts(params: Params) -> dict[str, int]:
    """Number of parameters of each network and in total: {'high_level', 'low_level', 'value',
    'total'} (high levels and values summed over tasks)."""
    counts = {
        k: int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(v)))
        for k, v in params.items()
    }
    counts["total"] = sum(counts.values())
    return counts
