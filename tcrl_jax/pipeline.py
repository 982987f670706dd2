"""The run folder and the pipeline's stages.

Built so far: the `source` stage (PPO on the source domain, `seeds` agents in one
program). A run folder holds `config.json` (the resolved configuration, written
atomically once it is validated) and one folder per stage with `metrics.csv`,
`tensorboard/`, `checkpoints/` and, once finished, `summary.json`.
`resume=<run folder>` re-enters the folder: finished stages are skipped, an
unfinished one continues from its latest checkpoint.
"""

from __future__ import annotations

import pathlib
import time

import jax

from tcrl_jax import checkpoint, loop
from tcrl_jax import config as config_lib
from tcrl_jax.agents.ppo import PPO
from tcrl_jax.envs import batched
from tcrl_jax.logging import write_json


def run_dir_for(config: config_lib.Config) -> pathlib.Path:
    """The run folder: the one being resumed, or a new one (created here)."""
    if config.resume:
        return pathlib.Path(config.resume)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    seeds = f"x{config.seeds}" if config.seeds > 1 else ""
    run_dir = (pathlib.Path(config.run_root)
               / f"{config.env.name}-{config.algo}-seed{config.seed}{seeds}-{stamp}")
    run_dir.mkdir(parents=True, exist_ok=False)
    write_json(run_dir / config_lib.RUN_CONFIG, config_lib.to_dict(config))
    return run_dir


def starting_policy(config: config_lib.Config, ppo: PPO) -> dict | None:
    """`init_from`'s policy, copied to every seed; None for a fresh start."""
    if not config.init_from:
        return None
    policies = checkpoint.load_policy(config.init_from, ppo.policy_template(),
                                      config.checkpoint_meta())
    one = jax.tree.map(lambda x: x[config.init_from_seed], policies)
    return loop.broadcast_seeds(one, config.seeds)


def run_source_stage(config: config_lib.Config, run_dir: pathlib.Path) -> dict:
    """PPO on `env.num_source_envs` environments of the source domain."""
    source = config.source_domain()
    env = batched.make_env([source], config.env.num_source_envs, config.env.episode_length)
    eval_env = batched.make_env([source], 2 * config.eval_episodes, config.env.episode_length)
    ppo = PPO(config.ppo, env.observation_size, env.action_size, env.num_envs)
    schedule = loop.Schedule(config.ppo.num_collects,
                             config.steps_per_log // config.ppo.steps_per_collect,
                             config.ppo.steps_per_collect, config.eval_every,
                             config.checkpoint_every)
    keys, eval_key = loop.keys_for_seeds(config.seed, config.seeds)
    return loop.run_stage(run_dir / "source", "source", ppo, env, eval_env, schedule,
                          config.checkpoint_meta(), keys, eval_key,
                          starting_policy(config, ppo))
