"""Pure-functional PPO on any batched environment with `reset` and `rollout`.

One `step(env, state)` = collect `steps_per_collect` transitions (one `lax.scan`
over the vmapped environments) + GAE + `epochs` passes of shuffled minibatch
updates (a `lax.scan` over minibatches inside a `lax.scan` over epochs). Defaults
are those of Tianshou's MuJoCo PPO, which the paper used (D.2).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from tcrl_jax.agents import networks
from tcrl_jax.agents.normalize import RewardScaler, RunningStats
from tcrl_jax.agents.trainer import Trainer


@dataclasses.dataclass
class PPOConfig:
    total_env_steps: int = 3_000_000
    steps_per_collect: int = 2048  # transitions per update, over all environments
    epochs: int = 10  # Tianshou's repeat_per_collect
    minibatch_size: int = 64
    learning_rate: float = 3e-4
    anneal_lr: bool = True  # linear decay to 0 over the run
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    vf_coef: float = 0.25
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5
    normalize_advantages: bool = False
    recompute_advantages: bool = True  # GAE with the current critic before each epoch
    normalize_observations: bool = True
    scale_rewards: bool = True
    hidden: tuple[int, ...] = (64, 64)
    init_log_std: float = -0.5

    def validate(self, num_envs: int) -> None:
        """Raise ValueError naming the first inconsistent value."""
        for key in ("total_env_steps", "steps_per_collect", "epochs", "minibatch_size"):
            if getattr(self, key) < 1:
                raise ValueError(f"ppo.{key}={getattr(self, key)} must be >= 1")
        if self.steps_per_collect % num_envs:
            raise ValueError(f"ppo.steps_per_collect={self.steps_per_collect} must be a multiple "
                             f"of the number of environments ({num_envs})")
        if self.steps_per_collect % self.minibatch_size:
            raise ValueError(f"ppo.minibatch_size={self.minibatch_size} must divide "
                             f"ppo.steps_per_collect={self.steps_per_collect}")
        for key in ("gamma", "gae_lambda"):
            if not 0 <= getattr(self, key) <= 1:
                raise ValueError(f"ppo.{key}={getattr(self, key)} must be in [0, 1]")
        if self.learning_rate <= 0 or self.clip_eps <= 0 or self.max_grad_norm <= 0:
            raise ValueError("ppo.learning_rate, ppo.clip_eps and ppo.max_grad_norm must be > 0")
        networks.check_hidden("ppo.hidden", self.hidden)

    @property
    def num_collects(self) -> int:
        return max(1, self.total_env_steps // self.steps_per_collect)


@struct.dataclass
class PPOState:
    params: dict  # {"actor": ..., "critic": ...}
    opt_state: optax.OptState
    obs_stats: RunningStats
    reward_scaler: RewardScaler
    env_state: object
    key: jax.Array
    env_steps: jax.Array
    collects: jax.Array

    def policy(self) -> dict:
        """What a checkpoint's `policy` item holds: enough to act or fine-tune."""
        return {"params": self.params, "obs_stats": self.obs_stats}

    def with_episodes_of(self, fresh: "PPOState") -> "PPOState":
        """This state with `fresh`'s environments and what accumulates over their
        episodes (the reward scaler's discounted returns): a resume whose checkpoint
        left the environments out."""
        return self.replace(env_state=fresh.env_state, reward_scaler=self.reward_scaler.replace(
            returns=fresh.reward_scaler.returns))


def gae(rewards, values, next_values, terminated, done, gamma: float, lam: float):
    """Generalized advantage estimates over [T, N] arrays.

    `next_values` are the critic's values of each step's true next observation, so a
    truncated step bootstraps from it; a terminated step does not. The recursion
    stops at every episode end (terminated or truncated).
    """
    deltas = rewards + gamma * next_values * (1.0 - terminated) - values

    def backward(advantage, inputs):
        delta, end = inputs
        advantage = delta + gamma * lam * (1.0 - end) * advantage
        return advantage, advantage

    _, advantages = jax.lax.scan(backward, jnp.zeros_like(deltas[0]),
                                 (deltas, done.astype(deltas.dtype)), reverse=True)
    return advantages, advantages + values


