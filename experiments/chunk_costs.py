"""Where a stage's training chunks took far longer than its steady chunk: the compilation
(or compile-cache read) at a process's start, an evaluation program's first use.

    python experiments/chunk_costs.py --metrics STAGE/metrics.csv [--metrics ...] --tag NAME

From metrics.csv's `wall_s` (the stage's training time over every process, continued by
each resume), one seed's rows: the time each logged chunk took, their median, and every
chunk over `--factor` times the median with its env steps. A resume's first chunk is
one of them (its process's compilations). The rows a stopped stage's latest checkpoint
holds unlogged (waiting for an evaluation in flight) count as the resume will log them.
`--in-flight STAGE` records, for each checkpoint a stage folder keeps, the evaluations it
holds in flight: those a resume from it starts again (e.g. a call's archive, extracted).
Checkpoints are opened as a resume opens them (which clears a save a kill cut short): read
stages no process is training. Writes chunk_costs_<tag>.json.
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402

from tcrl_jax import checkpoint  # noqa: E402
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


def _checkpoints(stage: pathlib.Path) -> checkpoint.Checkpoints | None:
    """The stage folder's checkpoints, or None if it keeps none (a finished stage)."""
    if not (stage / "checkpoints" / checkpoint.META).exists():
        return None
    return checkpoint.Checkpoints(stage, checkpoint.read_meta(stage / "checkpoints"))


def stage_rows(metrics: pathlib.Path) -> list[dict]:
    """metrics.csv's rows, then those its stage's latest checkpoint holds unlogged past
    them, as a resume logs them."""
    _, rows = read_metrics(metrics)
    ckpts = _checkpoints(metrics.parent)
    record = ckpts and ckpts.restore_unlogged(ckpts.latest_step())
    logged = rows[-1]["env_steps"] if rows else -1
    return rows + [{"env_steps": step, **row} for step, waiting, _ in
                   (record or {"rows": []})["rows"] if step > logged for row in waiting]


def held_in_flight(stage: pathlib.Path) -> dict[int, list[int]]:
    """Per checkpoint the stage folder keeps, the steps of the evaluations it holds in
    flight."""
    ckpts = _checkpoints(stage)
    if ckpts is None:
        raise SystemExit(f"--in-flight {stage}: no checkpoints there")
    return {step: (ckpts.restore_unlogged(step) or {"evaluated": []})["evaluated"]
            for step in ckpts.steps()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--metrics", action="append", required=True)
    parser.add_argument("--in-flight", action="append", default=[], metavar="STAGE")
    parser.add_argument("--factor", type=float, default=3.0)
    parser.add_argument("--tag", required=True)
    parser.add_argument("--out", default=str(common.RESULTS))
    args = parser.parse_args()
    found = {}
    for path in map(pathlib.Path, args.metrics):
        columns, _ = read_metrics(path)
        if columns is None or WALL_KEY not in columns:
            raise SystemExit(f"--metrics {path}: no metrics.csv with a {WALL_KEY} column there")
        found[str(path)] = chunk_costs(stage_rows(path), args.factor)
    in_flight = {stage: held_in_flight(pathlib.Path(stage)) for stage in args.in_flight}
    record = {"stages": found, "in_flight": in_flight, "factor": args.factor,
              "command": "python experiments/chunk_costs.py " + " ".join(sys.argv[1:]),
              "provenance": common.provenance()}
    print(f"# -> {common.write(f'chunk_costs_{args.tag}', record, pathlib.Path(args.out))}")
    for path, costs in found.items():
        print(path, costs["median_chunk_s"], costs["slow_chunks"])


if __name__ == "__main__":
    main()
