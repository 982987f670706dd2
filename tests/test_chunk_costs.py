"""experiments/chunk_costs.py: chunk times from the wall clock, and the slow ones."""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))

import chunk_costs  # noqa: E402


def test_a_resumes_first_chunk_stands_out_against_the_median():
    walls = [10.0, 15.0, 20.0, 25.0, 85.0, 90.0]  # a resume before the fifth chunk
    rows = [{"env_steps": 64 * (i + 1), "seed": seed, "wall_s": wall}
            for i, wall in enumerate(walls) for seed in (0, 1)]
    assert chunk_costs.chunk_costs(rows, 3.0) == {
        "first_chunk": {"env_steps": 64, "s": 10.0}, "median_chunk_s": 5.0,
        "slow_chunks": [{"env_steps": 320, "s": 60.0}]}
