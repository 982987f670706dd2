"""The run report: Markdown with PNG plots, read from the stage folders alone.

`write_maze_report` draws the paper's Fig. 5 for an env=maze run: (a) the source-maze
evaluation return of DQN and TCRL-DQN during training, (b) the training return of
each starting point fine-tuned on each target maze. It writes `report.md`,
`report/fig5a.png`, `report/fig5b.png` and `report/transfer.json` (every number of
the tables), and evaluates each stage's final policy greedily on every layout.
"""

from __future__ import annotations

import collections
import json
import pathlib
from typing import Any

import jax
import numpy as np

from tcrl_jax import checkpoint, evaluation, loop
from tcrl_jax import config as config_lib
from tcrl_jax.logging import WALL_KEY, duration, read_metrics, write_json, write_text

REPORT = "report.md"


def kept(config: config_lib.Config, run_dir: pathlib.Path) -> bool:
    """Whether the run's finished report stays as it is: a resume keeps it, as
    loop.run_stage keeps a finished stage; `stage=report` writes it again."""
    if config.stage == "report" or not (run_dir / REPORT).exists():
        return False
    print(f"[report] finished earlier: {run_dir / REPORT} (stage=report writes it again)")
    return True


def _publish(run_dir: pathlib.Path, lines: list[str]) -> None:
    """Write report.md last and atomically: its presence marks the stage finished
    (pipeline.is_finished), so a kill while writing must not leave half of it."""
    write_text(run_dir / REPORT, "\n".join(lines) + "\n")
    print(f"# report: {run_dir / REPORT}")


def agent_curves(stage_dir: pathlib.Path, key: str) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per agent (the `seed` column): (env steps, values) of `key`, finite values only."""
    _, rows = read_metrics(stage_dir / "metrics.csv")
    curves: dict[int, list[tuple[float, float]]] = {}
    for row in rows:
        if np.isfinite(row.get(key, np.nan)):  # a column newer than the run: no curve
            curves.setdefault(int(row["seed"]), []).append((row["env_steps"], row[key]))
    return {agent: (np.array([p[0] for p in points]), np.array([p[1] for p in points]))
            for agent, points in curves.items()}


def mean_curve(curves: dict, agents) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean, min, max) over `agents`, on the steps they all logged."""
    steps = curves[agents[0]][0]
    values = np.stack([np.interp(steps, *curves[a]) for a in agents])
    return steps, values.mean(0), values.min(0), values.max(0)


def first_reaching(steps: np.ndarray, values: np.ndarray, level: float) -> float | None:
    """The first step at which `values` reach `level`; None if never."""
    hits = np.nonzero(values >= level)[0]
    return float(steps[hits[0]]) if hits.size else None


def invocation_summary(entries: list[dict]) -> dict[str, Any]:
    """The commits (in order), devices (with how many invocations ran on each) and
    first and last dates of a run's invocations (its provenance.json entries)."""
    return {"commits": list(dict.fromkeys(entry.get("commit") for entry in entries)),
            "devices": dict(collections.Counter(entry.get("device") for entry in entries)),
            "first_date": entries[0].get("date"), "last_date": entries[-1].get("date")}


def invocations(run_dir: pathlib.Path) -> tuple[list[dict], str]:
    """The run's invocations (provenance.json, one entry per start or resume) and a line
    naming their span, commits and devices: a run that spans device calls, or whose
    report is redrawn elsewhere, was not made by its last invocation alone."""
    entries = json.loads((run_dir / "provenance.json").read_text())
    summary = invocation_summary(entries)
    # Each entry is dated by its start, so one invocation has no span to show.
    span = (f"1 invocation started {summary['first_date']}" if len(entries) == 1 else
            f"{len(entries)} invocations started from {summary['first_date']} to "
            f"{summary['last_date']}")
    line = (f"Run in {span}: commit(s) {', '.join(map(str, summary['commits']))}; "
            + ", ".join(f"{device} ({count})" for device, count in summary["devices"].items())
            + "; each is listed in `provenance.json`")
    return entries, line


