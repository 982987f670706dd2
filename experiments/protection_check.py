"""Where a finished run's protection holds: its PPO source and TCRL policies, as they are
(no fine-tuning), evaluated on each family of domains the run drew.

    python experiments/protection_check.py --run experiments/runs/<name>/<run folder>
        [--domains 16] [--tag hopper_fast] [--out experiments/results]
    python experiments/protection_check.py --table TAG [TAG ...] --tag NAME

Groups: the source domain; the authorized domain; the unauthorized domains TCRL trained
on (`tcrl/unauthorized_domains.json`); the screening's accepted domains TCRL did not use;
its rejected ones; and the transfer stage's fresh unauthorized targets
(`transfer/targets.json`, or drawn as that stage will draw them if it has not run), which
no stage trained on. Each (policy, seed, group) is one
agent of one `loop.evaluate_seeds` program: 2 x `--domains` environments cycling through
the group's first `--domains` domains, the first half deterministic, the second sampling
(`evaluation.evaluate`), one first episode each. TCRL is meant to score low on the
unauthorized groups while PPO scores as it does on the source; if its low returns hold
on the domains it trained on but not on fresh ones, the protection does not generalize
over the randomization ranges. Writes protection_<tag>.json and a plot. `--table` puts
earlier results side by side (protection_<NAME>.json and .md), with each unauthorized
group's selectivity: TCRL/PPO there over TCRL/PPO on the source, and its bootstrap
interval over seeds and domains.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402

from tcrl_jax import loop, pipeline, randomization, sharding  # noqa: E402
from tcrl_jax import config as config_lib  # noqa: E402
from tcrl_jax.agents.ppo import PPO  # noqa: E402
from tcrl_jax.envs import domains as domains_lib  # noqa: E402
from tcrl_jax.transfer import TARGETS, evaluation_indices, target_domains  # noqa: E402
from tcrl_jax.transfer import TRAINED_STAGE as POLICIES  # noqa: E402
from tcrl_jax.transfer import trained_policies  # noqa: E402


def transfer_targets(config: config_lib.Config, run_dir: pathlib.Path) -> list:
    """The transfer stage's fresh unauthorized targets: as it recorded them, or, before
    that stage ran, drawn as it will draw them."""
    recorded = run_dir / "transfer" / TARGETS
    if recorded.exists():
        return [domains_lib.Domain.from_json(d)
                for d in json.loads(recorded.read_text())["unauthorized"]]
    return target_domains(config)["unauthorized"]


def domain_groups(config: config_lib.Config, run_dir: pathlib.Path) -> dict[str, list]:
    """Each group's domains, as the run recorded them."""
    def read(path: pathlib.Path) -> list:
        return json.loads(path.read_text())

    artifact = run_dir / "randomization" / randomization.ARTIFACT
    # A run given its unauthorized domains (domains.unauthorized) screened none.
    screening = read(artifact) if artifact.exists() else {"accepted": [], "rejected": []}
    used = read(run_dir / "tcrl" / pipeline.UNAUTHORIZED_DOMAINS)
    groups = {"source": [config.source_domain()], "authorized": [config.authorized_domain()],
              "unauthorized_training": [domains_lib.Domain.from_json(d) for d in used],
              "accepted_unused": [domains_lib.Domain.from_json(item["domain"])
                                  for item in screening["accepted"][len(used):]],
              "rejected": [domains_lib.Domain.from_json(item["domain"])
                           for item in screening["rejected"]],
              "transfer_targets": transfer_targets(config, run_dir)}
    return {name: found for name, found in groups.items() if found}


def evaluate_groups(config: config_lib.Config, run_dir: pathlib.Path, per_group: int,
                    key: jax.Array) -> dict:
    """Per group and policy: deterministic and sampling returns, per seed and per domain."""
    groups = {name: found[:per_group] for name, found in domain_groups(config, run_dir).items()}
    every = [d for found in groups.values() for d in found]
    env = config.env.make(every, 1)
    meta = config.checkpoint_meta("ppo")
    ppo = PPO(config.ppo, meta.observation_size, meta.action_size, config.env.num_source_envs)
    loaded = trained_policies(config, run_dir, ppo)
    first, indices, agents, policies = 0, [], [], []
    for group, found in groups.items():
        group_indices = evaluation_indices((first, len(found), per_group))
        first += len(found)
        for name in POLICIES:
            for seed in range(config.seeds):
                indices.append(group_indices)
                agents.append((group, name, seed))
                policies.append(jax.tree.map(lambda x, s=seed: x[s], loaded[name]))
    stacked = jax.tree.map(lambda *x: np.stack([np.asarray(a) for a in x]), *policies)
    eval_env = loop.PerSeed.from_indices(env, np.stack(indices))
    found = sharding.to_host(loop.evaluate_seeds(ppo, eval_env, stacked, key))
    result: dict = {group: {name: {"deterministic_per_seed": [], "stochastic_per_seed": [],
                                   "deterministic_per_domain": []}
                            for name in POLICIES} for group in groups}
    for agent, (group, name, _) in enumerate(agents):
        entry = result[group][name]
        entry["deterministic_per_seed"].append(float(found["eval_return_deterministic"][agent]))
        entry["stochastic_per_seed"].append(float(found["eval_return_stochastic"][agent]))
        count = len(groups[group])
        deterministic = found["eval_returns"][agent][:per_group]
        entry["deterministic_per_domain"].append(
            [float(deterministic[i::count].mean()) for i in range(count)])
    for group, by_policy in result.items():
        for entry in by_policy.values():
            entry["deterministic"] = float(np.mean(entry["deterministic_per_seed"]))
            entry["stochastic"] = float(np.mean(entry["stochastic_per_seed"]))
        by_policy["num_domains"] = len(groups[group])
        by_policy["tcrl_over_ppo"] = by_policy["tcrl"]["deterministic"] / \
            by_policy["ppo"]["deterministic"]
    return result


