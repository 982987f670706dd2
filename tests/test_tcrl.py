"""The TCRL terms against NumPy, the Eq. 2 loss as the sum of its terms, ablations,
the direction of the reverse term, and a few iterations on hopper."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from references import running_discounted_returns
from tcrl_jax.agents import networks
from tcrl_jax.agents.ppo import PPOConfig
from tcrl_jax.tcrl import terms
from tcrl_jax.tcrl.trainer import TCRL, TCRLConfig


def mmd_numpy(x, y, num_kernels=5, mul=2.0):
    joint = np.concatenate([x, y])
    d2 = ((joint[:, None] - joint[None]) ** 2).sum(-1)
    n = len(joint)
    base = d2.sum() / (n * n - n)
    k = sum(np.exp(-d2 / (base * mul ** e)) for e in range(-(num_kernels // 2),
                                                             num_kernels - num_kernels // 2))
    m = len(x)
    return k[:m, :m].mean() + k[m:, m:].mean() - 2 * k[:m, m:].mean()


@pytest.mark.parametrize("num_kernels", [1, 5])
def test_mmd_matches_numpy_is_zero_for_identical_batches_and_grows_with_separation(num_kernels):
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(2, 16, 4))
    np.testing.assert_allclose(terms.mmd(jnp.asarray(x), jnp.asarray(y), num_kernels),
                               mmd_numpy(x, y, num_kernels), rtol=1e-4, atol=1e-6)
    assert abs(float(terms.mmd(jnp.asarray(x), jnp.asarray(x), num_kernels))) < 1e-6
    values = [float(terms.mmd(jnp.asarray(x), jnp.asarray(y + shift), num_kernels))
              for shift in (0.0, 0.5, 1.0, 2.0)]
    assert values == sorted(values) and values[-1] > 5 * values[0]
    assert float(terms.mmd_loss(jnp.asarray(30.0), 1.0, 0.1)) == 1.0  # clipped at α
    assert float(terms.mmd_loss(jnp.asarray(3.0), 1.0, 0.1)) == pytest.approx(0.3)


def test_gaussian_kl_matches_the_closed_form_and_is_zero_for_identical_policies():
    rng = np.random.default_rng(1)
    mp, mq, lp, lq = rng.normal(size=(4, 5, 3)) * 0.5
    expected = (np.log(np.exp(lq) / np.exp(lp))
                + (np.exp(lp) ** 2 + (mp - mq) ** 2) / (2 * np.exp(lq) ** 2) - 0.5).sum(-1)
    got = terms.gaussian_kl(*(jnp.asarray(a) for a in (mp, lp, mq, lq)))
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    np.testing.assert_allclose(terms.gaussian_kl(*(jnp.asarray(a) for a in (mp, lp, mp, lp))),
                               0.0, atol=1e-6)
    # Against a Monte Carlo estimate of E_p[log p - log q].
    samples = mp[0] + np.exp(lp[0]) * rng.normal(size=(200_000, 3))
    log_p = networks.gaussian_log_prob(jnp.asarray(mp[0]), jnp.asarray(lp[0]), samples)
    log_q = networks.gaussian_log_prob(jnp.asarray(mq[0]), jnp.asarray(lq[0]), samples)
    log_ratio = np.asarray(log_p - log_q)
    standard_error = log_ratio.std() / np.sqrt(len(log_ratio))
    assert abs(log_ratio.mean() - float(got[0])) < 4 * standard_error


CONFIG = PPOConfig(steps_per_collect=32, minibatch_size=8, epochs=1, hidden=(8, 8),
                   learning_rate=3e-4)


def tiny_tcrl(**switches):
    return TCRL(CONFIG, TCRLConfig(**switches), 3, 2, 2, 2, authorized_size=8)


def tiny_minibatch(seed=0):
    rng = np.random.default_rng(seed)

    def group():
        return {"obs": rng.normal(size=(8, 3)), "action": rng.normal(size=(8, 2)),
                "log_prob": rng.normal(size=8) - 2, "advantage": rng.normal(size=8),
                "return": rng.normal(size=8)}

    batch = {"source": group(), "unauthorized": group(),
             "authorized": {"obs": rng.normal(size=(8, 3)), "mean": rng.normal(size=(8, 2)),
                            "log_std": rng.normal(size=(8, 2)) * 0.1 - 0.5}}
    batch["unauthorized"]["obs"] += 2.0  # a distinct domain: MMD well above zero
    return jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), batch)


def tiny_params(tcrl, seed=0):
    policy = tcrl.init_policy(jax.random.key(seed))
    # Give the policy head weight so that ratios move away from 1.
    return jax.tree.map(lambda x: x * 20 if x.ndim == 2 and x.shape[-1] == 2 else x,
                        policy["params"])


def separately_computed_terms(tcrl, params, mb):
    """Each term of Eq. 2 from the library's primitives, one at a time."""
    out = {}
    for name in ("source", "unauthorized"):
        g = mb[name]
        mean, log_std, z = tcrl.actor.apply(params["actor"], g["obs"])
        log_prob = networks.gaussian_log_prob(mean, log_std, g["action"])
        ratio = np.exp(np.asarray(log_prob - g["log_prob"]))
        adv = np.asarray(g["advantage"])
        out[name] = np.minimum(ratio * adv, np.clip(ratio, 0.8, 1.2) * adv).mean()
        out[f"{name}_negated"] = np.minimum(-ratio * adv, -np.clip(ratio, 0.8, 1.2) * adv).mean()
        out[f"z_{name}"] = np.asarray(z)
        value = np.asarray(tcrl.critic.apply(params["critic"], g["obs"]))
        out[f"value_{name}"] = ((np.asarray(g["return"]) - value) ** 2).mean()
    out["l_mmd"] = min(1.0, 0.1 * mmd_numpy(out["z_source"], out["z_unauthorized"]))
    a = mb["authorized"]
    mean, log_std, _ = (np.asarray(v) for v in tcrl.actor.apply(params["actor"], a["obs"]))
    mq, lq = np.asarray(a["mean"]), np.asarray(a["log_std"])
    out["kl"] = (lq - log_std + (np.exp(2 * log_std) + (mean - mq) ** 2)
                 / (2 * np.exp(2 * lq)) - 0.5).sum(-1).mean()
    out["value_loss"] = 0.5 * (out["value_source"] + out["value_unauthorized"])
    return out


