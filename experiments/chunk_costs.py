"""Where a stage's training chunks took far longer than its steady chunk: the compilation
(or compile-cache read) at a process's start, an evaluation program's first use.

    python experiments/chunk_costs.py --metrics STAGE/metrics.csv [--metrics ...] --tag NAME

From metrics.csv's `wall_s` (the stage's training time over every process, continued by
each resume), one seed's rows: the time each logged chunk took, their median, and every
chunk over `--factor` times the median with its env steps. A resume's first chunk is
one of them (its process's compilations). Writes chunk_costs_<tag>.json.
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402

from tcrl_jax.logging import WALL_KEY, read_metrics  # noqa: E402


def chunk_costs(rows: list[dict], factor: float) -> dict:
    """Seed 0's chunk times from `rows` (read_metrics'), their median and the slow ones."""
    walls = [(row["env_steps"], row[WALL_KEY]) for row in rows if row["seed"] == 0]
    times = [(step, wall - before) for (_, before), (step, wall) in zip(walls, walls[1:])]
    median = statistics.median(t for _, t in times)
    return {"first_chunk": {"env_steps": walls[0][0], "s": walls[0][1]},
            "median_chunk_s": median,
            "slow_chunks": [{"env_steps": step, "s": t} for step, t in times
                            if t > factor * median]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--metrics", action="append", required=True)
    parser.add_argument("--factor", type=float, default=3.0)
    parser.add_argument("--tag", required=True)
    parser.add_argument("--out", default=str(common.RESULTS))
    args = parser.parse_args()
    found = {}
    for path in map(pathlib.Path, args.metrics):
        columns, rows = read_metrics(path)
        if columns is None or WALL_KEY not in columns:
            raise SystemExit(f"--metrics {path}: no metrics.csv with a {WALL_KEY} column there")
        found[str(path)] = chunk_costs(rows, args.factor)
    record = {"stages": found, "factor": args.factor,
              "command": "python experiments/chunk_costs.py " + " ".join(sys.argv[1:]),
              "provenance": common.provenance()}
    print(f"# -> {common.write(f'chunk_costs_{args.tag}', record, pathlib.Path(args.out))}")
    for path, costs in found.items():
        print(path, costs["median_chunk_s"], costs["slow_chunks"])


if __name__ == "__main__":
    main()
