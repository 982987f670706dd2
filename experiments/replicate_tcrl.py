"""Is a run's TCRL stage reproducible to the bit here? Train it again, briefly, under other
names, and compare the logged rows with the run's collected ones.

    python experiments/replicate_tcrl.py --study readings_hopper_paper \
        --run readings_hopper_paper_per_group_critic_statistics_no_bonus_lam_1e-4 \
        --copies 2 --budget-s 420 --tag hopper_lam_1e-4_cpu [--unpack-dir experiments/carry]

Each copy, `<run>_replicate_<i>` in experiments/runs/, takes the run's first stages from
the study's sources and reference, as the run did (never from the run itself, whose TCRL
stage it would copy), and trains its TCRL stage for `--budget-s` seconds; the first copy
compiles, the next ones read jax's compile cache. Every row both logged (env steps, seed)
is compared in every column but the wall clock: equal, or where they first differ.
`--against` adds other collected metrics.csv files (an earlier training of the same
settings). Writes replicate_tcrl_<tag>.json.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402
import pipeline_run  # noqa: E402
import studies  # noqa: E402

from tcrl_jax.logging import WALL_KEY  # noqa: E402


def logged_rows(metrics: pathlib.Path) -> dict[tuple[int, int], dict]:
    """metrics.csv's rows by (env steps, seed), as text: the written digits compare
    exactly, NaN included (`logging.read_metrics`' numbers would make NaN unequal)."""
    with metrics.open() as handle:
        return {(int(r["env_steps"]), int(r["seed"])): r for r in csv.DictReader(handle)}


def compare(first: dict, second: dict) -> dict:
    """The rows both logged: how many, how many equal in every column but the wall clock,
    and the first (in env steps, then seed) that differs, with its differing columns."""
    common_keys = sorted(set(first) & set(second))
    equal, differs = 0, None
    for key in common_keys:
        columns = [c for c in first[key] if c != WALL_KEY and c in second[key]]
        changed = {c: [first[key][c], second[key][c]] for c in columns
                   if first[key][c] != second[key][c]}
        if not changed:
            equal += 1
        elif differs is None:
            differs = {"env_steps": key[0], "seed": key[1], "columns": changed}
    return {"rows_compared": len(common_keys), "rows_equal": equal,
            "up_to_env_steps": common_keys[-1][0] if common_keys else None,
            "first_difference": differs}


def train_copy(study: studies.Study, run: studies.Run, name: str, budget_s: float) -> pathlib.Path:
    """`run` again as `name`, its TCRL stage trained for `budget_s`; its metrics.csv."""
    copy = dataclasses.replace(run, name=name)
    studies.start_from_nearest(copy, (), (*study.sources, study.reference))
    pipeline_run.advance(copy.name, copy.env, list(copy.overrides), budget_s, "", "tcrl",
                         min(120.0, budget_s / 2))
    return pipeline_run.run_folder(name) / "tcrl" / "metrics.csv"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", required=True, choices=sorted(studies.STUDIES))
    parser.add_argument("--run", required=True)
    parser.add_argument("--copies", type=int, default=2)
    parser.add_argument("--budget-s", type=float, default=420.0)
    parser.add_argument("--against", nargs="*", default=[], metavar="METRICS_CSV")
    parser.add_argument("--unpack-dir", default="", help="restore the study's carried runs "
                        "from DIR/<name>.tgz first (a device call's fresh machine)")
    parser.add_argument("--tag", required=True)
    parser.add_argument("--out", default=str(common.RESULTS))
    args = parser.parse_args()
    study = studies.STUDIES[args.study]
    runs = {r.name: r for r in study.runs}
    if args.run not in runs:
        raise SystemExit(f"--run {args.run!r}: not a run of {args.study}; its runs: "
                         f"{sorted(runs)}")
    collected = pipeline_run.RESULTS / args.run / "tcrl" / "metrics.csv"
    for path in (collected, *map(pathlib.Path, args.against)):
        if not path.exists():
            raise SystemExit(f"{path}: no such metrics.csv (the run's TCRL stage collected?)")
    if args.copies < 1:
        raise SystemExit(f"--copies {args.copies}: at least 1")
    if args.unpack_dir:
        studies.unpack_carried(study, pathlib.Path(args.unpack_dir))
    copies = [train_copy(study, runs[args.run], f"{args.run}_replicate_{i}", args.budget_s)
              for i in range(1, args.copies + 1)]
    reference = logged_rows(collected)
    copied = [logged_rows(p) for p in copies]
    record = {"run": args.run, "collected": str(collected.relative_to(pipeline_run.ROOT)),
              "copies": [str(p.relative_to(pipeline_run.ROOT)) for p in copies],
              "collected_vs_copy": [compare(reference, rows) for rows in copied],
              "copy_1_vs_others": [compare(copied[0], rows) for rows in copied[1:]],
              "collected_vs_against": {a: compare(reference, logged_rows(pathlib.Path(a)))
                                       for a in args.against},
              "command": "python experiments/replicate_tcrl.py " + " ".join(sys.argv[1:]),
              "provenance": common.provenance()}
    path = common.write(f"replicate_tcrl_{args.tag}", record, pathlib.Path(args.out))
    for label, result in (("copy", record["collected_vs_copy"]),
                          ("copy 1 against", record["copy_1_vs_others"])):
        for found in result:
            print(f"# {label}: {found['rows_equal']} of {found['rows_compared']} rows equal, "
                  f"to {found['up_to_env_steps']} env steps")
    print(f"# -> {path}")


if __name__ == "__main__":
    main()
