"""Pipeline stages and the run folder.

Built so far: the `source` stage (PPO on the source domain). A run folder holds
`config.json` (the resolved configuration), `metrics.csv`, `tensorboard/` and
`source/summary.json`. The folder is created only after the configuration is
validated, and `config.json` is written atomically.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import time

import jax
import numpy as np

from tcrl_jax import config as config_lib
from tcrl_jax.agents.ppo import PPO
from tcrl_jax.envs import batched
from tcrl_jax.logging import MetricsLogger, Progress


def write_json(path: pathlib.Path, payload) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    tmp.replace(path)


def new_run_dir(config: config_lib.Config) -> pathlib.Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_dir = pathlib.Path(config.run_root) / f"{config.env.name}-ppo-seed{config.seed}-{stamp}"
    run_dir.mkdir(parents=True, exist_ok=False)
    write_json(run_dir / "config.json", config_lib.to_dict(config))
    return run_dir


def run_source_stage(config: config_lib.Config, run_dir: pathlib.Path) -> dict:
    """PPO on `env.num_source_envs` environments of the source domain."""
    env = batched.make_env([config.source_domain()], config.env.num_source_envs,
                           config.env.episode_length)
    ppo = PPO(config.ppo, env.observation_size, env.action_size, env.num_envs)
    collects_per_call = config.steps_per_log // config.ppo.steps_per_collect
    calls = math.ceil(config.ppo.num_collects / collects_per_call)
    train = jax.jit(lambda env, state: ppo.steps(env, state, collects_per_call))
    state = jax.jit(ppo.init)(env, jax.random.key(config.seed))
    total = calls * collects_per_call * config.ppo.steps_per_collect
    logger, progress = MetricsLogger(run_dir), Progress("source", total)
    last_return, started = float("nan"), time.perf_counter()
    try:
        for _ in range(calls):
            state, metrics = train(env, state)
            metrics = jax.tree.map(np.asarray, metrics)
            finished = metrics["episodes"].sum()
            if finished > 0:  # mean over the episodes completed in this call
                last_return = float(np.nansum(metrics["episode_return"] * metrics["episodes"])
                                    / finished)
            row = {k: float(np.nanmean(v)) for k, v in metrics.items() if k != "env_steps"}
            row["episode_return"] = last_return
            step = int(state.env_steps)
            logger.log(step, row)
            progress.update(step, last_return)
    finally:
        progress.close()
        logger.close()
    summary = {"env_steps": int(state.env_steps), "final_episode_return": last_return,
               "wall_s": round(time.perf_counter() - started, 1),
               "ppo": dataclasses.asdict(config.ppo)}
    (run_dir / "source").mkdir(exist_ok=True)
    write_json(run_dir / "source" / "summary.json", summary)
    return summary
