"""experiments/protection_check.py --table: earlier results side by side, with each
unauthorized group's selectivity computed by hand."""

import json
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))

import protection_check  # noqa: E402


def _result(path: pathlib.Path, returns: dict) -> None:
    groups = {group: {"ppo": {"deterministic": ppo}, "tcrl": {"deterministic": tcrl},
                      "tcrl_over_ppo": tcrl / ppo, "num_domains": 1}
              for group, (ppo, tcrl) in returns.items()}
    path.write_text(json.dumps({"groups": groups, "provenance": {
        "commit": "abc1234", "device": "cpu: cpu", "date": "2026-12-16T10:00:00+00:00"}}))


def test_the_table_divides_each_unauthorized_ratio_by_the_source_ratio(tmp_path):
    _result(tmp_path / "protection_weak.json",
            {"source": (2000.0, 1000.0), "unauthorized_training": (1200.0, 120.0),
             "transfer_targets": (1000.0, 500.0)})
    result = protection_check.table(["weak"], tmp_path)
    (row,) = result["rows"]
    # TCRL/PPO: 0.5 on the source, 0.1 and 0.5 on the unauthorized groups.
    assert row["selectivity"] == pytest.approx({"unauthorized_training": 0.2,
                                                "transfer_targets": 1.0})
    assert row["tcrl_over_ppo"]["source"] == pytest.approx(0.5)
    text = protection_check.table_markdown(result)
    assert "| weak | 0.50 | – | 0.10 (0.20) | – | – | 0.50 (1.00) | abc1234, cpu: cpu, " \
           "2026-12-16 |" in text
    with pytest.raises(SystemExit, match="--table missing: no .*protection_missing.json"):
        protection_check.table(["missing"], tmp_path)


def test_a_group_where_ppo_scores_at_most_zero_gets_no_ratio(tmp_path):
    # Halfcheetah's authorized domain, 2026-12-22: PPO -20, TCRL -58 would read 2.91.
    _result(tmp_path / "protection_negative.json",
            {"source": (2000.0, 1000.0), "authorized": (-20.0, -58.0),
             "rejected": (-5.0, 30.0), "transfer_targets": (1000.0, 500.0)})
    result = protection_check.table(["negative"], tmp_path)
    (row,) = result["rows"]
    assert row["tcrl_over_ppo"]["authorized"] is None
    assert row["tcrl_over_ppo"]["rejected"] is None
    assert row["selectivity"] == pytest.approx({"transfer_targets": 1.0})
    assert "| negative | 0.50 | n/a: PPO -20 | – | – | n/a: PPO -5 | 0.50 (1.00) |" in \
        protection_check.table_markdown(result)


def _per_domain(ppo: list[list[float]], tcrl: list[list[float]]) -> dict:
    return {name: {"deterministic_per_domain": returns,
                   "deterministic_per_seed": [float(np.mean(r)) for r in returns]}
            for name, returns in (("ppo", ppo), ("tcrl", tcrl))}


def test_a_selectivity_that_every_seed_and_domain_share_has_no_spread():
    groups = {"source": _per_domain([[2000.0], [1000.0], [3000.0]],
                                    [[1000.0], [500.0], [1500.0]]),
              "rejected": _per_domain([[100.0, 900.0], [400.0, 50.0], [700.0, 300.0]],
                                      [[10.0, 90.0], [40.0, 5.0], [70.0, 30.0]])}
    # TCRL/PPO: 0.5 on the source, 0.1 in every cell of the group, whatever is resampled.
    assert protection_check.selectivity_interval(groups, "rejected", 2) == \
        pytest.approx((0.2, 0.2))


def test_the_selectivity_interval_is_a_plain_bootstrap_over_seeds_and_domains():
    rng = np.random.default_rng(3)
    ppo, tcrl = rng.uniform(100, 1000, (3, 5)), rng.uniform(50, 1000, (3, 5))
    source_ppo, source_tcrl = rng.uniform(1000, 3000, 3), rng.uniform(500, 3000, 3)
    groups = {"source": _per_domain(source_ppo[:, None].tolist(), source_tcrl[:, None].tolist()),
              "rejected": _per_domain(ppo.tolist(), tcrl.tolist())}
    # 16 environments cycle through the 5 domains: the first plays 4 of them, the rest 3.
    weights = [4, 3, 3, 3, 3]
    assert protection_check.domain_weights(5, 16).tolist() == weights
    low, high = protection_check.selectivity_interval(groups, "rejected", 16, draws=500, seed=9)
    # The same draws, one at a time.
    draw = np.random.default_rng(9)
    seed_draws, domain_draws = draw.integers(0, 3, (500, 3)), draw.integers(0, 5, (500, 5))
    ratios = []
    for seeds, domains in zip(seed_draws, domain_draws):
        totals = {"ppo": 0.0, "tcrl": 0.0}
        for s in seeds:
            for d in domains:
                totals["ppo"] += weights[d] * ppo[s, d]
                totals["tcrl"] += weights[d] * tcrl[s, d]
        source = sum(source_tcrl[s] for s in seeds) / sum(source_ppo[s] for s in seeds)
        ratios.append(totals["tcrl"] / totals["ppo"] / source)
    assert (low, high) == pytest.approx(tuple(np.percentile(ratios, [5, 95])))
    assert low < high
    with pytest.raises(ValueError, match="6 domain.* on 5 environment"):
        protection_check.domain_weights(6, 5)
