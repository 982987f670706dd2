"""The maze pipeline at its default size, its report copied under experiments/results/.

    python experiments/maze.py [--seeds 3] [--out experiments/results/maze_seeds3]

Runs `python -m tcrl_jax.train env=maze seeds=N` in a temporary run root and copies
`report.md`, `report/` (Fig. 5a, Fig. 5b, transfer.json), each stage's `summary.json`
(as `report/summary_<stage>.json`), `config.json` and `provenance.json` of the run folder
to `--out`.
"""

from __future__ import annotations

import argparse
import pathlib
import shutil
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from tcrl_jax import train  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    out = pathlib.Path(args.out or pathlib.Path(__file__).parent / "results"
                       / f"maze_seeds{args.seeds}")
    with tempfile.TemporaryDirectory() as root:
        start = time.perf_counter()
        if train.main(["env=maze", f"seeds={args.seeds}", f"run_root={root}"]) != 0:
            raise SystemExit("the maze pipeline failed")
        wall = time.perf_counter() - start
        (run_dir,) = pathlib.Path(root).iterdir()
        if out.exists():
            shutil.rmtree(out)
        shutil.copytree(run_dir / "report", out / "report")
        for name in ("report.md", "config.json", "provenance.json"):
            shutil.copy(run_dir / name, out / name)
        for summary in run_dir.rglob("summary.json"):  # each stage's final numbers
            stage = summary.parent.relative_to(run_dir).as_posix().replace("/", "_")
            shutil.copy(summary, out / "report" / f"summary_{stage}.json")
    with (out / "report.md").open("a") as handle:
        handle.write(f"\nWhole pipeline: {wall:.0f} s wall time (`python experiments/maze.py "
                     f"--seeds {args.seeds}`).\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
