"""Pure-functional DQN on any batched environment with discrete actions.

One `step(env, state)` = every environment acts ε-greedily once, the transitions go
into a replay buffer held in JAX arrays, and (after `learning_starts` env steps) one
gradient step on the TD loss of a uniformly sampled minibatch; the target network
is copied every `target_update_every` gradient steps. The Q-network's hidden layers
are the feature net whose output z the TCRL MMD term compares.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from tcrl_jax.agents.networks import FeatureNet, _dense, check_hidden
from tcrl_jax.agents.ppo import episode_metrics
from tcrl_jax.agents.trainer import Trainer


@dataclasses.dataclass
class DQNConfig:
    """Defaults: the maze of Section 5.2 (measured there, docs/method.md): 16 mazes x
    3,000 steps; γ=0.9 and a target copy every 25 updates so that values learned for
    a goal that a fine-tune removes fade within its budget."""

    total_env_steps: int = 48_000
    buffer_size: int = 20_000
    batch_size: int = 64
    learning_rate: float = 3e-4
    gamma: float = 0.9
    learning_starts: int = 500  # env steps before the first update
    target_update_every: int = 25  # gradient steps
    epsilon_start: float = 1.0
    epsilon_end: float = 0.05
    epsilon_fraction: float = 0.4  # of total_env_steps, linear decay
    max_grad_norm: float = 10.0
    hidden: tuple[int, ...] = (64, 64)

    def validate(self) -> None:
        for key in ("total_env_steps", "buffer_size", "batch_size", "target_update_every"):
            if getattr(self, key) < 1:
                raise ValueError(f"dqn.{key}={getattr(self, key)} must be >= 1")
        if not self.learning_rate > 0 or self.learning_starts < 0:
            raise ValueError(f"dqn.learning_rate={self.learning_rate} must be > 0 and "
                             f"dqn.learning_starts={self.learning_starts} >= 0")
        if not 0 <= self.gamma <= 1:
            raise ValueError(f"dqn.gamma={self.gamma} must be in [0, 1]")
        for key in ("epsilon_start", "epsilon_end", "epsilon_fraction"):
            if not 0 <= getattr(self, key) <= 1:
                raise ValueError(f"dqn.{key}={getattr(self, key)} must be in [0, 1]")
        check_hidden("dqn.hidden", self.hidden)


class QNetwork(nn.Module):
    """Returns (Q-values [.., actions], features z)."""

    num_actions: int
    hidden: tuple[int, ...] = (64, 64)

    @nn.compact
    def __call__(self, obs: jax.Array):
        z = FeatureNet(self.hidden, name="features")(obs)
        return _dense(self.num_actions, 1.0)(z), z


@struct.dataclass
class Replay:
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
    position: jax.Array  # next slot to write
    size: jax.Array

    @staticmethod
    def create(capacity: int, observation_size: int) -> "Replay":
        zeros = jnp.zeros(capacity)
        return Replay(jnp.zeros((capacity, observation_size)), zeros.astype(jnp.int32), zeros,
                      jnp.zeros((capacity, observation_size)), zeros,
                      jnp.asarray(0, jnp.int32), jnp.asarray(0, jnp.int32))

    def add(self, obs, action, reward, next_obs, terminated) -> "Replay":
        """Write a batch [n, ...] at the ring position (n ≤ capacity)."""
        capacity, n = self.obs.shape[0], obs.shape[0]
        slots = (self.position + jnp.arange(n)) % capacity
        return Replay(self.obs.at[slots].set(obs), self.action.at[slots].set(action),
                      self.reward.at[slots].set(reward), self.next_obs.at[slots].set(next_obs),
                      self.terminated.at[slots].set(terminated.astype(jnp.float32)),
                      (self.position + n) % capacity, jnp.minimum(self.size + n, capacity))

    def sample(self, key: jax.Array, batch_size: int) -> dict:
        index = jax.random.randint(key, (batch_size,), 0, jnp.maximum(self.size, 1))
        return {"obs": self.obs[index], "action": self.action[index],
                "reward": self.reward[index], "next_obs": self.next_obs[index],
                "terminated": self.terminated[index]}


@struct.dataclass
class DQNState:
    params: dict
    target_params: dict
    opt_state: optax.OptState
    replay: Replay
    env_state: object
    key: jax.Array
    env_steps: jax.Array
    updates: jax.Array
    collects: jax.Array  # calls of `step`: one transition from every environment each

    def policy(self) -> dict:
        """What a checkpoint's `policy` item holds."""
        return {"params": self.params}

    def with_episodes_of(self, fresh: "DQNState") -> "DQNState":
        """This state with `fresh`'s environments (see `PPOState.with_episodes_of`)."""
        return self.replace(env_state=fresh.env_state)


def td_loss(q_network, params, target_params, batch: dict, gamma: float):
    """Mean squared TD error against the target network's max (Eq. 6's J); (loss, z)."""
    q, z = q_network.apply(params, batch["obs"])
    q_taken = jnp.take_along_axis(q, batch["action"][:, None], axis=1)[:, 0]
    next_q, _ = q_network.apply(target_params, batch["next_obs"])
    target = batch["reward"] + gamma * (1 - batch["terminated"]) * next_q.max(-1)
    return jnp.mean((q_taken - jax.lax.stop_gradient(target)) ** 2), z