def plot(result: dict, path: pathlib.Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(result)
    fig, ax = plt.subplots(figsize=(8, 4))
    for offset, (name, label) in zip((-0.2, 0.2), (("ppo", "PPO source"), ("tcrl", "TCRL"))):
        x = np.arange(len(groups)) + offset
        ax.bar(x, [result[g][name]["deterministic"] for g in groups], width=0.38, label=label,
               alpha=0.7)
        for xi, group in zip(x, groups):
            seeds = result[group][name]["deterministic_per_seed"]
            ax.plot([xi] * len(seeds), seeds, "k.", ms=4)
    ax.set_xticks(np.arange(len(groups)),
                  [f"{g}\n({result[g]['num_domains']})" for g in groups], fontsize=8)
    ax.set(ylabel="deterministic return, no fine-tuning", title=title)
    ax.legend(fontsize=8)
    common.save_figure(fig, path)


UNAUTHORIZED_GROUPS = ("unauthorized_training", "accepted_unused", "rejected",
                       "transfer_targets")
INTERVAL_LEVEL = 0.9


def domain_weights(count: int, per_group: int) -> np.ndarray:
    """How many of a group's `per_group` evaluation environments play each of its `count`
    domains (as `evaluate_groups` lays them out, `evaluation_indices`)."""
    if not 1 <= count <= per_group:
        raise ValueError(f"{count} domain(s) evaluated on {per_group} environment(s): each "
                         "domain needs at least one")
    deterministic_half = evaluation_indices((0, count, per_group))[:per_group]
    return np.bincount(deterministic_half, minlength=count)


def selectivity_interval(groups: dict, group: str, per_group: int, draws: int = 4000,
                         seed: int = 0) -> tuple[float, float] | None:
    """A bootstrap `INTERVAL_LEVEL` interval of `group`'s selectivity: the seeds resampled
    (the same draw for both policies and for the source, whose seed-to-seed spread is
    part of the ratio's) and the group's domains resampled, each keeping its weight in
    the evaluation (its share of the `per_group` environments that cycle through the
    domains), so that the draw that keeps every seed and domain once gives the table's
    selectivity. None for a result without per-domain returns."""
    entry, source = groups[group], groups["source"]
    if "deterministic_per_domain" not in entry["ppo"]:
        return None
    ppo, tcrl = (np.asarray(entry[name]["deterministic_per_domain"]) for name in POLICIES)
    source_ppo, source_tcrl = (np.asarray(source[name]["deterministic_per_seed"])
                               for name in POLICIES)
    num_seeds, count = ppo.shape
    weights = domain_weights(count, per_group)
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, num_seeds, (draws, num_seeds))
    domains = rng.integers(0, count, (draws, count))
    weight = weights[domains][:, None, :]

    def weighted(returns: np.ndarray) -> np.ndarray:
        return (returns[seeds[:, :, None], domains[:, None, :]] * weight).sum(axis=(1, 2))

    ratio = weighted(tcrl) / weighted(ppo)
    source_ratio = source_tcrl[seeds].sum(axis=1) / source_ppo[seeds].sum(axis=1)
    tail = 50 * (1 - INTERVAL_LEVEL)
    low, high = np.percentile(ratio / source_ratio, [tail, 100 - tail])
    return float(low), float(high)


def tcrl_over_ppo(by_policy: dict) -> float | None:
    """A group's TCRL/PPO deterministic return; None where PPO's is at or below 0, which
    makes the ratio meaningless (on halfcheetah's authorized domain both policies score
    below 0: -58 / -20 reads 2.91)."""
    return by_policy["tcrl_over_ppo"] if by_policy["ppo"]["deterministic"] > 0 else None


