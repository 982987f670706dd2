"""Transfer-Controllable Training (paper Algorithm 2) as a PPO variant.

Each iteration collects one domain-batched rollout: the first `num_source_envs`
environments run the source domain, the rest the unauthorized domains (the paper's
32 + 8×4 layout, 2,048 + 2,048 transitions). GAE runs per environment, so each
domain group gets its own advantages. Every minibatch pairs `minibatch_size`
source transitions with as many unauthorized ones and as many states of the fixed
authorized dataset D_auth; one gradient step computes all the terms of Eq. 2.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from tcrl_jax.agents import networks
from tcrl_jax.agents.ppo import PPO, PPOConfig, PPOState, clipped_surrogate, episode_metrics
from tcrl_jax.agents.ppo import shuffled_minibatches
from tcrl_jax.tcrl import terms

KL_SIGNS = {"minimize": -1.0, "printed": 1.0}
# Where Algorithm 2 starts: a fresh initialization (its line 2) or each source seed's
# trained PPO policy.
STARTS = ("random", "source")
# The reverse term's surrogate. literal: Eq. 2's −η·L_MMD·J(A), the clipped objective
# minimized; its min() clips only the direction PPO moves, so minimizing it pushes
# ratios to 0 or ∞ without a trust region. negated_advantage: +η·L_MMD·J(−A), PPO on
# the unauthorized advantages with their sign flipped, clipped in the direction the
# reverse step moves.
REVERSE_SURROGATES = ("literal", "negated_advantage")
# The critic whose values give each group's advantages. shared: one V(s) fit to both
# groups' returns (Eq. 2's value loss on both domains), blind to which physics produced s.
# per_group: the source group keeps the policy's critic and the unauthorized group has
# its own, so neither group's returns bias the other's advantages.
CRITICS = ("shared", "per_group")
# The observation and reward statistics. pooled: the observation normalizer and the
# reward scale follow both groups, so the unauthorized physics shift the source group's
# inputs and advantages. per_group: the normalizer, which the policy carries wherever it
# is deployed, follows the source group alone (the unauthorized states are normalized by
# the source's statistics), and each group's rewards are scaled by its own return std.
STATISTICS = ("pooled", "per_group")
# Where per_group keeps the unauthorized group's critic in the training parameters; a
# saved policy leaves it out, so PPO loads it (the transfer attack, tcrl.start).
UNAUTHORIZED_CRITIC = "unauthorized_critic"


@dataclasses.dataclass
class TCRLConfig:
    # η: the paper's "learning rate of the reverse training", 3e-5 against 3e-4 (D.2).
    # With eta_is_learning_rate the reverse term is weighted η / ppo.learning_rate
    # (0.1) in the one loss; otherwise η is the weight itself.
    eta: float = 3e-5
    eta_is_learning_rate: bool = True
    # η as the learning rate of a second Adam that steps on the reverse term's gradient
    # alone (with PPO's clip and decay), its update added to the main one: Adam scales
    # each step to its learning rate, so the reverse step is about η/lr of the main one
    # however small its gradient is beside J_src's. Needs eta_is_learning_rate.
    reverse_optimizer: bool = False
    # L_MMD = min(α, β·MMD) (Eq. 3); α=1, β=0.1 as Non-Transferable Learning.
    alpha: float = 1.0
    beta: float = 0.1
    # λ, the weight of KL(π_θ ‖ π_auth) on D_auth (Table 7's default).
    lam: float = 1e-3
    # minimize: keep π_θ close to π_auth (the text); printed: Eq. 2's literal + sign.
    kl_sign: str = "minimize"
    num_kernels: int = 5  # 1: single Gaussian kernel
    kernel_mul: float = 2.0
    # The MMD's cost grows with the square of its batch: it uses the first
    # `mmd_samples` transitions of each group's (shuffled) minibatch, a uniform
    # subsample; 0 uses them all. The paper's minibatch (64) is far below it.
    mmd_samples: int = 1024
    # Gradient through L_MMD in the product η·L_MMD·J_unauth (the literal Eq. 2), or
    # L_MMD as a weight only.
    mmd_weight_gradient: bool = False
    # Coefficient of +L_MMD in the objective (the text: "−L_MMD could increase the
    # distribution distance"); 0 drops that term.
    mmd_bonus: float = 1.0
    # Eq. 5: add β·L_MMD·(−log π(a|s)) to the rewards before GAE.
    advantage_mmd_bonus: bool = False
    # Ablations: each removes exactly its term.
    use_mmd: bool = True  # False: L_MMD -> 1 in the reverse weight, no MMD term
    use_kl: bool = True
    use_reverse: bool = True
    reverse_surrogate: str = "literal"  # see REVERSE_SURROGATES
    # False: the reverse term's gradient stops at the log-std, so it acts through the
    # state-dependent mean only. The log-std is one vector for every domain: lowering it
    # cannot be selective, and a thief undoes it in one line (transfer.reset_log_std).
    reverse_through_log_std: bool = True
    # False: the reverse term's gradient stops at the feature net's output z, so it moves
    # the mean head (and the log-std) only; the feature net, which the source states
    # share, learns from J_src, the KL and the MMD terms. (With mmd_weight_gradient, the
    # L_MMD factor's own gradient still reaches the feature net.)
    reverse_through_features: bool = True
    # False: the MMD's gradient stops at the source rows' features, so the +L_MMD bonus
    # (and with mmd_weight_gradient the weight's gradient) moves the unauthorized
    # group's features away from the source's, not the source's away from them.
    mmd_through_source_features: bool = True
    # random: Algorithm 2's "Randomize the parameters"; source: seed i starts from the
    # source stage's seed i (actor, critic and observation statistics), a warm start.
    start: str = "random"
    critic: str = "shared"  # see CRITICS
    statistics: str = "pooled"  # see STATISTICS

    def reverse_weight(self, learning_rate: float) -> float:
        """The weight of the reverse term in the one loss (1 with its own optimizer,
        whose learning rate is η)."""
        if self.reverse_optimizer:
            return 1.0
        return self.eta / learning_rate if self.eta_is_learning_rate else self.eta

    def validate(self) -> None:
        """Raise ValueError naming the first value out of range."""
        for key in ("eta", "alpha", "beta", "kernel_mul"):
            if not getattr(self, key) > 0:
                raise ValueError(f"tcrl.{key}={getattr(self, key)} must be > 0")
        if self.lam < 0:
            raise ValueError(f"tcrl.lam={self.lam} must be >= 0")
        if self.mmd_bonus < 0:
            raise ValueError(f"tcrl.mmd_bonus={self.mmd_bonus} must be >= 0")
        if self.mmd_samples < 0:
            raise ValueError(f"tcrl.mmd_samples={self.mmd_samples} must be >= 0 (0: all)")
        if self.num_kernels < 1:
            raise ValueError(f"tcrl.num_kernels={self.num_kernels} must be >= 1")
        if self.kl_sign not in KL_SIGNS:
            raise ValueError(f"tcrl.kl_sign={self.kl_sign!r}; allowed: {sorted(KL_SIGNS)}")
        if self.start not in STARTS:
            raise ValueError(f"tcrl.start={self.start!r}; allowed: {list(STARTS)}")
        if self.critic not in CRITICS:
            raise ValueError(f"tcrl.critic={self.critic!r}; allowed: {list(CRITICS)}")
        if self.statistics not in STATISTICS:
            raise ValueError(f"tcrl.statistics={self.statistics!r}; allowed: {list(STATISTICS)}")
        if self.reverse_surrogate not in REVERSE_SURROGATES:
            raise ValueError(f"tcrl.reverse_surrogate={self.reverse_surrogate!r}; allowed: "
                             f"{list(REVERSE_SURROGATES)}")
        if self.reverse_optimizer and not self.eta_is_learning_rate:
            raise ValueError("tcrl.reverse_optimizer=true makes tcrl.eta the reverse "
                             "optimizer's learning rate; it cannot go with "
                             "tcrl.eta_is_learning_rate=false (η as a weight)")


def paired_optimizer(main: optax.GradientTransformation,
                     reverse: optax.GradientTransformation) -> optax.GradientTransformation:
    """Steps on a pair (main gradients, reverse-term gradients), each with its own
    optimizer, and adds the two updates (`tcrl.reverse_optimizer`)."""

    def init(params):
        return main.init(params), reverse.init(params)

    def update(gradients, state, params=None):
        main_updates, main_state = main.update(gradients[0], state[0], params)
        reverse_updates, reverse_state = reverse.update(gradients[1], state[1], params)
        return jax.tree.map(jnp.add, main_updates, reverse_updates), (main_state, reverse_state)

    return optax.GradientTransformation(init, update)


@struct.dataclass
class AuthorizedData:
    """D_auth and π_auth's Gaussian on it (fixed during training)."""

    obs: jax.Array  # [n, obs] raw observations
    mean: jax.Array  # [n, act]
    log_std: jax.Array  # [n, act]


