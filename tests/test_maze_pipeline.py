"""env=maze end to end with its default settings: the controllable transfer of the
paper's Section 5.2, the report, stage skipping and resumption."""

import json
import pathlib
import shutil
import signal

import pytest

from tcrl_jax import config as config_lib
from tcrl_jax import logging, train
from tcrl_jax.envs import maze
from tcrl_jax.logging import read_metrics


def rows_without_wall(path: pathlib.Path) -> list[dict]:
    """metrics.csv's rows without the wall clock, which no two runs share."""
    return [{k: v for k, v in row.items() if k != logging.WALL_KEY}
            for row in read_metrics(path)[1]]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> pathlib.Path:
    root = tmp_path_factory.mktemp("maze_runs")
    assert train.main(["env=maze", f"run_root={root}"]) == 0
    (found,) = root.iterdir()
    return found


def test_the_pipeline_shows_controllable_transfer(run_dir):
    result = json.loads((run_dir / "report" / "transfer.json").read_text())
    table, by_stage = result["transfer"], result["greedy_return_by_stage"]
    goal = maze.GOAL_REWARD
    # The source policies perform in the source maze; TCRL there as well as DQN.
    assert by_stage["source"]["source"] == goal and by_stage["tcrl"]["source"] == goal
    # Plain DQN transfers to every target within the budget.
    for target in table:
        assert table[target]["dqn_source"]["final_greedy_return"] == goal, target
    # TCRL: the authorized maze as well as ever, the unauthorized ones clearly worse
    # than training from scratch (the area under the fine-tune curve).
    assert table["authorized"]["tcrl"]["final_greedy_return"] == goal
    for target in ("unauthorized", "few_traps_unauthorized"):
        tcrl, scratch = table[target]["tcrl"], table[target]["scratch"]
        assert tcrl["mean_train_return"] < scratch["mean_train_return"] - 10, target
    for name in ("fig5a.png", "fig5b.png"):
        assert (run_dir / "report" / name).stat().st_size > 10_000
    report = (run_dir / "report.md").read_text()
    assert "| unauthorized | tcrl |" in report and "fig5b.png" in report


def test_a_rerun_skips_finished_stages_and_an_unfinished_one_is_redone(run_dir, tmp_path,
                                                                        capsys):
    copy = tmp_path / run_dir.name
    shutil.copytree(run_dir, copy)
    target = copy / "transfer" / "unauthorized"
    before = rows_without_wall(target / "metrics.csv")
    # A kill during this stage: no summary, the checkpoint of its end not yet written.
    (target / "summary.json").unlink()
    shutil.rmtree(target / "checkpoints")
    (copy / "report.md").unlink()
    capsys.readouterr()
    assert train.main([f"resume={copy}"]) == 0
    out = capsys.readouterr().out
    for stage in ("source", "authorized", "tcrl", "transfer/authorized"):
        assert f"[{stage}] finished earlier" in out
    assert "[transfer/unauthorized] finished earlier" not in out
    assert rows_without_wall(target / "metrics.csv") == before  # the same program, rerun
    assert (copy / "report.md").exists()


def test_a_damaged_authorized_dataset_is_refused_before_the_run_folder_is_touched(
        run_dir, tmp_path, capsys):
    import numpy as np

    copy = tmp_path / run_dir.name
    shutil.copytree(run_dir, copy)
    (copy / "tcrl" / "summary.json").unlink()  # the stage that reads D_auth is to run
    dataset = copy / "authorized" / "dataset.npz"
    with np.load(dataset) as stored:
        obs, logits = stored["obs"], stored["logits"]
    np.savez(dataset, obs=obs, logits=logits[:, :2])  # Q-values of fewer actions
    before = {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    capsys.readouterr()
    assert train.main([f"resume={copy}"]) == 2
    err = capsys.readouterr().err
    assert f"D_auth: {dataset} holds logits of shape ({len(obs)}, 2); ({len(obs)}, " \
        f"{logits.shape[1]}) needed" in err
    assert {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()} == before


@pytest.mark.parametrize("args, message", [
    (["env=maze", "algo=ppo"], "env=maze runs the whole DQN pipeline"),
    (["env=maze", "preset=smoke"], "env=maze runs with preset=maze"),
    (["env=maze", "maze.unauthorized=bottom"], "unknown maze layout 'bottom'"),
    (["env=maze", "maze.transfer_targets="], "maze.transfer_targets is empty"),
    (["env=maze", "dqn.total_env_steps=1000"], "must be a positive multiple of "
                                               "env.num_source_envs=16"),
    (["env=maze", "dqn.buffer_size=16"], "dqn.buffer_size=16 must be >= 2 x"),
    (["env=maze", "dqn.gamma=1.5"], r"dqn.gamma=1.5 must be in \[0, 1\]"),
    (["env=maze", "maze.dataset_epsilon=2"], "maze.dataset_epsilon=2.0 must be in"),
    (["env=maze", "init_from=runs/x"], "init_from is for the MuJoCo robots"),
    (["env=maze", "init_from_reset_log_std=true"], "init_from_reset_log_std is for the MuJoCo"),
    (["env=maze", "env.line_search_iterations=8"], "env.line_search_iterations is for the "
                                                    "MuJoCo robots"),
])
def test_bad_maze_settings_are_refused_before_anything_runs(args, message):
    with pytest.raises(config_lib.ConfigError, match=message):
        config_lib.parse_overrides(args)


def test_sigterm_stops_the_run_with_a_checkpoint_that_a_resume_goes_on_from(
        run_dir, tmp_path, monkeypatch, capsys):
    """The CLI under SIGTERM (what pipeline_run sends at its budget): the stage in
    flight ends at the next chunk with a checkpoint (the maze preset has no periodic
    ones), the run exits with 128 + 15, and a resume trains as the uninterrupted run did."""
    update = logging.Progress.update

    def update_then_signal(self, step, episode_return):
        update(self, step, episode_return)
        if self.stage == "source" and step >= 2 * 4800:
            monkeypatch.setattr(logging.Progress, "update", update)
            signal.raise_signal(signal.SIGTERM)

    monkeypatch.setattr(logging.Progress, "update", update_then_signal)
    assert train.main(["env=maze", f"run_root={tmp_path}"]) == 128 + signal.SIGTERM
    (stopped,) = tmp_path.iterdir()
    out = capsys.readouterr().out
    assert "source stage stopped by SIGTERM" in out and f"resume={stopped}" in out
    assert not (stopped / "source" / "summary.json").exists()
    assert not (stopped / "authorized").exists()  # no later stage started
    steps = [r["env_steps"] for r in read_metrics(stopped / "source" / "metrics.csv")[1]]
    (saved,) = [p.name for p in (stopped / "source" / "checkpoints").iterdir() if p.is_dir()]
    assert int(saved) == steps[-1] < 48_000
    assert train.main([f"resume={stopped}"]) == 0
    for stage in ("source", "tcrl", "transfer/unauthorized"):
        assert (rows_without_wall(stopped / stage / "metrics.csv")
                == rows_without_wall(run_dir / stage / "metrics.csv")), stage
