"""What state a finished run's policies are in where a fine-tune starts from them: the PPO
source and TCRL policies beside a fresh initialization (the transfer stage's scratch start),
on the states of the run's D_auth.

    python experiments/plasticity_check.py --run experiments/runs/<name>/<run folder> \
        [--run ...] --tag NAME [--out experiments/results]

Per run, policy and seed: the actor's log-std (how widely the fine-tune explores at first);
the share of the feature net's tanh units that are saturated (|tanh| > 0.99, where a unit
passes under 2 % of the gradient a linear one would); the share of mean actions outside
[-1, 1] (there the environment gets every action clipped to the bound, so moving the mean
changes nothing it feels until the mean comes back); and each network's parameter norm. A
policy that no fine-tune repairs quickly on any domain shows it here, whatever its domain.
Writes plasticity_<tag>.json and .md.
"""

from __future__ import annotations

import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402

from tcrl_jax import pipeline, transfer  # noqa: E402
from tcrl_jax import config as config_lib  # noqa: E402
from tcrl_jax.agents.ppo import PPO  # noqa: E402

SATURATED = 0.99


def describe(ppo: PPO, policy: dict, obs: np.ndarray) -> dict[str, float]:
    """The numbers of the docstring for one seed's `policy` on raw states `obs`."""
    actor = policy["params"]["actor"]
    normalized = ppo.normalize(policy["obs_stats"], jnp.asarray(obs))
    # Each tanh layer's input: the feature net's Dense outputs, as flax captures them.
    (mean, log_std, _), captured = ppo.actor.apply(
        actor, normalized, mutable=["intermediates"],
        capture_intermediates=lambda module, _: (isinstance(module, nn.Dense)
                                                 and module.scope.path[0] == "features"))
    layers = [jnp.tanh(layer["__call__"][0])
              for layer in captured["intermediates"]["features"].values()]

    def norm(tree) -> float:
        return float(jnp.sqrt(sum(jnp.sum(x ** 2) for x in jax.tree.leaves(tree))))

    return {"log_std": float(log_std.mean()),
            "saturated_units": float(np.mean([jnp.mean(jnp.abs(h) > SATURATED)
                                              for h in layers])),
            "mean_action_outside_bounds": float(jnp.mean(jnp.abs(mean) > 1)),
            "mean_abs_action_mean": float(jnp.abs(mean).mean()),
            "actor_norm": norm(actor), "critic_norm": norm(policy["params"]["critic"])}


def check_run(run_dir: pathlib.Path) -> dict:
    """Per policy (ppo, tcrl, scratch), per number: one value per seed and their mean."""
    config = config_lib.load_run_config(str(run_dir))
    meta = config.checkpoint_meta("ppo")
    ppo = PPO(config.ppo, meta.observation_size, meta.action_size, config.env.num_source_envs)
    obs = pipeline.load_authorized_dataset(config, run_dir)
    policies = transfer.trained_policies(config, run_dir, ppo)
    # The scratch start exactly as the transfer stage builds it.
    scratch = transfer.agents_of("scratch", transfer.GROUPS[0], config.seeds)
    policies["scratch"] = jax.tree.map(lambda x: x[np.asarray(scratch)],
                                       transfer.starting_policies(config, run_dir, ppo))
    result = {}
    for name, stacked in policies.items():
        per_seed = [describe(ppo, jax.tree.map(lambda x, s=seed: x[s], stacked), obs)
                    for seed in range(config.seeds)]
        result[name] = {key: {"per_seed": [row[key] for row in per_seed],
                              "mean": float(np.mean([row[key] for row in per_seed]))}
                        for key in per_seed[0]}
    return {"run": str(run_dir), "env": config.env.name, "seeds": config.seeds,
            "dataset_states": int(obs.shape[0]), "policies": result}


def markdown(result: dict) -> str:
    keys = ("log_std", "saturated_units", "mean_action_outside_bounds", "mean_abs_action_mean",
            "actor_norm", "critic_norm")
    lines = ["Mean over seeds (per seed in the JSON), on the run's D_auth states.", "",
             "| run | policy | " + " | ".join(keys) + " |", "|---|---|" + "---:|" * len(keys)]
    for run in result["runs"]:
        label = pathlib.Path(run["run"]).parent.name
        for name, numbers in run["policies"].items():
            lines.append(f"| {label} | {name} | "
                         + " | ".join(f"{numbers[k]['mean']:.3f}" for k in keys) + " |")
    lines += ["", common.written_by(result)]
    return "\n".join(lines) + "\n"


def main() -> None:
    args = common.runs_parser(__doc__, "a finished run folder").parse_args()
    runs = common.run_folders(args.run, "tcrl/summary.json", "no finished tcrl stage there")
    common.write_with_markdown(f"plasticity_{args.tag}", [check_run(run_dir) for run_dir in runs],
                               markdown, pathlib.Path(args.out))


if __name__ == "__main__":
    main()
