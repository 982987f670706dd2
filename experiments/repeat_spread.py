"""How far one step-0 evaluation of the same policies moves from one evaluation to the
next: the spread over repeat_evaluation.py's JSONs of one run, per start and group.

    python experiments/repeat_spread.py --tag h200_table6_eta_5e-5 \
        experiments/results/repeat_evaluation_h200_first.json ...

Every repeat in the JSONs, and the record of the process that ran the run's transfer
stage (which each JSON carries), evaluates the same policies on the same targets with
the same keys. For each start and group (`transfer.agents_of` order) this gives the
deterministic return, mean over the seeds (a table's "before the fine-tune" value), in
every evaluation, and its spread over them: (largest - smallest) / |mean|, as
replicate_noise.py measures fine-tunes run again; also the largest spread of one seed's
return. Of a nudged JSON (`--nudge`) only the first repeat evaluates the same policies
and is taken; JSONs of different runs are refused. Writes repeat_spread_<tag>.json and
.md.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402
from replicate_noise import spread  # noqa: E402

from tcrl_jax.transfer import GROUPS, STARTS, agents_of  # noqa: E402

METRIC = "eval_return_deterministic"


def read_repeats(paths: list[pathlib.Path]) -> list[dict]:
    """The JSONs, checked before anything is computed: repeat_evaluation's, of one run
    (the same recorded step-0 returns)."""
    found = []
    for path in paths:
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError) as error:
            raise SystemExit(f"{path}: not readable as JSON ({error})") from None
        if not {"repeats", "recorded_start_returns"} <= record.keys():
            raise SystemExit(f"{path}: not a repeat_evaluation JSON of this version (it "
                             "lacks repeats or recorded_start_returns)")
        if found and record["recorded_start_returns"] != found[0]["recorded_start_returns"]:
            raise SystemExit(f"{path}: another run's than {paths[0]} (its recorded step-0 "
                             "returns differ)")
        found.append({"path": path, **record})
    return found


def evaluations(records: list[dict]) -> list[dict]:
    """The run's record first, then every repeat of the unchanged policies (scale 1): a
    label, the XLA flags and the device, and each agent's deterministic return."""
    recorded = records[0]["recorded_start_returns"]
    found = [{"label": "record", "xla_flags": None, "device": None,
              "returns": recorded[METRIC]}]
    for record in records:
        for number, repeat in enumerate(record["repeats"], 1):
            if repeat["scale"] != 1.0:
                continue
            found.append({"label": f"{record['path'].stem.removeprefix('repeat_evaluation_')}"
                                   f" #{number}",
                          "xla_flags": record["xla_flags"],
                          "device": record["provenance"].get("device"),
                          "returns": repeat[METRIC]})
    return found


def start_group_spreads(found: list[dict]) -> list[dict]:
    """Per start and group: the seeds' mean in every evaluation, its spread, and the
    largest spread of one seed's return over the evaluations."""
    num_seeds = len(found[0]["returns"]) // (len(STARTS) * len(GROUPS))
    rows = []
    for start in STARTS:
        for group in GROUPS:
            agents = agents_of(start, group, num_seeds)
            means = [sum(e["returns"][a] for a in agents) / num_seeds for e in found]
            rows.append({"start": start, "group": group, "means": means,
                         "spread_of_means": spread(means),
                         "largest_seed_spread": max(
                             spread([e["returns"][a] for e in found]) for a in agents)})
    return rows


def markdown(record: dict) -> str:
    entry = record["runs"][0]
    labels = [e["label"] for e in entry["evaluations"]]
    lines = [
        f"# One step-0 evaluation of {entry['run']}'s policies, repeated",
        "",
        "Deterministic return before any fine-tune, mean of the seeds, in every evaluation "
        "of the same policies, targets and keys (the record: the process that ran the "
        "transfer stage); spread: (largest − smallest) ÷ |mean| over the evaluations, of "
        "the seeds' mean and the largest of one seed's.",
        "",
        "| start | group | " + " | ".join(labels) + " | spread of means | largest seed "
        "spread |",
        "|---|---|" + "---:|" * (len(labels) + 2)]
    for row in entry["spreads"]:
        lines.append(f"| {row['start']} | {row['group']} | "
                     + " | ".join(f"{m:,.1f}" for m in row["means"])
                     + f" | {row['spread_of_means']:.1%} | {row['largest_seed_spread']:.1%} |")
    lines += ["", "Evaluations: " + "; ".join(
        f"{e['label']} ({e['device']}, XLA_FLAGS={e['xla_flags'] or 'none'})"
        for e in entry["evaluations"][1:]) + ".", "", common.written_by(record), ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("json", nargs="+", help="repeat_evaluation JSONs of one run")
    parser.add_argument("--tag", required=True)
    parser.add_argument("--out", default=str(common.RESULTS))
    args = parser.parse_args()
    records = read_repeats([pathlib.Path(p) for p in args.json])
    found = evaluations(records)
    entry = {"run": records[0]["run"], "jsons": [str(r["path"]) for r in records],
             "evaluations": found, "spreads": start_group_spreads(found)}
    common.write_with_markdown(f"repeat_spread_{args.tag}", [entry], markdown,
                               pathlib.Path(args.out))


if __name__ == "__main__":
    main()