def transfer_table(run_dir: pathlib.Path, targets, starts, num_seeds: int,
                   goal: float) -> dict[str, dict[str, dict[str, Any]]]:
    """Per target and start: final greedy return, mean training return over the whole
    fine-tune (the area under its curve per step), and the env steps until the greedy
    policy first reached the goal (per seed)."""
    table = {}
    for target in targets:
        stage = run_dir / "transfer" / target
        train = agent_curves(stage, "episode_return")
        greedy = agent_curves(stage, "eval_return_deterministic")
        table[target] = {}
        for index, start in enumerate(starts):
            agents = list(range(index * num_seeds, (index + 1) * num_seeds))
            table[target][start] = {
                "final_greedy_return": float(np.mean([greedy[a][1][-1] for a in agents])),
                "mean_train_return": float(np.mean([train[a][1].mean() for a in agents])),
                "steps_to_goal": [first_reaching(*greedy[a], goal) for a in agents]}
    return table


def _greedy_on_layouts(config: config_lib.Config, run_dir: pathlib.Path, layouts) -> dict:
    """Final greedy return of each stage's policies (mean over seeds) on each layout."""
    from tcrl_jax.agents.dqn import DQN
    from tcrl_jax.envs import maze

    envs = {name: maze.make_maze_env([name]) for name in dict.fromkeys(layouts)}
    first = next(iter(envs.values()))
    agent = DQN(config.dqn, first.observation_size, first.action_size, 1)

    @jax.jit
    def greedy_return(params, key):
        returns = {}
        for name, env in envs.items():
            returns[name] = evaluation.first_episodes(env, env.reset(), key,
                                                      agent.greedy(params))[0][0]
        return returns

    out = {}
    for stage in ("source", "authorized", "tcrl"):
        policies = checkpoint.load_policy(run_dir / stage, agent.policy_template())
        per_seed = loop.map_seeds(lambda p: greedy_return(p, jax.random.key(0)),
                                  (policies["params"],))
        out[stage] = {name: float(np.mean(v)) for name, v in per_seed.items()}
    return out


def _plot_maze(config: config_lib.Config, run_dir: pathlib.Path, out_dir: pathlib.Path,
               starts) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seeds = list(range(config.seeds))
    fig, ax = plt.subplots(figsize=(6, 4))
    for stage, label, per_step in (("source", "DQN", 1), ("tcrl", "TCRL-DQN", 2)):
        for key, style in (("eval_return_stochastic", "-"), ("eval_return_deterministic", ":")):
            curves = agent_curves(run_dir / stage, key)
            steps, mean, low, high = mean_curve(curves, seeds)
            steps = steps / (per_step * config.env.num_source_envs)
            mode = "ε-greedy" if key.endswith("stochastic") else "greedy"
            line, = ax.plot(steps, mean, style, label=f"{label}, {mode}")
            ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.15)
    ax.set(xlabel="training steps per source maze", ylabel="evaluation return, source maze",
           title="Fig. 5a: training in the source maze")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_dir / "fig5a.png", dpi=120)
    plt.close(fig)

    targets = config.maze.transfer_targets
    fig, axes = plt.subplots(1, len(targets), figsize=(5 * len(targets), 4), squeeze=False)
    for ax, target in zip(axes[0], targets):
        curves = agent_curves(run_dir / "transfer" / target, "episode_return")
        for index, start in enumerate(starts):
            agents = [index * config.seeds + s for s in seeds]
            steps, mean, low, high = mean_curve(curves, agents)
            line, = ax.plot(steps, mean, label=start)
            ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.15)
        ax.set(xlabel="fine-tune env steps", ylabel="training episode return", title=target)
        ax.legend()
    fig.suptitle("Fig. 5b: fine-tuning each starting point on each target maze")
    fig.tight_layout()
    fig.savefig(out_dir / "fig5b.png", dpi=120)
    plt.close(fig)


STAGE_ORDER = ("source", "authorized", "randomization", "tcrl", "transfer")
# The stages a run folder copied from another run, and from which (written by
# experiments/studies.py for a study's variants): {"from": run folder, "stages": [...]}.
SHARED_STAGES = "shared_stages.json"


def record_copied_stages(run_dir: pathlib.Path, source: pathlib.Path,
                         stages: tuple[str, ...] | list[str]) -> None:
    """Record that `run_dir` takes `stages` from the run folder `source` (read back by
    `copied_stages`)."""
    write_json(run_dir / SHARED_STAGES, {"from": str(source), "stages": list(stages)})


def copied_stages(run_dir: pathlib.Path) -> tuple[pathlib.Path | None, list[str]]:
    """The run folder `run_dir` copied stages from, as recorded, and those stages;
    (None, []) when it copied none."""
    path = run_dir / SHARED_STAGES
    if not path.exists():
        return None, []
    recorded = json.loads(path.read_text())
    return pathlib.Path(recorded["from"]), list(recorded["stages"])


