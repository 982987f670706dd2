"""A vmapped, auto-resetting environment over a batch of domains.

Each environment runs one domain of a `DomainBatch`, chosen by `domain_index`.
One `jax.vmap` steps all of them; the brax environment's observation, reward and
termination are used unchanged, with its model swapped for each environment's
(the pattern of brax's own domain-randomization wrapper). Episodes end by
termination (the robot fell) or truncation (the time limit), kept apart so that
learners bootstrap through truncation.
"""

from __future__ import annotations

import contextlib
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from tcrl_jax.envs import physics, registry
from tcrl_jax.envs.domains import Domain


@struct.dataclass
class EnvState:
    physics: object  # brax State of every environment
    steps: jax.Array  # [num_envs] steps since the episode began
    episode_return: jax.Array  # [num_envs] return so far this episode

    @property
    def obs(self) -> jax.Array:
        return self.physics.obs


@struct.dataclass
class Transition:
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array  # the observation the step reached, before any reset
    terminated: jax.Array  # episode ended by the task (no bootstrap)
    truncated: jax.Array  # episode ended by the time limit (bootstrap from next_obs)
    episode_return: jax.Array  # return including this step (complete where done)
    episode_length: jax.Array
    domain_index: jax.Array

    @property
    def done(self) -> jax.Array:
        return self.terminated | self.truncated


Policy = Callable[[jax.Array, jax.Array], jax.Array]  # (obs, key) -> action


@contextlib.contextmanager
def _using_model(env, model):
    original = env.sys
    env.sys = model
    try:
        yield env
    finally:
        env.sys = original


@struct.dataclass
class BatchedEnv:
    """`num_envs` environments of one robot, environment i running domain
    `domain_index[i]` of `batch`. A pytree: it can be passed through `jit`/`vmap`."""

    batch: physics.DomainBatch
    domain_index: jax.Array  # [num_envs] int32
    episode_length: int = struct.field(pytree_node=False)
    # The solver's line-search iterations in every domain; 0: the brax environment's own
    # (EnvConfig.line_search_iterations).
    line_search_iterations: int = struct.field(pytree_node=False, default=0)

    @property
    def robot(self) -> str:
        return self.batch.robot

    @property
    def num_envs(self) -> int:
        return self.domain_index.shape[0]

    @property
    def observation_size(self) -> int:
        return registry.env_sizes(self.robot)[0]

    @property
    def action_size(self) -> int:
        return registry.env_sizes(self.robot)[1]

    def domain_model(self, domain):
        """The model environment `domain` (an index, or a traced one) steps."""
        return registry.with_line_search(self.batch.domain_model(domain),
                                         self.line_search_iterations)

    def _run(self, method: str, domain, *args):
        env = registry.make_brax_env(self.robot)
        with _using_model(env, self.domain_model(domain)) as env_in_domain:
            return getattr(env_in_domain, method)(*args)

    def reset(self, key: jax.Array) -> EnvState:
        return self.reset_from_keys(jax.random.split(key, self.num_envs))

    def reset_from_keys(self, keys: jax.Array) -> EnvState:
        """Reset environment i with `keys[i]`."""
        state = jax.vmap(lambda d, k: self._run("reset", d, k))(self.domain_index, keys)
        zeros = jnp.zeros(self.num_envs)
        return EnvState(state, zeros.astype(jnp.int32), zeros)

    def step(self, state: EnvState, action: jax.Array,
             reset_state: EnvState) -> tuple[EnvState, Transition]:
        """One step of every environment; those whose episode ends continue from
        `reset_state` (same batch layout)."""
        nxt = jax.vmap(lambda d, s, a: self._run("step", d, s, a))(
            self.domain_index, state.physics, action)
        steps = state.steps + 1
        episode_return = state.episode_return + nxt.reward
        terminated = nxt.done > 0
        truncated = (steps >= self.episode_length) & ~terminated
        transition = Transition(
            obs=state.obs, action=action, reward=nxt.reward, next_obs=nxt.obs,
            terminated=terminated, truncated=truncated, episode_return=episode_return,
            episode_length=steps, domain_index=self.domain_index)
        stepped = EnvState(nxt, steps, episode_return)
        done = transition.done

        def pick(reset_leaf, stepped_leaf):
            mask = done.reshape(done.shape + (1,) * (stepped_leaf.ndim - 1))
            return jnp.where(mask, reset_leaf, stepped_leaf)

        return jax.tree.map(pick, reset_state, stepped), transition

    def policy_steps(self, key: jax.Array, policy: Policy, num_steps: int):
        """`(step, step_keys)`: one step of `policy` as `step(state, step_key) ->
        (state, transition)`, and the `num_steps` keys `rollout` scans it over (an
        evaluation loop that stops early steps through the same keys).

        Fresh initial states are drawn once per rollout (one reset per environment,
        not per step); an environment that ends two episodes within one rollout
        restarts the second time from the same draw.
        """
        reset_key, step_keys = self.step_keys(key, num_steps)
        reset_state = self.reset(reset_key)

        def step(state, step_key):
            return self.step(state, policy(state.obs, step_key), reset_state)

        return step, step_keys

    @staticmethod
    def step_keys(key: jax.Array, num_steps: int) -> tuple[jax.Array, jax.Array]:
        """(the key of the rollout's reset states, its `num_steps` step keys) from `key`."""
        reset_key, key = jax.random.split(key)
        return reset_key, jax.random.split(key, num_steps)

    def rollout(self, state: EnvState, key: jax.Array, policy: Policy,
                num_steps: int) -> tuple[EnvState, Transition]:
        """`num_steps` steps as one `lax.scan`; transitions are [num_steps, num_envs]."""
        step, step_keys = self.policy_steps(key, policy, num_steps)
        return jax.lax.scan(step, state, step_keys)

    def joined(self, other: "BatchedEnv") -> "BatchedEnv":
        """This batch's environments, then `other`'s (one robot, episode length and
        solver setting), as one batch: one vmapped step advances both."""
        for field in ("episode_length", "line_search_iterations"):
            if getattr(self, field) != getattr(other, field):
                raise ValueError(f"{field} {getattr(self, field)} and {getattr(other, field)} "
                                 "cannot share a batch")
        index = jnp.concatenate([self.domain_index,
                                 other.domain_index + self.batch.num_domains])
        return self.replace(batch=physics.concat_batches(self.batch, other.batch),
                            domain_index=index)

    def tiled(self, copies: int) -> "BatchedEnv":
        """These environments repeated `copies` times, in one batch."""
        return self.replace(domain_index=jnp.tile(self.domain_index, copies))


