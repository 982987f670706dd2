"""The training loop: checkpoints, stop/resume equality, seeds, evaluation, fine-tune start."""

import csv
import dataclasses
import json
import signal
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from point_reach import PointReach
from tcrl_jax import checkpoint, evaluation, logging, loop, stopping
from tcrl_jax.envs import maze
from tcrl_jax.agents.ppo import PPO, PPOConfig

CONFIG = PPOConfig(total_env_steps=8 * 64, steps_per_collect=64, minibatch_size=32, epochs=2,
                   hidden=(16, 16))
ENV = PointReach(num_envs=8)
EVAL_ENV = PointReach(num_envs=4)


def meta(num_seeds=1, hidden=(16, 16), robot="point"):
    return checkpoint.CheckpointMeta(robot, 2, 1, hidden, num_seeds, "ppo")


def run(stage_dir, num_seeds=1, seed=0, policy=None, eval_every=128, env_state=True,
        alongside=False, checkpoint_every=128, collects_per_call=2):
    ppo = PPO(CONFIG, 2, 1, ENV.num_envs)
    schedule = loop.Schedule(CONFIG.num_collects, collects_per_call, CONFIG.steps_per_collect,
                             eval_every, checkpoint_every, env_state, alongside)
    keys, eval_key = loop.keys_for_seeds(seed, num_seeds)
    return loop.run_stage(stage_dir, "test", ppo, ENV, EVAL_ENV, schedule, meta(num_seeds),
                          keys, eval_key, policy)


def read_rows(stage_dir):
    """metrics.csv's rows without the wall clock, which no two runs share."""
    return [{k: v for k, v in row.items() if k != logging.WALL_KEY}
            for row in read_walled_rows(stage_dir)]


def read_walled_rows(stage_dir):
    """metrics.csv's rows; none before the logger wrote one."""
    if not (stage_dir / "metrics.csv").exists():
        return []
    with (stage_dir / "metrics.csv").open() as handle:
        return list(csv.DictReader(handle))


def run_killed_at_log(monkeypatch, kill_at: int, stage_dir, runner=None, **kwargs) -> None:
    """`runner` (`run`), killed (a KeyboardInterrupt) as it logs its `kill_at`-th row."""
    original_log = logging.MetricsLogger.log
    calls = {"n": 0}

    def crash(self, step, rows):
        calls["n"] += 1
        if calls["n"] == kill_at:
            raise KeyboardInterrupt("simulated kill")
        original_log(self, step, rows)

    monkeypatch.setattr(logging.MetricsLogger, "log", crash)
    with pytest.raises(KeyboardInterrupt):
        (runner or run)(stage_dir, **kwargs)
    monkeypatch.setattr(logging.MetricsLogger, "log", original_log)


def run_tcrl(stage_dir):
    """TCRL on PointReach (its first 4 envs "source", the others "unauthorized") with a
    fixed D_auth, checkpointed every 128 steps."""
    from tcrl_jax.tcrl.trainer import TCRL, TCRLConfig, authorized_data

    config = dataclasses.replace(CONFIG, minibatch_size=8, epochs=1)
    trainer = TCRL(config, TCRLConfig(), 2, 1, 4, 4, authorized_size=16)
    authorized = authorized_data(trainer.actor, trainer.init_policy(jax.random.key(5)),
                                 jax.random.normal(jax.random.key(6), (16, 2)), trainer.normalize)
    schedule = loop.Schedule(config.num_collects, 2, config.steps_per_collect, 256, 128)
    keys, eval_key = loop.keys_for_seeds(0, 1)
    summary = loop.run_stage(stage_dir, "tcrl", trainer, ENV, EVAL_ENV, schedule,
                             checkpoint.CheckpointMeta("point", 2, 1, (16, 16), 1, "tcrl"),
                             keys, eval_key,
                             fixed={"authorized": loop.broadcast_seeds(authorized, 1)})
    return summary, jax.eval_shape(lambda k: loop.init_seeds(trainer, ENV, k), keys)


