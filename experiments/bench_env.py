"""Env steps/s of the mixed-domain rollout against one shared model.

    python experiments/bench_env.py [--envs 64,1024,4096] [--steps 100] [--repeats 3]
        [--env hopper] [--out experiments/results] [--tag cpu]

Mixed: half the environments run the source domain, the other half 8 sampled
unauthorized domains (mass, inertia, friction, damping and limb radii all drawn),
as in the paper's D.3 layout scaled up. Shared: every environment runs the source
model, so no model leaf is batched. Both use a uniformly random policy inside one
jitted `lax.scan`; compile time is that of the first call (reset + rollout).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402
from tcrl_jax.config import EnvConfig  # noqa: E402
from tcrl_jax.envs import batched, domains  # noqa: E402

# The solver's line-search cap of the library's environments (EnvConfig's default), which
# every benchmark measures unless told another.
LINE_SEARCH = EnvConfig.line_search_iterations


def sample_domains(robot: str, count: int, key) -> list[domains.Domain]:
    """`count` domains drawn around the source with the default randomization."""
    params = domains.sample(key, robot, domains.to_params(domains.Domain(robot)),
                            domains.Randomization(), count)
    return [domains.from_params(robot, jax.tree.map(lambda x: x[i], params))
            for i in range(count)]


def make(robot: str, num_envs: int, mixed: bool, key,
         line_search_iterations: int = LINE_SEARCH) -> batched.BatchedEnv:
    source = domains.Domain(robot)
    if not mixed:
        return batched.make_env([source], num_envs,
                                line_search_iterations=line_search_iterations)
    num_domains = 8
    if num_envs % (2 * num_domains):
        raise SystemExit(f"--envs {num_envs}: must be a multiple of {2 * num_domains}")
    return batched.make_mixed_env(source, sample_domains(robot, num_domains, key),
                                  num_envs // 2, num_envs // 2 // num_domains,
                                  line_search_iterations=line_search_iterations)


def measure(env: batched.BatchedEnv, steps: int, repeats: int) -> dict:
    action_size = env.action_size

    def policy(obs, key):
        return jax.random.uniform(key, (obs.shape[0], action_size), minval=-1, maxval=1)

    @jax.jit
    def run(env, state, key):
        state, transitions = env.rollout(state, key, policy, steps)
        return state, transitions.reward.sum()

    start = time.perf_counter()
    state = jax.jit(lambda e, k: e.reset(k))(env, jax.random.key(0))
    state, total = run(env, state, jax.random.key(1))
    jax.block_until_ready(total)
    compile_s = time.perf_counter() - start
    times = []
    for i in range(repeats):
        start = time.perf_counter()
        state, total = run(env, state, jax.random.key(2 + i))
        jax.block_until_ready(total)
        times.append(time.perf_counter() - start)
    best = min(times)
    return {"num_envs": env.num_envs, "steps": steps, "compile_s": round(compile_s, 2),
            "seconds_per_rollout": [round(t, 4) for t in times],
            "env_steps_per_s": round(env.num_envs * steps / best, 1),
            "batched_leaves": sorted(env.batch.leaves)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="hopper")
    parser.add_argument("--envs", default="64,1024,4096")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=None)
    parser.add_argument("--tag", default=jax.default_backend())
    args = parser.parse_args()
    rows = []
    for num_envs in [int(n) for n in args.envs.split(",")]:
        for mixed in (False, True):
            row = {"layout": "mixed" if mixed else "shared",
                   **measure(make(args.env, num_envs, mixed, jax.random.key(7)), args.steps,
                             args.repeats)}
            print({k: v for k, v in row.items() if k != "batched_leaves"}, flush=True)
            rows.append(row)
    payload = {"benchmark": "bench_env", "env": args.env, "line_search_iterations": LINE_SEARCH,
               **common.provenance(), "rows": rows}
    for row in rows:
        if row["layout"] == "mixed":
            shared = next(r for r in rows if r["layout"] == "shared"
                          and r["num_envs"] == row["num_envs"])
            row["mixed_over_shared"] = round(row["env_steps_per_s"] / shared["env_steps_per_s"], 3)
    path = common.write(f"bench_env_{args.env}_{args.tag}", payload, args.out)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
