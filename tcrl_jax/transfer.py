"""The transfer attack (the paper's Section 5.4): what a thief gets by fine-tuning.

Three starting points — the PPO source policy, the TCRL policy and a fresh
initialization (PPO_Random) — are each fine-tuned by PPO with the from-scratch
settings on two target groups: the authorized domain, and `transfer.num_unauthorized_
domains` unauthorized domains drawn fresh from the randomization ranges with their
own key, so none was seen in training (spread over `env.num_source_envs`
environments, one or more each). Evaluations run on the group's first
`transfer.eval_domains` domains. Every fine-tune (starts x groups x seeds) runs in
one program, stage `transfer`: agent `agents_of(start, group, seeds)[s]` is seed s of
that start on that group. Each agent is also evaluated once before its fine-tune
(`loop.START_RETURNS`, step 0 of its curve): what a thief's copy scores on the targets as it
is. `transfer.attacker_critic` says whether a thief's copy holds the trained critic,
`transfer.reset_log_std` whether the thief resets its exploration first.
At the paper's 32 environments per fine-tune MJX is latency-bound, so the 3 starts
side by side cost little more than one.
"""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import numpy as np

from tcrl_jax import checkpoint, loop, randomization
from tcrl_jax import config as config_lib
from tcrl_jax.agents.ppo import PPO, with_log_std
from tcrl_jax.envs import domains as domains_lib
from tcrl_jax.logging import record_or_reuse_json

STARTS = ("ppo", "tcrl", "scratch")  # Table 1: PPO source, TCRL, PPO_Random
TRAINED_STAGE = {"ppo": "source", "tcrl": "tcrl"}  # each trained start: the stage that made it
GROUPS = ("authorized", "unauthorized")
TARGETS = "targets.json"


def target_domains(config: config_lib.Config) -> dict[str, list[domains_lib.Domain]]:
    """Each group's target domains: the authorized domain; fresh unauthorized draws."""
    key = jax.random.key(config.seed + 20)  # not a screening key: unseen domains
    return {"authorized": [config.authorized_domain()],
            "unauthorized": randomization.sample_domains(
                config, key, config.transfer.num_unauthorized_domains)}


def agents_of(start: str, group: str, num_seeds: int) -> list[int]:
    """The agents of the transfer stage that fine-tune `start` on `group`, by seed
    (start-major, then group, then seed)."""
    first = (STARTS.index(start) * len(GROUPS) + GROUPS.index(group)) * num_seeds
    return list(range(first, first + num_seeds))


def evaluation_indices(*groups: tuple[int, int, int]) -> np.ndarray:
    """The domain index of each of an evaluation's environments: the deterministic half
    and the sampling half alike hold, per group (first, count, episodes), `episodes`
    environments cycling through domains first .. first + count - 1."""
    half = np.concatenate([first + np.arange(episodes) % count
                           for first, count, episodes in groups])
    return np.concatenate([half, half])


def agent_envs(config: config_lib.Config, targets: dict) -> tuple[loop.PerSeed, loop.PerSeed]:
    """(training, evaluation) environments of every agent, in `agents_of` order: group
    g's environments cycle through its domains; evaluation cycles through the first
    `transfer.eval_domains` of them in each half (deterministic, stochastic)."""
    every = [d for group in GROUPS for d in targets[group]]
    env = config.env.make(every, 1)
    first = {"authorized": 0, "unauthorized": len(targets["authorized"])}
    train, evaluate = {}, {}
    for group in GROUPS:
        count = len(targets[group])
        shown = min(count, config.transfer.eval_domains)
        train[group] = first[group] + np.arange(config.env.num_source_envs) % count
        evaluate[group] = evaluation_indices((first[group], shown, config.eval_episodes))
    order = [group for _ in STARTS for group in GROUPS for _ in range(config.seeds)]
    return loop.PerSeed.from_indices(env, np.stack([train[g] for g in order])), \
        loop.PerSeed.from_indices(env, np.stack([evaluate[g] for g in order]))


def thiefs_copy(trained: dict, scratch: dict, settings: config_lib.TransferConfig) -> dict:
    """`trained` (policies, seed axis first) with what the thief replaces taken from
    `scratch`: the critic (`attacker_critic=fresh`), the actor's log-std (`reset_log_std`)."""
    copy = trained
    if settings.attacker_critic == "fresh":
        copy = {**copy, "params": {**copy["params"], "critic": scratch["params"]["critic"]}}
    if settings.reset_log_std:
        copy = with_log_std(copy, scratch["params"]["actor"]["params"]["log_std"])
    return copy