def test_tcrl_loss_is_the_sum_of_its_terms_and_each_switch_removes_exactly_one():
    mb = tiny_minibatch()
    base = tiny_tcrl()
    params = tiny_params(base)
    t = separately_computed_terms(base, params, mb)
    weight = 3e-5 / 3e-4  # η read as the reverse learning rate
    assert t["l_mmd"] > 0.01
    pieces = {"source": t["source"], "reverse": -weight * t["l_mmd"] * t["unauthorized"],
              "kl": -1e-3 * t["kl"], "mmd": t["l_mmd"]}

    def expected(*dropped, reverse_weight_mmd=True):
        objective = sum(v for k, v in pieces.items() if k not in dropped)
        if not reverse_weight_mmd:  # no MMD: the reverse term keeps η but loses L_MMD
            objective += weight * t["l_mmd"] * t["unauthorized"] - weight * t["unauthorized"]
        return -objective + 0.25 * t["value_loss"]

    cases = [({}, expected()),
             ({"use_reverse": False}, expected("reverse")),
             ({"use_kl": False}, expected("kl")),
             ({"use_mmd": False}, expected("mmd", reverse_weight_mmd=False)),
             ({"mmd_bonus": 0.0}, expected("mmd")),
             # J(−A) replaces −J(A): the reverse piece becomes +η·L_MMD·J(−A).
             ({"reverse_surrogate": "negated_advantage"},
              expected() + weight * t["l_mmd"] * (-t["unauthorized"] - t["unauthorized_negated"]))]
    for switches, value in cases:
        loss, metrics = tiny_tcrl(**switches).loss(params, mb)
        np.testing.assert_allclose(float(loss), value, rtol=1e-4, atol=1e-6, err_msg=str(switches))
    _, metrics = base.loss(params, mb)
    np.testing.assert_allclose(metrics["kl"], t["kl"], rtol=1e-4)
    np.testing.assert_allclose(metrics["l_mmd"], t["l_mmd"], rtol=1e-4)
    # The printed sign of the KL term adds λ·KL to the objective instead.
    loss, _ = tiny_tcrl(kl_sign="printed").loss(params, mb)
    np.testing.assert_allclose(float(loss), expected() - 2e-3 * t["kl"], rtol=1e-4, atol=1e-6)


