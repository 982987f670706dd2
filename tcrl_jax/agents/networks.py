"""Actor (feature net + Gaussian mean head, state-independent log-std) and critic.

The actor's feature net output z is the feature the TCRL MMD term compares
between domains (paper Eq. 3, D.1): two tanh layers, then a linear mean head.
Orthogonal initialization as in Tianshou's MuJoCo PPO: gain sqrt(2) for hidden
layers, 0.01 for the last policy layer, 1 for the value head.
"""

from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


def check_hidden(key: str, hidden: Sequence[int]) -> None:
    """Hidden layer widths, as `key` gives them: at least one layer of at least one unit."""
    if not hidden or min(hidden) < 1:
        raise ValueError(f"{key}={','.join(map(str, hidden)) or '(empty)'}: expected one or "
                         "more layer widths >= 1, such as 64,64")


def _dense(features: int, gain: float) -> nn.Dense:
    return nn.Dense(features, kernel_init=nn.initializers.orthogonal(gain),
                    bias_init=nn.initializers.zeros)


class FeatureNet(nn.Module):
    hidden: Sequence[int] = (64, 64)

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = obs
        for width in self.hidden:
            x = jnp.tanh(_dense(width, math.sqrt(2))(x))
        return x


class Actor(nn.Module):
    """Returns (mean, log_std, z) of a diagonal Gaussian policy."""

    action_size: int
    hidden: Sequence[int] = (64, 64)
    init_log_std: float = -0.5

    @nn.compact
    def __call__(self, obs: jax.Array, head_only_rows: jax.Array | None = None):
        """`head_only_rows` (bool, one per row): those rows' features reach the mean head
        without their gradient, so a loss on them moves the head and the log-std, not
        the feature net (`tcrl.reverse_through_features`); the outputs are unchanged."""
        z = FeatureNet(self.hidden, name="features")(obs)
        head_input = (z if head_only_rows is None else
                      jnp.where(head_only_rows[:, None], jax.lax.stop_gradient(z), z))
        mean = _dense(self.action_size, 0.01)(head_input)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std),
                             (self.action_size,))
        return mean, jnp.broadcast_to(log_std, mean.shape), z


class Critic(nn.Module):
    hidden: Sequence[int] = (64, 64)

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return _dense(1, 1.0)(FeatureNet(self.hidden)(obs))[..., 0]


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    z = (action - mean) / jnp.exp(log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi), axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    return jnp.sum(log_std + 0.5 * math.log(2 * math.pi * math.e), axis=-1)
