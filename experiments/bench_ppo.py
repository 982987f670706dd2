"""Training throughput of our PPO against the raw rollout and brax's PPO, in one process.

    python experiments/bench_ppo.py [--env hopper] [--envs 4096] [--calls 3]
        [--parts raw,ours,tcrl,brax,vmapped] [--runs 32] [--out experiments/results] [--tag gpu]

- raw: the domain-batched rollout with a random policy (experiments/bench_env.py).
- ours: `loop.train_chunk` (rollout + GAE + epochs x minibatches, one seed) at
  `--envs` environments: 16 steps per env per collect, 8 minibatches, 4 epochs.
- brax: `brax.training.agents.ppo.train` on the same MJX environment with the same
  batch (unroll 16, 8 minibatches of 512 x 16, 4 updates per batch), evaluation off;
  its own `training/sps` of the second epoch (the first includes compilation).
- tcrl: the TCRL training step at `--envs` environments (half source, half 8
  unauthorized domains), 16 steps per env, 8 minibatches of 1/16 of the collect per
  group (as many gradient steps and samples as `ours`), 4 epochs.
- vmapped: the paper's PPO (64 envs, Tianshou settings), 1 run against `--runs` runs
  vmapped in one program (seeds), aggregate env steps/s; with tcrl also the paper's
  TCRL iteration (32 + 32 envs, 2,048 + 2,048 steps) against the PPO iteration.
Every timed call follows a compile call; the numbers are env steps per second.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import bench_env  # noqa: E402
import common  # noqa: E402
from tcrl_jax import loop, sharding  # noqa: E402
from tcrl_jax.agents.ppo import PPO, PPOConfig  # noqa: E402
from tcrl_jax.envs import batched, domains, registry  # noqa: E402


def time_ours(robot: str, num_envs: int, config: PPOConfig, num_runs: int, collects: int,
              calls: int, batching: str | None = None, env=None,
              line_search_iterations: int = bench_env.LINE_SEARCH) -> dict:
    """`num_runs` PPO runs of `num_envs` environments each in one program; `env` (a
    `loop.PerSeed` with a leading axis of `num_runs`) gives each run its own domains,
    by default they all share the source domain (with `line_search_iterations`)."""
    env = env or batched.make_env([domains.Domain(robot)], num_envs,
                                  line_search_iterations=line_search_iterations)
    ppo = PPO(config, *registry.env_sizes(robot), num_envs)
    keys, _ = loop.keys_for_seeds(0, num_runs)
    start = time.perf_counter()
    state = sharding.place_state(loop.init_seeds(ppo, env, keys, None, batching),
                                 sharding.make_mesh())
    state, metrics = loop.train_chunk(ppo, env, state, collects, batching)
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        state, metrics = loop.train_chunk(ppo, env, state, collects, batching)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - start)
    steps = num_runs * collects * config.steps_per_collect
    return {"num_envs": num_envs, "runs": num_runs, "env_steps_per_call": steps,
            "compile_and_first_call_s": round(compile_s, 2),
            "call_s": [round(t, 4) for t in times],
            "env_steps_per_s": steps / float(np.median(times)),
            "value_loss_last": float(np.asarray(metrics["value_loss"]).mean())}


def time_tcrl(robot: str, num_envs: int, config: PPOConfig, collects: int, calls: int,
              line_search_iterations: int = bench_env.LINE_SEARCH) -> dict:
    """TCRL on `num_envs` environments: half source, half 8 sampled unauthorized
    domains; `config.steps_per_collect` counts both halves. D_auth: zeros (the cost
    does not depend on its values)."""
    from tcrl_jax.tcrl.trainer import TCRL, TCRLConfig

    env = bench_env.make(robot, num_envs, True, jax.random.key(0), line_search_iterations)
    half = num_envs // 2
    trainer = TCRL(config, TCRLConfig(), env.observation_size, env.action_size, half, half,
                   authorized_size=max(2048, config.minibatch_size))
    keys, _ = loop.keys_for_seeds(0, 1)
    start = time.perf_counter()
    state = sharding.place_state(loop.init_seeds(trainer, env, keys), sharding.make_mesh())
    state, metrics = loop.train_chunk(trainer, env, state, collects)
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        state, metrics = loop.train_chunk(trainer, env, state, collects)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - start)
    steps = collects * config.steps_per_collect
    return {"num_envs": num_envs, "env_steps_per_call": steps,
            "compile_and_first_call_s": round(compile_s, 2),
            "call_s": [round(t, 4) for t in times],
            "seconds_per_iteration": float(np.median(times)) / collects,
            "env_steps_per_s": steps / float(np.median(times)),
            "mmd_last": float(np.asarray(metrics["mmd"]).mean())}


def fast_config(num_envs: int) -> PPOConfig:
    steps = num_envs * 16
    return PPOConfig(total_env_steps=steps * 1000, steps_per_collect=steps,
                     minibatch_size=steps // 8, epochs=4)


def tcrl_fast_config(num_envs: int) -> PPOConfig:
    """`fast_config`'s envs, steps and gradient steps for TCRL: half the collect per
    group, so each group's minibatch is half of PPO's and a step sees as many samples."""
    steps = num_envs * 16
    return PPOConfig(total_env_steps=steps * 1000, steps_per_collect=steps,
                     minibatch_size=steps // 16, epochs=4)


def time_brax(robot: str, num_envs: int,
              line_search_iterations: int = bench_env.LINE_SEARCH) -> dict:
    from brax.training.agents.ppo import train as brax_ppo

    common.patch_brax_for_new_jax()
    env = registry.brax_env_with_line_search(robot, line_search_iterations)
    per_update = num_envs * 16
    records = []
    start = time.perf_counter()

    def progress(step, metrics):
        records.append({"step": int(step), "wall_s": time.perf_counter() - start,
                        **{k: float(v) for k, v in metrics.items() if k.startswith("training/")}})

    brax_ppo.train(environment=env, num_timesteps=per_update * 10 * 2, num_envs=num_envs,
                   episode_length=1000, unroll_length=16, batch_size=num_envs // 8,
                   num_minibatches=8, num_updates_per_batch=4, learning_rate=3e-4,
                   entropy_cost=0.0, discounting=0.99, gae_lambda=0.95, clipping_epsilon=0.2,
                   normalize_observations=True, num_evals=3, run_evals=False,
                   progress_fn=progress, seed=0)
    trained = [r for r in records if "training/sps" in r]
    return {"num_envs": num_envs, "epochs": trained,
            "env_steps_per_s": trained[-1]["training/sps"] if trained else None,
            "first_epoch_wall_s": trained[0]["wall_s"] if trained else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="hopper")
    parser.add_argument("--envs", default="4096")
    parser.add_argument("--calls", type=int, default=3)
    parser.add_argument("--parts", default="raw,ours,tcrl,brax,vmapped")
    parser.add_argument("--runs", type=int, default=32)
    parser.add_argument("--out", default=str(common.RESULTS))
    parser.add_argument("--tag", default=jax.default_backend())
    args = parser.parse_args()
    parts = args.parts.split(",")
    result = {"provenance": common.provenance(), "env": args.env,
              "line_search_iterations": bench_env.LINE_SEARCH, "parts": {}}
    name, out = f"bench_ppo_{args.env}_{args.tag}", pathlib.Path(args.out)

    def report(part: str, value) -> None:
        # Saved after every part, so a call stopped at its time limit keeps what finished.
        print(part, value, flush=True)
        common.write(name, result, out)
    for num_envs in [int(n) for n in args.envs.split(",")]:
        if "raw" in parts:
            env = bench_env.make(args.env, num_envs, False, jax.random.key(0))
            result["parts"].setdefault("raw", []).append(bench_env.measure(env, 100, 3))
            report("raw", result["parts"]["raw"][-1])
        if "ours" in parts:
            ours = time_ours(args.env, num_envs, fast_config(num_envs), 1, 2, args.calls)
            result["parts"].setdefault("ours", []).append(ours)
            report("ours", ours)
        if "tcrl" in parts:
            tcrl = time_tcrl(args.env, num_envs, tcrl_fast_config(num_envs), 2, args.calls)
            result["parts"].setdefault("tcrl", []).append(tcrl)
            report("tcrl", tcrl)
        if "brax" in parts:
            result["parts"].setdefault("brax", []).append(time_brax(args.env, num_envs))
            report("brax", result["parts"]["brax"][-1])
    if "vmapped" in parts:
        paper = PPOConfig()
        one = time_ours(args.env, 64, paper, 1, 4, args.calls)
        many = time_ours(args.env, 64, paper, args.runs, 4, args.calls)
        result["parts"]["vmapped"] = {"one_run": one, "many_runs": many,
                                      "speedup": many["env_steps_per_s"] / one["env_steps_per_s"]}
        report("vmapped", result["parts"]["vmapped"])
        if "tcrl" in parts:  # the paper's TCRL iteration: 32 + 32 envs, 2,048 + 2,048 steps
            tcrl = time_tcrl(args.env, 64, PPOConfig(steps_per_collect=4096), 4, args.calls)
            ppo_iteration = float(np.median(one["call_s"])) / 4
            result["parts"]["paper_iteration"] = {
                "ppo_seconds_per_iteration": ppo_iteration, "tcrl": tcrl,
                "tcrl_over_ppo": tcrl["seconds_per_iteration"] / ppo_iteration}
            report("paper_iteration", result["parts"]["paper_iteration"])
    print(f"wrote {common.write(name, result, out)}")


if __name__ == "__main__":
    main()
