"""What the attack gives at each fine-tune budget, from a transfer stage's evaluations,
finished or stopped: Table 1's ratios to PPO_Random and the ratios to scratch on the
same group at every evaluation all fine-tunes logged.

    python experiments/attack_by_budget.py --run experiments/runs/<name>/<run folder> \
        [--run ...] --tag NAME [--out experiments/results]

A finished run's report has the same-group ratios (report.md, "By attacker budget");
this script also reads a transfer stage that a budget stopped, and adds the ratios to
PPO_Random (the scratch return averaged over both groups, as Table 1 divides), which
the paper's goals (authorized ≥ 98.78 %, unauthorized ≤ 50.38 %) are stated in.
Writes attack_by_budget_<tag>.json and .md.
"""

from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402

from tcrl_jax import config as config_lib  # noqa: E402
from tcrl_jax import pipeline  # noqa: E402
from tcrl_jax import report  # noqa: E402

# Table 1's ratios (report.table1_ratios' keys) and the start and group each divides.
RATIOS = {f"{start}_{group}_ratio": (start, group)
          for start in ("tcrl", "ppo") for group in ("authorized", "unauthorized")}


def run_label(run_dir: pathlib.Path, config: config_lib.Config) -> str:
    """The study run's name: the folder above a trainer's run folder (`runs/<name>/<env>-
    <algo>-seed...`), or a collected copy's own name (`results/<name>`)."""
    trainers = run_dir.name.startswith(pipeline.run_name_prefix(config))
    return run_dir.parent.name if trainers else run_dir.name


def by_budget(run_dir: pathlib.Path) -> dict:
    """`report.by_attacker_budget` of the run's transfer stage, with Table 1's ratios
    (`report.table1_ratios`) at each of its budgets, None where `report.ratio_at_budget`
    gives none for PPO_Random."""
    config = config_lib.load_run_config(str(run_dir))
    curves = report.transfer_curves(run_dir)
    if not curves:
        raise SystemExit(f"--run {run_dir}: no evaluation in transfer/metrics.csv yet")
    budgets = report.by_attacker_budget(curves, config.seeds)
    mean = budgets["mean_return"]
    table1 = []
    for i, steps in enumerate(budgets["env_steps"]):
        returns = {start: {group: values[i] for group, values in groups.items()}
                   for start, groups in mean.items()}
        random = report.table1_ratios(returns)["ppo_random"]
        table1.append({"ppo_random": random,
                       **{name: report.ratio_at_budget(steps, returns[start][group], random)
                          for name, (start, group) in RATIOS.items()}})
    return {"run": str(run_dir), "label": run_label(run_dir, config),
            "env": config.env.name, "seeds": config.seeds,
            "attacker": report.attacker_copy(config),
            "fine_tune_env_steps": config.transfer.budget(config.ppo),
            **budgets, "table1_ratios": table1}


def markdown(result: dict) -> str:
    pct = report.percent
    lines = []
    for run in result["runs"]:
        lines += [f"## {run['label']} ({run['env']}, {run['seeds']} seeds)", "",
                  f"{run['attacker']} Mean deterministic returns over seeds at each "
                  f"evaluation (fine-tune env steps, of {run['fine_tune_env_steps']:,}); "
                  "÷ PPO_Random: Table 1's ratio (the paper's goals: authorized ≥ 98.78 %, "
                  "unauthorized ≤ 50.38 %); ÷ scratch: on the same group.", "",
                  "| env steps | PPO_Random | TCRL auth. ÷ PPO_Random | TCRL unauth. ÷ "
                  "PPO_Random | PPO auth. ÷ PPO_Random | PPO unauth. ÷ PPO_Random "
                  "| TCRL auth. ÷ scratch | TCRL unauth. ÷ scratch |",
                  "|---:|---:|---:|---:|---:|---:|---:|---:|"]
        same_group = run["vs_scratch_same_group"]["tcrl"]
        for i, steps in enumerate(run["env_steps"]):
            ratios = run["table1_ratios"][i]
            cells = [f"{steps:,}", f"{ratios['ppo_random']:.1f}",
                     *(pct(ratios[name]) for name in RATIOS),
                     pct(same_group["authorized"][i]), pct(same_group["unauthorized"][i])]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    lines.append(common.written_by(result))
    return "\n".join(lines) + "\n"


def main() -> None:
    args = common.runs_parser(__doc__, "a run folder whose transfer stage has evaluated"
                              ).parse_args()
    runs = common.run_folders(args.run, "config.json", "not a run folder (no config.json)")
    common.write_with_markdown(f"attack_by_budget_{args.tag}",
                               [by_budget(run_dir) for run_dir in runs],
                               markdown, pathlib.Path(args.out))


if __name__ == "__main__":
    main()
