"""experiments/replicate_tcrl.py: two trainings' logged rows compared, the wall clock aside."""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))

import replicate_tcrl  # noqa: E402


def _metrics(path: pathlib.Path, rows: list[tuple[int, int, str, str]]) -> pathlib.Path:
    lines = ["env_steps,seed,episode_return,wall_s"]
    lines += [f"{step},{seed},{ret},{wall}" for step, seed, ret, wall in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_rows_are_equal_but_for_the_wall_clock_until_the_first_difference(tmp_path):
    first = replicate_tcrl.logged_rows(_metrics(tmp_path / "a.csv", [
        (64, 0, "1.5", "3.0"), (64, 1, "2.5", "3.0"), (128, 0, "4.0", "6.0"),
        (128, 1, "5.0", "6.0"), (192, 0, "7.0", "9.0")]))
    # Another process's clock; seed 1 differs at 128; it stopped before 192.
    second = replicate_tcrl.logged_rows(_metrics(tmp_path / "b.csv", [
        (64, 0, "1.5", "4.1"), (64, 1, "2.5", "4.1"), (128, 0, "4.0", "8.0"),
        (128, 1, "5.25", "8.0")]))
    assert replicate_tcrl.compare(first, second) == {
        "rows_compared": 4, "rows_equal": 3, "up_to_env_steps": 128,
        "first_difference": {"env_steps": 128, "seed": 1,
                             "columns": {"episode_return": ["5.0", "5.25"]}}}
    assert replicate_tcrl.compare(first, first)["first_difference"] is None
    assert replicate_tcrl.compare(first, {}) == {"rows_compared": 0, "rows_equal": 0,
                                                 "up_to_env_steps": None,
                                                 "first_difference": None}