def test_a_per_group_critic_fits_each_group_to_its_own_returns_and_stays_out_of_the_policy():
    from tcrl_jax.tcrl.trainer import UNAUTHORIZED_CRITIC, TCRLState

    mb = tiny_minibatch()
    shared, per_group = tiny_tcrl(), tiny_tcrl(critic="per_group")
    params = per_group.training_params(tiny_params(shared))
    assert params[UNAUTHORIZED_CRITIC] is params["critic"]  # starts as the policy's copy
    params[UNAUTHORIZED_CRITIC] = jax.tree.map(lambda x: x * 3 + 0.1, params["critic"])
    t = separately_computed_terms(shared, params, mb)
    critic_u = np.asarray(per_group.critic.apply(params[UNAUTHORIZED_CRITIC],
                                                 mb["unauthorized"]["obs"]))
    value_u = ((np.asarray(mb["unauthorized"]["return"]) - critic_u) ** 2).mean()
    shared_loss, _ = shared.loss(params, mb)
    loss, _ = per_group.loss(params, mb)
    np.testing.assert_allclose(float(loss), float(shared_loss) + 0.25 * 0.5 * (
        value_u - t["value_unauthorized"]), rtol=1e-5, atol=1e-6)

    # The unauthorized returns move the shared critic, and only the second critic here.
    other = {**mb, "unauthorized": {**mb["unauthorized"],
                                    "return": mb["unauthorized"]["return"] + 5.0}}

    def critic_gradients(tcrl, batch):
        grads, _ = jax.grad(tcrl.loss, has_aux=True)(params, batch)
        return grads["critic"], grads.get(UNAUTHORIZED_CRITIC)

    def same(a, b):
        return all(np.allclose(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))

    assert not same(critic_gradients(shared, mb)[0], critic_gradients(shared, other)[0])
    (source_grad, unauth_grad), (source_other, unauth_other) = (
        critic_gradients(per_group, mb), critic_gradients(per_group, other))
    assert same(source_grad, source_other) and not same(unauth_grad, unauth_other)

    # Rollout values [T, envs]: the first 2 envs (source) from the policy's critic.
    obs = jnp.asarray(np.random.default_rng(1).normal(size=(5, 4, 3)), jnp.float32)
    values = per_group.values(params, obs)
    np.testing.assert_allclose(values[:, :2], shared.critic.apply(params["critic"], obs[:, :2]),
                               rtol=1e-6)
    np.testing.assert_allclose(values[:, 2:], shared.critic.apply(params[UNAUTHORIZED_CRITIC],
                                                                  obs[:, 2:]), rtol=1e-6)
    assert not np.allclose(values[:, 2:], shared.values(params, obs)[:, 2:])

    # A saved policy is PPO's shape: the transfer attack and tcrl.start load it as PPO's.
    state = TCRLState(params, None, None, None, None, None, None, None)
    assert jax.tree.structure(state.policy()["params"]) == jax.tree.structure(
        per_group.policy_template()["params"])


