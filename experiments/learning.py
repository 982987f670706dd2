"""Learning at equal env steps: our PPO against brax's PPO on the same MJX environment.

    python experiments/learning.py [--env hopper] [--preset fast] [--env-steps 3000000]
        [--seeds 3] [--evals 10] [--parts ours,brax] [--budget-s 540] [--eval-reserve-s 90]
        [--stop-notice-s 30] [--brax-seeds-per-call 0] [--brax-reward-scaling 1.0]
        [--set key=value ...]
        [--tar-dir DIR] [--unpack-dir DIR] [--out experiments/results] [--tag gpu]

- ours: the product itself, `python -m tcrl_jax.train env=<env> algo=ppo preset=<preset>
  seeds=<seeds> ppo.total_env_steps=<env steps> eval_every=<env steps / evals>` (the
  seeds vmapped in one program), run through `pipeline_run.advance`: it runs within
  `--budget-s` less `--eval-reserve-s`, which are kept for the final evaluation of its
  policies in this process (asked to stop `--stop-notice-s` before its share ends, as
  `pipeline_run.py` asks), and resumes from its checkpoint at the next call
  (experiments/runs/learning_<env>_<tag>/, git-ignored). A device machine starts bare:
  `--tar-dir` packs that run folder into DIR/learning_<env>_<tag>.tgz (or parts) to carry
  back, and `--unpack-dir` restores it from there before the run.
- brax: `brax.training.agents.ppo.train`, one seed after another, on the same robot,
  solver setting (`env.line_search_iterations`), float32 matmul precision
  (`matmul_precision`), number of environments and env steps,
  with our configuration's settings wherever
  brax has the same knob (`brax_settings`), and brax's constant reward factor from
  `--brax-reward-scaling` (ours scales rewards by a running statistic instead); a seed
  already in the results file is not run again, so a call stopped at its limit keeps
  the seeds it finished; a seed cannot stop midway, so one starts only where the
  longest finished so far, its final evaluation included, fits in what is left of
  `--budget-s` (`brax_seed_fits`).
`--env-steps` is rounded up to whole collects between the `--evals` evaluations, so that
both run the same steps (`equal_budget`). Both are evaluated the same way at the end:
`evaluation.evaluate` (one episode in each of 2 x eval_episodes environments of the
source domain, half deterministic, half sampling) with the same key; the curves are
each library's own periodic evaluation (deterministic). Writes
learning_<env>_<tag>.json after every part and seed (each with the provenance of the
call that ran it: the parts may come from separate device calls), and a plot. A results
file or run folder of that tag whose recorded configuration resolves otherwise is
refused (`check_same_comparison`): one made before the solver cap's default, 4, continues
with `--set env.line_search_iterations=0`, the setting it ran. On a GPU this process,
which runs brax, allocates memory as it goes, so that our run's child process gets the
GPU's memory (pipeline_run.CHILD_ENV).
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import pathlib
import sys
import time

import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402
import pipeline_run  # noqa: E402
from tcrl_jax import config as config_lib  # noqa: E402
from tcrl_jax import checkpoint, evaluation, loop, train  # noqa: E402
from tcrl_jax.agents.ppo import PPO, PPOConfig  # noqa: E402
from tcrl_jax.envs import registry  # noqa: E402

PARTS = ("ours", "brax")

# What brax's PPO does its own way, recorded beside its results.
UNMATCHED = {
    "learning rate": "ours decays linearly to 0 (ppo.anneal_lr); brax's is constant",
    "reward scaling": "ours divides by a running std of the discounted return "
                      "(ppo.scale_rewards); brax multiplies by a constant "
                      "(brax_settings.reward_scaling, --brax-reward-scaling)",
    "advantages": "ours recomputes GAE with the current critic before each epoch "
                  "(ppo.recompute_advantages); brax computes them once per batch",
    "policy distribution": "ours: a Gaussian with a state-independent log-std, the sample "
                           "clipped to [-1, 1]; brax: its default tanh-squashed Gaussian",
    "time limit": "ours bootstraps a truncated episode from its critic; brax 0.14.2's "
                  "bootstrap_on_timeout reads a `time_out` field that its EpisodeWrapper does "
                  "not set, so brax runs with it off",
    "initialization": "ours orthogonal, last policy layer x 0.01; brax's lecun_uniform",
}


# Seconds kept after our run for its final evaluation: on an H100, halfcheetah's at
# preset=fast (3 policies, one compilation) did not finish in the 30 s a call had left.
EVAL_RESERVE_S = 90.0


# brax's own default reward factor; results files from before the factor was recorded
# ran with it (`recorded_brax_settings`).
BRAX_REWARD_SCALING = 1.0


def brax_settings(ppo: PPOConfig, num_envs: int,
                  reward_scaling: float = BRAX_REWARD_SCALING) -> dict:
    """brax `ppo.train` keyword arguments with `ppo`'s batch and update settings: each
    brax training step collects one `steps_per_collect`-transition batch from
    `num_envs` environments and makes `epochs` passes of the same minibatches.
    `reward_scaling` is brax's constant reward factor, the one knob with no
    counterpart in ours, which scales by a running statistic instead."""
    unroll = ppo.steps_per_collect // num_envs
    minibatches = ppo.steps_per_collect // ppo.minibatch_size
    if num_envs % minibatches:
        raise ValueError(f"{minibatches} minibatches per collect must divide num_envs={num_envs} "
                         f"for brax (its minibatch is whole environments' unrolls)")
    return {"num_envs": num_envs, "unroll_length": unroll,
            "num_minibatches": minibatches, "batch_size": num_envs // minibatches,
            "num_updates_per_batch": ppo.epochs, "learning_rate": ppo.learning_rate,
            "entropy_cost": ppo.ent_coef, "discounting": ppo.gamma,
            "gae_lambda": ppo.gae_lambda, "clipping_epsilon": ppo.clip_eps,
            "max_grad_norm": ppo.max_grad_norm, "vf_loss_coefficient": ppo.vf_coef,
            "normalize_advantage": ppo.normalize_advantages,
            "normalize_observations": ppo.normalize_observations,
            "reward_scaling": reward_scaling}


def recorded_brax_settings(result: dict) -> dict:
    """The brax settings a results file records, with brax's default reward factor
    where the file predates recording it."""
    return {"reward_scaling": BRAX_REWARD_SCALING, **result["brax_settings"]}


def equal_budget(requested: int, steps_per_collect: int, evals: int) -> tuple[int, int]:
    """(total env steps, env steps between evaluations): `requested` rounded up so that
    both libraries run the same whole collects between evaluations (brax rounds each of
    its evaluation epochs up to whole training steps)."""
    between = -(-requested // (evals * steps_per_collect)) * steps_per_collect
    return between * evals, between


def final_evaluation(config: config_lib.Config, act, policies: list) -> list[dict]:
    """`evaluation.evaluate` of each of `policies` on the source domain, with one key
    for every run; `act(policy, deterministic)` is its `(obs, key) -> action`. One
    compilation: the policy is an argument of the jitted evaluation."""
    env = config.env.make([config.source_domain()], 2 * config.eval_episodes)
    evaluate = jax.jit(lambda e, p, k: evaluation.evaluate(e, act(p, True), act(p, False), k))
    found = [evaluate(env, policy, jax.random.key(12345)) for policy in policies]
    return [{key: float(f[key]) for key in evaluation.EVAL_KEYS} for f in found]


def run_ours(config: config_lib.Config, overrides: list[str], name: str,
             budget_s: float, tar: str = "",
             notice_s: float = pipeline_run.STOP_NOTICE_S) -> dict | None:
    """Advance our run within `budget_s` (packing its folder into `tar` if given; asked to
    stop `notice_s` before the end); its summary, curves and final evaluation once finished."""
    start = time.perf_counter()
    pipeline_run.advance(name, config.env.name, overrides, budget_s, tar, notice_s=notice_s)
    run_dir = pipeline_run.run_folder(name)
    summary_path = run_dir / "source" / "summary.json" if run_dir else None
    if summary_path is None or not summary_path.exists():
        return None
    summary = json.loads(summary_path.read_text())
    evaluation_start = time.perf_counter()
    ppo = PPO(config.ppo, *registry.env_sizes(config.env.name), config.env.num_source_envs)
    policies = checkpoint.load_policy(run_dir / "source", ppo.policy_template(),
                                      config.checkpoint_meta("ppo"))
    finals = final_evaluation(
        config, lambda p, deterministic: ppo.policy(p["params"], p["obs_stats"], deterministic),
        [jax.tree.map(lambda x: x[seed], policies) for seed in range(config.seeds)])
    evaluation_s = time.perf_counter() - evaluation_start
    print(f"# our final evaluation: {evaluation_s:.0f} s (--eval-reserve-s keeps time for it)")
    curve = {}
    with open(run_dir / "source" / "metrics.csv") as rows:
        for row in csv.DictReader(rows):
            value = float(row["eval_return_deterministic"])
            if not np.isnan(value):
                curve.setdefault(int(row["env_steps"]), []).append(value)
    return {"run_dir": str(run_dir), "last_call_wall_s": time.perf_counter() - start,
            "final_evaluation_s": evaluation_s, "env_steps": summary["env_steps"],
            "final_per_seed": finals,
            "final": {key: loop.mean_std([f[key] for f in finals])
                      for key in evaluation.EVAL_KEYS[:2]},
            "summary_final": {key: summary[f"final_{key}"] for key in
                              ("eval_return_deterministic", "eval_return_stochastic")},
            "best_eval_return_deterministic": summary["best_eval_return_deterministic"],
            "curve": {"env_steps": sorted(curve),
                      "eval_return_deterministic": [curve[s] for s in sorted(curve)]}}


def run_brax_seed(config: config_lib.Config, settings: dict, seed: int, env_steps: int,
                  evals: int) -> dict:
    """One brax PPO run with `settings` (`brax_settings`): its own evaluation curve, then
    ours of its final policy."""
    import flax.linen as nn
    from brax.training.agents.ppo import networks as brax_networks
    from brax.training.agents.ppo import train as brax_ppo

    common.patch_brax_for_new_jax()
    records, start = [], time.perf_counter()

    def progress(step, metrics):
        records.append({"env_steps": int(step), "wall_s": time.perf_counter() - start,
                        **{k: float(v) for k, v in metrics.items()
                           if k in ("eval/episode_reward", "training/sps")}})
        # brax prints nothing itself: one line per evaluation shows where a seed is.
        print(f"# brax seed {seed}: {int(step):,} env steps, "
              f"return {records[-1].get('eval/episode_reward', float('nan')):.1f}, "
              f"{records[-1]['wall_s']:.0f} s", flush=True)

    networks = functools.partial(brax_networks.make_ppo_networks,
                                 policy_hidden_layer_sizes=tuple(config.ppo.hidden),
                                 value_hidden_layer_sizes=tuple(config.ppo.hidden),
                                 activation=nn.tanh)
    make_policy, params, _ = brax_ppo.train(
        environment=registry.brax_env_with_line_search(config.env.name,
                                                       config.env.line_search_iterations),
        num_timesteps=env_steps,
        episode_length=config.env.episode_length or
        registry.get_robot(config.env.name).episode_length,
        num_evals=evals + 1, num_eval_envs=config.eval_episodes, deterministic_eval=True,
        network_factory=networks, progress_fn=progress, seed=seed,
        **settings)
    wall_s = time.perf_counter() - start

    def act(policy_params, deterministic):
        policy = make_policy(policy_params, deterministic=deterministic)
        return lambda obs, key: policy(obs, key)[0]

    evaluation_start = time.perf_counter()
    (final,) = final_evaluation(config, act, [params])
    return {"seed": seed, "wall_s": wall_s,
            "final_evaluation_s": time.perf_counter() - evaluation_start,
            "final": final, "curve": records,
            "env_steps": records[-1]["env_steps"] if records else None}


def brax_seeds_to_run(finished: list[dict], seeds: int, per_call: int) -> list[int]:
    """The seeds below `seeds` not yet in `finished`, at most `per_call` of them (0: all):
    short calls bring back what they ran even where a machine is taken back mid-call."""
    left = [seed for seed in range(seeds) if all(run["seed"] != seed for run in finished)]
    return left[:per_call] if per_call else left


def longest_seed_s(finished: list[dict]) -> float:
    """The longest a finished brax seed took, its final evaluation included (seeds
    recorded before that was timed count their training alone); 0 with none."""
    return max((run["wall_s"] + run.get("final_evaluation_s", 0.0) for run in finished),
               default=0.0)


def brax_seed_fits(finished: list[dict], seconds_left: float) -> bool:
    """Whether another brax seed should start with `seconds_left` of the call's budget: a
    seed cannot stop midway, so one starts only where the longest seed finished so far
    took no longer (the first whenever any time is left: nothing tells its length yet)."""
    return seconds_left > 0 and longest_seed_s(finished) <= seconds_left


def script_overrides(preset: str, seeds: int, env_steps: int, eval_every: int) -> list[str]:
    """The overrides this script gives our run before the user's --set ones."""
    return ["algo=ppo", f"preset={preset}", f"seeds={seeds}",
            f"ppo.total_env_steps={env_steps}", f"eval_every={eval_every}"]