def episode_metrics(done, episode_return, episode_length) -> dict[str, jax.Array]:
    """Number, mean return and mean length of the episodes that end where `done`."""
    finished = done.sum()
    safe = jnp.maximum(finished, 1)
    return {"episodes": finished,
            "episode_return": jnp.where(finished > 0, (episode_return * done).sum() / safe,
                                        jnp.nan),
            "episode_length": jnp.where(finished > 0, (episode_length * done).sum() / safe,
                                        jnp.nan)}


def shuffled_minibatches(flat: dict, key: jax.Array, num_minibatches: int) -> dict:
    """Permute the leading axis of every leaf alike and cut it into minibatches."""
    size = jax.tree.leaves(flat)[0].shape[0]
    order = jax.random.permutation(key, size)
    return jax.tree.map(lambda x: x[order].reshape((num_minibatches, -1, *x.shape[1:])), flat)


def clipped_surrogate(log_prob, old_log_prob, advantage, clip_eps: float):
    """The PPO clipped objective (to maximize), its mean over the batch."""
    ratio = jnp.exp(log_prob - old_log_prob)
    clipped = jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps)
    return jnp.minimum(ratio * advantage, clipped * advantage).mean(), ratio


def with_log_std(policy: dict, log_std) -> dict:
    """`policy` (any leading axes) with its actor's log-std set to `log_std`, broadcast
    to its shape; every other leaf kept: trained weights with a fresh start's exploration."""
    params = policy["params"]
    actor = params["actor"]["params"]
    fresh = jnp.broadcast_to(jnp.asarray(log_std, actor["log_std"].dtype),
                             actor["log_std"].shape)
    return {**policy, "params": {**params, "actor": {**params["actor"],
                                                     "params": {**actor, "log_std": fresh}}}}


