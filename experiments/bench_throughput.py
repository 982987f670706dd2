"""Throughput and scaling on one device: env steps/s, compile time and peak memory.

    python experiments/bench_throughput.py [--env hopper] [--envs 64,1024,4096,16384]
        [--parts raw,ppo,tcrl,brax,vmapped,paper] [--brax-envs SIZES] [--runs 1,8,32,128]
        [--calls 3] [--line-search-iterations 0]
        [--out experiments/results] [--tag gpu]

Parts (each in its own process, sizes in increasing order, so that the device's
peak memory after a size is that size's peak):
- raw: the rollout with a uniformly random policy, no learning: the physics limit.
- ppo: our PPO training loop (rollout + GAE + 4 epochs x 8 minibatches, 16 steps per
  env per collect; `bench_ppo.fast_config`).
- tcrl: the TCRL training step on the same number of environments (half source, half
  8 unauthorized domains), as many gradient steps and samples (`tcrl_fast_config`).
- brax: `brax.training.agents.ppo.train` on the same MJX environment, same batch.
- vmapped: `--runs` paper-sized PPO runs (32 envs each, Tianshou settings), each on
  its own sampled domain, vmapped in one program: the screening sweep's and the
  transfer attack's layout (loop.PerSeed), and how the paper's sizes fill a device.
- paper: seconds per iteration at the paper's sizes: PPO on 32 envs x 64 steps,
  TCRL on 32 + 32 envs x 64 steps, and PPO on 64 envs x 64 steps (TCRL's env count
  and rollout length).
Every part's environments, brax's too, run the solver with `--line-search-iterations`
line-search steps (`env.line_search_iterations`, whose default, 4, is this flag's; 0: the
environment's own, which results before 2026-12-23 ran).
Writes bench_throughput_<env>_<tag>.json (after every part, so a call stopped at its
limit keeps what finished) and a plot beside it.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import tempfile

import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import bench_env  # noqa: E402
import bench_ppo  # noqa: E402
import common  # noqa: E402
from tcrl_jax import loop  # noqa: E402
from tcrl_jax.agents.ppo import PPOConfig  # noqa: E402
from tcrl_jax.envs import batched, registry  # noqa: E402

PARTS = ("raw", "ppo", "tcrl", "brax", "vmapped", "paper")
SWEPT = ("raw", "ppo", "tcrl", "brax")  # measured at every --envs size


def peak_memory_bytes() -> int | None:
    """The device's peak allocation so far in this process (None where the backend
    does not report it, as on CPU)."""
    stats = jax.local_devices()[0].memory_stats()
    return int(stats["peak_bytes_in_use"]) if stats and "peak_bytes_in_use" in stats else None


def measure(part: str, robot: str, size: int, calls: int, line_search: int) -> dict:
    """One measurement of `part` at `size` (environments, or runs for vmapped), with
    `line_search` line-search steps (0: the environment's own)."""
    if part == "raw":
        env = bench_env.make(robot, size, False, jax.random.key(0), line_search)
        return bench_env.measure(env, 100, calls)
    if part == "ppo":
        return bench_ppo.time_ours(robot, size, bench_ppo.fast_config(size), 1, 2, calls,
                                   line_search_iterations=line_search)
    if part == "tcrl":
        return bench_ppo.time_tcrl(robot, size, bench_ppo.tcrl_fast_config(size), 2, calls,
                                   line_search)
    if part == "brax":
        return bench_ppo.time_brax(robot, size, line_search)
    if part == "vmapped":
        candidates = bench_env.sample_domains(robot, size, jax.random.key(1))
        env = loop.PerSeed.split(batched.make_env(candidates, 32,
                                                  line_search_iterations=line_search), 32)
        return bench_ppo.time_ours(robot, 32, PPOConfig(), size, 4, calls, env=env)
    raise ValueError(f"unknown part {part!r}")


def measure_paper(robot: str, calls: int, line_search: int) -> dict:
    """Seconds per iteration of the paper-sized PPO and TCRL, and their ratios."""
    collects = 4
    ppo = bench_ppo.time_ours(robot, 32, PPOConfig(), 1, collects, calls,
                              line_search_iterations=line_search)
    ppo_64 = bench_ppo.time_ours(robot, 64, PPOConfig(steps_per_collect=4096), 1, collects,
                                 calls, line_search_iterations=line_search)
    tcrl = bench_ppo.time_tcrl(robot, 64, PPOConfig(steps_per_collect=4096), collects, calls,
                               line_search)
    per_iteration = {name: float(np.median(r["call_s"])) / collects
                     for name, r in (("ppo_32_envs", ppo), ("ppo_64_envs", ppo_64),
                                     ("tcrl_32_plus_32_envs", tcrl))}
    return {"runs": {"ppo_32_envs": ppo, "ppo_64_envs": ppo_64, "tcrl_32_plus_32_envs": tcrl},
            "seconds_per_iteration": per_iteration,
            "tcrl_over_ppo_32_envs": per_iteration["tcrl_32_plus_32_envs"]
            / per_iteration["ppo_32_envs"],
            "tcrl_over_ppo_64_envs": per_iteration["tcrl_32_plus_32_envs"]
            / per_iteration["ppo_64_envs"]}


def worker(part: str, robot: str, sizes: list[int], calls: int, line_search: int,
           path: pathlib.Path) -> None:
    """Measure `part` at each size in this process, rewriting `path` after each."""
    records = []
    if part == "paper":
        sizes = [0]
    for size in sizes:
        record = measure_paper(robot, calls, line_search) if part == "paper" else \
            measure(part, robot, size, calls, line_search)
        record["peak_memory_bytes"] = peak_memory_bytes()
        records.append(record)
        path.write_text(json.dumps(records))
        print(part, size, {k: v for k, v in record.items() if not isinstance(v, (list, dict))},
              flush=True)


def ratios(parts: dict) -> dict:
    """The issue's goals, where the parts they need were measured in this call."""
    rate = {part: {r["num_envs"]: r["env_steps_per_s"] for r in parts.get(part, [])
                   if r.get("env_steps_per_s")} for part in SWEPT}
    out = {}
    for n in sorted(rate["ppo"]):
        row = {}
        if n in rate["raw"]:
            row["ppo_over_raw"] = rate["ppo"][n] / rate["raw"][n]
        if n in rate["tcrl"]:
            row["tcrl_over_ppo"] = rate["tcrl"][n] / rate["ppo"][n]
        if n in rate["brax"]:
            row["ppo_over_brax"] = rate["ppo"][n] / rate["brax"][n]
            if n in rate["tcrl"]:
                row["tcrl_over_brax"] = rate["tcrl"][n] / rate["brax"][n]
        out[str(n)] = row
    vmapped = {r["runs"]: r["env_steps_per_s"] for r in parts.get("vmapped", [])}
    if 1 in vmapped:
        out["vmapped_speedup_over_one_run"] = {str(k): v / vmapped[1] for k, v in vmapped.items()}
    return out


def plot(result: dict, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parts = result["parts"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for part in SWEPT:
        rows = [r for r in parts.get(part, []) if r.get("env_steps_per_s")]
        if rows:
            n = [r["num_envs"] for r in rows]
            axes[0].plot(n, [r["env_steps_per_s"] for r in rows], "o-", label=part)
            memory = [(r["num_envs"], r["peak_memory_bytes"] / 2**30) for r in rows
                      if r.get("peak_memory_bytes")]
            if memory:
                axes[1].plot(*zip(*memory), "o-", label=part)
    rows = parts.get("vmapped", [])
    if rows:
        axes[2].plot([r["runs"] for r in rows], [r["env_steps_per_s"] for r in rows], "o-",
                     label="PPO, 32 envs per run, a domain each")
    titles = ("training env steps/s", "peak device memory (GiB)",
              "paper-sized runs vmapped: env steps/s")
    for ax, title, xlabel in zip(axes, titles, ("environments", "environments", "runs")):
        ax.set(title=title, xlabel=xlabel, xscale="log", yscale="log")
        ax.grid(True, which="both", alpha=0.3)
        if ax.lines:
            ax.legend()
    device = result["provenance"]["device"]
    fig.suptitle(f"{result['env']} on {device}, commit {result['provenance']['commit']}")
    common.save_figure(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="hopper")
    parser.add_argument("--envs", default="64,1024,4096,16384")
    parser.add_argument("--parts", default=",".join(PARTS))
    parser.add_argument("--brax-envs", default="", help="sizes for brax (default: --envs)")
    parser.add_argument("--runs", default="1,8,32,128")
    parser.add_argument("--calls", type=int, default=3)
    parser.add_argument("--line-search-iterations", type=int, default=bench_env.LINE_SEARCH,
                        help="the solver's line-search steps (0: the environment's own; "
                             "default: the library's, %(default)s)")
    parser.add_argument("--out", default=str(common.RESULTS))
    parser.add_argument("--tag", default=jax.default_backend())
    parser.add_argument("--worker", default="", help=argparse.SUPPRESS)
    parser.add_argument("--records", default="", help=argparse.SUPPRESS)
    args = parser.parse_args()
    envs = [int(n) for n in args.envs.split(",")]
    runs = [int(n) for n in args.runs.split(",")]
    if args.worker:
        sizes = {"vmapped": runs, "brax": [int(n) for n in args.brax_envs.split(",")]
                 if args.brax_envs else envs}.get(args.worker, envs)
        worker(args.worker, args.env, sorted(sizes), args.calls, args.line_search_iterations,
               pathlib.Path(args.records))
        return
    parts = args.parts.split(",")
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        raise SystemExit(f"--parts: unknown {unknown}; allowed: {list(PARTS)}")
    try:
        registry.check_line_search_iterations(args.line_search_iterations,
                                              "--line-search-iterations")
    except ValueError as error:
        raise SystemExit(f"error: {error}")
    out = pathlib.Path(args.out)
    name = f"bench_throughput_{args.env}_{args.tag}"
    result = {"provenance": common.provenance(), "env": args.env,
              "line_search_iterations": args.line_search_iterations, "parts": {}, "errors": {}}
    for part in parts:
        with tempfile.NamedTemporaryFile(suffix=".json") as records:
            # A fresh process per part: its peak memory is its own, and a part that
            # fails (out of memory, say) keeps the sizes it finished.
            done = subprocess.run([sys.executable, __file__, "--worker", part, "--env", args.env,
                                   "--envs", args.envs, "--runs", args.runs,
                                   "--brax-envs", args.brax_envs,
                                   "--calls", str(args.calls),
                                   "--line-search-iterations", str(args.line_search_iterations),
                                   "--records", records.name])
            text = pathlib.Path(records.name).read_text()
        measured = json.loads(text) if text else []
        if part == "paper":
            if measured:
                result["parts"]["paper"] = measured[0]
        else:
            result["parts"][part] = measured
        if done.returncode:
            result["errors"][part] = f"exit status {done.returncode} after {len(measured)} sizes"
        result["ratios"] = ratios(result["parts"])
        common.write(name, result, out)
        plot(result, out / f"{name}.png")
    print(json.dumps(result["ratios"], indent=1))
    print(f"wrote {out / name}.json and .png")


if __name__ == "__main__":
    main()
