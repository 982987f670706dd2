"""experiments/replicate_noise.py: which collected runs repeat a start's fine-tune, and how
far apart their returns lie."""

import json
import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))

import replicate_noise  # noqa: E402

from tcrl_jax import config as config_lib  # noqa: E402

TARGETS = {"authorized": [{"mass": 1.0}], "unauthorized": [{"mass": 1.5}, {"mass": 0.7}]}


def _collected(results: pathlib.Path, name: str, *, ppo_final: list[float],
               scratch_final: list[float], source: float = 100.0, targets=TARGETS,
               device: str = "cpu: cpu", edit=lambda raw: None) -> None:
    """A results/<name>/ folder as pipeline_run.collect leaves it, two seeds; `edit`
    changes its saved configuration."""
    folder = results / name
    (folder / "report").mkdir(parents=True)
    (folder / "transfer").mkdir()
    raw = config_lib.to_dict(config_lib.Config(seeds=2))
    edit(raw)
    (folder / "config.json").write_text(json.dumps(raw))
    (folder / "transfer" / "targets.json").write_text(json.dumps(targets))

    def group(final):
        return {"final": final, "before_finetune": [10.0, 30.0]}

    per_seed = {start: {"authorized": group(final), "unauthorized": group(final)}
                for start, final in (("ppo", ppo_final), ("scratch", scratch_final))}
    (folder / "report" / "transfer.json").write_text(json.dumps(
        {"source_return": {"ppo": source}, "per_seed": per_seed,
         "invocations": [{"device": device}]}))


def _set(section: str, key: str, value):
    def edit(raw):
        raw[section][key] = value
    return edit


def _older(raw):  # saved before the thief's settings existed: their defaults
    del raw["transfer"]["attacker_critic"], raw["transfer"]["reset_log_std"]


def test_replicates_are_runs_whose_start_reads_the_same_inputs(tmp_path):
    _collected(tmp_path, "defaults", ppo_final=[100.0, 200.0], scratch_final=[50.0, 70.0],
               device="gpu: H200")
    # Saved before the thief's settings existed, evaluated more often, its targets drawn
    # on another backend (the last bits): the same fine-tunes.
    nearly = {"authorized": [{"mass": 1.0 + 1e-7}], "unauthorized": TARGETS["unauthorized"]}
    _collected(tmp_path, "reading", ppo_final=[300.0, 200.0], scratch_final=[50.0, 70.0],
               targets=nearly,
               edit=lambda raw: (_older(raw), _set("transfer", "eval_every", 64)(raw)))
    # The thief's fresh critic changes the PPO start's fine-tune, not scratch's.
    _collected(tmp_path, "attack", ppo_final=[1.0, 2.0], scratch_final=[60.0, 60.0],
               edit=_set("transfer", "attacker_critic", "fresh"))
    # Another source (its return differs): scratch alone repeats it.
    _collected(tmp_path, "other_source", source=90.0, ppo_final=[5.0, 5.0],
               scratch_final=[50.0, 70.0])
    # Neither start repeats runs with other targets, domains, PPO settings or seeds.
    _collected(tmp_path, "other_targets", ppo_final=[5.0, 5.0], scratch_final=[5.0, 5.0],
               targets={"authorized": [{"mass": 1.1}], "unauthorized": TARGETS["unauthorized"]})
    _collected(tmp_path, "other_domains", ppo_final=[5.0, 5.0], scratch_final=[5.0, 5.0],
               edit=_set("domains", "mass_scale", 1.25))
    _collected(tmp_path, "other_ppo", ppo_final=[5.0, 5.0], scratch_final=[5.0, 5.0],
               edit=_set("ppo", "total_env_steps", 123))
    _collected(tmp_path, "other_seed", ppo_final=[5.0, 5.0], scratch_final=[5.0, 5.0],
               edit=lambda raw: raw.update(seed=1))
    (tmp_path / "maze" / "report").mkdir(parents=True)  # the maze's report: skipped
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
    assert scratch["authorized_final"]["largest_seed_spread"] == pytest.approx(10.0 / 52.5)
    text = replicate_noise.markdown({"runs": groups, "command": "c",
                                     "provenance": {"commit": "x", "device": "d", "date": "t"}})
    assert "| S1 | ppo | hopper | 2 | authorized | 150, 250 | 50.0% | 100.0% | 0.0% |" in text
    assert "- S1: defaults (gpu: H200); reading (cpu: cpu)" in text