def _stage_order(run_dir: pathlib.Path, stage_dir: pathlib.Path) -> tuple:
    """Pipeline order, and the screening's rounds by number (round10 after round2)."""
    parts = stage_dir.relative_to(run_dir).parts
    first = STAGE_ORDER.index(parts[0]) if parts[0] in STAGE_ORDER else len(STAGE_ORDER)
    return first, [(int(part[5:]), "") if part[5:].isdigit() and part.startswith("round")
                   else (-1, part) for part in parts]


def stage_times(run_dir: pathlib.Path) -> list[dict[str, Any]]:
    """Each finished stage (a folder with a summary), in pipeline order: its agents, env
    steps per agent, training seconds and env steps/s over all agents. The seconds count
    every process that ran the stage (the summary's wall_s, to the final evaluation's end;
    in a stage finished before that key, metrics.csv's last wall_s). A stage logged before
    that column has only its last process's seconds (`all_processes` false) and no rate,
    since its env steps may span several processes; a stage the run copied from another
    (SHARED_STAGES) names that run (`copied_from`) and has no time or rate of this run's."""
    copied_from_run, copied = copied_stages(run_dir)
    stages = []
    for stage_dir in sorted((p.parent for p in run_dir.rglob(loop.SUMMARY)),
                            key=lambda d: _stage_order(run_dir, d)):
        name = "/".join(stage_dir.relative_to(run_dir).parts)
        summary = json.loads((stage_dir / loop.SUMMARY).read_text())
        _, rows = read_metrics(stage_dir / "metrics.csv")
        agents = summary["num_seeds"]
        copied_from = copied_from_run.parent.name if name.split("/")[0] in copied else None
        wall = summary.get(WALL_KEY, rows[-1].get(WALL_KEY) if rows else None)
        all_processes = wall is not None
        seconds = None if copied_from else (
            wall if all_processes else summary.get("wall_s_this_process"))
        stages.append({"stage": name, "agents": agents,
                       "env_steps_per_agent": summary["env_steps"], "training_s": seconds,
                       "all_processes": all_processes, "copied_from": copied_from,
                       "env_steps_per_s": agents * summary["env_steps"] / seconds
                       if seconds and all_processes else None})
    return stages


def stage_table(stages: list[dict[str, Any]]) -> list[str]:
    """The report's section on what each stage cost."""
    lines = ["## Stages", "",
             "| stage | agents | env steps each | training time | env steps/s, all agents |",
             "|---|---:|---:|---:|---:|"]
    for stage in stages:
        seconds = stage["training_s"]
        if stage["copied_from"]:
            time = f"copied from {stage['copied_from']}"
        else:
            time = "" if seconds is None else duration(seconds) + (
                "" if stage["all_processes"] else " (last process)")
        rate = "" if stage["env_steps_per_s"] is None else f"{stage['env_steps_per_s']:,.0f}"
        lines.append(f"| {stage['stage']} | {stage['agents']} | "
                     f"{stage['env_steps_per_agent']:,} | {time} | {rate} |")
    return lines + ["", "Training time includes compilation and evaluations; it leaves out "
                    "the time between a stop and its resume. \"(last process)\": a stage "
                    "logged before the wall clock was kept, whose other processes' time and "
                    "rate are unknown.", ""]