def trained_policies(config: config_lib.Config, run_dir: pathlib.Path,
                     ppo: PPO) -> dict[str, dict]:
    """The PPO source and TCRL policies as their stages saved them (seed axis first)."""
    return {start: checkpoint.load_policy(run_dir / stage, ppo.policy_template(),
                                          config.checkpoint_meta(start))
            for start, stage in TRAINED_STAGE.items()}


def starting_policies(config: config_lib.Config, run_dir: pathlib.Path, ppo: PPO) -> dict:
    """Every agent's starting policy, in `agents_of` order: seed s of its start. With
    `transfer.attacker_critic=fresh` the trained starts carry seed s of the scratch
    start's critic instead of their own; with `transfer.reset_log_std`, its log-std."""
    keys = jax.random.split(jax.random.key(config.seed + 21), config.seeds)
    scratch = loop.map_seeds(ppo.init_policy, (keys,))
    copies = {start: thiefs_copy(policy, scratch, config.transfer)
              for start, policy in trained_policies(config, run_dir, ppo).items()}
    per_start = []
    for start in STARTS:
        per_start += [copies.get(start, scratch)] * len(GROUPS)
    return jax.tree.map(lambda *x: np.concatenate([np.asarray(a) for a in x]), *per_start)


@dataclasses.dataclass(frozen=True)
class Attack:
    """What the transfer stage fine-tunes and evaluates, every agent in `agents_of` order."""

    ppo: PPO  # the thief's PPO, with the from-scratch settings and the attack's budget
    env: loop.PerSeed
    eval_env: loop.PerSeed
    policies: dict  # each agent's starting policy (`starting_policies`)
    keys: jax.Array  # each agent's training key
    eval_key: jax.Array  # the evaluations' key (step s: folded with s)


def prepare_attack(config: config_lib.Config, run_dir: pathlib.Path) -> Attack:
    """The transfer stage's inputs, its targets drawn once and kept in
    `run_dir`/transfer/TARGETS (a later call reads them back)."""
    drawn = {group: [d.to_json() for d in found]
             for group, found in target_domains(config).items()}
    recorded = record_or_reuse_json(run_dir / "transfer" / TARGETS, drawn, ValueError,
                                    "target domains")
    targets = {group: [domains_lib.Domain.from_json(d) for d in found]
               for group, found in recorded.items()}
    env, eval_env = agent_envs(config, targets)
    ppo_config = dataclasses.replace(config.ppo,
                                     total_env_steps=config.transfer.budget(config.ppo))
    meta = config.checkpoint_meta("ppo")
    ppo = PPO(ppo_config, meta.observation_size, meta.action_size, config.env.num_source_envs)
    num_agents = len(STARTS) * len(GROUPS) * config.seeds
    keys, eval_key = loop.keys_for_seeds(config.seed + 30, num_agents)
    return Attack(ppo, env, eval_env, starting_policies(config, run_dir, ppo), keys, eval_key)


def run_transfer_stage(config: config_lib.Config, run_dir: pathlib.Path) -> dict:
    """Evaluate every start on its targets, then fine-tune every start on both target
    groups in one program; the stage summary."""
    attack = prepare_attack(config, run_dir)
    ppo_config = attack.ppo.config
    spc = ppo_config.steps_per_collect
    # Host syncs no further apart than the evaluations: the curves' resolution.
    eval_every = config.transfer.resolved_eval_every(config.eval_every)
    per_call = loop.collects_between_syncs(config.steps_per_log, eval_every, spc)
    schedule = loop.Schedule(ppo_config.num_collects, per_call, spc, eval_every,
                             config.checkpoint_every,
                             config.checkpoint_env_state, config.eval_alongside())
    loop.evaluate_before_training(run_dir / "transfer", attack.ppo, attack.eval_env,
                                  attack.policies, attack.eval_key)
    return loop.run_stage(run_dir / "transfer", "transfer", attack.ppo, attack.env,
                          attack.eval_env, schedule,
                          config.checkpoint_meta("ppo", len(attack.keys)), attack.keys,
                          attack.eval_key, attack.policies)
