"""env=maze: the paper's Section 5.2 with DQN, start to finish in minutes on a CPU.

Stages, each a folder of the run folder, skipped when finished and rerun when not
(a stage takes seconds, so it checkpoints only at its end):
- `source`: DQN on the source maze (both goals), `seeds` agents in one program.
- `authorized`: source seed 0 fine-tuned on the authorized maze (π_auth); then
  D_auth: `authorized_dataset_size` states that π_auth visits acting ε-greedily
  (`maze.dataset_epsilon`) over a rollout of one episode length (as the MuJoCo
  pipeline's), with its Q-values on them (`dataset.npz`).
- `tcrl`: TCRL-DQN (Eq. 2 with the DQN objective) from a fresh initialization,
  `env.num_source_envs` source and as many unauthorized mazes.
- `transfer/<target>`: the attack. DQN source, TCRL and a fresh initialization are
  fine-tuned on the target with the same budget (`maze.finetune_env_steps`) and the
  from-scratch DQN settings, all in one program: agent `i` is start
  `STARTS[i // seeds]`, seed `i % seeds`.
- the report (`report.md`, `report/`): `tcrl_jax.report.write_maze_report`.
"""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from tcrl_jax import checkpoint, loop
from tcrl_jax import config as config_lib
from tcrl_jax.agents.dqn import DQN
from tcrl_jax.envs import maze
from tcrl_jax.logging import read_npz, write_npz
from tcrl_jax.tcrl.dqn import TCRLDQN
from tcrl_jax.tcrl.trainer import draw_authorized_states

STARTS = ("dqn_source", "tcrl", "scratch")
AUTHORIZED_DATASET = "dataset.npz"


def _schedule(config: config_lib.Config, total_env_steps: int, num_envs: int) -> loop.Schedule:
    """`total_env_steps` over `num_envs` mazes; one collect = one step of every maze."""
    per_call = config.steps_per_log // config.env.num_source_envs
    return loop.Schedule(total_env_steps // num_envs, per_call, num_envs, config.eval_every,
                         config.checkpoint_every, config.checkpoint_env_state)


def _eval_env(config: config_lib.Config, layout: str) -> maze.MazeEnv:
    return maze.make_maze_env([layout], 2 * config.eval_episodes)


def _dqn(config: config_lib.Config, env: maze.MazeEnv, total_env_steps: int) -> DQN:
    dqn_config = dataclasses.replace(config.dqn, total_env_steps=total_env_steps)
    return DQN(dqn_config, env.observation_size, env.action_size, env.num_envs)


def _policies(config: config_lib.Config, stage_dir: pathlib.Path, agent: DQN) -> dict:
    return checkpoint.load_policy(stage_dir, agent.policy_template(), config.checkpoint_meta())


def run_source_stage(config: config_lib.Config, run_dir: pathlib.Path) -> dict:
    """DQN on `env.num_source_envs` source mazes."""
    env = maze.make_maze_env([config.maze.source], config.env.num_source_envs)
    agent = _dqn(config, env, config.dqn.total_env_steps)
    keys, eval_key = loop.keys_for_seeds(config.seed, config.seeds)
    return loop.run_stage(run_dir / "source", "source", agent, env,
                          _eval_env(config, config.maze.source),
                          _schedule(config, config.dqn.total_env_steps, env.num_envs),
                          config.checkpoint_meta(), keys, eval_key)


def run_authorized_stage(config: config_lib.Config, run_dir: pathlib.Path) -> dict:
    """Fine-tune source seed 0 on the authorized maze (π_auth), then collect D_auth."""
    env = maze.make_maze_env([config.maze.authorized], config.env.num_source_envs)
    agent = _dqn(config, env, config.authorized_env_steps)
    stage_dir = run_dir / "authorized"
    source = _policies(config, run_dir / "source", agent)
    start = loop.broadcast_seeds(jax.tree.map(lambda x: x[0], source), 1)
    keys, eval_key = loop.keys_for_seeds(config.seed + 1, 1)
    summary = loop.run_stage(stage_dir, "authorized", agent, env,
                             _eval_env(config, config.maze.authorized),
                             _schedule(config, config.authorized_env_steps, env.num_envs),
                             config.checkpoint_meta(num_seeds=1), keys, eval_key, start)
    dataset = stage_dir / AUTHORIZED_DATASET
    if not dataset.exists():
        params = jax.tree.map(lambda x: x[0], checkpoint.load_policy(
            stage_dir, agent.policy_template(), config.checkpoint_meta(num_seeds=1)))["params"]
        act = agent.epsilon_greedy(params, config.maze.dataset_epsilon)
        drawn = jax.jit(lambda k: draw_authorized_states(
            lambda rk, steps: env.rollout(env.reset(), rk, act, steps)[1],
            config.authorized_rollout_steps(env.episode_length),
            config.authorized_dataset_size, k))(jax.random.key(config.seed + 2))
        logits = agent.q_network.apply(params, drawn["obs"])[0]
        write_npz(dataset, logits=np.asarray(logits), **jax.tree.map(np.asarray, drawn))
    return summary