class DQN(Trainer):
    def __init__(self, config: DQNConfig, observation_size: int, num_actions: int,
                 num_envs: int):
        config.validate()
        if config.buffer_size < num_envs:
            raise ValueError(f"dqn.buffer_size={config.buffer_size} must be >= the number of "
                             f"environments ({num_envs})")
        self.config, self.num_envs = config, num_envs
        self.observation_size, self.num_actions = observation_size, num_actions
        self.q_network = QNetwork(num_actions, tuple(config.hidden))
        self.optimizer = optax.chain(optax.clip_by_global_norm(config.max_grad_norm),
                                     optax.adam(config.learning_rate))

    def _key(self):
        return (dataclasses.astuple(self.config), self.observation_size, self.num_actions,
                self.num_envs)

    def evaluation_key(self):
        return (self.observation_size, self.num_actions, tuple(self.config.hidden),
                self.config.epsilon_end)

    def init_policy(self, key: jax.Array) -> dict:
        """Fresh `{"params"}` of the Q-network."""
        return {"params": self.q_network.init(key, jnp.zeros((1, self.observation_size)))}

    def init(self, env, key: jax.Array, policy: dict | None = None) -> DQNState:
        """A fresh state (empty replay, ε at its start); `policy` (from `init_policy`
        or a checkpoint) sets the starting Q-network, as for a fine-tune."""
        net_key, env_key, key = jax.random.split(key, 3)
        params = (self.init_policy(net_key) if policy is None else policy)["params"]
        zero = jnp.asarray(0, jnp.int32)
        return DQNState(params, params, self.optimizer.init(params),
                        Replay.create(self.config.buffer_size, self.observation_size),
                        env.reset(env_key), key, zero, zero, zero)

    def epsilon(self, env_steps: jax.Array) -> jax.Array:
        config = self.config
        span = max(1.0, config.epsilon_fraction * config.total_env_steps)
        fraction = jnp.clip(env_steps / span, 0.0, 1.0)
        return config.epsilon_start + fraction * (config.epsilon_end - config.epsilon_start)

    def greedy(self, params):
        """(obs, key) -> the greedy action."""
        return lambda obs, key: jnp.argmax(self.q_network.apply(params, obs)[0], axis=-1)

    def epsilon_greedy(self, params, epsilon: float | jax.Array):
        """(obs, key) -> the greedy action, or with probability `epsilon` a uniform one."""

        def act(obs, key):
            explore_key, action_key = jax.random.split(key)
            random_action = jax.random.randint(action_key, (obs.shape[0],), 0,
                                               self.num_actions)
            explore = jax.random.uniform(explore_key, (obs.shape[0],)) < epsilon
            return jnp.where(explore, random_action, self.greedy(params)(obs, key))

        return act

    def evaluation_policies(self, policy: dict):
        """(greedy, ε-greedy at the final exploration rate) of `policy`."""
        params = policy["params"]
        return self.greedy(params), self.epsilon_greedy(params, self.config.epsilon_end)

    def loss(self, params, target_params, batch: dict):
        loss, _ = td_loss(self.q_network, params, target_params, batch, self.config.gamma)
        return loss, {"td_loss": loss}

    def step(self, env, state: DQNState):
        config = self.config
        act_key, sample_key, key = jax.random.split(state.key, 3)
        action = self.epsilon_greedy(state.params, self.epsilon(state.env_steps))(
            state.env_state.obs, act_key)
        env_state, tr = env.step(state.env_state, action)
        state = self._add(state, tr, action)
        env_steps = state.env_steps + self.num_envs
        batch = self._sample(state, sample_key)
        grads, metrics = jax.grad(self.loss, has_aux=True)(state.params, state.target_params,
                                                          batch)
        learning = env_steps >= config.learning_starts
        updates, opt_state = self.optimizer.update(grads, state.opt_state, state.params)
        stepped = optax.apply_updates(state.params, updates)
        params = jax.tree.map(lambda new, old: jnp.where(learning, new, old), stepped,
                              state.params)
        opt_state = jax.tree.map(lambda new, old: jnp.where(learning, new, old), opt_state,
                                 state.opt_state)
        num_updates = state.updates + learning.astype(jnp.int32)
        refresh = learning & (num_updates % config.target_update_every == 0)
        target = jax.tree.map(lambda p, t: jnp.where(refresh, p, t), params,
                              state.target_params)
        metrics.update(self.episode_metrics(tr))
        metrics.update(epsilon=self.epsilon(state.env_steps), env_steps=env_steps)
        return state.replace(params=params, target_params=target, opt_state=opt_state,
                             env_state=env_state, key=key, env_steps=env_steps,
                             updates=num_updates, collects=state.collects + 1), metrics

    def episode_metrics(self, tr) -> dict[str, jax.Array]:
        """Number, mean return and mean length of the episodes that ended in `tr`."""
        return episode_metrics(tr.done, tr.episode_return, tr.episode_length)

    def _add(self, state: DQNState, tr, action) -> DQNState:
        """Store the transitions (TCRL-DQN splits them by domain group)."""
        return state.replace(replay=state.replay.add(tr.obs, action, tr.reward, tr.next_obs,
                                                     tr.terminated))

    def _sample(self, state: DQNState, key: jax.Array) -> dict:
        return state.replay.sample(key, self.config.batch_size)

    def steps(self, env, state: DQNState, num_steps: int):
        return jax.lax.scan(lambda s, _: self.step(env, s), state, None, length=num_steps)
