"""Running statistics for observation normalization and reward scaling."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class RunningStats:
    """Mean and variance of everything seen so far (Chan et al.'s parallel update)."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @staticmethod
    def create(shape: tuple[int, ...] = ()) -> "RunningStats":
        # A tiny prior count keeps the first update well defined (as gym/SB3 do).
        return RunningStats(jnp.zeros(shape), jnp.ones(shape), jnp.asarray(1e-4, jnp.float32))

    def update(self, batch: jax.Array) -> "RunningStats":
        """Fold in `batch`, whose leading axes are samples (all but the stat shape)."""
        batch = batch.reshape((-1, *self.mean.shape))
        n = batch.shape[0]
        batch_mean, batch_var = batch.mean(0), batch.var(0)
        total = self.count + n
        delta = batch_mean - self.mean
        mean = self.mean + delta * n / total
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        return RunningStats(mean, m2 / total, total)

    def normalize(self, x: jax.Array, clip: float = 10.0, eps: float = 1e-8) -> jax.Array:
        return jnp.clip((x - self.mean) / jnp.sqrt(self.var + eps), -clip, clip)


@struct.dataclass
class RewardScaler:
    """Divides rewards by the running std of the discounted return (per env
    accumulators), as gym's NormalizeReward: the scale changes, the optimum does not."""

    returns: jax.Array  # [num_envs] running discounted return
    stats: RunningStats

    @staticmethod
    def create(num_envs: int) -> "RewardScaler":
        return RewardScaler(jnp.zeros(num_envs), RunningStats.create())

    def update(self, rewards: jax.Array, dones: jax.Array, gamma: float) -> "RewardScaler":
        """Fold in rewards [T, num_envs] (dones end the accumulation after their step)."""

        def step(returns, inputs):
            reward, done = inputs
            returns = returns * gamma + reward
            return jnp.where(done, 0.0, returns), returns

        returns, seen = jax.lax.scan(step, self.returns, (rewards, dones))
        return RewardScaler(returns, self.stats.update(seen))

    def scale(self, rewards: jax.Array, eps: float = 1e-8) -> jax.Array:
        return rewards / jnp.sqrt(self.stats.var + eps)
