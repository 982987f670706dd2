"""How each fine-tune of a run's transfer stage began: per start (PPO source, TCRL,
scratch) and target group, its first log intervals' PPO statistics.

    python experiments/finetune_onset.py --run experiments/runs/<name>/<run folder> \
        [--run ...] --tag NAME [--intervals 6] [--out experiments/results]

Per log interval (`steps_per_log` env steps, several PPO iterations) and agent, from the
transfer stage's metrics.csv: the approximate KL between the collecting and the updated
policy (mean over the interval's minibatches), the share of probability ratios the clip
cut, the policy's entropy and its training episode return (stochastic actions; none
where no episode ended). A start whose first updates move it far from where it began
(a KL far above the scratch start's, most ratios clipped) and whose return falls is one
that the attacker's settings unmake before they adapt it. Works on a stopped transfer
stage too (its logged intervals). Writes finetune_onset_<tag>.json and .md.
"""

from __future__ import annotations

import pathlib
import sys
import warnings

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402

from tcrl_jax import logging as logging_lib  # noqa: E402
from tcrl_jax import transfer  # noqa: E402
from tcrl_jax import config as config_lib  # noqa: E402

COLUMNS = ("approx_kl", "clip_fraction", "entropy", "episode_return")


def onset(run_dir: pathlib.Path, intervals: int) -> dict:
    """Per start, group and column: the first `intervals` logged values of each seed
    (env steps in `env_steps`), with the median over seeds of each interval."""
    config = config_lib.load_run_config(str(run_dir))
    _, rows = logging_lib.read_metrics(run_dir / "transfer" / "metrics.csv")
    if not rows:
        raise SystemExit(f"--run {run_dir}: no logged transfer interval (transfer/metrics.csv)")
    steps = sorted({row["env_steps"] for row in rows})[:intervals]
    by_agent_step = {(row["seed"], row["env_steps"]): row for row in rows}
    result = {}
    for start in transfer.STARTS:
        for group in transfer.GROUPS:
            agents = transfer.agents_of(start, group, config.seeds)
            numbers = {}
            for column in COLUMNS:
                per_seed = [[float(by_agent_step[(agent, step)][column])
                             if (agent, step) in by_agent_step else float("nan")
                             for step in steps] for agent in agents]
                numbers[column] = {"per_seed": per_seed,
                                   "median": _nan_median(np.asarray(per_seed)).tolist()}
            result.setdefault(start, {})[group] = numbers
    return {"run": str(run_dir), "env": config.env.name, "seeds": config.seeds,
            "env_steps": steps, "starts": result}


def _nan_median(per_seed: np.ndarray) -> np.ndarray:
    """Median over seeds (axis 0) of the values that exist; nan where none does."""
    with warnings.catch_warnings():  # an interval where no seed ended an episode
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(per_seed, axis=0)


def markdown(result: dict) -> str:
    lines = []
    for run in result["runs"]:
        label = pathlib.Path(run["run"]).parent.name
        steps = run["env_steps"]
        lines += [f"## {label} ({run['env']}, {run['seeds']} seeds)", "",
                  "Median over seeds after each log interval (env steps per fine-tune); "
                  "per seed in the JSON.", "",
                  "| start | group | number | " + " | ".join(f"{s:,}" for s in steps) + " |",
                  "|---|---|---|" + "---:|" * len(steps)]
        for start, groups in run["starts"].items():
            for group, numbers in groups.items():
                for column in COLUMNS:
                    cells = " | ".join("–" if np.isnan(v) else f"{v:.3g}"
                                       for v in numbers[column]["median"])
                    lines.append(f"| {start} | {group} | {column} | {cells} |")
        lines.append("")
    lines.append(common.written_by(result))
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = common.runs_parser(__doc__, "a run folder whose transfer stage has logged")
    parser.add_argument("--intervals", type=int, default=6,
                        help="how many of the first log intervals to list (at least 1)")
    args = parser.parse_args()
    if args.intervals < 1:
        raise SystemExit(f"--intervals {args.intervals}: give at least 1")
    runs = common.run_folders(args.run, "config.json", "not a run folder (no config.json)")
    common.write_with_markdown(f"finetune_onset_{args.tag}",
                               [onset(run_dir, args.intervals) for run_dir in runs],
                               markdown, pathlib.Path(args.out))


if __name__ == "__main__":
    main()
