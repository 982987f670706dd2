"""experiments/repeat_spread.py: the spread of one step-0 evaluation repeated, per start
and group, against a plain NumPy computation."""

import json
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))

import repeat_spread  # noqa: E402

SEEDS = 2
AGENTS = 3 * 2 * SEEDS  # starts x groups x seeds


def _returns(rng: np.random.Generator) -> list[float]:
    return [float(v) for v in rng.uniform(10.0, 1000.0, AGENTS)]


def _json(path: pathlib.Path, recorded: list[float], repeats: list[list[float]],
          scales: list[float] | None = None) -> pathlib.Path:
    """A repeat_evaluation JSON with the deterministic returns given (one list per
    repeat) and the run's record."""
    scales = scales or [1.0] * len(repeats)
    path.write_text(json.dumps({
        "run": "some_run", "xla_flags": "", "nudge": 0.0 if set(scales) == {1.0} else 1e-6,
        "recorded_start_returns": {repeat_spread.METRIC: recorded},
        "provenance": {"device": "cpu: cpu"},
        "repeats": [{"scale": s, repeat_spread.METRIC: r} for s, r in zip(scales, repeats)]}))
    return path


def test_spread_per_start_and_group_matches_numpy(tmp_path):
    rng = np.random.default_rng(0)
    recorded = _returns(rng)
    first = [_returns(rng), _returns(rng)]
    nudged = [_returns(rng), _returns(rng)]  # the second repeat evaluates other policies
    paths = [_json(tmp_path / "repeat_evaluation_a.json", recorded, first),
             _json(tmp_path / "repeat_evaluation_b.json", recorded, nudged, [1.0, 1.000001])]
    found = repeat_spread.evaluations(repeat_spread.read_repeats(paths))
    assert [e["label"] for e in found] == ["record", "a #1", "a #2", "b #1"]
    table = np.array([recorded, *first, nudged[0]])  # evaluations x agents
    rows = repeat_spread.start_group_spreads(found)
    assert len(rows) == 6
    for row in rows:
        # transfer's agent order: start-major, then group, then seed.
        first_agent = (("ppo", "tcrl", "scratch").index(row["start"]) * 2
                       + ("authorized", "unauthorized").index(row["group"])) * SEEDS
        block = table[:, first_agent:first_agent + SEEDS]
        means = block.mean(axis=1)
        np.testing.assert_allclose(row["means"], means)
        np.testing.assert_allclose(row["spread_of_means"],
                                   (means.max() - means.min()) / abs(means.mean()))
        np.testing.assert_allclose(row["largest_seed_spread"], max(
            (block[:, s].max() - block[:, s].min()) / abs(block[:, s].mean())
            for s in range(SEEDS)))


def test_identical_evaluations_spread_zero_and_other_runs_are_refused(tmp_path):
    recorded = _returns(np.random.default_rng(1))
    same = _json(tmp_path / "repeat_evaluation_same.json", recorded, [recorded, recorded])
    rows = repeat_spread.start_group_spreads(
        repeat_spread.evaluations(repeat_spread.read_repeats([same])))
    assert all(row["spread_of_means"] == 0 and row["largest_seed_spread"] == 0 for row in rows)
    other = _json(tmp_path / "repeat_evaluation_other.json",
                  _returns(np.random.default_rng(2)), [recorded])
    with pytest.raises(SystemExit, match="another run's"):
        repeat_spread.read_repeats([same, other])
    old = tmp_path / "repeat_evaluation_old.json"
    old.write_text(json.dumps({"run": "some_run", "repeats": []}))
    with pytest.raises(SystemExit, match="lacks repeats or recorded_start_returns"):
        repeat_spread.read_repeats([old])
