"""PPO pieces against plain references, and a small agent that really learns."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from point_reach import PointReach
from references import running_discounted_returns
from tcrl_jax.agents.normalize import RewardScaler, RunningStats
from tcrl_jax.agents.ppo import PPO, PPOConfig, gae


def gae_loop(rewards, values, next_values, terminated, done, gamma, lam):
    T, N = rewards.shape
    adv = np.zeros((T, N))
    for n in range(N):
        running = 0.0
        for t in reversed(range(T)):
            if done[t, n]:
                running = 0.0
            delta = rewards[t, n] + gamma * next_values[t, n] * (1 - terminated[t, n]) - values[t, n]
            running = delta + gamma * lam * running
            adv[t, n] = running
    return adv, adv + values


def test_gae_matches_a_python_loop():
    rng = np.random.default_rng(0)
    T, N = 17, 5
    rewards, values, next_values = rng.normal(size=(3, T, N))
    terminated = rng.random((T, N)) < 0.1
    truncated = (rng.random((T, N)) < 0.1) & ~terminated
    done = terminated | truncated
    adv, ret = gae(jnp.asarray(rewards), jnp.asarray(values), jnp.asarray(next_values),
                   jnp.asarray(terminated, jnp.float32), jnp.asarray(done), 0.99, 0.95)
    ref_adv, ref_ret = gae_loop(rewards, values, next_values, terminated, done, 0.99, 0.95)
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, ref_ret, rtol=1e-5, atol=1e-5)


def test_ppo_loss_matches_numpy():
    config = PPOConfig(steps_per_collect=8, minibatch_size=8, vf_coef=0.25, ent_coef=0.01)
    ppo = PPO(config, observation_size=3, action_size=2, num_envs=1)
    params = {"actor": ppo.actor.init(jax.random.key(0), jnp.zeros((1, 3))),
              "critic": ppo.critic.init(jax.random.key(1), jnp.zeros((1, 3)))}
    # Give the policy head weight so the ratio moves away from 1.
    params = jax.tree.map(lambda x: x * 30 if x.ndim == 2 and x.shape[-1] == 2 else x, params)
    rng = np.random.default_rng(1)
    batch = {"obs": rng.normal(size=(8, 3)), "action": rng.normal(size=(8, 2)),
             "log_prob": rng.normal(size=8) - 2, "advantage": rng.normal(size=8),
             "return": rng.normal(size=8)}
    batch = {k: jnp.asarray(v, jnp.float32) for k, v in batch.items()}
    loss, metrics = ppo.loss(params, batch)

    mean, log_std, _ = (np.asarray(a) for a in ppo.actor.apply(params["actor"], batch["obs"]))
    a = np.asarray(batch["action"])
    log_prob = (-0.5 * ((a - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
    ratio = np.exp(log_prob - np.asarray(batch["log_prob"]))
    adv = np.asarray(batch["advantage"])
    surrogate = np.minimum(ratio * adv, np.clip(ratio, 0.8, 1.2) * adv).mean()
    value = np.asarray(ppo.critic.apply(params["critic"], batch["obs"]))
    value_loss = ((np.asarray(batch["return"]) - value) ** 2).mean()
    entropy = (log_std + 0.5 * np.log(2 * np.pi * np.e)).sum(-1).mean()
    expected = -surrogate + 0.25 * value_loss - 0.01 * entropy
    assert (np.abs(ratio - 1) > 0.2).any()  # clipping is exercised
    np.testing.assert_allclose(loss, expected, rtol=1e-4)
    np.testing.assert_allclose(metrics["value_loss"], value_loss, rtol=1e-4)


def test_running_stats_match_numpy():
    rng = np.random.default_rng(2)
    chunks = [rng.normal(3.0, 2.0, size=(n, 4)) for n in (5, 50, 1, 200)]
    stats = RunningStats.create((4,))
    for chunk in chunks:
        stats = stats.update(jnp.asarray(chunk))
    data = np.concatenate(chunks)
    np.testing.assert_allclose(stats.mean, data.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(stats.var, data.var(0), rtol=1e-3)


@pytest.mark.parametrize("num_groups", [1, 2])
def test_reward_scaler_tracks_discounted_returns(num_groups):
    rng = np.random.default_rng(3)
    # Two groups of 2 envs whose rewards differ in scale: each gets its own std.
    rewards = rng.normal(1.0, 1.0, size=(30, 4)) * np.array([1.0, 1.0, 5.0, 5.0])
    dones = rng.random((30, 4)) < 0.1
    scaler = RewardScaler.create(4, num_groups).update(jnp.asarray(rewards), jnp.asarray(dones),
                                                       0.9)
    seen, running = running_discounted_returns(rewards, dones, 0.9)
    groups = np.split(seen, num_groups, axis=1)
    np.testing.assert_allclose(scaler.stats.var, np.squeeze([np.var(g) for g in groups]),
                               rtol=1e-3)
    np.testing.assert_allclose(scaler.returns, running, rtol=1e-5, atol=1e-6)
    std = np.repeat([np.sqrt(np.var(g)) for g in groups], 4 // num_groups)
    np.testing.assert_allclose(scaler.scale(jnp.asarray(rewards)), rewards / std, rtol=1e-3)
    with pytest.raises(ValueError, match="4 environments cannot form 3 equal"):
        RewardScaler.create(4, 3)


def test_bad_ppo_config_is_refused():
    with pytest.raises(ValueError, match="minibatch_size=60 must divide"):
        PPOConfig(steps_per_collect=2048, minibatch_size=60).validate(64)
    with pytest.raises(ValueError, match="multiple of the number of environments"):
        PPOConfig(steps_per_collect=2000).validate(64)


def _evaluate(env, policy, key, episodes=4):
    state = env.reset(key)
    _, tr = env.rollout(state, key, policy, env.episode_length * episodes)
    return float((tr.episode_return * tr.truncated).sum() / tr.truncated.sum())


def test_ppo_learns_point_reach():
    env = PointReach(num_envs=16)
    config = PPOConfig(total_env_steps=60 * 320, steps_per_collect=320, minibatch_size=64,
                       epochs=4, learning_rate=3e-3)
    ppo = PPO(config, env.observation_size, env.action_size, env.num_envs)
    state = ppo.init(env, jax.random.key(0))
    train = jax.jit(lambda s: ppo.steps(env, s, config.num_collects))
    state, metrics = train(state)
    key = jax.random.key(9)
    learned = _evaluate(env, ppo.policy(state.params, state.obs_stats, deterministic=True), key)
    rand = _evaluate(env, lambda obs, k: jax.random.uniform(k, (obs.shape[0], 1), minval=-1,
                                                            maxval=1), key)
    best = _evaluate(env, lambda obs, k: jnp.clip(10 * (obs[:, 1:] - obs[:, :1]), -1, 1), key)
    assert best > rand + 3  # the task leaves room to learn
    assert learned > rand + 0.8 * (best - rand), (rand, learned, best)
    assert int(state.env_steps) == config.num_collects * 320
