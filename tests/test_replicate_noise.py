"""experiments/replicate_noise.py: which collected runs repeat a start's fine-tune, and how
far apart their returns lie."""

import json
import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))

import replicate_noise  # noqa: E402


def _collected(results: pathlib.Path, name: str, *, source: float, reset_log_std: bool,
               ppo_final: list[float], scratch_final: list[float], mass_scale: float = 1.5,
               device: str = "cpu: cpu") -> None:
    """A results/<name>/ folder as pipeline_run.collect leaves it, two seeds."""
    folder = results / name
    (folder / "report").mkdir(parents=True)
    config = {"seed": 0, "seeds": 2, "env": {"name": "hopper"}, "ppo": {"lr": 3e-4},
              "domains": {"mass_scale": mass_scale},
              "transfer": {"attacker_critic": "inherited", "reset_log_std": reset_log_std}}
    (folder / "config.json").write_text(json.dumps(config))

    def group(final):
        return {"final": final, "before_finetune": [10.0, 30.0]}

    per_seed = {start: {"authorized": group(final), "unauthorized": group(final)}
                for start, final in (("ppo", ppo_final), ("scratch", scratch_final))}
    (folder / "report" / "transfer.json").write_text(json.dumps(
        {"source_return": {"ppo": source}, "per_seed": per_seed,
         "invocations": [{"device": device}]}))


def test_replicates_are_runs_whose_start_reads_the_same_inputs(tmp_path):
    _collected(tmp_path, "defaults", source=100.0, reset_log_std=False,
               ppo_final=[100.0, 200.0], scratch_final=[50.0, 70.0], device="gpu: H200")
    _collected(tmp_path, "reading", source=100.0, reset_log_std=False,
               ppo_final=[300.0, 200.0], scratch_final=[50.0, 70.0])
    # The thief's log-std reset changes the PPO start's fine-tune, not scratch's.
    _collected(tmp_path, "attack", source=100.0, reset_log_std=True,
               ppo_final=[1.0, 2.0], scratch_final=[60.0, 60.0])
    # Another source (its return differs), and other domains: neither start repeats them.
    _collected(tmp_path, "other_source", source=90.0, reset_log_std=False,
               ppo_final=[5.0, 5.0], scratch_final=[50.0, 70.0])
    _collected(tmp_path, "other_domains", source=100.0, reset_log_std=False,
               ppo_final=[5.0, 5.0], scratch_final=[5.0, 5.0], mass_scale=1.25)
    (tmp_path / "maze" / "report").mkdir(parents=True)  # the maze's report: skipped
    (tmp_path / "maze" / "config.json").write_text("{}")
    (tmp_path / "maze" / "report" / "transfer.json").write_text('{"dqn": {}}')

    groups = replicate_noise.replicate_groups(
        list(replicate_noise.collected_runs(tmp_path)))
    members = {(g["start"], tuple(r["name"] for r in g["runs"])) for g in groups}
    assert members == {("ppo", ("defaults", "reading")),
                       ("scratch", ("attack", "defaults", "other_source", "reading"))}
    ppo = next(g for g in groups if g["start"] == "ppo")
    assert ppo["runs"][0]["devices"] == ["gpu: H200"]
    final = ppo["authorized_final"]
    assert final["per_run_mean"] == [150.0, 250.0]
    assert final["spread_of_means"] == pytest.approx(100.0 / 200.0)
    # Seed 0: 100 against 300 (mean 200), seed 1: 200 against 200.
    assert final["largest_seed_spread"] == pytest.approx(1.0)
    assert ppo["unauthorized_before_finetune"]["spread_of_means"] == 0.0
    scratch = next(g for g in groups if g["start"] == "scratch")
    assert scratch["authorized_final"]["per_run_mean"] == [60.0, 60.0, 60.0, 60.0]
    assert scratch["authorized_final"]["spread_of_means"] == 0.0
    assert scratch["authorized_final"]["largest_seed_spread"] == pytest.approx(10.0 / 52.5)  # seed 0: 50, 60, 50, 50
    text = replicate_noise.markdown({"runs": groups, "command": "c",
                                     "provenance": {"commit": "x", "device": "d", "date": "t"}})
    assert "| S1 | ppo | hopper | 2 | authorized | 150, 250 | 50.0% | 100.0% | 0.0% |" in text
    assert "- S1: defaults (gpu: H200); reading (cpu: cpu)" in text
