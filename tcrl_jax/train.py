"""`python -m tcrl_jax.train key=value ...`: the command-line entry point.

It maps `key=value` overrides onto the typed configuration (tcrl_jax.config),
validates them before anything is built, and prints the resolved configuration.
Then it runs the stages of `algo` (pipeline.stages_for): `ppo` trains PPO on the
source domain; `tcrl` adds the authorized fine-tune, the environment randomization
screening and TCRL training. `env=maze` runs the DQN pipeline of the paper's Section
5.2 (maze_pipeline.stages_for), with its transfer evaluation and report. With
algo=tcrl the MuJoCo pipeline ends with the transfer attack and the report;
`stage=NAME` (with resume=) runs one stage.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import sys
import time
from typing import Callable, Sequence

import jax

from tcrl_jax import config as config_lib
from tcrl_jax import sharding, stopping

USAGE = """usage: python -m tcrl_jax.train [key=value ...]

  env=NAME          robot: {robots}; or maze (DQN, Section 5.2)
  preset=NAME       named preset: {presets}
  algo=NAME         {algos}
  seed=N            PRNG seed; seeds=N trains N agents in one program
  resume=DIR        continue the run in DIR (its saved configuration)
  stage=NAME        with resume=: run only that stage (those before it finished)
  init_from=DIR     start from the policy in a run or checkpoint folder
                    (init_from_reset_log_std=true: with a fresh policy's log-std)
  SECTION.FIELD=V   any field; allowed keys:
{keys}
"""


def usage() -> str:
    from tcrl_jax.envs import registry

    keys = "\n".join(f"                      {k}" for k in config_lib.allowed_keys())
    return USAGE.format(algos=", ".join(config_lib.ALGOS), robots=", ".join(sorted(registry.ROBOTS)),
                        presets=", ".join(sorted(config_lib.PRESETS)), keys=keys)


def run_stages(config: config_lib.Config, run_dir: pathlib.Path,
               stages: Sequence[tuple[str, Callable]]) -> None:
    """Run `stages` ((name, function) pairs) of the run in `run_dir`, in order; each
    finds its own finished outputs. A stop asked for where no stage's loop looked for it
    (stopping.py) ends the run with stopping.Stopped once that stage has finished, if
    stages remain."""
    for index, (name, run) in enumerate(stages):
        started = time.perf_counter()
        if name == "report" and not sharding.is_primary():
            summary = {}  # the report reads files and computes nothing on the devices
        else:
            summary = run(config, run_dir)
        sharding.barrier(f"stage {name}")  # the next stage reads what process 0 wrote
        # This process's time in the stage: its setup, final evaluations and the wait at
        # the barrier included (metrics.csv's wall_s counts the training alone), so that
        # a device call's minutes outside training read off its log.
        time_here = f"{time.perf_counter() - started:.1f} s here"
        final = summary.get("final_eval_return_deterministic")
        if final is None:
            print(f"# {name} stage done ({time_here})")
        else:
            print(f"# {name} stage done ({time_here}): {summary['env_steps']:,} env steps, final "
                  f"deterministic evaluation return {final['mean']:.2f} ± {final['std']:.2f} "
                  f"over {summary['num_seeds']} seed(s)")
        signum = stopping.asked() if index + 1 < len(stages) else 0
        if signum:
            raise stopping.Stopped(name, None, signum)


def set_matmul_precision(precision: str) -> None:
    """Make `precision` (`Config.matmul_precision`) jax's default for float32 matrix
    products traced from here on; "default" leaves jax's own setting as it is."""
    if precision != "default":
        jax.config.update("jax_default_matmul_precision", precision)


DETERMINISTIC_OPS_FLAG = "--xla_gpu_deterministic_ops"


def set_deterministic_ops(on: bool) -> None:
    """With `on` (`Config.deterministic_ops`), add --xla_gpu_deterministic_ops=true to
    XLA_FLAGS, which XLA reads when jax's backend starts: a ConfigError where this
    process has started it without the flag. Off leaves XLA_FLAGS as it is."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    wanted = f"{DETERMINISTIC_OPS_FLAG}=true"
    given = [flag for flag in flags if flag.partition("=")[0] == DETERMINISTIC_OPS_FLAG]
    if not on or given[-1:] == [wanted]:  # XLA takes a flag's last value
        return
    # jax has no public way to ask this; the private one costs nothing to call.
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise config_lib.ConfigError(
            f"deterministic_ops=true: jax's backend has started in this process without "
            f"{wanted}, which XLA reads only when it starts; run it as its own process "
            f"(python -m tcrl_jax.train ...), or set XLA_FLAGS={wanted} before Python starts")
    kept = [flag for flag in flags if flag not in given]
    os.environ["XLA_FLAGS"] = " ".join([*kept, wanted])


def set_compile_cache(folder: str) -> None:
    """Keep the programs compiled from here on in `folder` (`Config.compile_cache`) and
    read them back from there; "" leaves jax's setting as it is, and so does the default
    where jax already has a cache (JAX_COMPILATION_CACHE_DIR). A folder given that
    cannot be created or written is a ConfigError; the default one, a printed note (the
    run goes on, compiling as without a cache)."""
    default = folder == config_lib.DEFAULT_COMPILE_CACHE
    if not folder or (default and jax.config.jax_compilation_cache_dir):
        return
    path = pathlib.Path(folder).expanduser()
    try:
        path.mkdir(parents=True, exist_ok=True)
        problem = "" if os.access(path, os.W_OK) else "not writable"
    except OSError as error:
        problem = f"cannot create it ({error.strerror})"
    if not problem:
        jax.config.update("jax_compilation_cache_dir", str(path))
    elif default:
        print(f"# no compile cache in {folder}: {problem}; compile_cache=DIR names another")
    else:
        raise config_lib.ConfigError(f"compile_cache={folder!r}: {problem}; give a writable "
                                     "folder, or compile_cache= for none")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help", "help") for a in argv):
        print(usage())
        return 0
    try:
        # XLA's flags, joining a multi-process job and naming the compile cache come
        # first: validating the rest loads the robots' models, which starts jax's backend
        # (after which XLA's flags are fixed and a job cannot be joined) and compiles
        # (after which jax keeps its cache).
        launch = config_lib.launch_settings(argv)
        set_deterministic_ops(launch.deterministic_ops)
        sharding.initialize(**dataclasses.asdict(launch.distributed))
        set_compile_cache(launch.compile_cache)
        config = config_lib.parse_overrides(argv)
        # The same value, unless the launch settings missed it (a hand-edited config.json):
        # then a ConfigError, the backend having started.
        set_deterministic_ops(config.deterministic_ops)
    except config_lib.ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        print("run `python -m tcrl_jax.train --help` for the allowed keys", file=sys.stderr)
        return 2
    print("# resolved configuration")
    print(config_lib.format_config(config))
    if config.dry_run:
        return 0
    set_matmul_precision(config.matmul_precision)
    # Heavy imports only once the config is valid.
    from tcrl_jax import checkpoint, pipeline, randomization

    try:  # before the run folder is touched
        every_stage = pipeline.stages_of(config)
        stages = pipeline.select_stages(every_stage, config.stage, pathlib.Path(config.resume))
        if config.resume:
            pipeline.check_resumed_inputs(config, pathlib.Path(config.resume), every_stage,
                                          [name for name, _ in stages])
        pipeline.check_domains_build(config, [name for name, _ in stages])
    except config_lib.ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    run_dir = pipeline.run_dir_for(config)
    print(f"# run folder: {run_dir}" + (" (resumed)" if config.resume else ""))
    notice = pipeline.cpu_notice(config, [name for name, _ in stages], run_dir)
    if notice:
        print(notice)
    print(f"# stages: {', '.join(name for name, _ in stages)}")
    try:
        with stopping.requests():  # a stop checkpoints and ends the stage
            run_stages(config, run_dir, stages)
    except stopping.Stopped as stop:
        print(f"# {stop}; resume with: python -m tcrl_jax.train resume={run_dir}")
        return 128 + stop.signum  # the shell's status for a signal's termination
    except (config_lib.ConfigError, checkpoint.CheckpointError,
            randomization.ScreeningError) as error:  # an input a stage found unfit
        print(f"error: {error}", file=sys.stderr)
        print(f"# the run folder keeps every finished stage: {run_dir}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
