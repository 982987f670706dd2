"""TCRL with DQN (paper Section 5.2): Eq. 2 with J the DQN objective (Eq. 6).

J = −TD loss, so the reverse term η·L_MMD·J_unauth, subtracted, *raises* the TD error
on unauthorized-maze transitions. The KL term compares the softmax policies of the
Q-function and of the authorized Q-function on D_auth states. The same `TCRLConfig`
readings and ablation switches as the PPO version apply; the terms are the shared
functions of `tcrl.terms`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from tcrl_jax.agents.dqn import DQN, DQNConfig, DQNState, Replay, td_loss
from tcrl_jax.tcrl import terms
from tcrl_jax.tcrl.trainer import KL_SIGNS, PairedTraining, TCRLConfig, check_pairing


def check_readings(tcrl: TCRLConfig) -> None:
    """Raise ValueError for a `TCRLConfig` reading that only the PPO version has."""
    if tcrl.reverse_surrogate != "literal":
        raise ValueError(f"tcrl.reverse_surrogate={tcrl.reverse_surrogate} is for the PPO "
                         "version; TCRL-DQN's J is the TD loss, which has no clipping")
    if tcrl.reverse_optimizer:
        raise ValueError("tcrl.reverse_optimizer=true is for the PPO version; TCRL-DQN "
                         "weighs its reverse term in its one loss")
    if not tcrl.reverse_through_log_std:
        raise ValueError("tcrl.reverse_through_log_std=false is for the PPO version; "
                         "TCRL-DQN's policy has no log-std")
    if not tcrl.reverse_through_features:
        raise ValueError("tcrl.reverse_through_features=false is for the PPO version; "
                         "TCRL-DQN's Q-network has no separate policy head")
    if not tcrl.mmd_through_source_features:
        raise ValueError("tcrl.mmd_through_source_features=false is for the PPO version; "
                         "TCRL-DQN keeps Eq. 3's MMD through both groups' features")
    if tcrl.advantage_mmd_bonus:
        raise ValueError("tcrl.advantage_mmd_bonus=true is for the PPO version; TCRL-DQN "
                         "has no advantages (its targets are TD targets)")
    if tcrl.mmd_samples != TCRLConfig.mmd_samples:
        raise ValueError(f"tcrl.mmd_samples={tcrl.mmd_samples} is for the PPO version; "
                         "TCRL-DQN's MMD uses each replay batch whole (dqn.batch_size)")


@struct.dataclass
class TCRLDQNState(DQNState):
    unauthorized_replay: Replay = None
    authorized_obs: jax.Array = None  # D_auth states
    authorized_logits: jax.Array = None  # the authorized Q-function on them


class TCRLDQN(PairedTraining, DQN):
    """The first `num_source_envs` environments play the source maze, the rest the
    unauthorized one; each group fills its own replay buffer."""

    def __init__(self, config: DQNConfig, tcrl: TCRLConfig, observation_size: int,
                 num_actions: int, num_source_envs: int, num_unauthorized_envs: int,
                 authorized_size: int):
        tcrl.validate()
        check_readings(tcrl)
        check_pairing(num_source_envs, num_unauthorized_envs)
        self.tcrl, self.num_source_envs, self.authorized_size = (tcrl, num_source_envs,
                                                                 authorized_size)
        super().__init__(config, observation_size, num_actions,
                         num_source_envs + num_unauthorized_envs)

    def init(self, env, key: jax.Array, policy: dict | None = None) -> TCRLDQNState:
        """As DQN's, with the buffer split in two halves and D_auth zeroed (the stage
        sets it)."""
        base = super().init(env, key, policy)
        half = max(1, self.config.buffer_size // 2)
        fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
        fields["replay"] = Replay.create(half, self.observation_size)
        return TCRLDQNState(
            **fields, unauthorized_replay=Replay.create(half, self.observation_size),
            authorized_obs=jnp.zeros((self.authorized_size, self.observation_size)),
            authorized_logits=jnp.zeros((self.authorized_size, self.num_actions)))

    def loss(self, params, target_params, batch: dict):
        """−J_TCRL with J = −TD loss; batch = {"source", "unauthorized", "authorized"}."""
        tcrl, gamma = self.tcrl, self.config.gamma
        source_td, z_source = td_loss(self.q_network, params, target_params, batch["source"],
                                      gamma)
        unauthorized_td, z_unauthorized = td_loss(self.q_network, params, target_params,
                                                  batch["unauthorized"], gamma)
        mmd_value = terms.mmd(z_source, z_unauthorized, tcrl.num_kernels, tcrl.kernel_mul)
        l_mmd = terms.mmd_loss(mmd_value, tcrl.alpha, tcrl.beta)
        q_auth, _ = self.q_network.apply(params, batch["authorized"]["obs"])
        kl = terms.categorical_kl(q_auth, batch["authorized"]["logits"]).mean()
        objective, term_values = terms.tcrl_objective(
            -source_td, -unauthorized_td if tcrl.use_reverse else jnp.zeros(()),
            l_mmd if tcrl.use_mmd else jnp.ones(()), kl if tcrl.use_kl else jnp.zeros(()),
            self.reverse_weight, tcrl.lam, tcrl.mmd_weight_gradient,
            tcrl.mmd_bonus if tcrl.use_mmd else 0.0, KL_SIGNS[tcrl.kl_sign])
        return -objective, {**term_values, "td_loss": source_td,
                            "unauthorized_td_loss": unauthorized_td, "mmd": mmd_value,
                            "l_mmd": l_mmd, "kl": kl}

    def _add(self, state: TCRLDQNState, tr, action) -> TCRLDQNState:
        n = self.num_source_envs
        source = state.replay.add(tr.obs[:n], action[:n], tr.reward[:n], tr.next_obs[:n],
                                  tr.terminated[:n])
        unauthorized = state.unauthorized_replay.add(tr.obs[n:], action[n:], tr.reward[n:],
                                                     tr.next_obs[n:], tr.terminated[n:])
        return state.replace(replay=source, unauthorized_replay=unauthorized)

    def _sample(self, state: TCRLDQNState, key: jax.Array) -> dict:
        source_key, unauthorized_key, authorized_key = jax.random.split(key, 3)
        size = self.config.batch_size
        index = jax.random.randint(authorized_key, (size,), 0, self.authorized_size)
        return {"source": state.replay.sample(source_key, size),
                "unauthorized": state.unauthorized_replay.sample(unauthorized_key, size),
                "authorized": {"obs": state.authorized_obs[index],
                               "logits": state.authorized_logits[index]}}
