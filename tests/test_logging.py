"""Recorded draws: a resume reuses what the run recorded, to within rounding."""

import json

import numpy as np
import pytest

from tcrl_jax.logging import duration, record_or_reuse_json, same_json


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
