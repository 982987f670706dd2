"""experiments/chunk_costs.py: chunk times from the wall clock, and the slow ones."""

import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))

import chunk_costs  # noqa: E402


def test_a_resumes_first_chunk_stands_out_against_the_median():
    walls = [10.0, 15.0, 20.0, 25.0, 85.0, 90.0]  # a resume before the fifth chunk
    rows = [{"env_steps": 64 * (i + 1), "seed": seed, "wall_s": wall}
            for i, wall in enumerate(walls) for seed in (0, 1)]
    assert chunk_costs.chunk_costs(rows, 3.0) == {
        "first_chunk": {"env_steps": 64, "s": 10.0}, "median_chunk_s": 5.0,
        "slow_chunks": [{"env_steps": 320, "s": 60.0}]}


class _Checkpoints:
    """A stopped stage's checkpoints: at 192 the rows of 128 (its evaluation in flight)
    and of 192 wait, unlogged; the one at 128 held none."""

    def latest_step(self):
        return 192

    def steps(self):
        return [128, 192]

    def restore_unlogged(self, step):
        rows = [[128, [{"seed": 0, "wall_s": 30.0}], True], [192, [{"seed": 0, "wall_s": 95.0}],
                                                              False]]
        return {"rows": rows, "evaluated": [128]} if step == 192 else None


def test_a_stopped_stages_waiting_rows_count_and_its_evaluations_in_flight_are_named(
        tmp_path, monkeypatch):
    metrics = tmp_path / "metrics.csv"
    metrics.write_text("env_steps,seed,wall_s\n64,0,10.0\n128,0,20.0\n")  # 128 logged by a kill
    monkeypatch.setattr(chunk_costs, "_checkpoints", lambda stage: _Checkpoints())
    assert [(r["env_steps"], r["wall_s"]) for r in chunk_costs.stage_rows(metrics)] == [
        (64, 10.0), (128, 20.0), (192, 95.0)]
    assert chunk_costs.held_in_flight(tmp_path) == {128: [], 192: [128]}
    monkeypatch.setattr(chunk_costs, "_checkpoints", lambda stage: None)
    assert len(chunk_costs.stage_rows(metrics)) == 2
    with pytest.raises(SystemExit, match="no checkpoints there"):
        chunk_costs.held_in_flight(tmp_path)
