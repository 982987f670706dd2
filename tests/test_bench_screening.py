"""experiments/bench_screening.py: the steady rate read off metrics.csv, and bad input."""

import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))

import bench_screening  # noqa: E402
from tcrl_jax.logging import WALL_KEY  # noqa: E402


def test_the_steady_rate_leaves_out_the_first_chunk():
    # Two seeds' rows per chunk; the first chunk (4 collects of 256) took 30 s with its
    # compilation, then 2 s per collect.
    rows = [{"env_steps": steps, "seed": seed, WALL_KEY: wall}
            for steps, wall in ((1024, 30.0), (2048, 38.0), (3072, 46.0)) for seed in (0, 1)]
    assert bench_screening.steady_seconds_per_collect(rows, 256) == pytest.approx(2.0)
    assert bench_screening.steady_seconds_per_collect(rows[:2], 256) is None
    # A shorter last chunk (1 collect) compiled its own program: left out.
    short_last = rows + [{"env_steps": 3328, "seed": seed, WALL_KEY: 70.0} for seed in (0, 1)]
    assert bench_screening.steady_seconds_per_collect(short_last, 256) == pytest.approx(2.0)


def test_the_projection_adds_a_recompile_where_the_budget_ends_in_a_short_chunk():
    # First chunk 4 collects of 256 in 30 s, 2 s per collect after: its compilation and
    # first evaluation are 30 - 4 x 2 = 22 s.
    whole = bench_screening.projected_wall(1024, 30.0, 2.0, 256, 12 * 256)
    assert whole == pytest.approx(30.0 + 8 * 2.0)  # 3 whole chunks: no recompile
    assert bench_screening.projected_wall(1024, 30.0, 2.0, 256, 14 * 256) == pytest.approx(
        30.0 + 10 * 2.0 + 22.0)  # 3 chunks and one of 2 collects, compiled anew


@pytest.mark.parametrize("argv, message", [
    (["--candidates", "1,0"], "--candidates 1,0"),
    (["--env-steps", "-5"], "--env-steps -5"),
    (["--set", "randomization.eval_every=-1"], "randomization.eval_every=-1"),
    (["--env", "hoppr"], "hoppr"),
])
def test_bad_input_stops_before_anything_compiles(monkeypatch, capsys, argv, message):
    def no_sweep(*args, **kwargs):
        raise AssertionError("a sweep ran")

    monkeypatch.setattr(bench_screening, "measure", no_sweep)
    monkeypatch.setattr(sys, "argv", ["bench_screening.py", *argv])
    with pytest.raises(SystemExit) as stop:
        bench_screening.main()
    assert message in str(stop.value)
