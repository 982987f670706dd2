"""The run folder and the pipeline's stages.

Stages: `source` (PPO on the source domain, `seeds` agents in one program); with
algo=tcrl also `authorized` (source seed 0 fine-tuned on the authorized domain:
π_auth, then D_auth collected by it), `randomization` (Algorithm 1's screening,
randomization.py; skipped when domains.unauthorized names a file), `tcrl`
(Algorithm 2 from a fresh initialization, against the unauthorized domains),
`transfer` (the attack, transfer.py) and `report` (report.py: Fig. 6, Fig. 7,
Table 1). `stage=NAME` runs one stage once those before it have finished. A run folder holds `config.json` (the resolved configuration, written
atomically once it is validated) and one folder per stage with `metrics.csv`,
`tensorboard/`, `checkpoints/` and, once finished, `summary.json`.
`resume=<run folder>` re-enters the folder: finished stages are skipped, an
unfinished one continues from its latest checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
from collections.abc import Sequence
from typing import NamedTuple

import jax
import numpy as np

from tcrl_jax import checkpoint, loop, randomization, sharding
from tcrl_jax import config as config_lib
from tcrl_jax.agents.ppo import PPO, PPOConfig, with_log_std
from tcrl_jax.envs import batched, physics
from tcrl_jax.envs import domains as domains_lib
from tcrl_jax.tcrl.trainer import TCRL, authorized_data, draw_authorized_states
from tcrl_jax.logging import duration, read_npz, write_json, write_npz
from tcrl_jax.provenance import provenance


PROVENANCE = "provenance.json"


def run_name_prefix(config: config_lib.Config) -> str:
    """How the trainer's run folders of `config` begin: `<env>-<algo>-seed`, then the seed,
    the seed count and the start time (run_dir_for)."""
    return f"{config.env.name}-{config.algo}-seed"


def run_dir_for(config: config_lib.Config) -> pathlib.Path:
    """The run folder: the one being resumed, or a new one (created here). Each start
    appends its command, device, versions, commit and date to provenance.json."""
    if config.resume:
        run_dir = pathlib.Path(config.resume)
    else:
        # Every process of a multi-process job names the folder by process 0's clock.
        stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(sharding.agree(int(time.time()))))
        seeds = f"x{config.seeds}" if config.seeds > 1 else ""
        run_dir = (pathlib.Path(config.run_root)
                   / f"{run_name_prefix(config)}{config.seed}{seeds}-{stamp}")
        if sharding.is_primary():
            # Made complete under another name, then renamed: a kill leaves either no run
            # folder or one with its config.json, which resume= can read.
            if run_dir.exists():
                raise FileExistsError(f"run folder {run_dir} exists already")
            staging = run_dir.with_name(f".{run_dir.name}.creating")
            staging.mkdir(parents=True)
            write_json(staging / config_lib.RUN_CONFIG, config_lib.to_dict(config))
            staging.rename(run_dir)
    history_path = run_dir / PROVENANCE
    history = json.loads(history_path.read_text()) if history_path.exists() else []
    write_json(history_path, history + [provenance()])
    sharding.barrier("run folder")
    return run_dir


def starting_policy(config: config_lib.Config, ppo: PPO) -> dict | None:
    """`init_from`'s policy, copied to every seed (with `init_from_reset_log_std`, its
    log-std set to `ppo.init_log_std`); None for a fresh start."""
    if not config.init_from:
        return None
    policies = checkpoint.load_policy(config.init_from, ppo.policy_template(),
                                      config.checkpoint_meta())
    one = jax.tree.map(lambda x: x[config.init_from_seed], policies)
    if config.init_from_reset_log_std:
        one = with_log_std(one, config.ppo.init_log_std)
    return loop.broadcast_seeds(one, config.seeds)


def _schedule(config: config_lib.Config, ppo_config: PPOConfig,
              source_steps_per_collect: int) -> loop.Schedule:
    return loop.Schedule(ppo_config.num_collects,
                         config.steps_per_log // source_steps_per_collect,
                         ppo_config.steps_per_collect, config.eval_every,
                         config.checkpoint_every, config.checkpoint_env_state,
                         config.eval_alongside())


def _eval_env(config: config_lib.Config, domain) -> batched.BatchedEnv:
    return config.env.make([domain], 2 * config.eval_episodes)


def run_source_stage(config: config_lib.Config, run_dir: pathlib.Path) -> dict:
    """PPO on `env.num_source_envs` environments of the source domain."""
    source = config.source_domain()
    env = config.env.make([source], config.env.num_source_envs)
    ppo = PPO(config.ppo, env.observation_size, env.action_size, env.num_envs)
    keys, eval_key = loop.keys_for_seeds(config.seed, config.seeds)
    return loop.run_stage(run_dir / "source", "source", ppo, env, _eval_env(config, source),
                          _schedule(config, config.ppo, config.ppo.steps_per_collect),
                          config.checkpoint_meta("ppo"), keys, eval_key,
                          starting_policy(config, ppo))


AUTHORIZED_DATASET = "dataset.npz"


def run_authorized_stage(config: config_lib.Config, run_dir: pathlib.Path) -> dict:
    """Fine-tune source seed 0 on the authorized domain (π_auth), then collect D_auth:
    `authorized_dataset_size` states visited by π_auth (sampling) on that domain, drawn
    from a rollout of `Config.authorized_rollout_steps` (`draw_authorized_states`)."""
    authorized = config.authorized_domain()
    env = config.env.make([authorized], config.env.num_source_envs)
    ppo_config = dataclasses.replace(config.ppo, total_env_steps=config.authorized_env_steps)
    ppo = PPO(ppo_config, env.observation_size, env.action_size, env.num_envs)
    stage_dir = run_dir / "authorized"
    source = checkpoint.load_policy(run_dir / "source", ppo.policy_template(),
                                    config.checkpoint_meta("ppo"))
    start = loop.broadcast_seeds(jax.tree.map(lambda x: x[0], source), 1)
    keys, eval_key = loop.keys_for_seeds(config.seed + 1, 1)
    summary = loop.run_stage(stage_dir, "authorized", ppo, env, _eval_env(config, authorized),
                             _schedule(config, ppo_config, ppo_config.steps_per_collect),
                             config.checkpoint_meta("ppo", 1), keys, eval_key, start)
    dataset = stage_dir / AUTHORIZED_DATASET
    if not dataset.exists():
        policy = jax.tree.map(lambda x: x[0], checkpoint.load_policy(
            stage_dir, ppo.policy_template(), config.checkpoint_meta("ppo", 1)))
        act = ppo.policy(policy["params"], policy["obs_stats"])
        draw = jax.jit(lambda k: draw_authorized_states(
            lambda rk, steps: env.rollout(env.reset(rk), rk, act, steps)[1],
            config.authorized_rollout_steps(env.episode_length),
            config.authorized_dataset_size, k))
        write_npz(dataset, **jax.tree.map(np.asarray, draw(jax.random.key(config.seed + 2))))
    return summary


UNAUTHORIZED_DOMAINS = "unauthorized_domains.json"


def unauthorized_domains(config: config_lib.Config, stage_dir: pathlib.Path) -> list:
    """The configured unauthorized domains, or the first `env.num_unauthorized_domains`
    accepted by the randomization stage; saved in the stage folder, which a resume
    reads back."""
    saved = stage_dir / UNAUTHORIZED_DOMAINS
    if saved.exists():
        return read_saved_domains(config, saved)
    found = config.unauthorized_domains()
    if found is None:
        found = randomization.accepted_domains(stage_dir.parent, config.env.name,
                                               config.env.num_unauthorized_domains)
    stage_dir.mkdir(parents=True, exist_ok=True)
    write_json(saved, [d.to_json() for d in found])
    return found


def read_saved_domains(config: config_lib.Config, path: pathlib.Path) -> list:
    """The unauthorized domains a TCRL stage saved, checked against this run."""
    try:
        found = [domains_lib.Domain.from_json(d) for d in json.loads(path.read_text())]
    except (ValueError, KeyError, TypeError, AttributeError) as error:
        raise config_lib.ConfigError(f"{path} is not a list of domains: {error}") from None
    try:
        domains_lib.check_robot(found, config.env.name)
    except ValueError as error:
        raise config_lib.ConfigError(f"{path}: {error}") from None
    if len(found) != config.env.num_unauthorized_domains:
        raise config_lib.ConfigError(
            f"{path} lists {len(found)} domain(s); this run needs "
            f"env.num_unauthorized_domains={config.env.num_unauthorized_domains}")
    return found


def load_authorized_dataset(config: config_lib.Config, run_dir: pathlib.Path) -> np.ndarray:
    """D_auth, the authorized stage's states, checked against this run's shape:
    (authorized_dataset_size, the observation size)."""
    wanted = (config.authorized_dataset_size, config.checkpoint_meta("ppo").observation_size)
    try:
        return read_npz(run_dir / "authorized" / AUTHORIZED_DATASET, {"obs": wanted})["obs"]
    except ValueError as error:
        raise config_lib.ConfigError(f"D_auth: {error} (authorized_dataset_size, the "
                                     "observation size)") from None


def tcrl_eval_env(config: config_lib.Config, source, unauthorized: list
                  ) -> tuple[batched.BatchedEnv, dict[str, int]]:
    """TCRL's evaluation environments and their groups: in each half (deterministic,
    then sampling) `eval_episodes` source environments, then at least as many cycling
    through the unauthorized domains, rounded up to a whole number of cycles (each
    domain weighs the same), so that Fig. 6's unauthorized curve is an evaluation of
    the policy as the source's is, not its training episodes."""
    from tcrl_jax.transfer import evaluation_indices

    episodes, count = config.eval_episodes, len(unauthorized)
    unauthorized_episodes = -(-episodes // count) * count
    index = evaluation_indices((0, 1, episodes), (1, count, unauthorized_episodes))
    env = config.env.make([source, *unauthorized], 1)
    return (env.replace(domain_index=jax.numpy.asarray(index, np.int32)),
            {"source": episodes, "unauthorized": unauthorized_episodes})


def tcrl_starting_policy(config: config_lib.Config, run_dir: pathlib.Path,
                         trainer: TCRL) -> dict | None:
    """TCRL's starting policies: None (a fresh initialization, Algorithm 2) or, with
    tcrl.start=source, the source stage's, seed for seed."""
    if config.tcrl.start == "random":
        return None
    return checkpoint.load_policy(run_dir / "source", trainer.policy_template(),
                                  config.checkpoint_meta("ppo"))


def run_tcrl_stage(config: config_lib.Config, run_dir: pathlib.Path) -> dict:
    """Algorithm 2: TCRL from a fresh initialization (or the source policies,
    tcrl.start) on the source + unauthorized batch, with π_auth and D_auth from the
    authorized stage. Each iteration collects
    ppo.steps_per_collect source and as many unauthorized transitions, so it runs as
    many iterations as the source stage (twice its env steps)."""
    stage_dir = run_dir / "tcrl"
    source, unauthorized = config.source_domain(), unauthorized_domains(config, stage_dir)
    env = config.env.make_mixed(source, unauthorized)
    ppo_config = dataclasses.replace(config.ppo,
                                     steps_per_collect=2 * config.ppo.steps_per_collect,
                                     total_env_steps=2 * config.ppo.total_env_steps)
    n = config.env.num_source_envs
    trainer = TCRL(ppo_config, config.tcrl, env.observation_size, env.action_size, n,
                   env.num_envs - n, config.authorized_dataset_size)
    pi_auth = jax.tree.map(lambda x: x[0], checkpoint.load_policy(
        run_dir / "authorized", trainer.policy_template(), config.checkpoint_meta("ppo", 1)))
    states = load_authorized_dataset(config, run_dir)
    authorized = authorized_data(trainer.actor, pi_auth, jax.numpy.asarray(states),
                                 trainer.normalize)
    keys, eval_key = loop.keys_for_seeds(config.seed + 4, config.seeds)
    eval_env, eval_groups = tcrl_eval_env(config, source, unauthorized)
    return loop.run_stage(stage_dir, "tcrl", trainer, env, eval_env,
                          _schedule(config, ppo_config, config.ppo.steps_per_collect),
                          config.checkpoint_meta("tcrl"), keys, eval_key,
                          tcrl_starting_policy(config, run_dir, trainer),
                          fixed={"authorized": loop.broadcast_seeds(authorized, config.seeds)},
                          eval_groups=eval_groups)


class CpuRate(NamedTuple):
    """A robot's cost on a 2-core CPU without an accelerator: env steps per second with
    the default line-search cap (4) and with the environment's own setting
    (env.line_search_iterations=0), the TCRL stage's with the cap, and seconds to
    compile a stage and run its first call."""

    capped: int
    own: int
    tcrl_capped: int
    compile_s: int


# The rates of a paper-sized PPO run (32 envs, Tianshou settings; the same on ant and
# humanoid, whose own setting is 4) from experiments/results/
# bench_throughput_<robot>_cpurate_{cap4,own}.json (`--parts vmapped --runs 1 --calls 2
# [--line-search-iterations 0]`, commit 3e8ea0c, 2026-12-23), and the TCRL stage's (32 +
# 32 envs, whose env step on a CPU costs 1.1-2.1x a PPO one, its update included) from
# bench_throughput_<robot>_cpurate_paper.json (`--parts paper --calls 2`, 906140a,
# 2026-12-23); rounded. The robots' physics differ by 6x. Each stage compiles once, so a
# stage costs about compile + steps / rate: hopper's TCRL stage at the paper's budget
# (results/readings_hopper_paper_cpu) gives 47 min against the 50 measured.
CPU_RATES: dict[str, CpuRate] = {
    "inverted_double_pendulum": CpuRate(31_000, 26_000, 14_900, 35),
    "ant": CpuRate(10_000, 10_000, 6_600, 40),
    "hopper": CpuRate(10_400, 5_300, 6_500, 45),
    "humanoid": CpuRate(5_500, 5_500, 2_600, 55),
    "walker2d": CpuRate(8_700, 3_600, 6_700, 45),
    "halfcheetah": CpuRate(4_800, 1_600, 4_300, 55)}


def cpu_rate(config: config_lib.Config, stage: str = "source") -> tuple[int, int]:
    """Env steps/s of `stage` of `config`'s robot on a 2-core CPU, and its compilation
    seconds (CPU_RATES): the own setting's rate for env.line_search_iterations=0, the
    default cap's for any cap (an estimate for caps other than 4: those above it run
    slower). The TCRL stage's rate under the own setting adds the own setting's physics
    time per env step to the capped TCRL step's (an estimate: not measured)."""
    rate = CPU_RATES[config.env.name]
    own = config.env.line_search_iterations == 0
    if stage != "tcrl":
        return (rate.own if own else rate.capped), rate.compile_s
    if not own:
        return rate.tcrl_capped, rate.compile_s
    seconds_per_step = 1 / rate.tcrl_capped + 1 / rate.own - 1 / rate.capped
    return round(1 / seconds_per_step), rate.compile_s


def planned_stages(config: config_lib.Config) -> dict[str, tuple[int, int]]:
    """Each stage of `algo`: the agents it trains at once and the env steps each runs
    (screening: its first round)."""
    seeds, total = config.seeds, config.ppo.total_env_steps
    planned = {"source": (seeds, total)}
    if config.algo == "tcrl":
        planned["authorized"] = (1, config.authorized_env_steps)
        if config.unauthorized_domains() is None and config.randomization.filter:
            planned["randomization"] = (config.randomization.candidates_per_round,
                                        randomization.threshold_steps(config))
        planned["tcrl"] = (seeds, 2 * total)
        from tcrl_jax.transfer import GROUPS, STARTS

        planned["transfer"] = (len(STARTS) * len(GROUPS) * seeds,
                               config.transfer.budget(config.ppo))
    return planned


def planned_env_steps(config: config_lib.Config) -> dict[str, int]:
    """The env steps each stage of `algo` will run, over all its agents."""
    return {name: agents * steps for name, (agents, steps) in planned_stages(config).items()}


def checkpointed_steps(run_dir: pathlib.Path, stage: str) -> int:
    """The env steps per agent of `stage`'s latest complete checkpoint in `run_dir` (0 if
    none; screening: its first round). Orbax names a step's folder by the step once it
    is complete, so only all-digit names count."""
    folder = (randomization.round_folder(run_dir / stage, 0) if stage == "randomization"
              else run_dir / stage) / "checkpoints"
    steps = [int(path.name) for path in folder.glob("*") if path.name.isdigit()]
    return max(steps, default=0)


def cpu_notice(config: config_lib.Config, stages: Sequence[str],
               run_dir: pathlib.Path) -> str | None:
    """What the `stages` still unfinished in `run_dir` will cost without an accelerator
    (a stage stopped midway: from its last checkpoint), and how to get a result in
    minutes (None for env=maze, a minute on a CPU, or when nothing is left to train)."""
    if jax.default_backend() != "cpu" or config.preset == "smoke" \
            or config.env.name == config_lib.MAZE:
        return None
    planned = planned_stages(config)
    left = [name for name in stages if name in planned and not is_finished(run_dir, name)]
    if not left:
        return None
    steps, seconds, names = 0, 0.0, []
    for name in left:
        agents, each = planned[name]
        done = min(checkpointed_steps(run_dir, name), each)
        stage_rate, stage_compile_s = cpu_rate(config, name)
        steps += agents * (each - done)
        seconds += stage_compile_s + agents * (each - done) / stage_rate
        names.append(f"{name} from its checkpoint at {done:,} of {each:,} env steps per "
                     "agent" if done else name)
    rate, compile_s = cpu_rate(config)
    tcrl = f", TCRL ~{cpu_rate(config, 'tcrl')[0]:,}," if "tcrl" in left else ""
    which = "" if names == list(planned) else f" in its unfinished stages ({', '.join(names)})"
    return (f"# no accelerator: preset={config.preset} runs {steps:,} env steps{which}, about "
            f"{duration(seconds)} on a 2-core CPU ({config.env.name}: ~{rate:,} env "
            f"steps/s{tcrl} and ~{compile_s} s of compilation per stage; a GPU runs many "
            "seeds and candidates at once). For a result in minutes: preset=smoke, or "
            "env=maze.")


def run_transfer_stage(config: config_lib.Config, run_dir: pathlib.Path) -> dict:
    from tcrl_jax import transfer

    return transfer.run_transfer_stage(config, run_dir)


def run_report_stage(config: config_lib.Config, run_dir: pathlib.Path) -> dict:
    from tcrl_jax import report

    return {} if report.kept(config, run_dir) else report.write_transfer_report(config, run_dir)


def stages_for(config: config_lib.Config) -> list[tuple[str, callable]]:
    """The stages `algo` runs, in order."""
    stages = [("source", run_source_stage)]
    if config.algo == "tcrl":
        stages.append(("authorized", run_authorized_stage))
        if config.unauthorized_domains() is None:
            stages.append(("randomization", randomization.run_randomization_stage))
        stages += [("tcrl", run_tcrl_stage), ("transfer", run_transfer_stage),
                   ("report", run_report_stage)]
    return stages


def stages_of(config: config_lib.Config) -> list[tuple[str, callable]]:
    """The stages of `config`'s run: the maze pipeline's or `stages_for`."""
    if config.env.name == config_lib.MAZE:
        from tcrl_jax import maze_pipeline

        return maze_pipeline.stages_for(config)
    return stages_for(config)


def is_finished(run_dir: pathlib.Path, stage: str) -> bool:
    """Whether `stage` of the run in `run_dir` has finished (its outputs exist)."""
    if stage == "randomization":
        path = run_dir / "randomization" / randomization.ARTIFACT
        return path.exists() and json.loads(path.read_text()).get("complete", False)
    if stage == "report":
        from tcrl_jax.report import REPORT

        return (run_dir / REPORT).exists()
    return (run_dir / stage / loop.SUMMARY).exists()


def select_stages(stages: list[tuple[str, callable]], wanted: str,
                  run_dir: pathlib.Path) -> list[tuple[str, callable]]:
    """All `stages`, or only `wanted` (`stage=NAME`) once the stages before it finished."""
    if not wanted:
        return stages
    names = [name for name, _ in stages]
    if wanted not in names:
        raise config_lib.ConfigError(f"stage={wanted!r} is not a stage of this run; allowed: "
                                     f"{names}")
    before = names[: names.index(wanted)]
    missing = [name for name in before if not is_finished(run_dir, name)]
    if missing:
        raise config_lib.ConfigError(
            f"stage={wanted} needs the stages before it finished; not finished in "
            f"{run_dir}: {', '.join(missing)} (run without stage= to run them, or "
            f"stage={missing[0]})")
    return [stages[names.index(wanted)]]


def _check_source(config: config_lib.Config, run_dir: pathlib.Path) -> None:
    checkpoint.check_loadable(run_dir / "source", config.checkpoint_meta("ppo"), config.seeds)
    summary = json.loads((run_dir / "source" / loop.SUMMARY).read_text())
    returns = summary["final_eval_return_deterministic"]["per_seed"]
    if len(returns) != config.seeds:  # P_model, the screening's pool, has a return per seed
        raise config_lib.ConfigError(f"{run_dir / 'source' / loop.SUMMARY} has {len(returns)} "
                                     f"source return(s); seeds={config.seeds} needed")


def _check_authorized(config: config_lib.Config, run_dir: pathlib.Path) -> None:
    checkpoint.check_loadable(run_dir / "authorized", config.checkpoint_meta("ppo", 1), 1)
    load_authorized_dataset(config, run_dir)


def _check_randomization(config: config_lib.Config, run_dir: pathlib.Path) -> None:
    randomization.accepted_domains(run_dir, config.env.name, config.env.num_unauthorized_domains)


def _check_tcrl(config: config_lib.Config, run_dir: pathlib.Path) -> None:
    checkpoint.check_loadable(run_dir / "tcrl", config.checkpoint_meta("tcrl"), config.seeds)


# What a finished stage left that later stages read, and how to check it.
FINISHED_OUTPUTS = {"source": _check_source, "authorized": _check_authorized,
                    "randomization": _check_randomization, "tcrl": _check_tcrl}


def check_domains_build(config: config_lib.Config, selected: Sequence[str]) -> None:
    """Before the run folder is touched: each kind of domain the `selected` stages build
    environments of (the authorized domain; the randomization ranges' upper corner, as
    far as a screening candidate or transfer target can go; the listed unauthorized
    domains), batched with the source host-side, so that one the physics refuses stops
    the run now with a ConfigError, not after the stages before it have trained."""
    if config.env.name == config_lib.MAZE:
        return
    source = config.source_domain()
    kinds = {}
    if {"authorized", "transfer"} & set(selected):
        kinds["the authorized domain"] = [config.authorized_domain()]
    if {"randomization", "transfer"} & set(selected):
        kinds["the randomization ranges' upper corner"] = [
            config.domains.randomization().upper_corner(source)]
    listed = config.unauthorized_domains()
    if "tcrl" in selected and listed:
        kinds["domains.unauthorized"] = listed
    for what, found in kinds.items():
        try:
            physics.build_batch([source, *found])
        except ValueError as error:
            raise config_lib.ConfigError(f"{what} cannot be built into environments "
                                         f"({found}): {error}") from None


def check_resumed_inputs(config: config_lib.Config, run_dir: pathlib.Path,
                         stages: list[tuple[str, callable]], selected: list[str]) -> None:
    """Before a resumed run touches its folder: what its finished stages left for the
    `selected` ones to read (checkpoints, D_auth, the screening's domains, the TCRL
    stage's saved domains; env=maze: D_auth), checked against its configuration without
    compiling anything, so that a foreign or damaged file is named by a ConfigError."""
    if config.env.name == config_lib.MAZE:
        from tcrl_jax import maze_pipeline

        checks = maze_pipeline.FINISHED_OUTPUTS
    else:
        checks = FINISHED_OUTPUTS
    names = [name for name, _ in stages]
    last = max(names.index(name) for name in selected)
    try:
        for name in names[:last]:
            if name in checks and is_finished(run_dir, name):
                checks[name](config, run_dir)
        saved = run_dir / "tcrl" / UNAUTHORIZED_DOMAINS
        if "tcrl" in selected and saved.exists():
            read_saved_domains(config, saved)
    except config_lib.ConfigError:
        raise
    except (randomization.ScreeningError, OSError, KeyError, TypeError, ValueError) as error:
        # CheckpointError is a ValueError; KeyError and TypeError: a summary of another form
        raise config_lib.ConfigError(f"resume={run_dir}: {error}") from None
