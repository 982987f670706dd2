"""experiments/pipeline_run.py: a run folder packed for the next device call keeps what
resuming needs and drops what it does not, in parts that are put back together."""

import argparse
import json
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import pipeline_run  # noqa: E402
from point_reach import PointReach  # noqa: E402
from tcrl_jax import checkpoint, loop  # noqa: E402
from tcrl_jax.agents.ppo import PPO, PPOConfig  # noqa: E402

CONFIG = PPOConfig(total_env_steps=4 * 64, steps_per_collect=64, minibatch_size=32, epochs=1,
                   hidden=(8, 8))
ENV = PointReach(num_envs=8)
META = checkpoint.CheckpointMeta("point", 2, 1, (8, 8), 2, "ppo")


def _stage(stage_dir: pathlib.Path) -> None:
    """A two-seed stage that checkpoints after every collect (two kept)."""
    ppo = PPO(CONFIG, 2, 1, ENV.num_envs)
    schedule = loop.Schedule(CONFIG.num_collects, 1, CONFIG.steps_per_collect, 0, 64)
    keys, eval_key = loop.keys_for_seeds(0, 2)
    loop.run_stage(stage_dir, "test", ppo, ENV, PointReach(num_envs=4), schedule, META, keys,
                   eval_key)


def _steps(stage_dir: pathlib.Path) -> dict[int, set[str]]:
    folder = stage_dir / "checkpoints"
    return {int(p.name): {item.name for item in p.iterdir() if item.is_dir()}
            for p in folder.iterdir() if p.name.isdigit()}


def test_packed_run_keeps_the_latest_checkpoints_and_finished_stages_policies(
        tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    run_dir = runs / "study" / "hopper-tcrl-seed0x2-1"
    _stage(run_dir / "source")  # finished: its summary.json is written
    _stage(run_dir / "tcrl")
    (run_dir / "tcrl" / "summary.json").unlink()  # as if stopped after its last checkpoint
    (run_dir / "config.json").write_text(json.dumps({"env": {"name": "hopper"}}))
    # The last checkpoint is written before the final evaluation: it keeps that row.
    unlogged = {checkpoint.UNLOGGED, checkpoint.UNLOGGED_POLICIES}
    assert _steps(run_dir / "source") == {192: {"state", "policy"},
                                          256: {"state", "policy", *unlogged}}
    ppo = PPO(CONFIG, 2, 1, ENV.num_envs)
    policy_before = checkpoint.load_policy(run_dir / "source", ppo.policy_template())
    template = jax.eval_shape(lambda k: loop.init_seeds(ppo, ENV, k), loop.keys_for_seeds(0, 2)[0])
    state_before = checkpoint.Checkpoints(run_dir / "tcrl", META).restore(template)

    # A save a kill left unfinished: orbax's temporary folder is not packed.
    unfinished_save = run_dir / "tcrl" / "checkpoints" / "320.orbax-checkpoint-tmp-1"
    unfinished_save.mkdir()
    (unfinished_save / "big").write_bytes(b"x" * 100)

    monkeypatch.setattr(pipeline_run, "PART_BYTES", 4096)
    out = tmp_path / "out"
    out.mkdir()
    stale = out / "study.tgz.part40"  # an earlier call's part: not taken for this one
    stale.write_bytes(b"old")
    parts = pipeline_run.pack(run_dir, out / "study.tgz")
    assert len(parts) > 1 and all(p.stat().st_size <= 4096 for p in parts)
    assert not (out / "study.tgz").exists() and not stale.exists()
    assert pipeline_run.archive_files(out / "study.tgz") == parts
    # Packing again where the last call's archive lies (parts, then one file) replaces it.
    monkeypatch.setattr(pipeline_run, "PART_BYTES", 2**30)
    for _ in range(2):
        assert pipeline_run.pack(run_dir, out / "study.tgz") == [out / "study.tgz"]
        assert sorted(out.iterdir()) == [out / "study.tgz"]
    monkeypatch.setattr(pipeline_run, "PART_BYTES", 4096)
    parts = pipeline_run.pack(run_dir, out / "study.tgz")
    assert sorted(out.iterdir()) == parts
    # --tar-dir need not exist yet (a local run; a device call's $OUT does).
    monkeypatch.setattr(pipeline_run, "PART_BYTES", 2**30)
    assert pipeline_run.pack(run_dir, tmp_path / "new" / "study.tgz") == [
        tmp_path / "new" / "study.tgz"]

    shutil.rmtree(runs)  # the next device call starts bare
    monkeypatch.setattr(pipeline_run, "RUNS", runs)
    pipeline_run.unpack("study", out / "study.tgz")
    assert pipeline_run.run_folder("study") == run_dir
    assert sorted(p.name for p in runs.iterdir()) == ["study"]  # no half-unpacked folder
    assert not unfinished_save.exists()
    assert _steps(run_dir / "source") == {256: {"policy"}}
    # An unfinished stage resumes from its latest checkpoint whole.
    assert _steps(run_dir / "tcrl") == {256: {"state", "policy", *unlogged}}
    assert (run_dir / "source" / "summary.json").exists()
    assert (run_dir / "source" / "metrics.csv").exists()
    policy_after = checkpoint.load_policy(run_dir / "source", ppo.policy_template())
    state_after = checkpoint.Checkpoints(run_dir / "tcrl", META).restore(template)
    for before, after in ((policy_before, policy_after), (state_before, state_after)):
        for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after)):
            if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
                a, b = jax.random.key_data(a), jax.random.key_data(b)
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    # A warm machine kept the folder: the carried archive is not unpacked over it.
    (run_dir / "tcrl" / "kept.txt").write_text("newer")
    pipeline_run.unpack("study", out / "study.tgz")
    assert (run_dir / "tcrl" / "kept.txt").exists()