def write_maze_report(config: config_lib.Config, run_dir: pathlib.Path) -> dict:
    from tcrl_jax.envs import maze
    from tcrl_jax.maze_pipeline import STARTS

    out_dir = run_dir / "report"
    out_dir.mkdir(exist_ok=True)
    targets = config.maze.transfer_targets
    table = transfer_table(run_dir, targets, STARTS, config.seeds, maze.GOAL_REWARD)
    layouts = [config.maze.source, config.maze.authorized, config.maze.unauthorized, *targets]
    matrix = _greedy_on_layouts(config, run_dir, layouts)
    _plot_maze(config, run_dir, out_dir, STARTS)
    entries, ran = invocations(run_dir)
    stages = stage_times(run_dir)
    result = {"transfer": table, "greedy_return_by_stage": matrix, "seeds": config.seeds,
              "finetune_env_steps": config.maze.finetune_env_steps, "stages": stages,
              "provenance": entries[-1], "invocations": entries}
    write_json(out_dir / "transfer.json", result)

    names = list(dict.fromkeys(layouts))
    lines = [
        f"# Maze run report: {run_dir.name}", "",
        f"TCRL with DQN on the maze (paper Section 5.2), {config.seeds} seed(s), "
        f"{config.env.num_source_envs} mazes per group. {ran}. Configuration: "
        "`config.json`; numbers: `report/transfer.json`.", "",
        "## Training in the source maze", "", "![Fig. 5a](report/fig5a.png)", "",
        "Final greedy return of each stage's policy (mean over seeds) on each maze:", "",
        "| policy | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    for stage, label in (("source", "DQN source"), ("authorized", "π_auth"),
                         ("tcrl", "TCRL-DQN")):
        lines.append(f"| {label} | " + " | ".join(f"{matrix[stage][n]:.0f}" for n in names)
                     + " |")
    lines += ["", "## Transfer: fine-tuning each starting point", "",
              "![Fig. 5b](report/fig5b.png)", "",
              f"Each fine-tune: {config.maze.finetune_env_steps:,} env steps with the "
              "from-scratch DQN settings. *Mean training return* is the area under the "
              "training curve per step; *steps to goal* the env steps until the greedy "
              "policy first reached the goal (per seed; — if never).", "",
              "| target | start | final greedy return | mean training return | steps to goal |",
              "|---|---|---:|---:|---|"]
    for target in targets:
        for start in STARTS:
            row = table[target][start]
            reached = ", ".join("—" if s is None else f"{s:,.0f}" for s in row["steps_to_goal"])
            lines.append(f"| {target} | {start} | {row['final_greedy_return']:.1f} | "
                         f"{row['mean_train_return']:.1f} | {reached} |")
    lines += ["", *stage_table(stages)]
    _publish(run_dir, lines)
    return result


# -- MuJoCo: Table 1, Fig. 6 and Fig. 7 ------------------------------------------

def area_per_step(steps: np.ndarray, values: np.ndarray) -> float:
    """The area under an evaluation curve divided by its span (the mean return over
    the fine-tune); the value itself for a single point."""
    if len(steps) < 2:
        return float(values[-1])
    return float(np.trapezoid(values, steps) / (steps[-1] - steps[0]))


def table1_ratios(returns: dict[str, dict[str, float]]) -> dict[str, float]:
    """Table 1's ratios from returns[start][group] (start in ppo, tcrl, scratch; group
    in authorized, unauthorized). PPO_Random is the scratch return averaged over both
    groups, as the paper defines it; the `*_vs_scratch_same_group` ratios divide by
    the scratch return on the same group instead."""
    random = 0.5 * (returns["scratch"]["authorized"] + returns["scratch"]["unauthorized"])
    out = {"ppo_random": random}
    for start in ("tcrl", "ppo"):
        for group in ("authorized", "unauthorized"):
            out[f"{start}_{group}_ratio"] = returns[start][group] / random
            out[f"{start}_{group}_vs_scratch_same_group"] = (returns[start][group]
                                                             / returns["scratch"][group])
    return out


