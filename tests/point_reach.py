"""A tiny pure-JAX task with the BatchedEnv interface, for fast loop and learning tests.

A point on a line moves by 0.1·clip(action) per step toward a random target;
reward is minus the squared distance after the move; episodes are truncated after
`episode_length` steps (no termination). It compiles in about a second on a CPU.
"""

import jax
import jax.numpy as jnp
from flax import struct

from tcrl_jax.envs.batched import Transition


@struct.dataclass
class PointState:
    x: jax.Array
    target: jax.Array
    steps: jax.Array
    episode_return: jax.Array

    @property
    def obs(self):
        return jnp.stack([self.x, self.target], -1)


@struct.dataclass
class PointReach:
    num_envs: int = struct.field(pytree_node=False)
    episode_length: int = struct.field(pytree_node=False, default=20)
    observation_size: int = struct.field(pytree_node=False, default=2)
    action_size: int = struct.field(pytree_node=False, default=1)

    def reset(self, key):
        x, target = jax.random.uniform(key, (2, self.num_envs), minval=-1, maxval=1)
        zeros = jnp.zeros(self.num_envs)
        return PointState(x, target, zeros.astype(jnp.int32), zeros)

    def step(self, state, action, reset_state):
        """One step of every environment; those whose episode ends continue from
        `reset_state`."""
        x = state.x + 0.1 * jnp.clip(action[:, 0], -1, 1)
        reward = -((x - state.target) ** 2)
        steps = state.steps + 1
        truncated = steps >= self.episode_length
        nxt = PointState(x, state.target, steps, state.episode_return + reward)
        tr = Transition(obs=state.obs, action=action, reward=reward, next_obs=nxt.obs,
                        terminated=jnp.zeros_like(truncated), truncated=truncated,
                        episode_return=nxt.episode_return, episode_length=steps,
                        domain_index=jnp.zeros_like(steps))
        return jax.tree.map(lambda a, b: jnp.where(truncated, a, b), reset_state, nxt), tr

    @staticmethod
    def step_keys(key, num_steps):
        reset_key, key = jax.random.split(key)
        return reset_key, jax.random.split(key, num_steps)

    def policy_steps(self, key, policy, num_steps):
        reset_key, step_keys = self.step_keys(key, num_steps)
        fresh = self.reset(reset_key)
        return lambda state, k: self.step(state, policy(state.obs, k), fresh), step_keys

    def rollout(self, state, key, policy, num_steps):
        step, step_keys = self.policy_steps(key, policy, num_steps)
        return jax.lax.scan(step, state, step_keys)

    def joined(self, other):
        return self.replace(num_envs=self.num_envs + other.num_envs)

    def tiled(self, copies):
        return self.replace(num_envs=self.num_envs * copies)