class PPO(Trainer):
    """PPO for one environment layout: networks, optimizer and the pure step."""

    def __init__(self, config: PPOConfig, observation_size: int, action_size: int,
                 num_envs: int):
        config.validate(num_envs)
        self.config = config
        self.num_envs = num_envs
        self.observation_size, self.action_size = observation_size, action_size
        self.rollout_length = config.steps_per_collect // num_envs
        self.num_minibatches = self.minibatches_per_epoch()
        self.actor = networks.Actor(action_size, config.hidden, config.init_log_std)
        self.critic = networks.Critic(config.hidden)
        self.optimizer = self.clipped_adam(config.learning_rate)

    # -- pieces -------------------------------------------------------------
    def clipped_adam(self, learning_rate: float) -> optax.GradientTransformation:
        """Adam after a global-norm clip, its learning rate decayed linearly to 0 over the
        run's gradient steps (`ppo.anneal_lr`)."""
        config = self.config
        total_updates = config.num_collects * config.epochs * self.num_minibatches
        schedule = (optax.linear_schedule(learning_rate, 0.0, total_updates)
                    if config.anneal_lr else learning_rate)
        return optax.chain(optax.clip_by_global_norm(config.max_grad_norm),
                           optax.adam(schedule, eps=1e-5))

    def minibatches_per_epoch(self) -> int:
        return self.config.steps_per_collect // self.config.minibatch_size

    def _key(self):
        return (dataclasses.astuple(self.config), self.observation_size, self.action_size,
                self.num_envs)

    def evaluation_key(self):
        config = self.config
        return (self.observation_size, self.action_size, tuple(config.hidden),
                config.init_log_std, config.normalize_observations)

    def init_policy(self, key: jax.Array) -> dict:
        """Fresh `{"params": {"actor", "critic"}, "obs_stats"}`."""
        actor_key, critic_key = jax.random.split(key)
        dummy = jnp.zeros((1, self.observation_size))
        return {"params": {"actor": self.actor.init(actor_key, dummy),
                           "critic": self.critic.init(critic_key, dummy)},
                "obs_stats": RunningStats.create((self.observation_size,))}

    def init(self, env, key: jax.Array, policy: dict | None = None) -> PPOState:
        """A fresh training state; `policy` (from `init_policy` or a checkpoint) sets the
        starting parameters and observation statistics, as for a fine-tune."""
        policy_key, env_key, key = jax.random.split(key, 3)
        policy = self.init_policy(policy_key) if policy is None else policy
        params = self.training_params(policy["params"])
        return PPOState(params, self.optimizer.init(params), policy["obs_stats"],
                        RewardScaler.create(self.num_envs, self.reward_groups),
                        env.reset(env_key), key,
                        jnp.asarray(0, jnp.int32), jnp.asarray(0, jnp.int32))

    def training_params(self, params: dict) -> dict:
        """The parameters training updates, from a policy's (PPO: the policy's own)."""
        return params

    def normalize(self, obs_stats: RunningStats, obs: jax.Array) -> jax.Array:
        return obs_stats.normalize(obs) if self.config.normalize_observations else obs

    # The number of equal, contiguous environment groups whose rewards are scaled each by
    # its own statistics (PPO: one).
    reward_groups: int = 1

    def normalized_states(self, obs: jax.Array) -> jax.Array:
        """The rollout observations [T, num_envs, obs] that the observation normalizer
        follows (PPO: all of them)."""
        return obs

    def policy(self, params, obs_stats: RunningStats, deterministic: bool = False):
        """(obs, key) -> action: the mean clipped to [-1, 1], or an unclipped sample (MuJoCo
        clamps it to the actuators' ctrlrange)."""

        def act(obs, key):
            mean, log_std, _ = self.actor.apply(params["actor"], self.normalize(obs_stats, obs))
            if deterministic:
                return jnp.clip(mean, -1, 1)
            return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)

        return act

    def evaluation_policies(self, policy: dict):
        """(deterministic, stochastic) of `policy` (a state's `policy()`): the mean, samples."""
        params, obs_stats = policy["params"], policy["obs_stats"]
        return (self.policy(params, obs_stats, deterministic=True),
                self.policy(params, obs_stats))

    def loss(self, params, batch: dict):
        """PPO loss on a minibatch of normalized observations; returns (loss, metrics)."""
        config = self.config
        mean, log_std, _ = self.actor.apply(params["actor"], batch["obs"])
        log_prob = networks.gaussian_log_prob(mean, log_std, batch["action"])
        advantage = batch["advantage"]
        if config.normalize_advantages:
            advantage = (advantage - advantage.mean()) / (advantage.std() + 1e-8)
        surrogate, ratio = clipped_surrogate(log_prob, batch["log_prob"], advantage,
                                             config.clip_eps)
        value = self.critic.apply(params["critic"], batch["obs"])
        value_loss = jnp.mean((batch["return"] - value) ** 2)
        entropy = networks.gaussian_entropy(log_std).mean()
        loss = -surrogate + config.vf_coef * value_loss - config.ent_coef * entropy
        return loss, {"policy_objective": surrogate, "value_loss": value_loss,
                      "entropy": entropy, "approx_kl": jnp.mean(batch["log_prob"] - log_prob),
                      "clip_fraction": jnp.mean(jnp.abs(ratio - 1) > config.clip_eps)}

    def gradients(self, params, minibatch: dict):
        """(what `self.optimizer` steps on, metrics): the loss's gradient."""
        return jax.grad(self.loss, has_aux=True)(params, minibatch)

    def values(self, params, obs: jax.Array) -> jax.Array:
        """The critic's values of rollout observations [T, num_envs, obs] -> [T, num_envs]."""
        return self.critic.apply(params["critic"], obs)

    def advantages(self, params, batch: dict):
        values = self.values(params, batch["obs"])
        next_values = self.values(params, batch["next_obs"])
        return gae(batch["reward"], values, next_values, batch["terminated"], batch["done"],
                   self.config.gamma, self.config.gae_lambda)

    # -- one training iteration ----------------------------------------------
    def step(self, env, state: PPOState):
        """Collect one batch and update on it: (state, metrics)."""
        config = self.config
        rollout_key, update_key, key = jax.random.split(state.key, 3)
        env_state, tr = env.rollout(state.env_state, rollout_key,
                                    self.policy(state.params, state.obs_stats),
                                    self.rollout_length)
        done = tr.terminated | tr.truncated
        scaler = state.reward_scaler
        if config.scale_rewards:
            scaler = scaler.update(tr.reward, done, config.gamma)
        obs = self.normalize(state.obs_stats, tr.obs)  # as the policy saw them
        mean, log_std, _ = self.actor.apply(state.params["actor"], obs)
        batch = {"obs": obs, "next_obs": self.normalize(state.obs_stats, tr.next_obs),
                 "action": tr.action,
                 "log_prob": networks.gaussian_log_prob(mean, log_std, tr.action),
                 "reward": scaler.scale(tr.reward) if config.scale_rewards else tr.reward,
                 "terminated": tr.terminated.astype(jnp.float32), "done": done}
        batch = self.shape_rewards(state, batch)
        params, opt_state, metrics = self.update(state, batch, update_key)
        obs_stats = (state.obs_stats.update(self.normalized_states(tr.obs))
                     if config.normalize_observations else state.obs_stats)
        metrics.update(self.episode_metrics(tr))
        env_steps = state.env_steps + config.steps_per_collect
        metrics["env_steps"] = env_steps
        return state.replace(params=params, opt_state=opt_state, obs_stats=obs_stats,
                             reward_scaler=scaler, env_state=env_state, key=key,
                             env_steps=env_steps, collects=state.collects + 1), metrics

    def shape_rewards(self, state: PPOState, batch: dict) -> dict:
        """A hook for reward bonuses before GAE (TCRL's Eq. 5); PPO adds none."""
        return batch

    def episode_metrics(self, tr) -> dict[str, jax.Array]:
        """Number, mean return and mean length of the episodes that ended in `tr`."""
        return episode_metrics(tr.done, tr.episode_return, tr.episode_length)

    def minibatches(self, state: PPOState, batch: dict, advantage: jax.Array,
                    returns: jax.Array, key: jax.Array) -> dict:
        """One epoch's shuffled minibatches, each leaf [num_minibatches, size, ...]."""
        flat = {k: batch[k].reshape((-1, *batch[k].shape[2:]))
                for k in ("obs", "action", "log_prob")}
        flat["advantage"], flat["return"] = advantage.reshape(-1), returns.reshape(-1)
        return shuffled_minibatches(flat, key, self.num_minibatches)

    def update(self, state: PPOState, batch: dict, key: jax.Array):
        """`epochs` passes of shuffled minibatch updates; returns mean metrics."""
        config = self.config
        params, opt_state = state.params, state.opt_state
        fixed_advantages = None if config.recompute_advantages else self.advantages(params, batch)

        def epoch(carry, epoch_key):
            params, opt_state = carry
            advantage, returns = (self.advantages(params, batch) if config.recompute_advantages
                                  else fixed_advantages)
            minibatches = self.minibatches(state, batch, advantage, returns, epoch_key)

            def minibatch(carry, mb):
                params, opt_state = carry
                grads, metrics = self.gradients(params, mb)
                updates, opt_state = self.optimizer.update(grads, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), metrics

            return jax.lax.scan(minibatch, (params, opt_state), minibatches)

        (params, opt_state), metrics = jax.lax.scan(
            epoch, (params, opt_state), jax.random.split(key, config.epochs))
        return params, opt_state, jax.tree.map(jnp.mean, metrics)

    def steps(self, env, state: PPOState, num_collects: int):
        """`num_collects` iterations in one `lax.scan` (jit this): metrics stacked."""
        return jax.lax.scan(lambda s, _: self.step(env, s), state, None, length=num_collects)
