"""experiments/protection_check.py --table: earlier results side by side, with each
unauthorized group's selectivity computed by hand."""

import json
import pathlib
import sys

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