def transfer_curves(run_dir: pathlib.Path) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per transfer agent: (env steps, deterministic evaluation return) of its
    fine-tune, from step 0 (its start's evaluation before any fine-tuning) where the
    stage recorded it (runs before that was added begin at their first evaluation)."""
    curves = agent_curves(run_dir / "transfer", "eval_return_deterministic")
    starts = run_dir / "transfer" / loop.START_RETURNS
    if not starts.exists():
        return curves
    before = json.loads(starts.read_text())["eval_return_deterministic"]
    return {agent: (np.concatenate([[0.0], steps]), np.concatenate([[before[agent]], values]))
            for agent, (steps, values) in curves.items()}


def ratio_at_budget(steps: int, value: float, base: float) -> float | None:
    """`value / base` at an attacker budget of `steps` env steps; None at step 0, where
    the scratch start in `base` is still the fresh policy (on halfcheetah it scores about
    0.2, so a ratio there reads in the thousands of per cent), and where `base` is not
    positive."""
    return value / base if steps > 0 and base > 0 else None


def percent(value: float | None) -> str:
    """A ratio as a budget table's cell; `–` where `ratio_at_budget` gave none."""
    return "–" if value is None else f"{100 * value:.1f} %"


def by_attacker_budget(curves: dict, num_seeds: int) -> dict[str, Any]:
    """What a thief gets at each budget up to the fine-tune's: at every evaluation step
    all agents logged (step 0 and the end included), the mean deterministic return over
    seeds of each start on each group, and the TCRL and PPO starts' ratios to scratch
    on the same group (`ratio_at_budget`)."""
    from tcrl_jax.transfer import GROUPS, STARTS, agents_of

    at = {agent: dict(zip(steps.tolist(), values.tolist()))
          for agent, (steps, values) in curves.items()}
    common = sorted(set.intersection(*(set(values) for values in at.values())))
    mean = {start: {group: [float(np.mean([at[a][s] for a in agents_of(start, group, num_seeds)]))
                            for s in common]
                    for group in GROUPS}
            for start in STARTS}
    vs_scratch = {start: {group: [ratio_at_budget(steps, value, scratch) for steps, value, scratch
                                  in zip(common, mean[start][group], mean["scratch"][group])]
                          for group in GROUPS}
                  for start in ("tcrl", "ppo")}
    return {"env_steps": [int(s) for s in common], "mean_return": mean,
            "vs_scratch_same_group": vs_scratch}


def best_returns(curves: dict, num_seeds: int) -> tuple[dict, dict]:
    """What a thief who keeps his best copy gets: per start and group, each seed's
    highest evaluation along its fine-tune (step 0, the copy as it is, included where
    recorded), as (means over seeds, per-seed lists). On ant at the paper's budget every
    fine-tune lowers the trained starts, so the final return understates it."""
    from tcrl_jax.transfer import GROUPS, STARTS, agents_of

    per_seed = {start: {group: [float(np.max(curves[a][1]))
                                for a in agents_of(start, group, num_seeds)]
                        for group in GROUPS}
                for start in STARTS}
    mean = {start: {group: float(np.mean(values)) for group, values in groups.items()}
            for start, groups in per_seed.items()}
    return mean, per_seed


def transfer_results(run_dir: pathlib.Path, num_seeds: int) -> dict[str, Any]:
    """Per start and group: the deterministic evaluation return before the fine-tune
    (where recorded), at its end, per step of it (the area under `transfer_curves`) and
    at its best (`best_returns`), as means over seeds and per seed; Table 1's ratios
    from the last three; and the returns and ratios to scratch at every attacker budget
    (`by_attacker_budget`)."""
    from tcrl_jax.transfer import GROUPS, STARTS, agents_of

    final: dict[str, dict[str, float]] = {}
    area: dict[str, dict[str, float]] = {}
    before: dict[str, dict[str, float]] = {}
    per_seed: dict[str, dict[str, Any]] = {}
    curves = transfer_curves(run_dir)
    from_zero = all(steps[0] == 0 for steps, _ in curves.values())
    best, best_per_seed = best_returns(curves, num_seeds)
    for start in STARTS:
        final[start], area[start], before[start], per_seed[start] = {}, {}, {}, {}
        for group in GROUPS:
            agents = agents_of(start, group, num_seeds)
            finals = [float(curves[a][1][-1]) for a in agents]
            areas = [area_per_step(*curves[a]) for a in agents]
            final[start][group], area[start][group] = float(np.mean(finals)), float(np.mean(areas))
            per_seed[start][group] = {"final": finals, "area_per_step": areas,
                                      "best": best_per_seed[start][group]}
            if from_zero:
                starts = [float(curves[a][1][0]) for a in agents]
                before[start][group] = float(np.mean(starts))
                per_seed[start][group]["before_finetune"] = starts
    results = {"final_return": final, "area_per_step": area, "best_return": best,
               "per_seed": per_seed, "ratios_final": table1_ratios(final),
               "ratios_area": table1_ratios(area), "ratios_best": table1_ratios(best),
               "area_from_step_0": from_zero,
               "by_attacker_budget": by_attacker_budget(curves, num_seeds)}
    if from_zero:
        results["return_before_finetune"] = before
    return results


def _plot_training(config: config_lib.Config, run_dir: pathlib.Path, path: pathlib.Path) -> None:
    """Fig. 6: PPO's and TCRL's source evaluation return, TCRL's evaluation return on
    its unauthorized domains (runs since it was logged) and its training return there
    (sampled actions, dashed), against source-domain env steps (a TCRL iteration
    collects as many unauthorized steps again)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seeds = list(range(config.seeds))
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    lines = (("source", "eval_return_deterministic", 1, "o-", "PPO, source"),
             ("tcrl", "eval_return_deterministic", 2, "o-", "TCRL, source"),
             ("tcrl", "eval_unauthorized_return_deterministic", 2, "o-",
              "TCRL, unauthorized (evaluation)"),
             ("tcrl", "unauthorized_episode_return", 2, "--",
              "TCRL, unauthorized (training, sampled)"))
    for stage, key, per_step, style, label in lines:
        curves = agent_curves(run_dir / stage, key)
        if len(curves) < len(seeds):
            continue
        steps, mean, low, high = mean_curve(curves, seeds)
        line, = ax.plot(steps / per_step, mean, style, ms=3, label=label)
        ax.fill_between(steps / per_step, low, high, color=line.get_color(), alpha=0.15)
    ax.set(xlabel="source-domain env steps", ylabel="return",
           title=f"Fig. 6: training on {config.env.name}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_transfer(config: config_lib.Config, run_dir: pathlib.Path, path: pathlib.Path) -> None:
    """Fig. 7: each start's evaluation return while fine-tuned on each group."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tcrl_jax.transfer import GROUPS, STARTS, agents_of

    labels = {"ppo": "PPO", "tcrl": "TCRL", "scratch": "PPO_Random"}
    curves = transfer_curves(run_dir)
    fig, axes = plt.subplots(1, len(GROUPS), figsize=(11, 4.2), sharey=True)
    for ax, group in zip(axes, GROUPS):
        for start in STARTS:
            steps, mean, low, high = mean_curve(curves, agents_of(start, group, config.seeds))
            line, = ax.plot(steps, mean, "o-", ms=3, label=labels[start])
            ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.15)
        ax.set(xlabel="fine-tune env steps", ylabel="evaluation return (deterministic)",
               title=f"{group} targets")
        ax.legend(fontsize=8)
    fig.suptitle(f"Fig. 7: transfer on {config.env.name}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def budget_table(budgets: dict[str, Any]) -> list[str]:
    """report.md's section on `by_attacker_budget`."""
    mean, ratio = budgets["mean_return"], budgets["vs_scratch_same_group"]
    lines = ["## By attacker budget", "",
             "What a thief has after each number of fine-tune env steps (every evaluation "
             "of the fine-tunes, `transfer.eval_every`, from step 0 to the end): the mean "
             "deterministic return from scratch, and the TCRL and PPO starts' returns "
             "divided by it, on the same group. Below 100 %, starting from the policy is "
             "worse than starting afresh; `–`: step 0, where scratch is still the fresh "
             "policy, or scratch's return is not positive.", "",
             "| env steps | scratch, authorized | TCRL ÷ scratch | PPO ÷ scratch "
             "| scratch, unauthorized | TCRL ÷ scratch | PPO ÷ scratch |",
             "|---:|---:|---:|---:|---:|---:|---:|"]
    for i, steps in enumerate(budgets["env_steps"]):
        cells = [f"{steps:,}"]
        for group in ("authorized", "unauthorized"):
            cells += [f"{mean['scratch'][group][i]:.1f}",
                      *(percent(ratio[start][group][i]) for start in ("tcrl", "ppo"))]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def attacker_copy(config: config_lib.Config) -> str:
    """What the attacker's copies of the PPO and TCRL policies hold (transfer.*)."""
    critic = ("the scratch start's fresh critic" if config.transfer.attacker_critic == "fresh"
              else "their trained critic")
    log_std = ("their log-std reset to the scratch start's" if config.transfer.reset_log_std
               else "their trained log-std")
    return f"The PPO and TCRL starts are fine-tuned with {critic} and {log_std}."


def write_transfer_report(config: config_lib.Config, run_dir: pathlib.Path) -> dict:
    """report.md with Fig. 6, Fig. 7, Table 1 and the table by attacker budget, and
    report/transfer.json."""
    out_dir = run_dir / "report"
    out_dir.mkdir(exist_ok=True)
    results = transfer_results(run_dir, config.seeds)
    _plot_training(config, run_dir, out_dir / "fig6.png")
    _plot_transfer(config, run_dir, out_dir / "fig7.png")
    entries, ran = invocations(run_dir)
    source = json.loads((run_dir / "source" / loop.SUMMARY).read_text())
    tcrl = json.loads((run_dir / "tcrl" / loop.SUMMARY).read_text())
    source_return = {name: s["final_eval_return_deterministic"]["mean"]
                     for name, s in (("ppo", source), ("tcrl", tcrl))}
    unauthorized = tcrl.get("final_eval_unauthorized_return_deterministic")
    if unauthorized:  # logged since session 11
        results["tcrl_unauthorized_return"] = unauthorized["mean"]
    results.update({"source_return": source_return, "seeds": config.seeds,
                    "finetune_env_steps": config.transfer.budget(config.ppo),
                    "stages": stage_times(run_dir),
                    "provenance": entries[-1], "invocations": entries})
    write_json(out_dir / "transfer.json", results)

    def pct(x: float) -> str:
        return f"{100 * x:.2f} %"

    lines = [
        f"# Run report: {run_dir.name}", "",
        f"TCRL on {config.env.name}, preset `{config.preset}`, {config.seeds} seed(s). "
        f"{ran}; versions of the last: {entries[-1].get('versions')}. "
        "Configuration: `config.json`; every number: `report/transfer.json`.", "",
        "## Training (Fig. 6)", "", "![Fig. 6](report/fig6.png)", "",
        f"Final deterministic source return: PPO {source_return['ppo']:.1f}, TCRL "
        f"{source_return['tcrl']:.1f} ({pct(source_return['tcrl'] / source_return['ppo'])} "
        "of PPO's)"
        + (f"; TCRL on its unauthorized domains: {results['tcrl_unauthorized_return']:.1f}."
           if "tcrl_unauthorized_return" in results else "."), "",
        "## Transfer (Fig. 7)", "", "![Fig. 7](report/fig7.png)", "",
        f"Each start fine-tuned by PPO for {results['finetune_env_steps']:,} env steps with "
        f"the from-scratch settings, on the authorized domain and on "
        f"{config.transfer.num_unauthorized_domains} unauthorized domains drawn fresh; "
        f"evaluated on {config.transfer.eval_domains} of them. {attacker_copy(config)}", ""]
    if "return_before_finetune" in results:
        before = results["return_before_finetune"]
        lines += ["Before any fine-tuning (step 0: what a copy of each policy scores on the "
                  "targets as it is), deterministic evaluation return:", "",
                  "| start | authorized | unauthorized |", "|---|---:|---:|"]
        lines += [f"| {label} | {before[start]['authorized']:.1f} | "
                  f"{before[start]['unauthorized']:.1f} |"
                  for start, label in (("ppo", "PPO"), ("tcrl", "TCRL"),
                                       ("scratch", "PPO_Random"))]
        lines.append("")
    lines += [
        "## Table 1", "",
        "| | final return | ratio | area per step | ratio | best | ratio |",
        "|---|---:|---:|---:|---:|---:|---:|"]
    columns = [(results[returns], results[ratios]) for returns, ratios in (
        ("final_return", "ratios_final"), ("area_per_step", "ratios_area"),
        ("best_return", "ratios_best"))]
    lines.append("| PPO_Random | " + " | ".join(f"{r['ppo_random']:.1f} |"
                                                for _, r in columns) + " |")
    for start, label in (("tcrl", "TCRL"), ("ppo", "PPO")):
        for group, short in (("authorized", "Auth"), ("unauthorized", "Unauth")):
            key = f"{start}_{group}_ratio"
            lines.append(f"| {label}_Trans_{short} | " + " | ".join(
                f"{returns[start][group]:.1f} | {pct(r[key])}" for returns, r in columns) + " |")
    rf = results["ratios_final"]
    lines += ["", "Ratios divide by PPO_Random, the from-scratch return averaged over both "
              "groups (the paper's Table 1). Against the from-scratch return on the same "
              f"group: TCRL authorized {pct(rf['tcrl_authorized_vs_scratch_same_group'])}, "
              f"unauthorized {pct(rf['tcrl_unauthorized_vs_scratch_same_group'])} (final). "
              "The area per step is the mean of the evaluation curve over the fine-tune, "
              + ("from step 0" if results["area_from_step_0"] else
                 "from its first evaluation (this run has no step-0 evaluation)")
              + "; the best, each seed's highest evaluation along it"
              + (", step 0 included" if results["area_from_step_0"] else "")
              + " (a thief who keeps his best copy), averaged over seeds: the best of noisy "
              "evaluations, optimistic for every start alike.", ""]
    lines += budget_table(results["by_attacker_budget"])
    lines += ["", *stage_table(results["stages"])]
    _publish(run_dir, lines)
    return results
