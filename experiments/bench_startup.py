"""The cost of learning a robot's observation size at the start of a run.

    python experiments/bench_startup.py [--robots hopper,ant] [--tag cpu]

brax's `env.observation_size` resets the environment eagerly, op by op, and every op
compiles on its own; `registry.env_sizes` traces one reset abstractly
(`jax.eval_shape`) instead. Each is timed in a fresh process (nothing compiled or
cached before it), after the model is built, with the number of XLA compilations it
caused. Writes bench_startup_<tag>.json.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402

METHODS = ("brax_observation_size", "registry_env_sizes")

WORKER = """
import json, logging, sys, time
import jax
from tcrl_jax.envs import registry
compiles = []
class Count(logging.Handler):
    def emit(self, record):
        if "Finished XLA compilation" in record.getMessage():
            compiles.append(1)
jax.config.update("jax_log_compiles", True)
logging.getLogger("jax").addHandler(Count())
logging.getLogger("jax").setLevel(logging.WARNING)
robot, method = sys.argv[1], sys.argv[2]
env = registry.make_brax_env(robot)
start = time.perf_counter()
sizes = (env.observation_size, env.action_size) if method == "brax_observation_size" \\
    else registry.env_sizes(robot)
print(json.dumps({"seconds": time.perf_counter() - start, "compilations": len(compiles),
                  "sizes": list(sizes)}))
"""


def measure(robot: str, method: str) -> dict:
    done = subprocess.run([sys.executable, "-c", WORKER, robot, method], capture_output=True,
                          text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--robots", default="hopper,ant")
    parser.add_argument("--tag", default="cpu")
    parser.add_argument("--out", default=str(common.RESULTS))
    args = parser.parse_args()
    rows = []
    for robot in args.robots.split(","):
        row = {"robot": robot, **{m: measure(robot, m) for m in METHODS}}
        if row[METHODS[0]]["sizes"] != row[METHODS[1]]["sizes"]:
            raise SystemExit(f"{robot}: the sizes differ: {row}")
        rows.append(row)
        print(json.dumps(row), flush=True)
    path = common.write(f"bench_startup_{args.tag}",
                        {"provenance": common.provenance(), "rows": rows},
                        pathlib.Path(args.out))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
