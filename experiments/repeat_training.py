"""Does a training run repeat itself in another process, with and without deterministic_ops?

    python experiments/repeat_training.py --env halfcheetah --processes 2 --tag h200 \
        [--set ppo.total_env_steps=32768 ...] [--out DIR]

Trains the same short run (`python -m tcrl_jax.train algo=ppo`, the paper preset, one seed
by default) in `--processes` fresh processes with the default XLA settings, and as many with
`deterministic_ops=true`, each compiling afresh (no compile cache: a second process reading
the first one's programs would repeat them by construction). Every metrics.csv column but
the wall clock of every later process is compared with the first process's of its setting,
bit for bit (the CSV writes each float32 exactly), and each process's seconds of training
(metrics.csv's `wall_s`: at the last row, compilation included; from the first row to the
last, the steady updates alone) tell what deterministic kernels cost.
repeat_evaluation.py asks the same of one evaluation; this one asks it of training, where
a difference in one bit compounds over the updates. Writes repeat_training_<env>_<tag>.json
after every process.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import common  # noqa: E402
import repeat_evaluation  # noqa: E402

from tcrl_jax.logging import WALL_KEY, read_metrics  # noqa: E402

# Short enough for a device call: 16 PPO iterations of the paper preset (32 envs x 64
# steps each), a metrics row every 2 and an evaluation halfway.
DEFAULTS = ("algo=ppo", "preset=paper", "seeds=1", "ppo.total_env_steps=32768",
            "steps_per_log=4096", "eval_every=16384", "checkpoint_every=0")
SETTINGS = {"default": (), "deterministic_ops": ("deterministic_ops=true",)}
NOT_COMPARED = ("env_steps", "seed", WALL_KEY)


def train_once(env: str, overrides: list[str], run_root: pathlib.Path) -> dict:
    """One training process; its stages' metrics (stage folder name -> rows) and seconds."""
    command = [sys.executable, "-m", "tcrl_jax.train", f"env={env}", *DEFAULTS, *overrides,
               f"run_root={run_root}", "compile_cache="]
    # compile_cache= alone would leave a cache named by JAX_COMPILATION_CACHE_DIR in use.
    environment = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    environment["JAX_ENABLE_COMPILATION_CACHE"] = "false"
    start = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True, env=environment,
                            cwd=pathlib.Path(__file__).resolve().parent.parent)
    seconds = time.perf_counter() - start
    if result.returncode:
        raise SystemExit(f"{' '.join(command)} failed ({result.returncode}):\n"
                         f"{result.stderr[-3000:]}")
    metrics = {path.parent.name: read_metrics(path)[1]
               for path in sorted(run_root.rglob("metrics.csv"))}
    if not metrics:
        raise SystemExit(f"{' '.join(command)} wrote no metrics.csv under {run_root}")
    return {"command": " ".join(command[1:]), "process_seconds": round(seconds, 2),
            "training_seconds": {stage: rows[-1][WALL_KEY] for stage, rows in metrics.items()},
            "after_first_row_seconds": {stage: round(rows[-1][WALL_KEY] - rows[0][WALL_KEY], 3)
                                        for stage, rows in metrics.items()},
            "metrics": metrics}


def against_first(first: dict, later: dict) -> dict:
    """Per stage: how many of the compared cells of `later`'s metrics.csv equal `first`'s
    bit for bit (NaN equals NaN), the first row that differs, and the largest relative gap."""
    result = {}
    for stage, rows in first.items():
        other = later.get(stage, [])
        columns = [c for c in rows[0] if c not in NOT_COMPARED]
        if len(other) != len(rows) or any(c not in other[0] for c in columns):
            result[stage] = {"comparable": False, "rows": len(other), "first_rows": len(rows)}
            continue
        this = np.array([[row[c] for c in columns] for row in other], np.float64)
        then = np.array([[row[c] for c in columns] for row in rows], np.float64)
        same = (this == then) | (np.isnan(this) & np.isnan(then))
        differing = np.flatnonzero(~same.all(axis=1))
        result[stage] = {
            "comparable": True, "cells_identical": int(same.sum()), "cells": int(same.size),
            "first_differing_env_steps": int(other[differing[0]]["env_steps"])
            if differing.size else None,
            "columns_differing": [c for c, ok in zip(columns, same.all(axis=0)) if not ok],
            "max_relative_difference": float(repeat_evaluation.gaps(this, then, same)[1].max())}
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="halfcheetah")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--settings", default=",".join(SETTINGS))
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="more overrides for every process (after the defaults)")
    parser.add_argument("--tag", required=True)
    parser.add_argument("--out", default=str(common.RESULTS))
    args = parser.parse_args()
    if args.processes < 2:
        raise SystemExit(f"--processes {args.processes}: at least 2 (the first is the "
                         "reference the others are compared with)")
    chosen = args.settings.split(",")
    if unknown := [s for s in chosen if s not in SETTINGS]:
        raise SystemExit(f"--settings {unknown}: not among {list(SETTINGS)}")
    if os.environ.get("XLA_FLAGS"):
        raise SystemExit(f"XLA_FLAGS={os.environ['XLA_FLAGS']!r}: the settings compared "
                         "are the script's own; unset it")
    record = {"env": args.env, "defaults": list(DEFAULTS), "overrides": args.set,
              "settings": {},
              "command": "python experiments/repeat_training.py " + " ".join(sys.argv[1:]),
              "provenance": common.provenance()}
    with tempfile.TemporaryDirectory() as scratch:
        for setting in chosen:
            processes = record["settings"][setting] = []
            for index in range(args.processes):
                done = train_once(args.env, [*SETTINGS[setting], *args.set],
                                  pathlib.Path(scratch) / f"{setting}_{index}")
                first = processes[0]["metrics"] if processes else done["metrics"]
                done["against_first_process"] = against_first(first, done["metrics"])
                processes.append(done)
                path = common.write(f"repeat_training_{args.env}_{args.tag}", record,
                                    pathlib.Path(args.out))
                summary = "; ".join(
                    f"{stage}: {c['cells_identical']} of {c['cells']} cells identical"
                    if c["comparable"] else f"{stage}: not comparable"
                    for stage, c in done["against_first_process"].items())
                print(f"# {setting} process {index + 1}: {done['process_seconds']} s, "
                      f"training {done['training_seconds']}, after the first row "
                      f"{done['after_first_row_seconds']}; against the first: {summary}",
                      flush=True)
    print(f"# -> {path}")


if __name__ == "__main__":
    main()