def _invoked(run_dir: pathlib.Path, *dates: str) -> None:
    (run_dir / "provenance.json").write_text(json.dumps([{"date": d} for d in dates]))


def test_a_folder_left_behind_by_the_archive_is_replaced_and_one_advanced_apart_refused(
        tmp_path, monkeypatch):
    """Which of a run folder already here and a carried archive of it is unpacked goes by
    their invocations (provenance.json): the one that extends the other."""
    runs = tmp_path / "runs"
    monkeypatch.setattr(pipeline_run, "RUNS", runs)
    run_dir = runs / "study" / "hopper-tcrl-seed0x2-1"
    (run_dir / "tcrl").mkdir(parents=True)
    (run_dir / "config.json").write_text("{}")
    (run_dir / "tcrl" / "state.txt").write_text("advanced on the device")
    _invoked(run_dir, "first", "device call")
    pipeline_run.pack(run_dir, tmp_path / "study.tgz")

    # This machine's folder from before the device call: replaced by the archive's.
    (run_dir / "tcrl" / "state.txt").write_text("stale")
    _invoked(run_dir, "first")
    pipeline_run.unpack("study", tmp_path / "study.tgz")
    assert (run_dir / "tcrl" / "state.txt").read_text() == "advanced on the device"
    assert sorted(p.name for p in runs.iterdir()) == ["study"]

    # Advanced here since (e.g. its numbers collected): kept.
    _invoked(run_dir, "first", "device call", "collected here")
    (run_dir / "tcrl" / "state.txt").write_text("ahead")
    pipeline_run.unpack("study", tmp_path / "study.tgz")
    assert (run_dir / "tcrl" / "state.txt").read_text() == "ahead"

    # Resumed here from the state before the device call: neither holds the other's work.
    _invoked(run_dir, "first", "resumed here")
    with pytest.raises(SystemExit, match="advanced apart .*resumed here.*device call"):
        pipeline_run.unpack("study", tmp_path / "study.tgz")
    assert (run_dir / "tcrl" / "state.txt").read_text() == "ahead"
    assert sorted(p.name for p in runs.iterdir()) == ["study"]


def test_a_repeated_first_command_resumes_and_other_settings_are_refused(tmp_path):
    run_dir = tmp_path / "hopper-tcrl-seed0x3-1"
    run_dir.mkdir()
    from tcrl_jax import config as config_lib

    saved = config_lib.parse_overrides(["env=hopper", "preset=fast", "checkpoint_env_state=false"])
    (run_dir / "config.json").write_text(json.dumps(config_lib.to_dict(saved)))
    pipeline_run.check_saved_overrides(run_dir, "hopper",
                                       ["preset=fast", "checkpoint_env_state=false"])
    with pytest.raises(SystemExit, match="seeds=2"):
        pipeline_run.check_saved_overrides(run_dir, "hopper", ["preset=fast", "seeds=2"])


