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
    accumulators), as gym's NormalizeReward: the scale changes, the optimum does not.

    With `num_groups` > 1 the environments form that many equal, contiguous groups,
    each scaled by its own statistics (TCRL's source and unauthorized groups)."""

    returns: jax.Array  # [num_envs] running discounted return
    stats: RunningStats  # shape () for one group, (num_groups,) otherwise

    @staticmethod
    def create(num_envs: int, num_groups: int = 1) -> "RewardScaler":
        if num_groups < 1 or num_envs % num_groups:
            raise ValueError(f"{num_envs} environments cannot form {num_groups} equal "
                             "reward-scaling groups")
        return RewardScaler(jnp.zeros(num_envs),
                            RunningStats.create(() if num_groups == 1 else (num_groups,)))

    @property
    def num_groups(self) -> int:
        return self.stats.mean.size

    def update(self, rewards: jax.Array, dones: jax.Array, gamma: float) -> "RewardScaler":
        """Fold in rewards [T, num_envs] (dones end the accumulation after their step)."""

        def step(returns, inputs):
            reward, done = inputs
            returns = returns * gamma + reward
            return jnp.where(done, 0.0, returns), returns

        returns, seen = jax.lax.scan(step, self.returns, (rewards, dones))
        # [T, groups, envs per group] -> samples first, the group last (the stats' axis).
        by_group = jnp.moveaxis(seen.reshape(seen.shape[0], self.num_groups, -1), 1, -1)
        return RewardScaler(returns, self.stats.update(by_group))

    def scale(self, rewards: jax.Array, eps: float = 1e-8) -> jax.Array:
        """Rewards [..., num_envs], each env's divided by its group's std."""
        std = jnp.sqrt(self.stats.var + eps).reshape(-1)
        return rewards / jnp.repeat(std, rewards.shape[-1] // self.num_groups)
