"""What jax's compile cache (`compile_cache=DIR`) saves a run that compiles what an earlier
one did: the same pipeline twice, each in a fresh process and run folder, sharing a fresh
cache.

    python experiments/bench_compile_cache.py [--env hopper] [--set preset=smoke ...] [--tag cpu]

The first run compiles every program and writes the cache; the second reads them back,
as a resumed run or a study's next variant of the same shapes would. Both runs' final
deterministic returns per stage are recorded: a cached program is the compiled one, so
they must agree. Writes bench_compile_cache_<env>_<tag>.json.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402


def folder_bytes(path: pathlib.Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def final_returns(run_root: pathlib.Path) -> dict:
    """Each stage's final deterministic evaluation return per seed, from its summary."""
    (run_dir,) = [p for p in run_root.iterdir() if p.is_dir()]
    found = {}
    for summary in sorted(run_dir.glob("*/summary.json")):
        final = json.loads(summary.read_text()).get("final_eval_return_deterministic")
        if final is not None:
            found[summary.parent.name] = final["per_seed"]
    return found


def timed_run(env: str, overrides: list[str], cache: pathlib.Path,
              run_root: pathlib.Path) -> dict:
    command = [sys.executable, "-m", "tcrl_jax.train", f"env={env}", *overrides,
               f"compile_cache={cache}", f"run_root={run_root}"]
    start = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return {"wall_s": time.perf_counter() - start, "cache_bytes_after": folder_bytes(cache),
            "cache_entries_after": sum(1 for _ in cache.iterdir()),
            "final_returns": final_returns(run_root)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="hopper")
    parser.add_argument("--set", nargs="*", default=["preset=smoke"], metavar="KEY=VALUE")
    parser.add_argument("--tag", default="cpu")
    parser.add_argument("--out", default=str(common.RESULTS))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-compile-cache-") as scratch:
        cache = pathlib.Path(scratch) / "cache"
        runs = [timed_run(args.env, args.set, cache, pathlib.Path(scratch) / f"run{i}")
                for i in (1, 2)]
    cold, warm = runs
    record = {"env": args.env, "overrides": args.set, "cold": cold, "warm": warm,
              "warm_over_cold": warm["wall_s"] / cold["wall_s"],
              "same_returns": cold["final_returns"] == warm["final_returns"],
              "command": "python experiments/bench_compile_cache.py " + " ".join(sys.argv[1:]),
              "provenance": common.provenance()}
    path = common.write(f"bench_compile_cache_{args.env}_{args.tag}", record,
                        pathlib.Path(args.out))
    print(f"cold {cold['wall_s']:.0f} s, warm {warm['wall_s']:.0f} s "
          f"({record['warm_over_cold']:.2f}), same returns: {record['same_returns']}; "
          f"cache {cold['cache_bytes_after'] / 1e6:.1f} MB -> {path}")


if __name__ == "__main__":
    main()