@struct.dataclass
class TCRLState(PPOState):
    authorized: AuthorizedData = None

    def policy(self) -> dict:
        """PPO's policy item: the unauthorized group's own critic stays out."""
        policy = super().policy()
        return {**policy, "params": {k: v for k, v in policy["params"].items()
                                     if k != UNAUTHORIZED_CRITIC}}


def draw_authorized_states(rollout, steps: int, size: int, key: jax.Array) -> dict:
    """D_auth: `size` of the states of a `steps`-long rollout of π_auth, drawn uniformly
    without replacement (in rollout order), so that they spread over its episodes
    rather than fill its first size / num_envs steps. `rollout(key, steps)` gives the
    transitions [steps, num_envs]. Returns `obs` and `episode_step`, the step of its
    episode each state was visited at (0 first)."""
    rollout_key, draw_key = jax.random.split(key)
    visited = rollout(rollout_key, steps)
    obs = visited.obs.reshape((-1, visited.obs.shape[-1]))
    picked = jnp.sort(jax.random.choice(draw_key, obs.shape[0], (size,), replace=False))
    return {"obs": obs[picked], "episode_step": visited.episode_length.reshape(-1)[picked] - 1}


def authorized_data(actor, policy: dict, obs: jax.Array, normalize) -> AuthorizedData:
    """π_auth (`policy`: params and obs_stats) evaluated once on the states `obs`."""
    mean, log_std, _ = actor.apply(policy["params"]["actor"], normalize(policy["obs_stats"], obs))
    return AuthorizedData(obs, mean, log_std)


