"""Policy evaluation: one full episode per environment, deterministic and stochastic.

The first half of the environments act deterministically (the policy's mean, or the
greedy action), the second half stochastically, in one rollout of `episode_length` steps (MJX at small batch is
latency-bound, so two half-size rollouts would cost twice one). Each environment's
first episode is the one counted.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


EVAL_KEYS = ("eval_return_deterministic", "eval_return_stochastic",
             "eval_length_deterministic", "eval_length_stochastic")


def first_episode(transitions) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(return, length, finished) of each environment's first episode in [T, N] transitions."""
    done = transitions.done
    first = jnp.argmax(done, axis=0)
    columns = jnp.arange(done.shape[1])
    return (transitions.episode_return[first, columns],
            transitions.episode_length[first, columns], done.any(axis=0))


def evaluate(env, deterministic, stochastic, key: jax.Array) -> dict[str, jax.Array]:
    """Mean first-episode return and length over `env`'s environments: the first half
    act with `deterministic(obs, key)`, the second half with `stochastic(obs, key)`
    (a policy's mean and its samples, or greedy and ε-greedy). `env.num_envs` must be
    even."""
    half = env.num_envs // 2
    first_half = jnp.arange(env.num_envs) < half

    def act(obs, step_key):
        chosen, sampled = deterministic(obs, step_key), stochastic(obs, step_key)
        mask = first_half.reshape((-1,) + (1,) * (chosen.ndim - 1))
        return jnp.where(mask, chosen, sampled)

    reset_key, rollout_key = jax.random.split(key)
    _, transitions = env.rollout(env.reset(reset_key), rollout_key, act, env.episode_length)
    returns, lengths, _ = first_episode(transitions)
    return {"eval_return_deterministic": returns[:half].mean(),
            "eval_return_stochastic": returns[half:].mean(),
            "eval_length_deterministic": lengths[:half].mean(),
            "eval_length_stochastic": lengths[half:].mean(),
            "eval_returns": returns}