def make_env(domains: Sequence[Domain], envs_per_domain: Sequence[int] | int = 1,
             episode_length: int | None = None,
             line_search_iterations: int = 0) -> BatchedEnv:
    """Environments over `domains`, `envs_per_domain` of each (in order), whose solver
    runs `line_search_iterations` line-search steps (0: the brax environment's own)."""
    counts = ([envs_per_domain] * len(domains) if isinstance(envs_per_domain, int)
              else list(envs_per_domain))
    if len(counts) != len(domains) or any(c < 1 for c in counts):
        raise ValueError(f"envs_per_domain={envs_per_domain!r} must be a positive int or one "
                         f"positive count per domain ({len(domains)} domains)")
    batch = physics.build_batch(domains)
    index = np.repeat(np.arange(len(domains)), counts).astype(np.int32)
    length = episode_length or registry.get_robot(batch.robot).episode_length
    if length < 1:
        raise ValueError(f"episode_length={length} must be >= 1")
    registry.check_line_search_iterations(line_search_iterations)
    return BatchedEnv(batch, jnp.asarray(index), int(length), int(line_search_iterations))


def make_mixed_env(source: Domain, unauthorized: Sequence[Domain], num_source_envs: int = 32,
                   envs_per_unauthorized_domain: int = 4, episode_length: int | None = None,
                   line_search_iterations: int = 0) -> BatchedEnv:
    """The paper's collection batch (D.3): `num_source_envs` source environments,
    then `envs_per_unauthorized_domain` environments of each unauthorized domain.
    Domain index 0 is the source."""
    return make_env([source, *unauthorized],
                    [num_source_envs] + [envs_per_unauthorized_domain] * len(unauthorized),
                    episode_length, line_search_iterations)