def check_pairing(num_source_envs: int, num_unauthorized_envs: int) -> None:
    """TCRL pairs each source sample with an unauthorized one: equal env counts."""
    if num_source_envs != num_unauthorized_envs:
        raise ValueError(f"{num_source_envs} source and {num_unauthorized_envs} unauthorized "
                         "environments: TCRL pairs them, the counts must be equal")


class PairedTraining:
    """What the PPO and DQN versions of TCRL share on top of their base learner: the
    compile key, the reverse-term weight and the episode metrics split by domain group.
    Mixed in before the learner class."""

    def _key(self):
        return (super()._key(), dataclasses.astuple(self.tcrl), self.num_source_envs,
                self.authorized_size)

    @property
    def reverse_weight(self) -> float:
        return self.tcrl.reverse_weight(self.config.learning_rate)

    def episode_metrics(self, tr) -> dict[str, jax.Array]:
        """Source-group episodes under the plain names, unauthorized ones prefixed
        (environments are the last axis of `tr`)."""
        n = self.num_source_envs
        source = episode_metrics(tr.done[..., :n], tr.episode_return[..., :n],
                                 tr.episode_length[..., :n])
        unauthorized = episode_metrics(tr.done[..., n:], tr.episode_return[..., n:],
                                       tr.episode_length[..., n:])
        return {**source, **{f"unauthorized_{k}": v for k, v in unauthorized.items()}}