@pytest.mark.parametrize("statistics", ["pooled", "per_group"])
def test_per_group_statistics_normalize_by_the_source_group_and_scale_each_groups_rewards(
        statistics):
    from flax import struct
    from point_reach import PointReach

    @struct.dataclass
    class TwoDomainReach(PointReach):
        """The last half of the envs ("unauthorized") see states shifted by 3 and
        rewards 5x the first half's: pooled statistics would mix the two."""

        def step(self, state, action, reset_state):
            state, tr = super().step(state, action, reset_state)
            other = jnp.arange(self.num_envs) >= self.num_envs // 2
            return state, tr.replace(obs=tr.obs + 3.0 * other[:, None],
                                     reward=tr.reward * jnp.where(other, 5.0, 1.0))

    env = TwoDomainReach(num_envs=8)
    config = dataclasses.replace(CONFIG, steps_per_collect=64)
    tcrl = TCRL(config, TCRLConfig(statistics=statistics), 2, 1, 4, 4, authorized_size=8)
    state = tcrl.init(env, jax.random.key(0))
    trained, _ = jax.jit(lambda s: tcrl.step(env, s))(state)
    # The step's own rollout, replayed from its key (PPO.step splits it first).
    rollout_key = jax.random.split(state.key, 3)[0]
    _, tr = env.rollout(state.env_state, rollout_key, tcrl.policy(state.params, state.obs_stats),
                        tcrl.rollout_length)
    obs, rewards, done = (np.asarray(a) for a in (tr.obs, tr.reward, tr.terminated | tr.truncated))
    followed = obs[:, :4] if statistics == "per_group" else obs
    np.testing.assert_allclose(trained.obs_stats.mean, followed.reshape(-1, 2).mean(0),
                               rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(trained.obs_stats.var, followed.reshape(-1, 2).var(0), rtol=1e-3)
    seen, _ = running_discounted_returns(rewards, done, config.gamma)
    expected = ([seen[:, :4].var(), seen[:, 4:].var()] if statistics == "per_group"
                else seen.var())
    np.testing.assert_allclose(trained.reward_scaler.stats.var, expected, rtol=1e-3)


def test_mmd_samples_computes_the_mmd_on_the_first_rows_of_each_group():
    mb = tiny_minibatch()
    params = tiny_params(tiny_tcrl())
    t = separately_computed_terms(tiny_tcrl(), params, mb)
    _, metrics = tiny_tcrl(mmd_samples=3).loss(params, mb)
    np.testing.assert_allclose(metrics["mmd"], mmd_numpy(t["z_source"][:3],
                                                         t["z_unauthorized"][:3]), rtol=1e-4)
    _, everything = tiny_tcrl(mmd_samples=0).loss(params, mb)
    np.testing.assert_allclose(everything["mmd"],
                               mmd_numpy(t["z_source"], t["z_unauthorized"]), rtol=1e-4)
    assert abs(float(metrics["mmd"]) - float(everything["mmd"])) > 1e-4


@pytest.mark.parametrize("surrogate", ["literal", "negated_advantage"])
def test_the_reverse_term_lowers_the_probability_of_good_unauthorized_actions(surrogate):
    tcrl = tiny_tcrl(mmd_bonus=0.0, use_kl=False, eta_is_learning_rate=False, eta=1.0,
                     reverse_surrogate=surrogate)
    params = tiny_params(tcrl)
    mb = tiny_minibatch(1)
    positive = mb["unauthorized"]["advantage"] > 0
    # The data of this very policy (every ratio 1), as at an update's first step:
    # there the two surrogates have the same gradient.
    g = mb["unauthorized"]
    mean, log_std, _ = tcrl.actor.apply(params["actor"], g["obs"])
    mb = {**mb, "unauthorized": {**g, "log_prob": networks.gaussian_log_prob(mean, log_std,
                                                                             g["action"])}}

    def reverse_only(params):
        # Only the reverse term: zero source advantages, no value loss through it.
        zero_source = {**mb, "source": {**mb["source"],
                                        "advantage": jnp.zeros_like(mb["source"]["advantage"])}}
        loss, metrics = tcrl.loss(params, zero_source)
        return loss - 0.25 * metrics["value_loss"]

    def log_prob(params):
        g = mb["unauthorized"]
        mean, log_std, _ = tcrl.actor.apply(params["actor"], g["obs"])
        return networks.gaussian_log_prob(mean, log_std, g["action"])

    grads = jax.grad(reverse_only)(params)
    stepped = jax.tree.map(lambda p, g: p - 1e-3 * g, params, grads)
    before, after = log_prob(params), log_prob(stepped)
    weights = jnp.where(positive, 1.0, 0.0)
    assert float(((after - before) * weights).sum()) < 0
    # The plain PPO direction (source term) raises them instead.
    plain = {**mb, "source": mb["unauthorized"]}
    ppo_grads = jax.grad(lambda p: tiny_tcrl(use_reverse=False, use_kl=False, mmd_bonus=0.0)
                         .loss(p, plain)[0])(params)
    ppo_step = jax.tree.map(lambda p, g: p - 1e-3 * g, params, ppo_grads)
    assert float(((log_prob(ppo_step) - before) * weights).sum()) > 0


def test_the_negated_advantage_reverse_term_stops_where_the_ratio_leaves_the_clip_range():
    """Past the clip range in the reverse direction (good actions at ratio 0.5, bad ones at
    2), the literal reverse term still pushes; the negated-advantage one has no gradient."""
    mb = tiny_minibatch(2)
    params = tiny_params(tiny_tcrl())
    g = mb["unauthorized"]
    mean, log_std, _ = tiny_tcrl().actor.apply(params["actor"], g["obs"])
    log_prob = networks.gaussian_log_prob(mean, log_std, g["action"])
    moved = jnp.where(g["advantage"] > 0, 0.5, 2.0)
    mb = {**mb, "unauthorized": {**g, "log_prob": log_prob - jnp.log(moved)}}

    def reverse_gradient(surrogate):
        tcrl = tiny_tcrl(mmd_bonus=0.0, use_kl=False, eta_is_learning_rate=False, eta=1.0,
                         reverse_surrogate=surrogate)
        zero_source = {**mb, "source": {**mb["source"],
                                        "advantage": jnp.zeros_like(mb["source"]["advantage"])}}
        grads = jax.grad(lambda p: tcrl.loss(p, zero_source)[0])(params)
        return sum(float(jnp.sum(g ** 2)) for g in jax.tree.leaves(grads["actor"]))

    assert reverse_gradient("literal") > 1e-6
    assert reverse_gradient("negated_advantage") == 0.0


def loss_and_grads(params, mb, **switches):
    """The tiny TCRL loss with `switches` and its gradient at `params`."""
    return jax.value_and_grad(lambda p: tiny_tcrl(**switches).loss(p, mb)[0])(params)


def gradients_split_by_switch(seed: int, detached: tuple, **switch):
    """Checks that `switch` leaves the loss as it is, gives the parameters under the path
    prefix `detached` the gradient of the loss without the reverse term and every other
    parameter the default's; returns (default gradient, no-reverse gradient)."""
    mb = tiny_minibatch(seed)
    params = tiny_params(tiny_tcrl())
    (default_loss, default), (loss, switched) = (loss_and_grads(params, mb),
                                                 loss_and_grads(params, mb, **switch))
    _, no_reverse = loss_and_grads(params, mb, use_reverse=False)
    np.testing.assert_allclose(float(loss), float(default_loss), rtol=1e-6)
    for (path, got), with_reverse, without in zip(
            jax.tree_util.tree_leaves_with_path(switched), jax.tree.leaves(default),
            jax.tree.leaves(no_reverse), strict=True):
        keys = tuple(k.key for k in path)
        want = without if keys[:len(detached)] == detached else with_reverse
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-8, err_msg=str(keys))
    return default, no_reverse


