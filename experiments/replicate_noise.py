"""How much two runs of the same fine-tune differ: the attack's PPO and scratch starts,
fine-tuned again by every collected run of a robot that shares their inputs.

    python experiments/replicate_noise.py [--results experiments/results] [--tag all]

Every Table 1, Tables 3-7 and reading run of a robot at one budget fine-tunes the same
PPO source policies and the same fresh initialization (scratch), with the same keys and
targets: apart from the device, the compiled program and their float rounding, those
fine-tunes are one computation done again. Their spread is the noise against which the
runs' TCRL rows are compared: a difference between two runs smaller than it is not
established by them. Runs are replicates of a start when their robot, seeds, PPO,
domain, evaluation and transfer settings (each configuration read with its defaults
filled in) and their fine-tune targets (`transfer/targets.json`, to within float
rounding) agree; for the PPO start also its source policies (their final returns stand
for them) and the thief's settings (critic, log-std), which scratch, having neither
trained, does not read. Writes replicate_noise_<tag>.json and .md.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Any, Iterator

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402

from tcrl_jax import config as config_lib  # noqa: E402
from tcrl_jax import logging, report  # noqa: E402
from tcrl_jax.transfer import GROUPS  # noqa: E402

# The starts every run of a robot fine-tunes again (transfer.STARTS less its own TCRL's).
STARTS = ("ppo", "scratch")
# What scratch's fine-tune does not read: it has no trained critic or log-std to keep.
THIEFS_SETTINGS = ("attacker_critic", "reset_log_std")
# Settings of the transfer stage that only say when it evaluates, not what it trains.
NOT_TRAINED = ("eval_every",)


def collected_runs(results: pathlib.Path) -> Iterator[dict]:
    """Each run under `results` whose report holds its transfer stage's numbers."""
    for numbers in sorted(results.glob("*/report/transfer.json")):
        folder = numbers.parent.parent
        data = json.loads(numbers.read_text())
        if "per_seed" not in data:  # the maze's DQN report, laid out otherwise
            continue
        # Through the configuration's own reader: a key saved before it existed is its
        # default (or what `from_dict` says such a run ran).
        config = config_lib.to_dict(config_lib.from_dict(
            json.loads((folder / "config.json").read_text())))
        targets = json.loads((folder / "transfer" / "targets.json").read_text())
        yield {"name": folder.name, "config": config, "targets": targets,
               "source_return": data["source_return"],
               "per_seed": data["per_seed"],
               "devices": sorted(report.invocation_summary(data["invocations"])["devices"])}


def replicate_key(run: dict, start: str) -> str:
    """Equal for two runs whose `start` fine-tunes are the same computation on targets
    that agree (`same_targets`)."""
    config = run["config"]
    transfer = {key: value for key, value in config["transfer"].items()
                if key not in NOT_TRAINED}
    identity: dict[str, Any] = {key: config[key] for key in (
        "seed", "seeds", "env", "ppo", "domains", "eval_episodes", "matmul_precision")}
    if start == "ppo":
        identity["source"] = round(run["source_return"]["ppo"], 3)
    else:
        for key in THIEFS_SETTINGS:
            transfer.pop(key)
    identity["transfer"] = transfer
    return json.dumps(identity, sort_keys=True)


def same_targets(run: dict, other: dict) -> bool:
    """The fine-tunes' domains agree, to within the last bits in which draws from one key
    differ between backends."""
    return logging.same_json(run["targets"], other["targets"])


def spread(values: list[float]) -> float:
    """(largest − smallest) ÷ |mean|: how far apart repeated numbers lie, relative."""
    mean = sum(values) / len(values)
    return (max(values) - min(values)) / abs(mean) if mean else float("inf")


def replicate_sets(runs: list[dict], start: str) -> list[list[dict]]:
    """`runs` partitioned into the sets whose `start` fine-tunes repeat one computation."""
    sets: list[tuple[str, list[dict]]] = []
    for run in runs:
        key = replicate_key(run, start)
        repeated = next((members for other, members in sets
                         if other == key and same_targets(run, members[0])), None)
        if repeated is None:
            sets.append((key, [run]))
        else:
            repeated.append(run)
    return [members for _, members in sets]


def set_entry(start: str, members: list[dict]) -> dict:
    """One replicate set's runs, and every group's final and before-fine-tune returns
    per run and per seed, with their spreads."""
    entry = {"start": start, "env": members[0]["config"]["env"]["name"],
             "runs": [{"name": r["name"], "devices": r["devices"]} for r in members]}
    for group in GROUPS:
        for when in ("final", "before_finetune"):
            per_run = [r["per_seed"][start][group][when] for r in members]
            means = [sum(seeds) / len(seeds) for seeds in per_run]
            entry[f"{group}_{when}"] = {
                "per_run_mean": means, "per_run_per_seed": per_run,
                "spread_of_means": spread(means),
                "largest_seed_spread": max(spread(list(seed)) for seed in zip(*per_run))}
    return entry


def replicate_groups(runs: list[dict]) -> list[dict]:
    """Each start's replicate sets of two runs or more (`set_entry`)."""
    return [set_entry(start, members) for start in STARTS
            for members in replicate_sets(runs, start) if len(members) > 1]


def markdown(record: dict) -> str:
    lines = [
        "# The same fine-tune run again: the attack's PPO and scratch starts across runs",
        "",
        "Each row: one start fine-tuned with the same inputs and keys by every run of its "
        "set (listed below the table, with their devices); the final deterministic return "
        "per run (mean of the seeds); spread: (largest − smallest) ÷ mean, of the runs' "
        "means, and of one seed's returns across the runs (the largest over the seeds); "
        "step 0: the same, before any fine-tune.",
        "",
        "| set | start | robot | runs | group | final return, per run | spread of means | "
        "largest seed spread | spread at step 0 |",
        "|---|---|---|---:|---|---|---:|---:|---:|"]
    sets = []
    for number, entry in enumerate(record["runs"], 1):
        sets.append(f"- S{number}: " + "; ".join(
            f"{r['name']} ({', '.join(r['devices'])})" for r in entry["runs"]))
        for group in GROUPS:
            final, before = entry[f"{group}_final"], entry[f"{group}_before_finetune"]
            values = ", ".join(f"{v:,.0f}" for v in final["per_run_mean"])
            lines.append(f"| S{number} | {entry['start']} | {entry['env']} | "
                         f"{len(entry['runs'])} | {group} | {values} "
                         f"| {final['spread_of_means']:.1%} | "
                         f"{final['largest_seed_spread']:.1%} | "
                         f"{before['spread_of_means']:.1%} |")
    lines += ["", *sets, "", common.written_by(record), ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", default=str(common.RESULTS))
    parser.add_argument("--tag", default="all")
    parser.add_argument("--out", default=str(common.RESULTS))
    args = parser.parse_args()
    runs = list(collected_runs(pathlib.Path(args.results)))
    common.write_with_markdown(f"replicate_noise_{args.tag}", replicate_groups(runs), markdown,
                               pathlib.Path(args.out))


if __name__ == "__main__":
    main()