class TCRL(PairedTraining, PPO):
    """PPO whose loss is Eq. 2; `config.steps_per_collect` counts both domain groups."""

    def __init__(self, config: PPOConfig, tcrl: TCRLConfig, observation_size: int,
                 action_size: int, num_source_envs: int, num_unauthorized_envs: int,
                 authorized_size: int):
        tcrl.validate()
        check_pairing(num_source_envs, num_unauthorized_envs)
        if authorized_size < config.minibatch_size:
            raise ValueError(f"D_auth has {authorized_size} states, fewer than "
                             f"ppo.minibatch_size={config.minibatch_size}")
        self.tcrl = tcrl
        self.num_source_envs = num_source_envs
        self.authorized_size = authorized_size
        super().__init__(config, observation_size, action_size,
                         num_source_envs + num_unauthorized_envs)
        if tcrl.reverse_optimizer:
            self.optimizer = paired_optimizer(self.optimizer, self.clipped_adam(tcrl.eta))

    def minibatches_per_epoch(self) -> int:
        return self.config.steps_per_collect // 2 // self.config.minibatch_size

    def init(self, env, key: jax.Array, policy: dict | None = None) -> TCRLState:
        """As PPO's, with a zero D_auth of the right shape: set it with
        `state.replace(authorized=...)` (see `authorized_data`)."""
        base = super().init(env, key, policy)
        act = self.action_size
        empty = AuthorizedData(jnp.zeros((self.authorized_size, self.observation_size)),
                               jnp.zeros((self.authorized_size, act)),
                               jnp.zeros((self.authorized_size, act)))
        return TCRLState(**{f.name: getattr(base, f.name) for f in dataclasses.fields(base)},
                         authorized=empty)

    def training_params(self, params: dict) -> dict:
        """With tcrl.critic=per_group, the unauthorized group's critic starts as a copy of
        the policy's (fresh or the source stage's, tcrl.start)."""
        if self.tcrl.critic == "shared":
            return params
        return {**params, UNAUTHORIZED_CRITIC: params["critic"]}

    def _group_values(self, params, source_obs: jax.Array, unauthorized_obs: jax.Array,
                      axis: int) -> jax.Array:
        """Each group's critic values, concatenated along `axis` (one pass if shared)."""
        if self.tcrl.critic == "shared":
            return self.critic.apply(params["critic"],
                                     jnp.concatenate([source_obs, unauthorized_obs], axis))
        return jnp.concatenate([self.critic.apply(params["critic"], source_obs),
                                self.critic.apply(params[UNAUTHORIZED_CRITIC], unauthorized_obs)],
                               axis)

    @property
    def reward_groups(self) -> int:
        """tcrl.statistics=per_group: the source and the unauthorized group, each its own."""
        return 1 if self.tcrl.statistics == "pooled" else 2

    def normalized_states(self, obs: jax.Array) -> jax.Array:
        return obs if self.tcrl.statistics == "pooled" else obs[:, :self.num_source_envs]

    def values(self, params, obs: jax.Array) -> jax.Array:
        if self.tcrl.critic == "shared":
            return super().values(params, obs)
        n = self.num_source_envs
        return self._group_values(params, obs[:, :n], obs[:, n:], axis=1)

    def _split(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """[T, N, ...] -> source [T·n_s, ...] and unauthorized [T·n_u, ...]."""
        n = self.num_source_envs
        source, unauthorized = x[:, :n], x[:, n:]
        return (source.reshape((-1, *x.shape[2:])), unauthorized.reshape((-1, *x.shape[2:])))

    def shape_rewards(self, state: TCRLState, batch: dict) -> dict:
        """Eq. 5's bonus β·L_MMD·(−log π(a|s)) on every reward, when switched on."""
        if not self.tcrl.advantage_mmd_bonus:
            return batch
        _, _, z = self.actor.apply(state.params["actor"], batch["obs"])
        n, size = self.num_source_envs, self.config.minibatch_size
        z_source = z[:, :n].reshape((-1, z.shape[-1]))[:size]
        z_unauthorized = z[:, n:].reshape((-1, z.shape[-1]))[:size]
        l_mmd = terms.mmd_loss(self._mmd(z_source, z_unauthorized), self.tcrl.alpha,
                               self.tcrl.beta)
        bonus = self.tcrl.beta * l_mmd * -batch["log_prob"]
        return {**batch, "reward": batch["reward"] + bonus}

    def minibatches(self, state: TCRLState, batch: dict, advantage: jax.Array,
                    returns: jax.Array, key: jax.Array) -> dict:
        groups = {}
        source_key, unauthorized_key, authorized_key = jax.random.split(key, 3)
        for name, part, group_key in (("source", 0, source_key),
                                      ("unauthorized", 1, unauthorized_key)):
            flat = {k: self._split(batch[k])[part] for k in ("obs", "action", "log_prob")}
            flat["advantage"] = self._split(advantage)[part]
            flat["return"] = self._split(returns)[part]
            groups[name] = shuffled_minibatches(flat, group_key, self.num_minibatches)
        index = jax.random.randint(authorized_key,
                                   (self.num_minibatches, self.config.minibatch_size), 0,
                                   self.authorized_size)
        auth = state.authorized
        groups["authorized"] = {"obs": self.normalize(state.obs_stats, auth.obs[index]),
                                "mean": auth.mean[index], "log_std": auth.log_std[index]}
        return groups

    def _mmd(self, z_source: jax.Array, z_unauthorized: jax.Array) -> jax.Array:
        """MMD on at most `mmd_samples` rows of each group (they arrive shuffled)."""
        samples = self.tcrl.mmd_samples or z_source.shape[0]
        return terms.mmd(z_source[:samples], z_unauthorized[:samples], self.tcrl.num_kernels,
                         self.tcrl.kernel_mul)

    def loss(self, params, minibatch: dict):
        """−J_TCRL + vf_coef·(value loss on both groups) − ent_coef·entropy."""
        config, tcrl = self.config, self.tcrl
        source, unauthorized, auth = (minibatch[k] for k in
                                      ("source", "unauthorized", "authorized"))
        size = source["obs"].shape[0]
        # One actor pass over the three batches and (a shared critic) one critic pass over
        # the two groups: at the paper's minibatch of 64 the step is launch-bound, so fewer,
        # larger matmuls are what makes it cheap.
        obs = jnp.concatenate([source["obs"], unauthorized["obs"], auth["obs"]])
        row = jnp.arange(obs.shape[0])
        # The unauthorized rows, whose loss is the reverse term's.
        head_only = (None if tcrl.reverse_through_features else (row >= size) & (row < 2 * size))
        mean, log_std, z = self.actor.apply(params["actor"], obs, head_only)
        values = self._group_values(params, source["obs"], unauthorized["obs"], axis=0)
        parts = {}
        # negated_advantage: J_unauth becomes −J(−A), so that the subtracted reverse
        # term is +J(−A) (REVERSE_SURROGATES).
        unauthorized_sign = -1.0 if tcrl.reverse_surrogate == "negated_advantage" else 1.0
        # The unauthorized objective enters the loss only through the reverse term.
        reverse_log_std = (log_std if tcrl.reverse_through_log_std
                           else jax.lax.stop_gradient(log_std))
        for name, mb, rows, sign, group_log_std in (
                ("source", source, slice(0, size), 1.0, log_std),
                ("unauthorized", unauthorized, slice(size, 2 * size), unauthorized_sign,
                 reverse_log_std)):
            log_prob = networks.gaussian_log_prob(mean[rows], group_log_std[rows], mb["action"])
            objective, ratio = clipped_surrogate(log_prob, mb["log_prob"],
                                                 sign * mb["advantage"], config.clip_eps)
            objective = sign * objective
            parts[name] = {"objective": objective, "ratio": ratio,
                           "value_loss": jnp.mean((mb["return"] - values[rows]) ** 2),
                           "approx_kl": jnp.mean(mb["log_prob"] - log_prob)}
        z_source = (z[:size] if tcrl.mmd_through_source_features
                    else jax.lax.stop_gradient(z[:size]))
        mmd_value = self._mmd(z_source, z[size:2 * size])
        l_mmd = terms.mmd_loss(mmd_value, tcrl.alpha, tcrl.beta)
        kl = terms.gaussian_kl(mean[2 * size:], log_std[2 * size:], auth["mean"],
                               auth["log_std"]).mean()
        objective, term_values = terms.tcrl_objective(
            parts["source"]["objective"],
            parts["unauthorized"]["objective"] if tcrl.use_reverse else jnp.zeros(()),
            l_mmd if tcrl.use_mmd else jnp.ones(()),
            kl if tcrl.use_kl else jnp.zeros(()),
            self.reverse_weight, tcrl.lam, tcrl.mmd_weight_gradient,
            tcrl.mmd_bonus if tcrl.use_mmd else 0.0, KL_SIGNS[tcrl.kl_sign])
        value_loss = 0.5 * (parts["source"]["value_loss"] + parts["unauthorized"]["value_loss"])
        entropy = networks.gaussian_entropy(log_std[:size]).mean()
        loss = -objective + config.vf_coef * value_loss - config.ent_coef * entropy
        return loss, {**term_values, "tcrl_objective": objective,
                      "unauthorized_objective": parts["unauthorized"]["objective"],
                      "mmd": mmd_value, "l_mmd": l_mmd, "kl": kl, "value_loss": value_loss,
                      "entropy": entropy, "approx_kl": parts["source"]["approx_kl"],
                      "clip_fraction": jnp.mean(jnp.abs(parts["source"]["ratio"] - 1)
                                                > config.clip_eps)}

    def gradients(self, params, minibatch: dict):
        """The loss's gradient; with `tcrl.reverse_optimizer`, the pair (gradient of the
        loss without the reverse term, gradient of the reverse term L_MMD·J_unauth) from
        one forward pass."""
        if not self.tcrl.reverse_optimizer:
            return super().gradients(params, minibatch)

        def main_and_reverse(params):
            loss, metrics = self.loss(params, minibatch)
            reverse = metrics["reverse_term"]  # weight 1 here: the loss holds +L_MMD·J_unauth
            return jnp.stack([loss - reverse, reverse]), metrics

        # One forward pass, two pullbacks: jax.jacrev's vmap over the two cotangents made
        # XLA:CPU crash at a minibatch of 8,192 and took 4.5x one gradient at 1,024.
        _, pullback, metrics = jax.vjp(main_and_reverse, params, has_aux=True)
        (main,), (reverse,) = (pullback(jnp.array([1.0, 0.0])), pullback(jnp.array([0.0, 1.0])))
        return (main, reverse), metrics