def largest_difference(a, b) -> float:
    return max(float(jnp.abs(x - y).max())
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def test_reverse_through_log_std_false_removes_exactly_the_reverse_terms_log_std_gradient():
    """tcrl.reverse_through_log_std=false: the same loss; the log-std's gradient is the
    one without the reverse term, every other parameter's the default's."""
    default, no_reverse = gradients_split_by_switch(5, ("actor", "params", "log_std"),
                                                    reverse_through_log_std=False)
    assert largest_difference(default["actor"]["params"]["log_std"],
                              no_reverse["actor"]["params"]["log_std"]) > 1e-5


def test_reverse_through_features_false_removes_exactly_the_reverse_terms_feature_gradient():
    """tcrl.reverse_through_features=false: the same loss; the feature net's gradient is
    the one without the reverse term, the mean head's and the log-std's the default's."""
    default, no_reverse = gradients_split_by_switch(6, ("actor", "params", "features"),
                                                    reverse_through_features=False)
    # The reverse term moves both the feature net and the mean head by default.
    for module in ("features", "Dense_0"):
        assert largest_difference(default["actor"]["params"][module],
                                  no_reverse["actor"]["params"][module]) > 1e-5


def test_mmd_through_source_features_false_removes_the_bonus_gradient_through_the_source_rows():
    """tcrl.mmd_through_source_features=false: the same loss; the gradient is the
    default's less the +L_MMD bonus's part through the source rows' features, which the
    chain rule splits off and which is computed here from the actor on the source states
    alone, the unauthorized features held fixed."""
    mb = tiny_minibatch(7)
    tcrl = tiny_tcrl()
    params = tiny_params(tcrl)
    (default_loss, default), (loss, switched) = (
        loss_and_grads(params, mb), loss_and_grads(params, mb, mmd_through_source_features=False))
    np.testing.assert_allclose(float(loss), float(default_loss), rtol=1e-6)
    z_unauthorized = tcrl.actor.apply(params["actor"], mb["unauthorized"]["obs"])[2]

    def bonus_through_source_rows(actor_params):
        z_source = tcrl.actor.apply(actor_params, mb["source"]["obs"])[2]
        return tcrl.tcrl.mmd_bonus * terms.mmd_loss(
            terms.mmd(z_source, z_unauthorized, tcrl.tcrl.num_kernels, tcrl.tcrl.kernel_mul),
            tcrl.tcrl.alpha, tcrl.tcrl.beta)

    through_source = {"actor": jax.grad(bonus_through_source_rows)(params["actor"]),
                      "critic": jax.tree.map(jnp.zeros_like, params["critic"])}
    assert largest_difference(through_source, jax.tree.map(jnp.zeros_like,
                                                            through_source)) > 1e-5
    # The loss is −objective and the bonus enters the objective with a plus sign.
    want = jax.tree.map(lambda g, part: g + part, default, through_source)
    for (path, got), expected in zip(jax.tree_util.tree_leaves_with_path(switched),
                                     jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-7, err_msg=str(path))


def test_the_reverse_optimizer_steps_on_the_loss_without_the_reverse_term_and_on_it_alone():
    """tcrl.reverse_optimizer: the main gradient is the loss's without the reverse term,
    the second is the reverse term's at weight 1, and each goes through its own Adam
    (learning rates ppo.learning_rate and η), whose updates add, as a NumPy Adam does."""
    mb = tiny_minibatch(3)
    tcrl = tiny_tcrl(reverse_optimizer=True)
    params = tiny_params(tcrl)
    (main, reverse), _ = tcrl.gradients(params, mb)

    def grad_of(loss):
        return jax.grad(lambda p: loss(p)[0])(params)

    without = tiny_tcrl(use_reverse=False).loss
    weighted_one = tiny_tcrl(eta_is_learning_rate=False, eta=1.0).loss
    for got, want in ((main, grad_of(lambda p: without(p, mb))),
                      (reverse, grad_of(lambda p: (weighted_one(p, mb)[0] - without(p, mb)[0],)))):
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-7)
    assert any(float(jnp.abs(g).max()) > 1e-6 for g in jax.tree.leaves(reverse))

    def numpy_adam(steps, learning_rate, total_updates, max_norm=0.5, eps=1e-5):
        """Each step's updates from a global-norm clip and Adam, the rate decayed linearly."""
        m, v = ([np.zeros_like(x) for x in steps[0]] for _ in range(2))
        out = []
        for t, g in enumerate(steps, start=1):
            scale = min(1.0, max_norm / np.sqrt(sum((x ** 2).sum() for x in g)))
            m = [0.9 * a + 0.1 * scale * x for a, x in zip(m, g)]
            v = [0.999 * a + 0.001 * (scale * x) ** 2 for a, x in zip(v, g)]
            rate = learning_rate * (1 - (t - 1) / total_updates)
            out.append([-rate * (a / (1 - 0.9 ** t)) / (np.sqrt(b / (1 - 0.999 ** t)) + eps)
                        for a, b in zip(m, v)])
        return out

    # Two steps on a small tree {"b", "w"} (leaves in that order); reverse gradients far
    # smaller than the main ones, as beside J_src: Adam still steps them at rate η.
    rng = np.random.default_rng(4)
    small = {"b": jnp.zeros(2), "w": jnp.zeros((3, 2))}
    main_steps = [[rng.normal(size=2), rng.normal(size=(3, 2))] for _ in range(2)]
    reverse_steps = [[3e-3 * rng.normal(size=2), 3e-3 * rng.normal(size=(3, 2))]
                     for _ in range(2)]
    total = CONFIG.num_collects * CONFIG.epochs * tcrl.num_minibatches
    want = [[a + b for a, b in zip(main_step, reverse_step)] for main_step, reverse_step in
            zip(numpy_adam(main_steps, 3e-4, total), numpy_adam(reverse_steps, 3e-5, total))]
    state = tcrl.optimizer.init(small)
    for t in range(2):
        pair = tuple(dict(zip(("b", "w"), map(jnp.asarray, steps[t])))
                     for steps in (main_steps, reverse_steps))
        updates, state = tcrl.optimizer.update(pair, state, small)
        for got, expected in zip(jax.tree.leaves(updates), want[t], strict=True):
            np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-10)