def table(tags: list[str], out: pathlib.Path) -> dict:
    """Earlier results protection_<tag>.json side by side: per tag, each group's TCRL/PPO
    deterministic return and, per unauthorized group, its `selectivity`: that ratio over
    the source's, with its bootstrap interval (`selectivity_interval`). Below 1, TCRL
    falls further below PPO there than on the source: a protection beyond a weaker
    policy, if the interval lies below 1 too."""
    rows = []
    for tag in tags:
        path = out / f"protection_{tag}.json"
        if not path.exists():
            raise SystemExit(f"--table {tag}: no {path}")
        raw = json.loads(path.read_text())
        groups, where = raw["groups"], raw["provenance"]
        ratios = {g: tcrl_over_ppo(v) for g, v in groups.items()}
        source = ratios["source"] or float("nan")  # 0 or None: no selectivity
        scored = [g for g in UNAUTHORIZED_GROUPS if ratios.get(g) is not None]
        rows.append({"tag": tag, "tcrl": raw.get("tcrl", {}),
                     "tcrl_over_ppo": ratios,
                     "deterministic": {g: {name: v[name]["deterministic"] for name in POLICIES}
                                       for g, v in groups.items()},
                     "selectivity": {g: ratios[g] / source for g in scored},
                     "selectivity_interval": {
                         g: selectivity_interval(groups, g, raw.get("domains_per_group", 0))
                         for g in scored},
                     "commit": where["commit"], "device": where["device"],
                     "date": where["date"]})
    return {"tags": tags, "rows": rows}


def table_markdown(result: dict) -> str:
    groups = ("source", "authorized", *UNAUTHORIZED_GROUPS)
    lines = ["Deterministic return without fine-tuning, TCRL / PPO source policy (mean of the "
             "seeds), per domain group; in brackets the selectivity (that ratio over the "
             "source's: below 1, TCRL is weaker there than its source return explains) and "
             f"its {INTERVAL_LEVEL:.0%} bootstrap interval over seeds and domains.", "",
             "| tag | " + " | ".join(groups) + " | commit, device, date |",
             "|---|" + "---:|" * len(groups) + "---|"]
    for row in result["rows"]:
        cells = []
        for group in groups:
            ratio = row["tcrl_over_ppo"].get(group)
            if group not in row["tcrl_over_ppo"]:
                cell = "–"
            elif ratio is None:
                cell = f"n/a: PPO {row['deterministic'][group]['ppo']:.0f}"
            else:
                cell = f"{ratio:.2f}"
            if group in row["selectivity"]:
                interval = row["selectivity_interval"].get(group)
                spread = "" if interval is None else f", {interval[0]:.2f}–{interval[1]:.2f}"
                cell += f" ({row['selectivity'][group]:.2f}{spread})"
            cells.append(cell)
        lines.append(f"| {row['tag']} | " + " | ".join(cells)
                     + f" | {row['commit']}, {row['device']}, {row['date'][:10]} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", help="a finished TCRL run folder")
    parser.add_argument("--table", nargs="+", metavar="TAG",
                        help="instead: tabulate earlier results protection_<TAG>.json in --out "
                             "into protection_<--tag>.json and .md")
    parser.add_argument("--domains", type=int, default=16,
                        help="domains per group evaluated (its first ones), 2 episodes each")
    parser.add_argument("--tag", default="")
    parser.add_argument("--out", default=str(common.RESULTS))
    args = parser.parse_args()
    if args.table:
        if not args.tag or args.tag in args.table:
            raise SystemExit(f"--table needs a --tag other than its inputs' (got "
                             f"{args.tag!r}): the name of the table it writes")
        result = table(args.table, pathlib.Path(args.out))
        path = common.write(f"protection_{args.tag}", {"provenance": common.provenance(),
                                                       **result}, pathlib.Path(args.out))
        text = table_markdown(result)
        path.with_suffix(".md").write_text(text + "\n")
        print(text)
        return
    if not args.run:
        raise SystemExit("give --run (a finished TCRL run folder) or --table")
    run_dir = pathlib.Path(args.run)
    if args.domains < 1:
        raise SystemExit(f"--domains {args.domains}: at least 1")
    if not (run_dir / config_lib.RUN_CONFIG).exists():
        raise SystemExit(f"--run {run_dir}: not a run folder (no {config_lib.RUN_CONFIG})")
    config = config_lib.load_run_config(str(run_dir))
    for stage in POLICIES.values():
        if not (run_dir / stage / loop.SUMMARY).exists():
            raise SystemExit(f"--run {run_dir}: stage {stage} has not finished")
    tag = args.tag or f"{config.env.name}_{config.preset}"
    result = evaluate_groups(config, run_dir, args.domains, jax.random.key(2026))
    payload = {"provenance": common.provenance(), "run": run_dir.name, "env": config.env.name,
               "preset": config.preset, "seeds": config.seeds,
               "tcrl": config_lib.to_dict(config)["tcrl"],
               "domains_per_group": args.domains, "groups": result}
    path = common.write(f"protection_{tag}", payload, pathlib.Path(args.out))
    plot(result, path.with_suffix(".png"),
         f"{tag}: policies as they are, per domain group")
    for group, by_policy in result.items():
        ratio = tcrl_over_ppo(by_policy)
        shown = "n/a (PPO <= 0)" if ratio is None else f"{ratio:.2f}"
        print(f"{group:>22} ({by_policy['num_domains']:>2} domains): PPO "
              f"{by_policy['ppo']['deterministic']:8.1f}  TCRL {by_policy['tcrl']['deterministic']:8.1f}"
              f"  TCRL/PPO {shown}")
    print(f"# wrote {path}")


if __name__ == "__main__":
    main()
