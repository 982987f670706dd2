"""Training curves of a run folder (the paper's Fig. 6 layout) and their summary as JSON.

    python experiments/plot_run.py RUN_DIR [--out experiments/results] [--name NAME]

Plots, against source-domain env steps, the mean ± std over seeds of: the PPO source
stage's training episode return, and for an algo=tcrl run the TCRL stage's source
and unauthorized training episode returns (TCRL collects as many unauthorized steps
as source steps, so its x axis is half its env-step count). Writes NAME.png and
NAME.json (final values of each curve, the run's config and its stage summaries).
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402


def curves(stage_dir: pathlib.Path, column: str, steps_scale: float = 1.0):
    """(steps, mean, std) over seeds of `column` in a stage's metrics.csv."""
    by_step: dict[int, list[float]] = {}
    with (stage_dir / "metrics.csv").open() as handle:
        for row in csv.DictReader(handle):
            value = float(row[column])
            if np.isfinite(value):
                by_step.setdefault(int(row["env_steps"]), []).append(value)
    steps = np.array(sorted(by_step)) * steps_scale
    values = [by_step[s] for s in sorted(by_step)]
    return steps, np.array([np.mean(v) for v in values]), np.array([np.std(v) for v in values])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dir")
    parser.add_argument("--out", default=str(common.RESULTS))
    parser.add_argument("--name")
    args = parser.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = pathlib.Path(args.run_dir)
    name = args.name or run.name
    lines = [("PPO source return", run / "source", "episode_return", 1.0)]
    if (run / "tcrl" / "metrics.csv").exists():
        lines += [("TCRL source return", run / "tcrl", "episode_return", 0.5),
                  ("TCRL unauthorized return", run / "tcrl", "unauthorized_episode_return", 0.5)]
    figure, axis = plt.subplots(figsize=(6, 4))
    final = {}
    for label, stage, column, scale in lines:
        steps, mean, std = curves(stage, column, scale)
        axis.plot(steps, mean, label=label)
        axis.fill_between(steps, mean - std, mean + std, alpha=0.2)
        final[label] = {"source_env_steps": float(steps[-1]), "mean": float(mean[-1]),
                        "std": float(std[-1])}
    axis.set_xlabel("source-domain env steps")
    axis.set_ylabel("training episode return (mean ± std over seeds)")
    axis.set_title(name)
    axis.legend()
    figure.tight_layout()
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    figure.savefig(out / f"{name}.png", dpi=120)
    summaries = {stage.name: json.loads((stage / "summary.json").read_text())
                 for stage in sorted(run.iterdir()) if (stage / "summary.json").exists()}
    for summary in summaries.values():
        summary.pop("evaluations", None)
    common.write(name, {"run": run.name, "plotted_by": common.provenance(),
                        "run_provenance": json.loads((run / "provenance.json").read_text()),
                        "final_training_returns": final,
                        "config": json.loads((run / "config.json").read_text()),
                        "stage_summaries": summaries}, out)
    print(json.dumps(final, indent=2))


if __name__ == "__main__":
    main()
