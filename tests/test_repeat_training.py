"""experiments/repeat_training.py: two processes' metrics.csv rows compared bit for bit."""

import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))

import repeat_training  # noqa: E402


def _rows(values: list[list[float]]) -> list[dict]:
    return [{"env_steps": 4096 * (i + 1), "seed": 0, "value_loss": loss, "entropy": entropy,
             "wall_s": 10.0 * i} for i, (loss, entropy) in enumerate(values)]


def test_identical_rows_agree_and_the_wall_clock_is_not_compared():
    first = {"source": _rows([[1.5, 0.25], [float("nan"), 0.5]])}
    later = {"source": _rows([[1.5, 0.25], [float("nan"), 0.5]])}
    for row in later["source"]:
        row["wall_s"] += 3.0
    found = repeat_training.against_first(first, later)["source"]
    assert found == {"comparable": True, "cells_identical": 4, "cells": 4,
                     "first_differing_env_steps": None, "columns_differing": [],
                     "max_relative_difference": 0.0}


def test_one_float32_step_in_one_cell_is_found_with_its_row_and_column():
    values = [[1.5, 0.25], [2.0, 0.5], [3.0, 0.75]]
    nudged = [list(v) for v in values]
    nudged[1][1] = float(np.nextafter(np.float32(0.5), np.float32(1.0)))
    found = repeat_training.against_first({"source": _rows(values)},
                                          {"source": _rows(nudged)})["source"]
    assert found["cells_identical"] == 5 and found["cells"] == 6
    assert found["first_differing_env_steps"] == 8192
    assert found["columns_differing"] == ["entropy"]
    assert np.isclose(found["max_relative_difference"], 2.0 ** -24 / 1.0)  # over max(|x|, 1)


def test_a_run_with_other_rows_is_not_comparable():
    found = repeat_training.against_first({"source": _rows([[1.0, 1.0], [2.0, 2.0]])},
                                          {"source": _rows([[1.0, 1.0]])})
    assert found == {"source": {"comparable": False, "rows": 1, "first_rows": 2}}
