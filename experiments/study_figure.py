"""A study's rows as a figure: what the owner and the thief get from each run's TCRL policy.

`studies.table` writes it beside the table, as results/study_<name>.png: per run, the
TCRL start's final return after the fine-tune on the authorized and the unauthorized
targets (ours beside the paper's), with PPO_Random (scratch's return, the ratios'
denominator; the paper's where it gives one) marked; and the TCRL source return as a
share of PPO's, with the issue's 95 % goal. Runs not measured yet are left out (the
table lists them); each run keeps the label it has among all the study's runs.
"""

from __future__ import annotations

import pathlib

import common

GROUPS = (("tcrl_authorized", "authorized"), ("tcrl_unauthorized", "unauthorized"))


def run_labels(rows: list[dict]) -> list[str]:
    """Each row's robot where the rows' robots differ, and its overrides that not every
    row shares (the setting the study varies), or "defaults"."""
    shared = set.intersection(*(set(row["overrides"]) for row in rows)) if rows else set()
    robots = len({row["env"] for row in rows}) > 1
    return [" ".join(([row["env"]] if robots else [])
                     + [o for o in row["overrides"] if o not in shared]) or "defaults"
            for row in rows]


def measured_rows(result: dict) -> tuple[list[dict], list[str]]:
    """The study's measured rows and their labels among all its rows (so that a run's
    label does not change as the others finish)."""
    labelled = zip(result["rows"], run_labels(result["rows"]))
    kept = [(row, label) for row, label in labelled if row["ours"] is not None]
    return [row for row, _ in kept], [label for _, label in kept]


def plot(result: dict, path: pathlib.Path) -> None:
    """Write `result` (`studies.table`'s record) as a PNG at `path`: one line per
    measured run, the runs top to bottom in the study's order."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows, labels = measured_rows(result)
    y = np.arange(len(rows))[::-1]
    label_inches = 0.065 * max(map(len, labels), default=10)
    fig, (returns, source) = plt.subplots(
        1, 2, sharey=True, figsize=(label_inches + 9.0, 1.6 + 0.62 * len(rows)),
        gridspec_kw={"width_ratios": [3, 1.2]})
    height = 0.2

    def value(row: dict, side: str, key: str) -> float:
        found = (row[side] or {}).get(key)
        return np.nan if found is None else found

    drawn = []  # every value on the returns axis, for its limits
    for index, (key, group) in enumerate(GROUPS):
        color = ("tab:green", "tab:red")[index]
        offset = (0.5 - index) * 2 * height
        ours = [value(r, "ours", key) for r in rows]
        returns.barh(y + offset + height / 2, ours, height, color=color,
                     label=f"ours, {group}")
        paper = [value(r, "paper", key) for r in rows]
        drawn += ours + paper
        if not np.isnan(paper).all():
            returns.barh(y + offset - height / 2, paper, height, color=color, alpha=0.35,
                         label=f"paper, {group}")
    for side, color, shift in (("ours", "black", height), ("paper", "gray", -height)):
        scratch = [value(r, side, "ppo_random") for r in rows]
        drawn += scratch
        if not np.isnan(scratch).all():
            returns.scatter(scratch, y + shift, marker="|", s=500, color=color, zorder=3,
                            label=f"{side}, PPO_Random")
    # Room on the right for the legend, which would otherwise hide the bars' ends; the
    # left edge at 0, or below it for a negative return.
    low = min(0.0, np.nanmin(drawn, initial=0.0))
    high = np.nanmax(drawn, initial=1.0)
    returns.set_xlim(low, high + 0.45 * (high - low))
    returns.set_yticks(y, labels, fontsize=8)
    returns.set_xlabel("final return after the thief's fine-tune")
    returns.legend(fontsize=7, loc="lower right")
    returns.set_title("TCRL start, fine-tuned on each target group", fontsize=9)
    share = [100 * value(r, "ours", "source_tcrl_over_ppo") for r in rows]
    source.barh(y, share, 0.5, color="tab:blue")
    source.axvline(95, color="black", linestyle="--", linewidth=1, label="goal, 95 %")
    source.set_xlabel("TCRL source return, % of PPO's")
    source.set_xlim(0, max(110, 1.1 * np.nanmax(share, initial=0)))
    source.legend(fontsize=7, loc="lower right")
    source.set_title("what TCRL training costs the owner", fontsize=9)
    seeds = sorted({row["ours"]["seeds"] for row in rows})
    fig.suptitle(f"{result['title']}: our runs ({'/'.join(map(str, seeds))} seeds each) "
                 "and the paper's", fontsize=10)
    common.save_figure(fig, path)
