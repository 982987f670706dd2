"""How close a finished run's TCRL policies stay to π_auth along π_auth's episodes.

    python experiments/authorized_closeness.py --run experiments/runs/<name>/<run folder>
        [--bins 0,64,128,256,512] [--tag NAME] [--out experiments/results]

The KL term of Eq. 2 keeps π_θ close to π_auth on the states of D_auth. Here π_auth
plays `env.num_source_envs` authorized environments for one episode length (sampling,
as D_auth is collected), and each TCRL seed and each PPO source seed is measured on the
states it visited: KL(π ‖ π_auth), the term's own measure, and the root-mean-square gap
of the clipped mean actions, per bin of the step of π_auth's episode (`--bins`, their
lower edges); beside them the same on D_auth, where D_auth's states lie in their
episodes (its `episode_step`; a D_auth saved before that was recorded came from the
rollout's first authorized_dataset_size / num_envs steps) and each policy's
deterministic return on the authorized domain (each environment's first episode). A
policy close to π_auth on D_auth and far from it past the steps D_auth covers keeps to
π_auth only there. Writes authorized_closeness_<tag>.json and a plot.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402
from tcrl_jax import checkpoint, pipeline  # noqa: E402
from tcrl_jax import config as config_lib  # noqa: E402
from tcrl_jax.agents.ppo import PPO  # noqa: E402
from tcrl_jax.evaluation import first_episodes  # noqa: E402
from tcrl_jax.tcrl.terms import gaussian_kl  # noqa: E402
from tcrl_jax.tcrl.trainer import AuthorizedData, authorized_data  # noqa: E402
from tcrl_jax.transfer import trained_policies  # noqa: E402


def closeness(ppo: PPO, policy: dict, auth: AuthorizedData) -> tuple[jax.Array, jax.Array]:
    """Per state of `auth` (π_auth's Gaussian on some states): KL(policy ‖ π_auth) and the
    RMS gap of their clipped mean actions."""
    ours = authorized_data(ppo.actor, policy, auth.obs, ppo.normalize)
    gap = jnp.sqrt(jnp.mean((jnp.clip(ours.mean, -1, 1) - jnp.clip(auth.mean, -1, 1)) ** 2, -1))
    return gaussian_kl(ours.mean, ours.log_std, auth.mean, auth.log_std), gap


def in_bins(steps: np.ndarray, edges: list[int]) -> list[np.ndarray]:
    """Per bin (lower edges `edges`, the last one open), which states' steps fall in it."""
    return [(steps >= lo) & (steps < hi) for lo, hi in zip(edges, [*edges[1:], np.inf])]


def by_bin(values: np.ndarray, steps: np.ndarray, edges: list[int]) -> list[float | None]:
    """The mean of `values` over the states whose episode step falls in each bin."""
    return [float(values[mask].mean()) if mask.any() else None for mask in in_bins(steps, edges)]


def measure(run_dir: pathlib.Path, edges: list[int]) -> dict:
    config = config_lib.load_run_config(str(run_dir))
    env = config.env.make([config.authorized_domain()], config.env.num_source_envs)
    meta = config.checkpoint_meta("ppo")
    ppo = PPO(config.ppo, meta.observation_size, meta.action_size, env.num_envs)
    pi_auth = jax.tree.map(lambda x: x[0], checkpoint.load_policy(
        run_dir / "authorized", ppo.policy_template(), config.checkpoint_meta("ppo", 1)))
    policies = trained_policies(config, run_dir, ppo)
    with np.load(run_dir / "authorized" / pipeline.AUTHORIZED_DATASET) as stored:
        d_auth = jnp.asarray(stored["obs"])
        d_auth_steps = np.asarray(stored["episode_step"]) if "episode_step" in stored else None
    key = jax.random.key(config.seed + 40)

    @jax.jit
    def visited(policy):
        act = ppo.policy(policy["params"], policy["obs_stats"])
        transitions = env.rollout(env.reset(key), key, act, env.episode_length)[1]
        return (transitions.obs.reshape((-1, transitions.obs.shape[-1])),
                transitions.episode_length.reshape(-1) - 1)

    @jax.jit
    def deterministic_return(policy):
        act = ppo.policy(policy["params"], policy["obs_stats"], deterministic=True)
        return first_episodes(env, env.reset(key), key, act)[0].mean()

    states, steps = visited(pi_auth)
    steps = np.asarray(steps)
    measured = jax.jit(lambda policy, auth: closeness(ppo, policy, auth))
    on_d_auth, on_visited = (authorized_data(ppo.actor, pi_auth, obs, ppo.normalize)
                             for obs in (d_auth, states))
    result = {"pi_auth": {"authorized_return_deterministic":
                          float(deterministic_return(pi_auth)),
                          "states_per_bin": [int(m.sum()) for m in in_bins(steps, edges)]},
              "d_auth": {"size": int(d_auth.shape[0]),
                         "rollout_steps": config.authorized_rollout_steps(env.episode_length),
                         "states_per_bin": None if d_auth_steps is None else
                         [int(m.sum()) for m in in_bins(d_auth_steps, edges)],
                         "last_step": None if d_auth_steps is None else int(d_auth_steps.max())}}
    for name, stacked in policies.items():
        for seed in range(config.seeds):
            policy = jax.tree.map(lambda x, s=seed: x[s], stacked)
            kl_auth, gap_auth = (np.asarray(v) for v in measured(policy, on_d_auth))
            kl, gap = (np.asarray(v) for v in measured(policy, on_visited))
            result[f"{name}_seed{seed}"] = {
                "kl_on_d_auth": float(kl_auth.mean()), "gap_on_d_auth": float(gap_auth.mean()),
                "kl_by_step": by_bin(kl, steps, edges), "gap_by_step": by_bin(gap, steps, edges),
                "authorized_return_deterministic": float(deterministic_return(policy))}
    return {"run": str(run_dir), "bins": edges,
            "authorized_dataset_steps": config.authorized_dataset_steps,
            "episode_length": env.episode_length, "num_envs": env.num_envs,
            "seeds": config.seeds, **result}


def plot(result: dict, path: pathlib.Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    edges = result["bins"]
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, style in (("tcrl", "-"), ("ppo", ":")):
        for seed in range(result["seeds"]):
            entry = result[f"{name}_seed{seed}"]
            values = [np.nan if v is None else v for v in entry["kl_by_step"]]
            ax.step(edges, values, style, where="post",
                    label=f"{name} seed {seed} ({entry['authorized_return_deterministic']:.0f})")
    d_auth = result["d_auth"]  # the last step it holds, or the rollout's where unrecorded
    ax.axvline(d_auth["rollout_steps"] - 1 if d_auth["last_step"] is None
               else d_auth["last_step"], color="grey", lw=0.8, label="D_auth's last step")
    ax.set(xlabel="step of π_auth's episode (bin's lower edge)", yscale="log",
           ylabel="KL(π ‖ π_auth) on π_auth's states", title=title)
    ax.legend(fontsize=7, title="authorized return, deterministic", title_fontsize=7)
    common.save_figure(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a TCRL run folder with its tcrl stage")
    parser.add_argument("--bins", default="0,64,128,256,512",
                        help="lower edges of the episode-step bins, increasing from 0")
    parser.add_argument("--tag", default="")
    parser.add_argument("--out", default=str(common.RESULTS))
    args = parser.parse_args()
    try:
        edges = [int(edge) for edge in args.bins.split(",")]
    except ValueError:
        raise SystemExit(f"--bins={args.bins}: expected integers separated by commas") from None
    if edges[0] != 0 or any(b <= a for a, b in zip(edges, edges[1:])):
        raise SystemExit(f"--bins={args.bins}: lower edges must start at 0 and increase")
    run_dir = pathlib.Path(args.run)
    for stage in ("authorized", "tcrl"):
        if not pipeline.is_finished(run_dir, stage):
            raise SystemExit(f"--run={run_dir}: its {stage} stage has not finished")
    tag = args.tag or run_dir.parent.name
    result = {**measure(run_dir, edges), "provenance": common.provenance()}
    path = common.write(f"authorized_closeness_{tag}", result, pathlib.Path(args.out))
    plot(result, path.with_suffix(".png"), tag)
    print(path)


if __name__ == "__main__":
    main()
