"""Recorded draws: a resume reuses what the run recorded, to within rounding; the
metrics a kill and a resume leave in metrics.csv and TensorBoard."""

import json
import struct

import numpy as np
import pytest

from tcrl_jax import logging
from tcrl_jax.logging import MetricsLogger, duration, read_metrics, record_or_reuse_json, \
    same_json


def test_same_json_tolerates_last_bit_rounding_only():
    recorded = {"mass": {"torso": 1.2345678}, "robot": "hopper", "sizes": [1, 2.5]}
    one_ulp = float(np.nextafter(np.float32(1.2345678), np.float32(2)))
    assert same_json({"mass": {"torso": one_ulp}, "robot": "hopper", "sizes": [1, 2.5]},
                     recorded)
    assert not same_json({"mass": {"torso": 1.2346}, "robot": "hopper", "sizes": [1, 2.5]},
                         recorded)
    assert not same_json({"mass": {"torso": 1.2345678}, "robot": "ant", "sizes": [1, 2.5]},
                         recorded)
    assert not same_json({"mass": {"torso": 1.2345678}, "robot": "hopper", "sizes": [1]},
                         recorded)
    assert not same_json({"mass": {}, "robot": "hopper", "sizes": [1, 2.5]}, recorded)
    assert not same_json(True, 1)


def test_record_or_reuse_json_writes_then_returns_the_recorded_value(tmp_path):
    path = tmp_path / "targets.json"
    drawn = [{"mass": 1.5}]
    assert record_or_reuse_json(path, drawn, ValueError, "targets") == drawn
    assert json.loads(path.read_text()) == drawn
    # Drawn again on another backend: the last bit differs; the recorded value is used.
    redrawn = [{"mass": float(np.nextafter(np.float32(1.5), np.float32(2)))}]
    assert record_or_reuse_json(path, redrawn, ValueError, "targets") == drawn
    with pytest.raises(ValueError, match="targets drawn now differ"):
        record_or_reuse_json(path, [{"mass": 1.6}], ValueError, "targets")
    assert json.loads(path.read_text()) == drawn  # the refused draw left the file as it was


@pytest.mark.parametrize("seconds, text", [
    (0, "0 s"), (44.6, "45 s"), (59.5, "1 min 00 s"), (725, "12 min 05 s"),
    (3599.4, "59 min 59 s"), (3600, "1 h 00 min"), (12_030, "3 h 20 min"),
    (134_280, "37 h 18 min"), (-3, "0 s")])
def test_duration_reads_as_seconds_minutes_or_hours(seconds, text):
    assert duration(seconds) == text


def _tensorboard_steps(log_dir, tag: str) -> list[int]:
    """The steps TensorBoard shows for `tag`: its event files read in name order (as
    TensorBoard does), each a TFRecord stream (u64 length, u32 crc, event, u32 crc), a
    SessionLog.START at step p hiding the events read before it at steps >= p, except
    the run's first START, which TensorBoard's server (plugin_event_accumulator) takes
    for the session's start."""
    from tensorboardX.proto import event_pb2

    steps: list[int] = []
    started = False
    for path in sorted(log_dir.iterdir()):
        data = path.read_bytes()
        at = 0
        while at < len(data):
            (length,) = struct.unpack("<Q", data[at:at + 8])
            event = event_pb2.Event.FromString(data[at + 12:at + 12 + length])
            at += 12 + length + 4
            if event.session_log.status == event_pb2.SessionLog.START:
                if started:
                    steps = [s for s in steps if s < event.step]
                started = True
            if any(value.tag == tag for value in event.summary.value):
                steps.append(event.step)
    return steps


@pytest.mark.parametrize("killed_in", ["tensorboard", "csv"])
def test_a_kill_between_the_two_writes_of_a_step_loses_no_tensorboard_point(
        tmp_path, monkeypatch, killed_in):
    """Two seeds log at steps 0, 10, 20 and 30, with a checkpoint at 30 whose row was
    not logged yet (an evaluation alongside training); the process is killed inside
    the write of step 20, in one file or the other. The resume from the checkpoint
    logs 20 and 30 again: metrics.csv and TensorBoard then each hold every step once."""
    def rows(step):
        return [{"seed": seed, "episode_return": float(step + seed), logging.WALL_KEY: 1.0}
                for seed in range(2)]

    logger = MetricsLogger(tmp_path)
    for step in (0, 10):
        logger.log(step, rows(step))

    def killed(*args, **kwargs):
        raise KeyboardInterrupt
    if killed_in == "tensorboard":
        monkeypatch.setattr(logger._tb, "add", killed)
    else:
        monkeypatch.setattr(logging.csv.DictWriter, "writerows", killed)
    with pytest.raises(KeyboardInterrupt):
        logger.log(20, rows(20))
    monkeypatch.undo()

    resumed = MetricsLogger(tmp_path, resume_after=30, rows_per_step=2)
    kept = sorted({row["env_steps"] for row in resumed.previous_rows()})
    for step in (20, 30, 40):
        if step not in kept:
            resumed.log(step, rows(step))
    resumed.close()
    _, logged = read_metrics(tmp_path / "metrics.csv")
    assert [row["env_steps"] for row in logged] == [0, 0, 10, 10, 20, 20, 30, 30, 40, 40]
    assert _tensorboard_steps(tmp_path / "tensorboard", "episode_return") == [0, 10, 20, 30, 40]


def test_a_stage_started_again_before_its_first_checkpoint_shows_each_step_once(tmp_path):
    first = MetricsLogger(tmp_path)
    for step in (0, 10):
        first.log(step, [{"seed": 0, "episode_return": 1.0}])
    # Killed before any checkpoint: the stage starts again from step 0.
    again = MetricsLogger(tmp_path)
    for step in (0, 10, 20):
        again.log(step, [{"seed": 0, "episode_return": 2.0}])
    again.close()
    _, logged = read_metrics(tmp_path / "metrics.csv")
    assert [row["env_steps"] for row in logged] == [0, 10, 20]
    assert _tensorboard_steps(tmp_path / "tensorboard", "episode_return") == [0, 10, 20]


def test_a_run_logged_by_tensorboardx_summary_writer_resumes_without_a_step_twice(tmp_path):
    """Runs logged before TensorBoardScalars hold SummaryWriter's event files, which
    have no START: the resume's must still hide the steps it logs again."""
    from tensorboardX import SummaryWriter

    old = SummaryWriter(str(tmp_path / "tensorboard"))
    with (tmp_path / "metrics.csv").open("w") as handle:
        handle.write("env_steps,seed,episode_return\n")
        for step in (0, 10, 20):
            handle.write(f"{step},0,1.0\n")
            old.add_scalar("episode_return", 1.0, step)
    old.close()
    resumed = MetricsLogger(tmp_path, resume_after=10)
    resumed.log(20, [{"seed": 0, "episode_return": 2.0}])
    resumed.close()
    assert _tensorboard_steps(tmp_path / "tensorboard", "episode_return") == [0, 10, 20]
