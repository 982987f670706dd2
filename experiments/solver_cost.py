"""What the MJX solver's line-search cap costs per robot, and what lowering it changes.

    python experiments/solver_cost.py [--robots halfcheetah,hopper,walker2d] [--envs 32]
        [--steps 100] [--caps 1,4,8,12] [--policy-run RUN_FOLDER]
        [--out experiments/results] [--tag cpu]

Each robot's brax environment sets the solver itself (ant and humanoid: Newton, 1
iteration, 4 line-search iterations; halfcheetah, hopper, walker2d: 4 iterations, 50
line-search iterations). MJX runs the line search as a scan of `ls_iterations` steps
whose finished steps are no-ops, and under `vmap` a no-op costs as much as a step, so the
cap, not the iterations a search needs, sets the cost. `env.line_search_iterations=N`
sets the cap in every environment the library builds (0: the environment's own). For
each robot, with the environment's own setting and each cap of `--caps`, on `--envs`
environments of the source domain (`EnvConfig.make`) under uniformly random actions:

- speed: env steps/s of a jitted `lax.scan` of `--steps` steps, after a compiling call;
- one-step change: along the environment's own trajectory, each step is also taken with
  the cap from the same state; the fraction of env steps whose next qvel differs at all,
  and the largest difference of qpos and qvel, beside the largest |qvel|. A trajectory
  over many steps is no measure: the dynamics amplify any change, a rounding one too.

With `--policy-run`, a run folder with a finished source stage of one of the robots: the
final evaluation (`evaluation.evaluate`, deterministic and sampling, eval_episodes each)
of each of its PPO policies on its source domain under each setting, with one key: where
the cap changes the physics only as rounding does, the returns differ as much as those
of two keys. Writes solver_cost_<tag>.json after each robot. Changes no default.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402
from tcrl_jax import checkpoint, evaluation  # noqa: E402
from tcrl_jax import config as config_lib  # noqa: E402
from tcrl_jax.agents.ppo import PPO  # noqa: E402
from tcrl_jax.envs import registry  # noqa: E402
from tcrl_jax.envs.domains import Domain  # noqa: E402

OWN = 0  # env.line_search_iterations of the environment's own setting


def setting_name(cap: int) -> str:
    return "env" if cap == OWN else f"cap={cap}"


def random_actions(key: jax.Array, steps: int, num_envs: int, action_size: int) -> jax.Array:
    return jax.random.uniform(key, (steps, num_envs, action_size), minval=-1, maxval=1)


@jax.jit
def rollout(env, actions, key):
    """The final qpos after `actions` (an ended episode restarts from a fresh state)."""
    start = env.reset(key)

    def step(state, action):
        return env.step(state, action, start)[0], None

    return jax.lax.scan(step, start, actions)[0].physics.pipeline_state.qpos


@jax.jit
def one_step_change(env, capped, actions, key):
    """Along `env`'s trajectory, the next state under `capped` from the same state:
    (qvel differs [steps, envs], |Δqpos| max, |Δqvel| max, |qvel| max)."""
    start = env.reset(key)

    def step(state, action):
        own = env.step(state, action, start)[0]
        other = capped.step(state, action, start)[0]
        own_data, other_data = own.physics.pipeline_state, other.physics.pipeline_state
        dqpos = jnp.abs(own_data.qpos - other_data.qpos)
        dqvel = jnp.abs(own_data.qvel - other_data.qvel)
        return own, (jnp.any(dqvel > 0, axis=-1), dqpos.max(), dqvel.max(),
                     jnp.abs(own_data.qvel).max())

    return jax.lax.scan(step, start, actions)[1]


def seconds_of(function, *args) -> tuple[float, float]:
    """(compile and first call, second call) wall seconds of `function(*args)`."""
    times = []
    for _ in range(2):
        began = time.perf_counter()
        jax.block_until_ready(function(*args))
        times.append(time.perf_counter() - began)
    return times[0], times[1]


def measure(robot: str, env_config: config_lib.EnvConfig, steps: int,
            caps: list[int]) -> dict:
    source = Domain(robot)
    envs = {cap: dataclasses.replace(env_config, line_search_iterations=cap).make(
        [source], env_config.num_source_envs) for cap in [OWN, *caps]}
    own = envs[OWN]
    actions = random_actions(jax.random.key(1), steps, own.num_envs, own.action_size)
    key = jax.random.key(0)
    records = {}
    for cap, env in envs.items():
        compile_s, seconds = seconds_of(rollout, env, actions, key)
        record = {"ls_iterations": int(env.domain_model(0).opt.ls_iterations),
                  "env_steps_per_s": steps * own.num_envs / seconds,
                  "compile_and_first_call_s": round(compile_s, 2)}
        if cap != OWN:
            differs, dqpos, dqvel, qvel = jax.device_get(one_step_change(own, env, actions, key))
            record.update({"steps_changed_fraction": float(np.mean(differs)),
                           "one_step_qpos_max_abs_change": float(np.max(dqpos)),
                           "one_step_qvel_max_abs_change": float(np.max(dqvel)),
                           "qvel_max_abs": float(np.max(qvel))})
        records[setting_name(cap)] = record
    for record in records.values():
        record["speed_over_env_setting"] = (record["env_steps_per_s"]
                                            / records["env"]["env_steps_per_s"])
    return {"num_envs": own.num_envs, "n_frames": registry.make_brax_env(robot)._n_frames,
            "settings": records}


def policy_returns(run_dir: pathlib.Path, caps: list[int]) -> dict:
    """Each source PPO policy's final evaluation on the source domain, per setting."""
    config = config_lib.load_run_config(str(run_dir))
    ppo = PPO(config.ppo, *registry.env_sizes(config.env.name), config.env.num_source_envs)
    policies = checkpoint.load_policy(run_dir / "source", ppo.policy_template(),
                                      config.checkpoint_meta("ppo"))
    evaluate = jax.jit(lambda env, policy, key: ppo.evaluate(env, policy, key))

    def per_seed(cap: int, key: jax.Array) -> list[dict]:
        env = dataclasses.replace(config.env, line_search_iterations=cap).make(
            [config.source_domain()], 2 * config.eval_episodes)
        found = [evaluate(env, jax.tree.map(lambda x: x[seed], policies), key)
                 for seed in range(config.seeds)]
        return [{name: float(f[name]) for name in evaluation.EVAL_KEYS[:2]} for f in found]

    out = {"run_dir": str(run_dir), "robot": config.env.name,
           "eval_episodes": config.eval_episodes, "settings": {}}
    for cap in [OWN, *caps]:
        out["settings"][setting_name(cap)] = per_seed(cap, jax.random.key(12345))
        print(config.env.name, setting_name(cap), out["settings"][setting_name(cap)],
              flush=True)
    # The own setting with another key: how far two draws of the episodes' starts and
    # samples move the returns (the same program: no compilation).
    out["env_other_key"] = per_seed(OWN, jax.random.key(54321))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--robots", default="halfcheetah,hopper,walker2d")
    parser.add_argument("--envs", type=int, default=32)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--caps", default="1,4,8,12",
                        help="line-search caps to compare with the environment's own")
    parser.add_argument("--policy-run", default="",
                        help="a run folder whose source policies are evaluated per setting")
    parser.add_argument("--out", default=str(common.RESULTS))
    parser.add_argument("--tag", default=jax.default_backend())
    args = parser.parse_args()
    robots = [r for r in args.robots.split(",") if r]
    unknown = [r for r in robots if r not in registry.ROBOTS]
    try:
        caps = [int(cap) for cap in args.caps.split(",")]
    except ValueError:
        caps = []
    policy_run = pathlib.Path(args.policy_run) if args.policy_run else None
    if (unknown or args.envs < 1 or args.steps < 1 or not caps or min(caps) < 1
            or (policy_run and not (policy_run / "source").is_dir())):
        raise SystemExit(f"--robots {unknown} (allowed {sorted(registry.ROBOTS)}), --envs "
                         f"{args.envs} and --steps {args.steps} (both >= 1), --caps "
                         f"{args.caps!r} (integers >= 1), --policy-run {args.policy_run!r} "
                         "(a run folder with a source stage): check these")
    result = {"provenance": common.provenance(), "steps": args.steps, "caps": caps,
              "robots": {}}
    env_config = config_lib.EnvConfig(num_source_envs=args.envs)
    for robot in robots:
        result["robots"][robot] = measure(robot, env_config, args.steps, caps)
        path = common.write(f"solver_cost_{args.tag}", result, pathlib.Path(args.out))
        print(robot, {name: (round(s["env_steps_per_s"]), s.get("steps_changed_fraction"),
                             s.get("one_step_qvel_max_abs_change"))
                      for name, s in result["robots"][robot]["settings"].items()}, flush=True)
    if policy_run:
        result["policy_returns"] = policy_returns(policy_run, caps)
        path = common.write(f"solver_cost_{args.tag}", result, pathlib.Path(args.out))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
