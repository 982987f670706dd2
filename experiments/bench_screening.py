"""The screening sweep's cost: C candidates fine-tuned in one program against one.

    python experiments/bench_screening.py [--env hopper] [--preset paper] [--candidates 1,32]
        [--env-steps N] [--set key=value ...] [--out experiments/results] [--tag gpu]

Each count runs `randomization.sweep`, the screening stage's own program (candidate i's
policy fine-tuned on candidate i with `env.num_source_envs` environments, evaluated
every `randomization.eval_every` env steps, logged and checkpointed as the stage does),
on candidates drawn as the stage draws them (`randomization.sample_candidates`), from
freshly initialized policies: the cost does not depend on the weights. `--env-steps` is
each candidate's budget (default: the preset's T_threshold, the real sweep's; a GPU call
uses less and projects). Per count it reports the sweep's wall seconds with compilation,
the seconds per collect in steady state (from metrics.csv's `wall_s`: the rows after the
first, whose chunk holds the compilation, up to the last full-length chunk), and the wall
time projected to the preset's T_threshold (`projected_wall`: the first chunk as measured,
then the steady rate, plus a recompilation where T_threshold ends in a shorter chunk); and
the ratios of each count to the first one. Writes bench_screening_<env>_<tag>.json after
each count. On one accelerator the evaluations run inside the chunks; where they run on
their own (a CPU, several devices) the first one's compilation falls in the steady
interval, so a CPU's numbers overstate the steady time.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile
import time

import jax

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402
from tcrl_jax import config as config_lib  # noqa: E402
from tcrl_jax import loop, randomization  # noqa: E402
from tcrl_jax.agents.ppo import PPO  # noqa: E402
from tcrl_jax.logging import WALL_KEY, read_metrics  # noqa: E402


def steady_seconds_per_collect(rows: list[dict], steps_per_collect: int) -> float | None:
    """Seconds per collect between the first logged chunk and the last full-length one
    (None with fewer than two): a shorter last chunk is a program of another length, whose
    compilation would count as steady time. Every seed's row of a chunk carries the same
    wall time."""
    walls = {row["env_steps"]: row[WALL_KEY] for row in rows}
    steps = sorted(walls)
    if len(steps) > 2 and steps[-1] - steps[-2] < steps[0]:
        steps = steps[:-1]
    if len(steps) < 2:
        return None
    return (walls[steps[-1]] - walls[steps[0]]) / ((steps[-1] - steps[0]) / steps_per_collect)


def projected_wall(first_env_steps: int, first_wall: float, steady: float,
                   steps_per_collect: int, full_budget: int) -> float:
    """The sweep's wall time at `full_budget` env steps per candidate: the first chunk as
    measured, the rest at the steady rate, and, where the budget ends in a chunk shorter
    than the first, that program's compilation again (taken as the first chunk's time
    beyond its steady share: compilation and the first evaluation's)."""
    per_chunk = first_env_steps // steps_per_collect
    collects = full_budget // steps_per_collect
    wall = first_wall + steady * (full_budget - first_env_steps) / steps_per_collect
    if collects > per_chunk and collects % per_chunk:
        wall += max(first_wall - steady * per_chunk, 0.0)
    return wall


def sweep_config(overrides: list[str], count: int, budget: int) -> config_lib.Config:
    """The configuration of a sweep of `count` candidates for `budget` env steps each (the
    sweep's budget is T_threshold = threshold_fraction x ppo.total_env_steps)."""
    return config_lib.parse_overrides([
        *overrides, f"randomization.candidates_per_round={count}",
        f"ppo.total_env_steps={budget}", "randomization.threshold_fraction=1"])


def measure(overrides: list[str], count: int, budget: int, full_budget: int) -> dict:
    """One sweep of `count` candidates for `budget` env steps each."""
    config = sweep_config(overrides, count, budget)
    budget = randomization.threshold_steps(config)
    candidates = randomization.sample_candidates(config, 0)
    meta = config.checkpoint_meta("ppo")
    ppo = PPO(config.ppo, meta.observation_size, meta.action_size, config.env.num_source_envs)
    policies = loop.map_seeds(ppo.init_policy,
                              (jax.random.split(jax.random.key(config.seed), count),))
    spc = config.ppo.steps_per_collect
    with tempfile.TemporaryDirectory() as stage_dir:
        started = time.perf_counter()
        randomization.sweep(config, pathlib.Path(stage_dir), candidates, policies,
                            jax.random.key(config.seed + 1))
        wall = time.perf_counter() - started
        _, rows = read_metrics(pathlib.Path(stage_dir) / "metrics.csv")
    steady = steady_seconds_per_collect(rows, spc)
    first = min(rows, key=lambda row: row["env_steps"])
    projected = (None if steady is None else projected_wall(
        int(first["env_steps"]), first[WALL_KEY], steady, spc, full_budget))
    return {"candidates": count, "envs_per_candidate": config.env.num_source_envs,
            "env_steps_per_candidate": budget, "wall_s": round(wall, 2),
            "first_chunk_env_steps": int(first["env_steps"]),
            "first_chunk_wall_s": first[WALL_KEY], "steady_s_per_collect": steady,
            "steady_env_steps_per_s": None if steady is None else count * spc / steady,
            "projected_wall_s_at_threshold": projected}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="hopper")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--candidates", default="1,32")
    parser.add_argument("--env-steps", type=int, default=0,
                        help="each candidate's budget (0: the preset's T_threshold)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="further overrides (e.g. env.num_source_envs=64)")
    parser.add_argument("--out", default=str(common.RESULTS))
    parser.add_argument("--tag", default=jax.default_backend())
    args = parser.parse_args()
    overrides = [f"env={args.env}", f"preset={args.preset}", *args.set]
    try:
        counts = [int(n) for n in args.candidates.split(",")]
        if not counts or min(counts) < 1 or args.env_steps < 0:
            raise ValueError(f"--candidates {args.candidates} (counts >= 1) and --env-steps "
                             f"{args.env_steps} (>= 0)")
        full_budget = randomization.threshold_steps(config_lib.parse_overrides(overrides))
        budget = args.env_steps or full_budget
        for count in counts:  # every sweep's configuration checked before any compiles
            sweep_config(overrides, count, budget)
    except (config_lib.ConfigError, ValueError) as error:
        raise SystemExit(f"error: {error}")
    name = f"bench_screening_{args.env}_{args.tag}"
    result = {"provenance": common.provenance(), "env": args.env, "preset": args.preset,
              "overrides": overrides, "threshold_env_steps": full_budget, "sweeps": []}
    for count in counts:
        record = measure(overrides, count, budget, full_budget)
        result["sweeps"].append(record)
        base = result["sweeps"][0]
        result["ratios_to_first"] = {
            str(r["candidates"]): {key: r[key] / base[key] if base[key] and r[key] else None
                                   for key in ("wall_s", "steady_s_per_collect",
                                               "projected_wall_s_at_threshold")}
            for r in result["sweeps"]}
        common.write(name, result, pathlib.Path(args.out))
        print(record, flush=True)
    print(result["ratios_to_first"])


if __name__ == "__main__":
    main()