def load_authorized_dataset(config: config_lib.Config, run_dir: pathlib.Path) -> dict:
    """D_auth, the authorized stage's states and π_auth's Q-values on them, checked
    against this run's shapes."""
    meta = config.checkpoint_meta()
    size = config.authorized_dataset_size
    try:
        return read_npz(run_dir / "authorized" / AUTHORIZED_DATASET,
                        {"obs": (size, meta.observation_size),
                         "logits": (size, meta.action_size)})
    except ValueError as error:
        raise config_lib.ConfigError(f"D_auth: {error} (authorized_dataset_size, the "
                                     "observation size / the number of actions)") from None


# What a finished stage left that later stages read, and how to check it
# (pipeline.check_resumed_inputs).
FINISHED_OUTPUTS = {"authorized": load_authorized_dataset}


def run_tcrl_stage(config: config_lib.Config, run_dir: pathlib.Path) -> dict:
    """TCRL-DQN from a fresh initialization on source + unauthorized mazes, as many
    iterations as the source stage (twice its env steps)."""
    n = config.env.num_source_envs
    env = maze.make_maze_env([config.maze.source, config.maze.unauthorized], [n, n])
    total = 2 * config.dqn.total_env_steps
    agent = TCRLDQN(dataclasses.replace(config.dqn, total_env_steps=total), config.tcrl,
                    env.observation_size, env.action_size, n, n,
                    config.authorized_dataset_size)
    data = load_authorized_dataset(config, run_dir)
    fixed = {"authorized_obs": jnp.asarray(data["obs"]),
             "authorized_logits": jnp.asarray(data["logits"])}
    keys, eval_key = loop.keys_for_seeds(config.seed + 4, config.seeds)
    return loop.run_stage(run_dir / "tcrl", "tcrl", agent, env,
                          _eval_env(config, config.maze.source),
                          _schedule(config, total, env.num_envs), config.checkpoint_meta(),
                          keys, eval_key,
                          fixed=jax.tree.map(lambda x: loop.broadcast_seeds(x, config.seeds),
                                             fixed))


def transfer_starts(config: config_lib.Config, run_dir: pathlib.Path, agent: DQN) -> dict:
    """The starting policies of the attack, [len(STARTS) x seeds] in STARTS order."""
    scratch_keys = jax.random.split(jax.random.key(config.seed + 5), config.seeds)
    scratch = loop.map_seeds(agent.init_policy, (scratch_keys,))
    starts = [_policies(config, run_dir / "source", agent),
              _policies(config, run_dir / "tcrl", agent), scratch]
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *starts)


def run_transfer_stage(config: config_lib.Config, run_dir: pathlib.Path) -> dict:
    """Fine-tune every start on every `maze.transfer_targets` layout."""
    summaries, starts = {}, None
    for index, target in enumerate(config.maze.transfer_targets):
        env = maze.make_maze_env([target], config.env.num_source_envs)
        agent = _dqn(config, env, config.maze.finetune_env_steps)
        starts = transfer_starts(config, run_dir, agent) if starts is None else starts
        num_agents = len(STARTS) * config.seeds
        keys, eval_key = loop.keys_for_seeds(config.seed + 10 + index, num_agents)
        summaries[target] = loop.run_stage(
            run_dir / "transfer" / target, f"transfer/{target}", agent, env,
            _eval_env(config, target),
            _schedule(config, config.maze.finetune_env_steps, env.num_envs),
            config.checkpoint_meta("dqn", num_agents), keys, eval_key, starts)
    return {"env_steps": config.maze.finetune_env_steps, "num_seeds": config.seeds,
            "targets": summaries}


def run_report_stage(config: config_lib.Config, run_dir: pathlib.Path) -> dict:
    from tcrl_jax import report

    return {} if report.kept(config, run_dir) else report.write_maze_report(config, run_dir)


def stages_for(config: config_lib.Config) -> list[tuple[str, callable]]:
    return [("source", run_source_stage), ("authorized", run_authorized_stage),
            ("tcrl", run_tcrl_stage), ("transfer", run_transfer_stage),
            ("report", run_report_stage)]