SCRIPT_KEYS = {item.partition("=")[0] for item in script_overrides("", 0, 0, 0)}


def devices(result: dict, records: list[dict]) -> str:
    """The devices `records` (a part's or its seeds' entries) ran on, from each one's
    provenance (the file's last call's where one has none): parts may come from separate
    calls on different cards."""
    found = [r.get("provenance", result["provenance"])["device"] for r in records]
    return ", ".join(dict.fromkeys(found).keys())


def plot(result: dict, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    ours = result["parts"].get("ours")
    if ours:
        steps = np.asarray(ours["curve"]["env_steps"])
        values = ours["curve"]["eval_return_deterministic"]
        mean = np.asarray([np.mean(v) for v in values])
        std = np.asarray([np.std(v) for v in values])
        ax.plot(steps, mean, "o-", label=f"ours ({len(values[0]) if values else 0} seeds; "
                                         f"{devices(result, [ours])})")
        ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
    runs = result["parts"].get("brax", {}).get("seeds", [])
    if runs:
        points = [[(r["env_steps"], r["eval/episode_reward"]) for r in run["curve"]
                   if "eval/episode_reward" in r] for run in runs]
        length = min(len(p) for p in points)
        steps = np.asarray([p[0] for p in points[0][:length]])
        values = np.asarray([[p[1] for p in run[:length]] for run in points])
        scaling = recorded_brax_settings(result)["reward_scaling"]
        scaled = f", reward × {scaling:g}" if scaling != BRAX_REWARD_SCALING else ""
        ax.plot(steps, values.mean(0), "s-",
                label=f"brax PPO ({len(runs)} seeds{scaled}; {devices(result, runs)})")
        ax.fill_between(steps, values.mean(0) - values.std(0), values.mean(0) + values.std(0),
                        alpha=0.2)
    # The solver setting, whose default changed (read as config_lib.from_dict reads a
    # saved one; a file recording no configuration ran the own one), and the other --set
    # overrides, which the title would otherwise hide.
    cap = (config_lib.from_dict(result["config"]).env.line_search_iterations
           if result.get("config") else 0)
    chosen = [item for item in result["overrides"]
              if item.partition("=")[0] not in (*SCRIPT_KEYS, "env.line_search_iterations")]
    ax.set(xlabel="env steps", ylabel="deterministic evaluation return",
           title=f"{result['env']}, {result['num_envs']} envs, line-search "
                 + (f"cap {cap}" if cap else "steps: the environment's own")
                 + (f"\n{' '.join(chosen)}" if chosen else ""))
    ax.grid(True, alpha=0.3)
    if ax.lines:
        ax.legend()
    common.save_figure(fig, path)


def differing_keys(saved: dict | None, config: config_lib.Config) -> list[str]:
    """The top-level keys in which a saved configuration (a run folder's, a results
    file's), as this version reads it (`config_lib.from_dict`: a key newer than the save
    takes the value the run had), differs from `config`; run_root aside."""
    if not saved:
        return []
    saved = config_lib.to_dict(config_lib.from_dict(saved))
    wanted = config_lib.to_dict(config)
    return sorted(k for k in wanted if k != "run_root" and saved.get(k) != wanted[k])


def check_same_comparison(previous: dict, path: pathlib.Path, name: str,
                          config: config_lib.Config, overrides: list[str],
                          settings: dict) -> None:
    """Refuse to continue a comparison (its results file, our run folder) under other
    settings: brax seeds and our resumed run would otherwise mix two budgets."""
    # The resolved configurations, where the file records one: equal overrides resolve
    # otherwise once a default changes (the solver's line-search cap did), and another
    # spelling (a --set of the old default) may resolve alike.
    differing = differing_keys(previous.get("config"), config)
    if differing:
        raise SystemExit(f"error: {path} holds a comparison configured with other "
                         f"{differing}; choose another --tag or --out")
    if previous and not previous.get("config") and previous.get("overrides") != overrides:
        raise SystemExit(f"error: {path} holds a comparison with {previous.get('overrides')}, "
                         f"not {overrides}; choose another --tag or --out")
    if previous.get("parts", {}).get("brax"):
        recorded = recorded_brax_settings(previous)
        if recorded != settings:
            raise SystemExit(f"error: {path} holds brax seeds run with {recorded}, not "
                             f"{settings}; choose another --tag or --out")
    run_dir = pipeline_run.run_folder(name)
    if run_dir is None:
        return
    differing = differing_keys(json.loads((run_dir / config_lib.RUN_CONFIG).read_text()),
                               config)
    if differing:
        raise SystemExit(f"error: {run_dir} was started with other {differing}; choose "
                         f"another --tag, or remove that folder")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="hopper")
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--env-steps", type=int, default=3_000_000)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--evals", type=int, default=10)
    parser.add_argument("--parts", default=",".join(PARTS))
    parser.add_argument("--budget-s", type=float, default=540,
                        help="seconds this call may take: our run stops within them, and a "
                             "brax seed starts only where the longest one so far fits in "
                             "what is left")
    parser.add_argument("--eval-reserve-s", type=float, default=EVAL_RESERVE_S,
                        help="seconds of --budget-s kept after our run for the final "
                             "evaluation of its policies (default: %(default)s)")
    pipeline_run.add_stop_notice(parser)
    parser.add_argument("--tar-dir", default="",
                        help="pack our run folder into DIR/learning_<env>_<tag>.tgz")
    parser.add_argument("--unpack-dir", default="",
                        help="first restore our run folder from DIR/learning_<env>_<tag>.tgz "
                             "(or its parts), where one is there")
    parser.add_argument("--brax-seeds-per-call", type=int, default=0,
                        help="run at most this many brax seeds in this call (0: all left)")
    parser.add_argument("--brax-reward-scaling", type=float, default=BRAX_REWARD_SCALING,
                        help="brax's constant reward factor (brax's default 1.0)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="further overrides for both (e.g. env.num_source_envs=4096)")
    parser.add_argument("--out", default=str(common.RESULTS))
    # Asking jax for its backend here would start it before deterministic_ops is read.
    parser.add_argument("--tag", default="", help="the results' name (default: jax's backend)")
    args = parser.parse_args()
    call_start = time.perf_counter()
    parts = args.parts.split(",")
    unknown = sorted(set(parts) - set(PARTS))
    if (unknown or args.evals < 1 or args.seeds < 1 or args.brax_seeds_per_call < 0
            or not 0 < args.brax_reward_scaling < float("inf")
            or not 0 <= args.eval_reserve_s < args.budget_s):
        raise SystemExit(f"--parts {unknown} (allowed {list(PARTS)}), --evals={args.evals} "
                         f"and --seeds={args.seeds} (both >= 1), --brax-seeds-per-call="
                         f"{args.brax_seeds_per_call} (>= 0), --brax-reward-scaling="
                         f"{args.brax_reward_scaling} (> 0, finite), --eval-reserve-s="
                         f"{args.eval_reserve_s} (>= 0, below --budget-s={args.budget_s}): "
                         "check these")
    try:
        # brax's PPO in this process computes as our run's process does (deterministic
        # GPU kernels only with deterministic_ops=true, or where XLA_FLAGS asked for them).
        # Set before parsing, which builds a model and so starts jax's backend.
        train.set_deterministic_ops(config_lib.launch_settings(args.set).deterministic_ops)
        chosen = config_lib.parse_overrides([f"env={args.env}", "algo=ppo",
                                             f"preset={args.preset}", *args.set])
        env_steps, eval_every = equal_budget(args.env_steps, chosen.ppo.steps_per_collect,
                                             args.evals)
        overrides = [*script_overrides(args.preset, args.seeds, env_steps, eval_every),
                     *args.set]
        config = config_lib.parse_overrides([f"env={args.env}", *overrides])
        settings = brax_settings(config.ppo, config.env.num_source_envs,
                                 args.brax_reward_scaling)
    except (config_lib.ConfigError, ValueError) as error:
        raise SystemExit(f"error: {error}")
    train.set_matmul_precision(config.matmul_precision)
    args.tag = args.tag or jax.default_backend()
    if env_steps != args.env_steps:
        print(f"# --env-steps {args.env_steps:,} rounded up to {env_steps:,}: {args.evals} "
              f"evaluations {eval_every:,} steps apart, whole collects of "
              f"{config.ppo.steps_per_collect:,}")
    name = f"learning_{args.env}_{args.tag}"
    out = pathlib.Path(args.out)
    path = out / f"{name}.json"
    previous = json.loads(path.read_text()) if path.exists() else {}
    carried = pathlib.Path(args.unpack_dir) / f"{name}.tgz"
    if "ours" in parts and args.unpack_dir and pipeline_run.archive_files(carried):
        pipeline_run.unpack(name, carried)
    check_same_comparison(previous, path, name, config, overrides, settings)
    result = {"provenance": common.provenance(), "env": args.env, "preset": args.preset,
              "num_envs": config.env.num_source_envs, "env_steps": env_steps,
              "env_steps_requested": args.env_steps,
              "overrides": overrides, "config": config_lib.to_dict(config),
              "brax_settings": settings,
              "unmatched": UNMATCHED, "parts": previous.get("parts", {})}

    def save() -> None:
        common.write(name, result, out)
        plot(result, out / f"{name}.png")

    if "ours" in parts:
        budget_s = args.budget_s - args.eval_reserve_s - (time.perf_counter() - call_start)
        tar = str(pathlib.Path(args.tar_dir) / f"{name}.tgz") if args.tar_dir else ""
        found = run_ours(config, overrides, name, budget_s, tar, args.stop_notice_s)
        if found is not None:
            result["parts"]["ours"] = {**found, "provenance": result["provenance"]}
        save()
    if "brax" in parts:
        brax = result["parts"].setdefault("brax", {"seeds": []})
        for seed in brax_seeds_to_run(brax["seeds"], args.seeds, args.brax_seeds_per_call):
            seconds_left = args.budget_s - (time.perf_counter() - call_start)
            if not brax_seed_fits(brax["seeds"], seconds_left):
                print(f"# brax seed {seed} not started: {seconds_left:.0f} s of --budget-s "
                      f"left, a seed took up to {longest_seed_s(brax['seeds']):.0f} s; the "
                      "next call runs it")
                break
            brax["seeds"].append({**run_brax_seed(config, settings, seed, env_steps,
                                                  args.evals),
                                  "provenance": result["provenance"]})
            brax["final"] = {key: loop.mean_std([run["final"][key] for run in brax["seeds"]])
                             for key in evaluation.EVAL_KEYS[:2]}
            save()
    save()
    print(json.dumps({part: value.get("final") for part, value in result["parts"].items()},
                     indent=1))
    print(f"wrote {path} and .png")


if __name__ == "__main__":
    main()