@pytest.mark.parametrize("changes, message", [
    ({"alpha": 0.0}, "tcrl.alpha=0.0 must be > 0"),
    ({"reverse_surrogate": "clip"}, "tcrl.reverse_surrogate='clip'; allowed"),
    ({"lam": -1.0}, "tcrl.lam=-1.0 must be >= 0"),
    ({"eta": -3e-5}, "tcrl.eta=-3e-05 must be > 0"),
    ({"kl_sign": "plus"}, "tcrl.kl_sign='plus'; allowed"),
    ({"critic": "split"}, "tcrl.critic='split'; allowed"),
    ({"statistics": "source"}, "tcrl.statistics='source'; allowed"),
    ({"mmd_samples": -1}, "tcrl.mmd_samples=-1 must be >= 0"),
    ({"reverse_optimizer": True, "eta_is_learning_rate": False},
     "cannot go with tcrl.eta_is_learning_rate=false"),
])
def test_bad_tcrl_values_are_refused(changes, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(TCRLConfig(), **changes).validate()
    with pytest.raises(ValueError, match="counts must be equal"):
        TCRL(CONFIG, TCRLConfig(), 3, 2, 2, 4, authorized_size=8)
    with pytest.raises(ValueError, match="D_auth has 4 states"):
        TCRL(CONFIG, TCRLConfig(), 3, 2, 2, 2, authorized_size=4)


@pytest.mark.parametrize("reverse_optimizer", [False, True])
def test_a_few_tcrl_iterations_on_hopper_give_finite_terms_of_the_right_signs(reverse_optimizer):
    from tcrl_jax import loop
    from tcrl_jax.envs import batched, domains
    from tcrl_jax.tcrl.trainer import authorized_data

    source = domains.Domain("hopper")
    unauthorized = domains.Domain.parse("hopper", "mass.torso=1.3,friction.foot_geom=0.8")
    env = batched.make_mixed_env(source, [unauthorized], 2, 2, episode_length=50)
    config = PPOConfig(steps_per_collect=64, minibatch_size=16, epochs=2)
    tcrl = TCRL(config, TCRLConfig(reverse_optimizer=reverse_optimizer), env.observation_size,
                env.action_size, 2, 2, authorized_size=32)
    keys, _ = loop.keys_for_seeds(0, 1)
    state = loop.init_seeds(tcrl, env, keys)
    # π_auth: another random policy; D_auth: states from the source environments.
    pi_auth = tcrl.init_policy(jax.random.key(5))
    states = jax.random.normal(jax.random.key(6), (32, env.observation_size))
    auth = authorized_data(tcrl.actor, pi_auth, states, tcrl.normalize)
    state = state.replace(authorized=jax.tree.map(lambda x: x[None], auth))
    state, metrics = loop.train_chunk(tcrl, env, state, 2)
    metrics = jax.tree.map(np.asarray, metrics)
    for key in ("tcrl_objective", "mmd", "l_mmd", "kl", "value_loss", "reverse_term"):
        assert np.isfinite(metrics[key]).all(), key
    assert (metrics["mmd"] > 0).all() and (metrics["l_mmd"] <= 1.0).all()
    assert (metrics["kl"] > 0).all() and (metrics["value_loss"] >= 0).all()
    assert "unauthorized_episode_return" in metrics
    assert int(state.env_steps[0]) == 128


def test_d_auth_is_drawn_without_replacement_from_every_step_of_the_rollout():
    """Against the rollout it draws from: `size` distinct visited states with the step
    of the episode each was visited at, in rollout order, past the first size / num_envs
    steps; a rollout of exactly `size` states gives them all."""
    from types import SimpleNamespace

    from tcrl_jax.tcrl.trainer import draw_authorized_states

    num_envs, episode = 4, 10
    asked = []

    def rollout(key, steps):  # state (t, env) observed as [t, env]; episodes of 10 steps
        asked.append(steps)
        t, env = np.meshgrid(np.arange(steps), np.arange(num_envs), indexing="ij")
        return SimpleNamespace(obs=jnp.asarray(np.stack([t, env], -1), jnp.float32),
                               episode_length=jnp.asarray(t % episode + 1))

    drawn = draw_authorized_states(rollout, 25, 16, jax.random.key(0))
    obs, step = np.asarray(drawn["obs"]), np.asarray(drawn["episode_step"])
    assert asked == [25] and obs.shape == (16, 2) and step.shape == (16,)
    assert len({tuple(row) for row in obs}) == 16  # without replacement
    assert ((obs[:, 0] >= 0) & (obs[:, 0] < 25) & (obs[:, 1] >= 0) & (obs[:, 1] < 4)).all()
    np.testing.assert_array_equal(step, obs[:, 0] % episode)
    order = obs[:, 0] * num_envs + obs[:, 1]
    assert (np.diff(order) > 0).all()  # rollout order
    assert obs[:, 0].max() >= 16 // num_envs  # not only the first size / num_envs steps
    everything = np.asarray(draw_authorized_states(rollout, 4, 16, jax.random.key(1))["obs"])
    np.testing.assert_array_equal(everything[:, 0] * num_envs + everything[:, 1], np.arange(16))


def test_categorical_kl_matches_numpy_and_is_zero_for_identical_policies():
    rng = np.random.default_rng(3)
    p, q = rng.normal(size=(2, 5, 4))
    pp = np.exp(p) / np.exp(p).sum(-1, keepdims=True)
    qq = np.exp(q) / np.exp(q).sum(-1, keepdims=True)
    np.testing.assert_allclose(terms.categorical_kl(jnp.asarray(p), jnp.asarray(q)),
                               (pp * np.log(pp / qq)).sum(-1), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(terms.categorical_kl(jnp.asarray(p), jnp.asarray(p)), 0,
                               atol=1e-6)


def test_tcrl_dqn_loss_is_the_sum_of_its_terms_and_its_step_runs_on_mixed_mazes():
    from tcrl_jax.agents.dqn import DQNConfig, td_loss
    from tcrl_jax.envs.maze import make_maze_env
    from tcrl_jax.tcrl.dqn import TCRLDQN

    env = make_maze_env(["source", "unauthorized"], [4, 4])
    config = DQNConfig(buffer_size=256, batch_size=16, learning_starts=16, hidden=(16,))
    agent = TCRLDQN(config, TCRLConfig(), env.observation_size, env.action_size, 4, 4,
                    authorized_size=16)
    state = agent.init(env, jax.random.key(0))
    state = state.replace(authorized_obs=jnp.eye(env.observation_size)[:16],
                          authorized_logits=jnp.ones((16, env.action_size)))
    state, metrics = jax.jit(lambda s: agent.steps(env, s, 20))(state)
    assert int(state.replay.size) == 80 and int(state.unauthorized_replay.size) == 80
    assert np.isfinite(np.asarray(metrics["td_loss"])).all()
    batch = agent._sample(state, jax.random.key(1))
    loss, m = agent.loss(state.params, state.target_params, batch)
    src, z_s = td_loss(agent.q_network, state.params, state.target_params, batch["source"],
                       config.gamma)
    unauth, z_u = td_loss(agent.q_network, state.params, state.target_params,
                          batch["unauthorized"], config.gamma)
    l_mmd = min(1.0, 0.1 * mmd_numpy(np.asarray(z_s), np.asarray(z_u)))
    q_auth = agent.q_network.apply(state.params, batch["authorized"]["obs"])[0]
    kl = float(terms.categorical_kl(q_auth, batch["authorized"]["logits"]).mean())
    weight = 3e-5 / config.learning_rate  # η read as the reverse learning rate
    assert agent.reverse_weight == pytest.approx(weight)
    expected = -(-float(src) - weight * l_mmd * -float(unauth) - 1e-3 * kl + l_mmd)
    np.testing.assert_allclose(float(loss), expected, rtol=1e-4, atol=1e-6)