def test_checkpoint_round_trip_restores_every_leaf(tmp_path):
    ppo = PPO(CONFIG, 2, 1, ENV.num_envs)
    keys, _ = loop.keys_for_seeds(3, 2)
    state = loop.init_seeds(ppo, ENV, keys)
    state, _ = loop.train_chunk(ppo, ENV, state, 1)
    ckpts = checkpoint.Checkpoints(tmp_path, meta(2))
    ckpts.save(64, state)
    ckpts.close()
    # A save cut short by a kill leaves orbax's temporary folder: gone once reopened.
    cut_short = ckpts.directory / f"128{checkpoint.TMP_SUFFIX}"
    cut_short.mkdir()
    ckpts = checkpoint.Checkpoints(tmp_path, meta(2))
    assert not cut_short.exists() and ckpts.latest_step() == 64
    template = jax.eval_shape(lambda k: loop.init_seeds(ppo, ENV, k), keys)
    restored = ckpts.restore(template)
    ckpts.close()
    assert jax.tree.structure(restored) == jax.tree.structure(state)
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(state)):
        if jax.dtypes.issubdtype(b.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_stopped_and_resumed_run_equals_an_uninterrupted_one(tmp_path, monkeypatch):
    through = run(tmp_path / "through")
    # After the checkpoint at 256 steps, before the one at 384.
    run_killed_at_log(monkeypatch, 3, tmp_path / "stopped")
    stopped = tmp_path / "stopped"
    assert not (stopped / loop.SUMMARY).exists()
    assert [int(r["env_steps"]) for r in read_rows(stopped)] == [128, 256]
    walls_before = [float(r[logging.WALL_KEY]) for r in read_walled_rows(stopped)]
    resumed = run(stopped)
    assert read_rows(stopped) == read_rows(tmp_path / "through")
    # The training time goes on from the last kept row, not from zero.
    walls = [float(r[logging.WALL_KEY]) for r in read_walled_rows(stopped)]
    assert walls[:2] == walls_before and walls_before[0] > 0
    assert all(b > a for a, b in zip(walls, walls[1:]))
    # The summary's time counts both processes, to the final evaluation's end.
    assert resumed[logging.WALL_KEY] >= walls[-1]
    assert resumed[logging.WALL_KEY] > resumed["wall_s_this_process"] + walls_before[-1] - 0.1
    for key in ("final_eval_return_deterministic", "best_eval_return_stochastic",
                "final_train_episode_return", "evaluations"):
        assert resumed[key] == through[key]
    # A finished stage is skipped, not retrained.
    assert run(stopped) == json.loads((stopped / loop.SUMMARY).read_text())


@pytest.mark.parametrize("alongside, logged", [(False, [128, 256]), (True, [])])
def test_a_signal_stops_the_stage_with_a_checkpoint_of_the_step_it_reached(
        tmp_path, monkeypatch, alongside, logged):
    """Without waiting for evaluations in flight (alongside, 128's comes in at 384):
    the checkpoint keeps their rows, which the resume logs."""
    # Checkpoints only at the end: the stop's checkpoint is the only one before it.
    through = run(tmp_path / "through", alongside=alongside, checkpoint_every=0)
    original_update = logging.Progress.update

    def update_then_signal(self, step, episode_return):
        original_update(self, step, episode_return)
        if step == 256:  # as the chunk that reached 256 steps ends
            signal.raise_signal(signal.SIGTERM)

    monkeypatch.setattr(logging.Progress, "update", update_then_signal)
    stopped = tmp_path / "stopped"
    with stopping.requests(), pytest.raises(stopping.Stopped) as stop:
        run(stopped, alongside=alongside, checkpoint_every=0)
    monkeypatch.setattr(logging.Progress, "update", original_update)
    assert (stop.value.env_steps, stop.value.signum) == (256, signal.SIGTERM)
    assert checkpoint.Checkpoints(stopped, meta()).latest_step() == 256
    assert not (stopped / loop.SUMMARY).exists()
    assert [int(r["env_steps"]) for r in read_rows(stopped)] == logged
    resumed = run(stopped, alongside=alongside, checkpoint_every=0)
    assert read_rows(stopped) == read_rows(tmp_path / "through")
    assert resumed["evaluations"] == through["evaluations"]


def test_signal_handlers_ask_once_then_act_and_are_restored_after(monkeypatch):
    before = signal.getsignal(signal.SIGINT)
    with stopping.requests():
        assert stopping.asked() == 0
        signal.raise_signal(signal.SIGINT)
        assert stopping.asked() == signal.SIGINT
        # The same request delivered twice (to the group and forwarded by a parent):
        # still one request to stop after the chunk.
        signal.raise_signal(signal.SIGINT)
        assert stopping.asked() == signal.SIGINT
        monkeypatch.setattr(stopping, "REPEAT_S", 0.0)
        with pytest.raises(KeyboardInterrupt):  # a later Ctrl-C interrupts at once
            signal.raise_signal(signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is before
    assert stopping.asked() == 0


def test_a_second_sigterm_after_the_repeat_window_terminates_at_once():
    program = ("import signal, time; from tcrl_jax import stopping\n"
               "with stopping.requests():\n"
               "    signal.raise_signal(signal.SIGTERM); signal.raise_signal(signal.SIGTERM)\n"
               "    assert stopping.asked() == signal.SIGTERM\n"
               "    print('a repeat at once: one request', flush=True)\n"
               "    time.sleep(stopping.REPEAT_S + 0.1); signal.raise_signal(signal.SIGTERM)\n"
               "    print('not terminated')\n")
    ran = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True,
                         timeout=60)
    assert ran.returncode == -signal.SIGTERM, ran.stderr
    assert "a repeat at once: one request" in ran.stdout
    assert "not terminated" not in ran.stdout
    assert ran.stderr.count("stopping after the chunk in flight") == 1


@pytest.mark.parametrize("signal_in, stops_after", [("authorized", "authorized"),
                                                   ("tcrl", None), (None, None)])
def test_a_signal_no_loop_saw_stops_the_run_once_its_stage_finished(tmp_path, signal_in,
                                                                     stops_after):
    """A signal within a stage that never asks (D_auth's collection, the report) ends
    the run at the stage boundary with a stop, unless no stage remains."""
    from types import SimpleNamespace

    from tcrl_jax import train

    ran = []

    def stage(name):
        def run_stage(config, run_dir):
            ran.append(name)
            if name == signal_in:
                signal.raise_signal(signal.SIGTERM)
            return {}
        return name, run_stage

    stages = [stage("authorized"), stage("tcrl")]
    with stopping.requests():
        if stops_after is None:
            train.run_stages(SimpleNamespace(stage=""), tmp_path, stages)
        else:
            with pytest.raises(stopping.Stopped, match="SIGTERM after the authorized stage"
                               ) as stop:
                train.run_stages(SimpleNamespace(stage=""), tmp_path, stages)
            assert (stop.value.stage, stop.value.env_steps) == ("authorized", None)
    assert ran == ["authorized", "tcrl"][: 1 if stops_after else 2]


def test_each_stage_done_line_gives_this_processs_time_in_it(tmp_path, monkeypatch, capsys):
    """The time a stage took here, its setup included: a device call's minutes outside
    metrics.csv's wall_s read off its log."""
    from types import SimpleNamespace

    from tcrl_jax import train

    clock = iter([10.0, 12.5, 20.0, 83.0])  # each stage's start and end
    monkeypatch.setattr(train, "time", SimpleNamespace(perf_counter=lambda: next(clock)))
    final = {"mean": 1.0, "std": 0.0}
    stages = [("randomization", lambda config, run_dir: {}),
              ("tcrl", lambda config, run_dir: {"env_steps": 4096, "num_seeds": 2,
                                                "final_eval_return_deterministic": final})]
    train.run_stages(SimpleNamespace(stage=""), tmp_path, stages)
    assert capsys.readouterr().out.splitlines() == [
        "# randomization stage done (2.5 s here)",
        "# tcrl stage done (63.0 s here): 4,096 env steps, final deterministic evaluation "
        "return 1.00 ± 0.00 over 2 seed(s)"]


def test_fixed_fields_stay_out_of_checkpoints_and_a_resume_sets_them_again(
        tmp_path, monkeypatch):
    through, template = run_tcrl(tmp_path / "through")
    run_killed_at_log(monkeypatch, 3, tmp_path / "stopped", runner=run_tcrl)
    recorded = json.loads((tmp_path / "stopped" / "checkpoints" / checkpoint.META).read_text())
    assert len(recorded["shapes"]["state"]) == len(jax.tree.leaves(
        template.replace(authorized=None))) < len(jax.tree.leaves(template))
    resumed, _ = run_tcrl(tmp_path / "stopped")
    # Every logged term after the resume (the KL term reads D_auth) as without the stop.
    assert read_rows(tmp_path / "stopped") == read_rows(tmp_path / "through")
    assert resumed["evaluations"] == through["evaluations"]


def test_checkpoints_without_environments_resume_from_fresh_episodes(tmp_path, monkeypatch):
    """checkpoint_env_state=false: the environments' state is not saved; a resumed stage
    restarts them from a reset keyed by the checkpoint's step and trains to the end."""
    run_killed_at_log(monkeypatch, 3, tmp_path / "small", env_state=False)
    with_envs = run(tmp_path / "whole")
    saved = json.loads((tmp_path / "small" / "checkpoints" / "meta.json").read_text())
    whole = json.loads((tmp_path / "whole" / "checkpoints" / "meta.json").read_text())
    state_leaves = len(jax.tree.leaves(loop.init_seeds(PPO(CONFIG, 2, 1, ENV.num_envs), ENV,
                                                       loop.keys_for_seeds(0, 1)[0]).env_state))
    assert len(whole["shapes"]["state"]) - len(saved["shapes"]["state"]) == state_leaves
    assert saved["shapes"]["policy"] == whole["shapes"]["policy"]

    reset_at = {}
    original_init = loop.init_seeds

    def recording_init(trainer, env, keys, policy=None, batching=None):
        reset_at["keys"] = keys
        return original_init(trainer, env, keys, policy, batching)

    monkeypatch.setattr(loop, "init_seeds", recording_init)
    resumed = run(tmp_path / "small", env_state=False)
    step_keys = jax.vmap(jax.random.fold_in, (0, None))(loop.keys_for_seeds(0, 1)[0], 256)
    np.testing.assert_array_equal(jax.random.key_data(reset_at["keys"]),
                                  jax.random.key_data(step_keys))
    rows = read_rows(tmp_path / "small")
    assert [int(r["env_steps"]) for r in rows] == [128, 256, 384, 512]
    assert rows[:2] == read_rows(tmp_path / "whole")[:2]  # before the kill: the same run
    assert resumed["env_steps"] == with_envs["env_steps"] == 512


def test_fresh_episodes_replace_the_environments_and_their_running_returns_only():
    ppo = PPO(CONFIG, 2, 1, ENV.num_envs)
    trained, _ = loop.train_chunk(ppo, ENV, loop.init_seeds(ppo, ENV, loop.keys_for_seeds(0, 1)[0]),
                                  2)
    fresh = loop.init_seeds(ppo, ENV, loop.keys_for_seeds(9, 1)[0])
    assert float(jnp.abs(trained.reward_scaler.returns).max()) > 0
    combined = trained.with_episodes_of(fresh)
    for name in ("env_state", "reward_scaler.returns"):
        pick = lambda s: s.env_state if name == "env_state" else s.reward_scaler.returns
        for a, b in zip(jax.tree.leaves(pick(combined)), jax.tree.leaves(pick(fresh))):
            np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves((combined.params, combined.opt_state, combined.obs_stats,
                                     combined.reward_scaler.stats, combined.collects)),
                    jax.tree.leaves((trained.params, trained.opt_state, trained.obs_stats,
                                     trained.reward_scaler.stats, trained.collects))):
        np.testing.assert_array_equal(a, b)