def test_stages_shared_with_a_reference_run_are_carried_by_that_run_alone(
        tmp_path, monkeypatch):
    """A study variant's copied stages stay out of its archive and come back from the
    reference run's folder; without that folder here, nothing is unpacked."""
    runs = tmp_path / "runs"
    monkeypatch.setattr(pipeline_run, "RUNS", runs)
    reference = runs / "reference" / "hopper-tcrl-seed0x2-1"
    variant = runs / "variant" / "hopper-tcrl-seed0x2-2"
    for run_dir in (reference, variant):
        (run_dir / "tcrl").mkdir(parents=True)
        (run_dir / "tcrl" / "summary.json").write_text(json.dumps({"run": run_dir.name}))
        (run_dir / "config.json").write_text("{}")
    (reference / "source").mkdir()
    (reference / "source" / "summary.json").write_text('{"source": 1}')
    pipeline_run.copy_stages(reference, variant, ["source"])
    # Recorded where another machine keeps its runs: found here by the run's name.
    (variant / pipeline_run.SHARED).write_text(json.dumps(
        {"from": f"/elsewhere/runs/reference/{reference.name}", "stages": ["source"]}))
    assert pipeline_run.shared_from(variant) == (reference, ["source"])
    assert pipeline_run.shared_from(reference) == (reference, [])
    out = tmp_path / "out"
    out.mkdir()
    pipeline_run.pack(variant, out / "variant.tgz")
    import tarfile

    with tarfile.open(out / "variant.tgz") as packed:
        names = packed.getnames()
    assert f"{variant.name}/tcrl/summary.json" in names
    assert not any("/source" in name for name in names)

    # A kill mid-copy left a partial stage: not packed; the next call copies it whole.
    shutil.rmtree(variant / "source")
    (variant / "source.copying").mkdir()
    pipeline_run.pack(variant, out / "variant.tgz")
    with tarfile.open(out / "variant.tgz") as packed:
        assert not any("copying" in name for name in packed.getnames())
    pipeline_run.complete_shared(variant)
    assert json.loads((variant / "source" / "summary.json").read_text()) == {"source": 1}
    assert not (variant / "source.copying").exists()

    shutil.rmtree(runs / "variant")
    shutil.rmtree(runs / "reference")
    with pytest.raises(SystemExit, match="shares stages \\['source'\\] with .*unpack that run"):
        pipeline_run.unpack("variant", out / "variant.tgz")
    assert not (runs / "variant").exists() and list(runs.iterdir()) == []
    (reference / "source").mkdir(parents=True)  # unfinished: no summary.json yet
    with pytest.raises(SystemExit, match="has not finished them here"):
        pipeline_run.unpack("variant", out / "variant.tgz")
    (reference / "source" / "summary.json").write_text('{"source": 1}')
    pipeline_run.unpack("variant", out / "variant.tgz")
    assert json.loads((variant / "source" / "summary.json").read_text()) == {"source": 1}
    assert json.loads((variant / "tcrl" / "summary.json").read_text()) == {"run": variant.name}
    # Its numbers are collected without the stages the reference run's results hold.
    monkeypatch.setattr(pipeline_run, "RESULTS", tmp_path / "results")
    collected = pipeline_run.collect(variant, "variant")
    assert sorted(str(p.relative_to(collected)) for p in collected.rglob("*.json")) == [
        "config.json", pipeline_run.SHARED, "tcrl/summary.json"]


def test_advance_until_a_stage_runs_each_unfinished_stage_up_to_it_in_turn(
        tmp_path, monkeypatch):
    from tcrl_jax import config as config_lib
    from tcrl_jax import pipeline

    monkeypatch.setattr(pipeline_run, "RUNS", tmp_path / "runs")
    monkeypatch.setattr(pipeline_run, "RESULTS", tmp_path / "results")
    with pytest.raises(SystemExit, match="holds no run: --until tcrl advances a started run"):
        pipeline_run.advance("variant", "hopper", [], 60, until="tcrl")
    config = config_lib.parse_overrides(
        ["env=hopper", "preset=smoke", f"run_root={tmp_path / 'runs' / 'variant'}"])
    run_dir = pipeline.run_dir_for(config)
    for stage in ("source", "authorized"):  # as copied from a reference run
        (run_dir / stage).mkdir()
        (run_dir / stage / "summary.json").write_text("{}")
    (run_dir / "randomization").mkdir()
    (run_dir / "randomization" / "domains.json").write_text('{"complete": true}')
    with pytest.raises(SystemExit, match="'nonsense' is not a stage of"):
        pipeline_run.pending_stages(run_dir, "nonsense")
    assert pipeline_run.pending_stages(run_dir, "transfer") == ["tcrl", "transfer"]

    calls = []

    def train(command, budget_s, notice_s, fail_at=""):
        calls.append(command)
        stage = command[-1].removeprefix("stage=")
        if stage == fail_at:
            return False
        (run_dir / stage).mkdir()
        (run_dir / stage / "summary.json").write_text("{}")
        return True

    monkeypatch.setattr(pipeline_run, "_train", lambda c, b, n: train(c, b, n, fail_at="transfer"))
    assert not pipeline_run.advance("variant", "hopper", [], 60, until="transfer")
    assert calls == [[f"resume={run_dir}", "stage=tcrl"], [f"resume={run_dir}", "stage=transfer"]]
    monkeypatch.setattr(pipeline_run, "_train", train)
    calls.clear()
    assert pipeline_run.advance("variant", "hopper", [], 60, until="transfer")
    assert calls == [[f"resume={run_dir}", "stage=transfer"]]
    assert (tmp_path / "results" / "variant" / "transfer" / "summary.json").exists()
    calls.clear()
    assert pipeline_run.advance("variant", "hopper", [], 60, until="tcrl")  # nothing to run
    assert calls == []
    # Without `until` a run is finished at its configuration's last stage: algo=ppo's
    # source stage (learning.py's runs), algo=tcrl's report.
    monkeypatch.setattr(pipeline_run, "_train", lambda command, budget_s, notice_s: True)
    assert not pipeline_run.advance("variant", "hopper", [], 60)
    ppo = config_lib.parse_overrides(
        ["env=hopper", "preset=smoke", "algo=ppo", f"run_root={tmp_path / 'runs' / 'ppo'}"])
    ppo_dir = pipeline.run_dir_for(ppo)
    assert pipeline_run.pending_stages(ppo_dir) == ["source"]
    (ppo_dir / "source").mkdir()
    (ppo_dir / "source" / "summary.json").write_text("{}")
    assert pipeline_run.advance("ppo", "hopper", ["algo=ppo"], 60)