def test_a_crash_before_the_first_checkpoint_restarts_cleanly(tmp_path):
    stage = tmp_path / "stage"
    stage.mkdir()
    # A row with no checkpoint behind it, and a line cut short by a kill.
    (stage / "metrics.csv").write_text("env_steps,seed,x\n64,0,1.0\n128,0")
    run(stage)
    assert [int(r["env_steps"]) for r in read_rows(stage)] == [128, 256, 384, 512]


@pytest.mark.parametrize("batching", ["vmap", "map"])
def test_batched_seeds_equal_separate_runs(batching):
    ppo = PPO(CONFIG, 2, 1, ENV.num_envs)
    keys, _ = loop.keys_for_seeds(0, 2)
    both, metrics = loop.train_chunk(ppo, ENV, loop.init_seeds(ppo, ENV, keys, None, batching),
                                     2, batching)
    for i in range(2):
        one, one_metrics = loop.train_chunk(ppo, ENV, loop.init_seeds(ppo, ENV, keys[i:i + 1]), 2)
        for a, b in zip(jax.tree.leaves(one.params), jax.tree.leaves(both.params)):
            np.testing.assert_allclose(a[0], b[i], rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(one_metrics["value_loss"][0], metrics["value_loss"][i],
                                   rtol=1e-4)
    # Different seeds really differ.
    first_leaf = jax.tree.leaves(both.params)[0]
    assert not np.allclose(first_leaf[0], first_leaf[1])


def test_summary_reports_mean_and_std_over_seeds(tmp_path):
    summary = run(tmp_path / "seeds", num_seeds=3)
    final = summary["final_eval_return_deterministic"]
    assert len(final["per_seed"]) == 3
    assert final["mean"] == pytest.approx(np.mean(final["per_seed"]))
    assert final["std"] == pytest.approx(np.std(final["per_seed"]))
    rows = read_rows(tmp_path / "seeds")
    assert {int(r["seed"]) for r in rows} == {0, 1, 2}
    assert len(summary["evaluations"]) == 4  # every 128 steps over 512


def test_evaluation_groups_split_each_half_by_hand():
    # Two seeds, 6 envs: per half 1 "source" env then 2 "other" envs.
    returns = np.array([[1.0, 2, 4, 10, 20, 40], [0, 3, 5, 0, 30, 50]])
    lengths = np.array([[5, 6, 7, 8, 9, 10], [1, 2, 3, 4, 5, 6]])
    result = {"eval_returns": returns, "eval_lengths": lengths,
              "eval_return_deterministic": returns[:, :3].mean(-1)}
    split = evaluation.split_groups(result, {"source": 1, "other": 2})
    np.testing.assert_allclose(split["eval_return_deterministic"], [1, 0])
    np.testing.assert_allclose(split["eval_return_stochastic"], [10, 0])
    np.testing.assert_allclose(split["eval_length_deterministic"], [5, 1])
    np.testing.assert_allclose(split["eval_length_stochastic"], [8, 4])
    np.testing.assert_allclose(split["eval_other_return_deterministic"], [3, 4])
    np.testing.assert_allclose(split["eval_other_return_stochastic"], [30, 40])
    assert evaluation.group_keys(["source", "other"]) == evaluation.EVAL_KEYS + (
        "eval_other_return_deterministic", "eval_other_return_stochastic")
    with pytest.raises(ValueError, match="do not fill an evaluation half of 3 envs"):
        evaluation.split_groups(result, {"source": 1, "other": 1})


@pytest.mark.parametrize("alongside", [False, True])
def test_a_stage_with_evaluation_groups_logs_and_summarizes_each_group(tmp_path, alongside):
    ppo = PPO(CONFIG, 2, 1, ENV.num_envs)
    schedule = loop.Schedule(CONFIG.num_collects, 2, CONFIG.steps_per_collect, 256, 0,
                             eval_alongside=alongside)
    keys, eval_key = loop.keys_for_seeds(0, 1)
    summary = loop.run_stage(tmp_path / "groups", "test", ppo, ENV, EVAL_ENV, schedule, meta(),
                             keys, eval_key, eval_groups={"main": 1, "other": 1})
    policy = checkpoint.load_policy(tmp_path / "groups", ppo.policy_template())
    final = evaluation.split_groups(jax.tree.map(np.asarray, loop.evaluate_seeds(
        ppo, EVAL_ENV, policy, jax.random.fold_in(eval_key, CONFIG.total_env_steps))),
        {"main": 1, "other": 1})
    rows = read_rows(tmp_path / "groups")
    assert float(rows[-1]["eval_other_return_deterministic"]) == pytest.approx(
        final["eval_other_return_deterministic"][0], rel=1e-5)
    assert float(rows[-1]["eval_return_deterministic"]) == pytest.approx(
        final["eval_return_deterministic"][0], rel=1e-5)
    assert summary["final_eval_other_return_stochastic"]["per_seed"] == pytest.approx(
        final["eval_other_return_stochastic"].tolist(), rel=1e-5)
    assert np.isnan(float(rows[0]["eval_other_return_deterministic"]))  # not evaluated


def test_evaluation_counts_each_first_episode_and_stops_once_all_have_ended():
    """Against a Python loop over the full rollout's transitions (same keys), on mazes
    whose random walkers end at different steps; the early stop is counted."""
    env = maze.make_maze_env(["source", "authorized", "unauthorized"], 4)
    calls = []

    def walker(obs, key):
        jax.debug.callback(lambda: calls.append(1))
        return jax.random.randint(key, (obs.shape[0],), 0, env.action_size)

    key = jax.random.key(3)
    returns, lengths, finished = jax.jit(
        lambda k: evaluation.first_episodes(env, env.reset(), k, walker))(key)
    stepped = len(calls)
    _, tr = env.rollout(env.reset(), key, walker, env.episode_length)
    done, episode_return = np.asarray(tr.done), np.asarray(tr.episode_return)
    expected_returns, expected_lengths = [], []
    for n in range(env.num_envs):
        t = next(t for t in range(env.episode_length) if done[t, n])
        expected_returns.append(episode_return[t, n])
        expected_lengths.append(t + 1)
    np.testing.assert_allclose(returns, expected_returns, rtol=1e-6)
    np.testing.assert_array_equal(lengths, expected_lengths)
    assert bool(finished.all())
    assert stepped == max(expected_lengths) < env.episode_length
    assert len(set(expected_lengths)) > 1  # the walkers really ended at different steps


def test_evaluation_vmapped_over_seeds_equals_each_seed_alone():
    """Under vmap the loop runs until the slowest seed's episodes have ended; the others
    must keep their first episodes."""
    env = maze.make_maze_env(["source", "unauthorized"], 3)
    walker = lambda obs, key: jax.random.randint(key, (obs.shape[0],), 0, env.action_size)
    keys = jax.random.split(jax.random.key(5), 4)
    one = jax.jit(lambda k: evaluation.first_episodes(env, env.reset(), k, walker))
    together = jax.jit(jax.vmap(one))(keys)
    alone = [one(k) for k in keys]
    for i, each in enumerate(alone):
        for got, expected in zip(together, each):
            np.testing.assert_array_equal(got[i], expected)
    assert len({int(each[1].max()) for each in alone}) > 1  # seeds end at different steps


def test_deterministic_evaluation_matches_a_manual_rollout():
    ppo = PPO(CONFIG, 2, 1, ENV.num_envs)
    policy = ppo.init_policy(jax.random.key(1))
    key = jax.random.key(2)
    result = ppo.evaluate(EVAL_ENV, policy, key)
    reset_key, _ = jax.random.split(key)
    state = EVAL_ENV.reset(reset_key)
    x, target = np.asarray(state.x), np.asarray(state.target)
    total = np.zeros(EVAL_ENV.num_envs)
    for _ in range(EVAL_ENV.episode_length):
        obs = ppo.normalize(policy["obs_stats"], jnp.stack([x, target], -1))
        mean, _, _ = ppo.actor.apply(policy["params"]["actor"], obs)
        x = x + 0.1 * np.clip(np.asarray(mean)[:, 0], -1, 1)
        total += -((x - target) ** 2)
    np.testing.assert_allclose(result["eval_returns"][:2], total[:2], rtol=1e-4)
    assert result["eval_length_deterministic"] == EVAL_ENV.episode_length


def test_fine_tune_starts_from_the_loaded_policy_and_rejects_other_shapes(tmp_path):
    run(tmp_path / "source", num_seeds=2)
    ppo = PPO(CONFIG, 2, 1, ENV.num_envs)
    policies = checkpoint.load_policy(tmp_path / "source", ppo.policy_template(), meta(2))
    keys, _ = loop.keys_for_seeds(0, 2)
    start = loop.broadcast_seeds(jax.tree.map(lambda x: x[1], policies), 2)
    state = loop.init_seeds(ppo, ENV, keys, start)
    np.testing.assert_array_equal(state.params["actor"]["params"]["log_std"][0],
                                  policies["params"]["actor"]["params"]["log_std"][1])
    # A loaded policy is placed as a fresh one is: it runs the same compiled program.
    compiled = loop.init_seeds._cache_size()
    loop.init_seeds(ppo, ENV, keys, loop.broadcast_seeds(ppo.init_policy(jax.random.key(5)), 2))
    assert loop.init_seeds._cache_size() == compiled
    np.testing.assert_array_equal(state.obs_stats.mean[0], policies["obs_stats"].mean[1])
    with pytest.raises(checkpoint.CheckpointError, match="hidden"):
        checkpoint.load_policy(tmp_path / "source", ppo.policy_template(), meta(hidden=(8,)))
    with pytest.raises(checkpoint.CheckpointError, match="robot"):
        checkpoint.load_policy(tmp_path / "source", ppo.policy_template(), meta(robot="hopper"))
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint found"):
        checkpoint.load_policy(tmp_path / "nowhere", ppo.policy_template())
    # A different network shape under the same metadata: the loader says it does not fit.
    other = PPO(PPOConfig(**{**CONFIG.__dict__, "hidden": (8, 8)}), 2, 1, ENV.num_envs)
    with pytest.raises(checkpoint.CheckpointError, match="does not fit"):
        checkpoint.load_policy(tmp_path / "source", other.policy_template())


def test_trainers_that_evaluate_alike_share_one_compiled_evaluation():
    first = PPO(CONFIG, 2, 1, ENV.num_envs)
    fine_tune = PPO(dataclasses.replace(CONFIG, learning_rate=1e-4, total_env_steps=128), 2, 1,
                    ENV.num_envs)
    wider = PPO(dataclasses.replace(CONFIG, hidden=(12, 12)), 2, 1, ENV.num_envs)
    assert first != fine_tune  # they train differently...
    policy = loop.broadcast_seeds(first.init_policy(jax.random.key(0)), 1)
    key = jax.random.key(1)
    got = loop.evaluate_seeds(first, EVAL_ENV, policy, key)
    compiled = loop._evaluate_seeds._cache_size()
    again = loop.evaluate_seeds(fine_tune, EVAL_ENV, policy, key)
    assert loop._evaluate_seeds._cache_size() == compiled  # ...but evaluate alike
    np.testing.assert_array_equal(got["eval_returns"], again["eval_returns"])
    loop.evaluate_seeds(wider, EVAL_ENV, loop.broadcast_seeds(
        wider.init_policy(jax.random.key(0)), 1), key)
    assert loop._evaluate_seeds._cache_size() == compiled + 1


def test_progress_line_says_when_its_steps_are_each_of_several_agents():
    import io

    lines = {}
    for agents in (1, 3):
        stream = io.StringIO()
        progress = logging.Progress("source", 1000, stream=stream, agents=agents)
        progress.update(100, 1.0)
        progress.update(200, 2.0)
        first, lines[agents] = stream.getvalue().splitlines()
        # The first line's time includes compilation: it gives no rate, not "nan".
        assert "… steps/s" in first and "ETA …" in first and "nan" not in first
        assert "nan" not in lines[agents] and "…" not in lines[agents]
    assert lines[1].startswith("[source] 200/1,000 steps  return") and "each" not in lines[1]
    assert lines[3].startswith("[source] 200/1,000 steps × 3  return")
    assert "steps/s each" in lines[3]


def test_evaluations_alongside_training_equal_separate_ones(tmp_path):
    """Same rows, same evaluations; an evaluation episode (20 steps) outlasts a call (16
    steps), so results come in calls later, and checkpoints keep the rows not logged."""
    separate = run(tmp_path / "separate", num_seeds=2)
    saved = []
    original_save = checkpoint.Checkpoints.save

    def recording_save(self, step, state, unlogged=None, unlogged_policies=None):
        saved.append((step, [int(r["env_steps"]) for r in read_rows(tmp_path / "alongside")],
                      unlogged and [row[0] for row in unlogged["rows"]]))
        original_save(self, step, state, unlogged, unlogged_policies)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(checkpoint.Checkpoints, "save", recording_save)
        alongside = run(tmp_path / "alongside", num_seeds=2, alongside=True)
    assert read_rows(tmp_path / "alongside") == read_rows(tmp_path / "separate")
    assert alongside["evaluations"] == separate["evaluations"]
    assert len(alongside["evaluations"]) == 4
    # Due every 128 steps, each written at its step: 128's row comes in at 384 (its
    # evaluation two calls later), so the checkpoints hold the rows not logged; the
    # last is written before its chunk's results are collected and its own evaluation
    # starts, so it holds 256's, 384's and 512's.
    assert saved == [(128, [], [128]), (256, [], [128, 256]),
                     (384, [128, 128], [256, 384]),
                     (512, [128, 128], [256, 384, 512])]


def test_a_resume_evaluates_again_the_rows_its_checkpoint_kept(tmp_path, monkeypatch):
    through = run(tmp_path / "through", num_seeds=2, alongside=True)
    # Killed as 128's row is logged, at 384: the checkpoint at 256 holds 128 and 256.
    run_killed_at_log(monkeypatch, 1, tmp_path / "stopped", num_seeds=2, alongside=True)
    stopped = tmp_path / "stopped"
    assert read_rows(stopped) == []
    ckpts = checkpoint.Checkpoints(stopped, meta(2))
    assert ckpts.latest_step() == 256
    assert ckpts.restore_unlogged(256)["evaluated"] == [128, 256]
    ckpts.close()
    evaluated, started = [], []
    original, original_start = loop.evaluate_seeds, loop.EvaluationsAlongside.start

    def recording_evaluate(trainer, env, policy, key, batching=None):
        evaluated.append(jax.tree.leaves(policy)[0].shape[0])
        return original(trainer, env, policy, key, batching)

    def recording_start(self, policy, key, step):
        started.append(step)
        original_start(self, policy, key, step)

    monkeypatch.setattr(loop, "evaluate_seeds", recording_evaluate)
    monkeypatch.setattr(loop.EvaluationsAlongside, "start", recording_start)
    resumed = run(stopped, num_seeds=2, alongside=True)
    # 128's and 256's started again alongside training, before its own: no evaluation
    # program of their own (one compilation fewer per resume on a GPU).
    assert started == [128, 256, 384, 512]
    assert evaluated == []
    assert read_rows(stopped) == read_rows(tmp_path / "through")
    assert resumed["evaluations"] == through["evaluations"]


def test_a_resume_gives_the_evaluations_it_starts_again_slots_of_their_own(tmp_path,
                                                                          monkeypatch):
    """Started again at once, they would fill the slots sized for evaluations started one
    by one, and a due evaluation would run the oldest to its end on its own (a program of
    its own, `_finish`), which an uninterrupted run does only at its end."""
    settings = dict(num_seeds=2, alongside=True, eval_every=64, collects_per_call=1)
    through = run(tmp_path / "through", **settings)
    # Killed as 128's row is logged (at 320): the checkpoint at 256 holds the evaluations
    # of 128, 192 and 256, in flight; 4 slots, as 20 steps of 8 envs span 2.5 calls.
    run_killed_at_log(monkeypatch, 2, tmp_path / "stopped", **settings)
    ckpts = checkpoint.Checkpoints(tmp_path / "stopped", meta(2))
    assert ckpts.latest_step() == 256
    assert ckpts.restore_unlogged(256)["evaluated"] == [128, 192, 256]
    ckpts.close()
    finished = []
    original = loop.EvaluationsAlongside._finish

    def recording_finish(self, slots):
        finished.append(bool(np.all(slots)))
        original(self, slots)

    monkeypatch.setattr(loop.EvaluationsAlongside, "_finish", recording_finish)
    resumed = run(tmp_path / "stopped", **settings)
    assert finished == [True]  # the stage's end alone
    assert read_rows(tmp_path / "stopped") == read_rows(tmp_path / "through")
    assert resumed["evaluations"] == through["evaluations"]


def test_a_resume_with_one_evaluation_to_start_again_runs_a_fresh_starts_program(
        tmp_path, monkeypatch):
    """The evaluations alongside are part of the training chunk's program: a resume whose
    checkpoint holds one in flight (as a stop's does) keeps a fresh start's slots, so
    jax's compile cache has its program; each one more takes a slot more."""
    settings = dict(num_seeds=2, alongside=True, collects_per_call=1)
    slots = []
    original_init = loop.EvaluationsAlongside.__init__

    def recording_init(self, trainer, eval_env, policy, num_slots):
        slots.append(num_slots)
        original_init(self, trainer, eval_env, policy, num_slots)

    monkeypatch.setattr(loop.EvaluationsAlongside, "__init__", recording_init)
    through = run(tmp_path / "through", **settings)
    original_update = logging.Progress.update

    def update_then_signal(self, step, episode_return):
        original_update(self, step, episode_return)
        if step == 128:  # the first evaluation's step: stopped with it in flight
            signal.raise_signal(signal.SIGTERM)

    monkeypatch.setattr(logging.Progress, "update", update_then_signal)
    with stopping.requests(), pytest.raises(stopping.Stopped):
        run(tmp_path / "stopped", **settings)
    monkeypatch.setattr(logging.Progress, "update", original_update)
    ckpts = checkpoint.Checkpoints(tmp_path / "stopped", meta(2))
    assert ckpts.latest_step() == 128
    assert ckpts.restore_unlogged(128)["evaluated"] == [128]
    ckpts.close()
    resumed = run(tmp_path / "stopped", **settings)
    assert slots == [3, 3, 3]  # 20 steps of 8 envs span 1.25 evaluation intervals
    assert read_rows(tmp_path / "stopped") == read_rows(tmp_path / "through")
    assert resumed["evaluations"] == through["evaluations"]


def test_stopped_and_resumed_run_alongside_equals_an_uninterrupted_one(tmp_path, monkeypatch):
    through = run(tmp_path / "through", alongside=True)
    # Killed as the final rows are logged: the checkpoint at 384 holds 256 and 384, which
    # were logged before the kill, so the resume keeps them and evaluates nothing again.
    run_killed_at_log(monkeypatch, 4, tmp_path / "stopped", alongside=True)
    assert [int(r["env_steps"]) for r in read_rows(tmp_path / "stopped")] == [128, 256, 384]
    evaluated = []
    original = loop.evaluate_seeds
    monkeypatch.setattr(loop, "evaluate_seeds",
                        lambda *args, **kwargs: evaluated.append(1) or original(*args, **kwargs))
    resumed = run(tmp_path / "stopped", alongside=True)
    assert evaluated == []
    assert read_rows(tmp_path / "stopped") == read_rows(tmp_path / "through")
    assert resumed["evaluations"] == through["evaluations"]


def test_a_step_half_written_by_a_kill_is_logged_again_whole(tmp_path, monkeypatch):
    through = run(tmp_path / "through", num_seeds=2, alongside=True)
    original_log = logging.MetricsLogger.log

    def killed_mid_write(self, step, rows):
        if step == 256:  # the final chunk logs 256, 384 and 512; the checkpoint at 384 holds 256
            original_log(self, step, rows[:1])
            raise KeyboardInterrupt("simulated kill")
        original_log(self, step, rows)

    monkeypatch.setattr(logging.MetricsLogger, "log", killed_mid_write)
    stopped = tmp_path / "stopped"
    with pytest.raises(KeyboardInterrupt):
        run(stopped, num_seeds=2, alongside=True)
    monkeypatch.setattr(logging.MetricsLogger, "log", original_log)
    assert [(r["env_steps"], r["seed"]) for r in read_rows(stopped)] == [
        ("128", "0"), ("128", "1"), ("256", "0")]
    resumed = run(stopped, num_seeds=2, alongside=True)
    assert read_rows(stopped) == read_rows(tmp_path / "through")
    assert resumed["evaluations"] == through["evaluations"]


def test_a_signal_while_a_resumes_evaluations_run_alongside_keeps_them_for_the_next(
        tmp_path, monkeypatch):
    """The evaluations a resume starts again alongside training, still in flight at a
    stop, go into the stop's checkpoint with the step's own: the next resume logs all."""
    through = run(tmp_path / "through", num_seeds=2, alongside=True)
    run_killed_at_log(monkeypatch, 1, tmp_path / "stopped", num_seeds=2, alongside=True)
    original_update = logging.Progress.update

    def update_then_signal(self, step, episode_return):
        original_update(self, step, episode_return)
        if step == 384:  # the first chunk after the resume from 256
            signal.raise_signal(signal.SIGTERM)

    monkeypatch.setattr(logging.Progress, "update", update_then_signal)
    with stopping.requests(), pytest.raises(stopping.Stopped) as stop:
        run(tmp_path / "stopped", num_seeds=2, alongside=True)
    monkeypatch.setattr(logging.Progress, "update", original_update)
    assert stop.value.env_steps == 384
    assert read_rows(tmp_path / "stopped") == []
    ckpts = checkpoint.Checkpoints(tmp_path / "stopped", meta(2))
    assert ckpts.latest_step() == 384
    assert ckpts.restore_unlogged(384)["evaluated"] == [128, 256, 384]
    ckpts.close()
    resumed = run(tmp_path / "stopped", num_seeds=2, alongside=True)
    assert read_rows(tmp_path / "stopped") == read_rows(tmp_path / "through")
    assert resumed["evaluations"] == through["evaluations"]


def test_a_signal_during_a_resumes_evaluations_stops_it_at_its_checkpoint(tmp_path,
                                                                          monkeypatch):
    # Started alongside (a GPU's eval_mode=auto), resumed with evaluations on their own
    # (a CPU's), which run each of the checkpoint's evaluations before training.
    run_killed_at_log(monkeypatch, 1, tmp_path / "stopped", num_seeds=2, alongside=True)
    original = loop.evaluate_seeds

    def evaluate_then_signal(*args, **kwargs):
        result = original(*args, **kwargs)
        signal.raise_signal(signal.SIGTERM)
        return result

    monkeypatch.setattr(loop, "evaluate_seeds", evaluate_then_signal)
    with stopping.requests(), pytest.raises(stopping.Stopped) as stop:
        run(tmp_path / "stopped", num_seeds=2)
    assert stop.value.env_steps == 256  # after the first of its two evaluations
    monkeypatch.setattr(loop, "evaluate_seeds", original)
    assert read_rows(tmp_path / "stopped") == []
    assert checkpoint.Checkpoints(tmp_path / "stopped", meta(2)).latest_step() == 256
    through = run(tmp_path / "through", num_seeds=2, alongside=True)
    resumed = run(tmp_path / "stopped", num_seeds=2, alongside=True)
    assert read_rows(tmp_path / "stopped") == read_rows(tmp_path / "through")
    assert resumed["evaluations"] == through["evaluations"]


def test_evaluator_alongside_waits_for_episodes_and_frees_a_slot_when_all_are_busy():
    ppo = PPO(CONFIG, 2, 1, ENV.num_envs)
    keys, eval_key = loop.keys_for_seeds(0, 2)
    first = loop.init_seeds(ppo, ENV, keys)
    alongside = loop.EvaluationsAlongside(ppo, EVAL_ENV, first.policy(), num_slots=1)
    alongside.start(first.policy(), jax.random.fold_in(eval_key, 1), 1)
    second, _ = alongside.train(ENV, first, 1)  # 8 of the episode's 20 steps
    assert alongside.completed() == {} and alongside.in_progress
    # The first runs to its end.
    alongside.start(second.policy(), jax.random.fold_in(eval_key, 2), 2)
    alongside.flush()
    got = alongside.completed()
    assert sorted(got) == [1, 2] and not alongside.in_progress
    for step, state in ((1, first), (2, second)):
        expected = loop.evaluate_seeds(ppo, EVAL_ENV, state.policy(),
                                       jax.random.fold_in(eval_key, step))
        for key in evaluation.EVAL_KEYS + ("eval_returns",):
            np.testing.assert_allclose(got[step][key], expected[key], rtol=1e-6)
    # Training is the same as without the evaluations beside it.
    plain, _ = loop.train_chunk(ppo, ENV, first, 1)
    for a, b in zip(jax.tree.leaves(plain.params), jax.tree.leaves(second.params)):
        np.testing.assert_array_equal(a, b)


def test_evaluation_slots_cover_the_evaluations_started_during_one_episode():
    schedule = loop.Schedule(100, 3, 65536, 196_608, 0)
    assert loop.evaluation_slots(schedule, 2048, 1000) == 12  # screening, preset=fast
    assert loop.evaluation_slots(loop.Schedule(305, 5, 65536, 2_000_000, 0), 2048, 1000) == 3
    assert loop.evaluation_slots(loop.Schedule(8, 2, 64, 0, 0), 8, 20) == 2  # only at the end


def test_collects_between_syncs_follow_the_evaluations_down_to_one_collect():
    assert loop.collects_between_syncs(1024, 0, 256) == 4  # only at the end: a log interval
    assert loop.collects_between_syncs(1024, 4096, 256) == 4
    assert loop.collects_between_syncs(1024, 512, 256) == 2
    assert loop.collects_between_syncs(1024, 100, 256) == 1


@pytest.mark.parametrize("alongside", [False, True])
def test_a_kill_during_the_final_evaluations_loses_no_training(tmp_path, monkeypatch,
                                                               alongside):
    """The last chunk's checkpoint is written before its evaluations run (on their own, or
    those in flight to their end) and holds its rows: a resume evaluates them without
    training a step again."""
    through = run(tmp_path / "through", num_seeds=2, alongside=alongside)
    stopped = tmp_path / "stopped"
    last = CONFIG.total_env_steps
    if alongside:
        patched, name = loop.EvaluationsAlongside, "flush"

        def killed(self):
            raise KeyboardInterrupt("simulated kill")
    else:
        patched, name = loop.SeparateEvaluations, "start"
        original_start = loop.SeparateEvaluations.start

        def killed(self, policy, key, step):
            if step == last:
                raise KeyboardInterrupt("simulated kill")
            original_start(self, policy, key, step)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(patched, name, killed)
        with pytest.raises(KeyboardInterrupt):
            run(stopped, num_seeds=2, alongside=alongside)
    ckpts = checkpoint.Checkpoints(stopped, meta(2))
    assert ckpts.latest_step() == last
    assert last in ckpts.restore_unlogged(last)["evaluated"]
    ckpts.close()
    trained = []
    chunk = "train_chunk_alongside" if alongside else "train_chunk"
    original = getattr(loop, chunk)
    monkeypatch.setattr(loop, chunk,
                        lambda *args, **kwargs: trained.append(1) or original(*args, **kwargs))
    resumed = run(stopped, num_seeds=2, alongside=alongside)
    assert trained == []
    assert read_rows(stopped) == read_rows(tmp_path / "through")
    assert resumed["evaluations"] == through["evaluations"]