@pytest.mark.parametrize("child, how, status", [
    ("pass", "finished", 0),
    # A run that checkpoints on SIGTERM and exits as tcrl_jax.train does.
    ("signal.signal(signal.SIGTERM, lambda *a: sys.exit(143)); time.sleep(30)",
     "asked to stop", 143),
    ("signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(30)", "killed", -9),
])
def test_a_run_is_asked_to_stop_before_its_budget_and_killed_at_its_end(child, how, status):
    started = time.monotonic()
    argv = [sys.executable, "-c", f"import signal, sys, time; {child}"]
    assert pipeline_run.run_within(argv, budget_s=4, notice_s=2) == (how, status)
    assert time.monotonic() - started < 10


def test_a_sigterm_to_the_parent_reaches_the_run_and_stops_the_parent(tmp_path):
    stopped, ready = tmp_path / "stopped", tmp_path / "ready"
    child = ("import pathlib, signal, sys, time\n"
             "def stop(*_):\n"
             "    pathlib.Path(sys.argv[1]).write_text('checkpointed'); sys.exit(143)\n"
             "signal.signal(signal.SIGTERM, stop)\n"
             "pathlib.Path(sys.argv[2]).write_text('ready'); time.sleep(60)\n")
    parent = ("import sys; sys.path.insert(0, 'experiments'); import pipeline_run\n"
              f"pipeline_run.run_within([sys.executable, '-c', {child!r}, {str(stopped)!r}, "
              f"{str(ready)!r}], budget_s=120)\n"
              "print('went on to the next run')\n")
    root = pathlib.Path(pipeline_run.__file__).resolve().parent.parent
    # Its own session: the signal goes to the parent alone, as `kill <pid>` sends it.
    process = subprocess.Popen([sys.executable, "-c", parent], cwd=root, text=True,
                               stdout=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + 60
    while not ready.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    process.send_signal(signal.SIGTERM)
    out, _ = process.communicate(timeout=30)
    assert process.returncode == 128 + signal.SIGTERM
    assert stopped.read_text() == "checkpointed"
    assert "passed on to the run, which ended with status 143" in out
    assert "went on" not in out


def test_the_stop_notice_reaches_each_train_call_and_must_be_positive(monkeypatch, tmp_path):
    notices = []
    monkeypatch.setattr(pipeline_run, "RUNS", tmp_path / "runs")
    monkeypatch.setattr(pipeline_run, "run_within",
                        lambda argv, budget_s, notice_s: notices.append(notice_s) or ("killed", -9))
    assert not pipeline_run.advance("fresh", "hopper", [], 600, notice_s=150)
    assert not pipeline_run.advance("fresh", "hopper", [], 600)
    assert notices == [150, pipeline_run.STOP_NOTICE_S]
    parser = argparse.ArgumentParser()
    pipeline_run.add_stop_notice(parser)
    assert parser.parse_args(["--stop-notice-s", "120"]).stop_notice_s == 120
    for bad in ("0", "-5"):
        with pytest.raises(SystemExit):
            parser.parse_args(["--stop-notice-s", bad])


@pytest.mark.parametrize("how, status, finished", [
    ("finished", 0, True), ("finished", 2, False),
    # The stop request came as its last stage ended: train exits 0, nothing to resume.
    ("asked to stop", 0, True),
    ("asked to stop", 143, False), ("killed", -9, False),
])
def test_a_train_that_ends_its_stages_after_the_stop_request_counts_as_finished(
        monkeypatch, capsys, how, status, finished):
    monkeypatch.setattr(pipeline_run, "run_within",
                        lambda argv, budget_s, notice_s: (how, status))
    assert pipeline_run._train(["env=hopper"], 60) is finished
    assert ("run again" in capsys.readouterr().out) is (how != "finished" and not finished)
