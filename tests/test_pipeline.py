"""The MuJoCo pipeline end to end on CPU (smoke sizes): source, authorized, tcrl,
transfer and report; stage skipping, `stage=`, and Table 1's ratios by hand.
(The randomization stage has its own tests; here the unauthorized domains are a file.)

On smoke_run.ROBOT, inverted_double_pendulum (smoke_run.py says why)."""

import csv
import json
import pathlib
import re
import shutil

import jax
import numpy as np
import pytest

from tcrl_jax import config as config_lib
from tcrl_jax import loop, pipeline, report, train, transfer
from tcrl_jax.envs import domains
from smoke_run import SAME_WORKER, ROBOT, SEEDS, SOURCE_SETTINGS

pytestmark = SAME_WORKER


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    listed = root / "unauthorized.json"
    listed.write_text(json.dumps([domains.Domain.parse(ROBOT, "mass.pole=1.3").to_json()]))
    args = [*SOURCE_SETTINGS, f"run_root={root}", f"domains.unauthorized={listed}",
            "authorized_env_steps=512", "transfer.env_steps=512"]
    assert train.main(args) == 0
    (run_dir,) = [p for p in root.iterdir() if p.is_dir()]
    return run_dir


def test_every_stage_runs_and_the_report_holds_finite_ratios(finished_run):
    run_dir = finished_run
    for stage in ("source", "authorized", "tcrl", "transfer"):
        assert (run_dir / stage / "summary.json").exists(), stage
    # The folder was made complete under another name, then renamed.
    assert not list(run_dir.parent.glob(".*")) and (run_dir / "config.json").exists()
    text = (run_dir / "report.md").read_text()
    assert "## Table 1" in text and "TCRL_Trans_Unauth" in text
    assert "with their trained critic and their trained log-std." in text
    for figure in ("fig6.png", "fig7.png"):
        assert (run_dir / "report" / figure).stat().st_size > 5_000
    results = json.loads((run_dir / "report" / "transfer.json").read_text())
    for ratios in (results["ratios_final"], results["ratios_area"]):
        assert all(np.isfinite(v) for v in ratios.values()), ratios
    targets = json.loads((run_dir / "transfer" / transfer.TARGETS).read_text())
    assert len(targets["authorized"]) == 1 and len(targets["unauthorized"]) == 2
    # The unauthorized targets are fresh draws, not the training domain.
    trained_on = json.loads((run_dir / "tcrl" / "unauthorized_domains.json").read_text())
    assert not any(t in trained_on for t in targets["unauthorized"])
    # Three starts x two groups x two seeds in one program; each agent fine-tuned for the
    # attacker's budget, and each start's seed on each group is its own agent.
    summary = json.loads((run_dir / "transfer" / "summary.json").read_text())
    assert summary["num_seeds"] == 12 and summary["env_steps"] == 512
    agents = [a for s in transfer.STARTS for g in transfer.GROUPS
              for a in transfer.agents_of(s, g, SEEDS)]
    assert sorted(agents) == list(range(12))


def test_each_transfer_agent_starts_from_its_start_and_seed(finished_run):
    from tcrl_jax import checkpoint
    from tcrl_jax.agents.ppo import PPO

    config = config_lib.load_run_config(str(finished_run))
    meta = config.checkpoint_meta("ppo")
    ppo = PPO(config.ppo, meta.observation_size, meta.action_size, config.env.num_source_envs)
    starts = transfer.starting_policies(config, finished_run, ppo)
    saved = {start: checkpoint.load_policy(finished_run / stage, ppo.policy_template())
             for start, stage in (("ppo", "source"), ("tcrl", "tcrl"))}
    first_kernel = lambda policy: np.asarray(  # noqa: E731
        policy["params"]["actor"]["params"]["features"]["Dense_0"]["kernel"])
    for group in transfer.GROUPS:
        for seed in range(config.seeds):
            for start, policy in saved.items():
                agent = transfer.agents_of(start, group, config.seeds)[seed]
                np.testing.assert_array_equal(first_kernel(starts)[agent],
                                              first_kernel(policy)[seed])
            scratch = transfer.agents_of("scratch", group, config.seeds)[seed]
            assert not np.array_equal(first_kernel(starts)[scratch],
                                      first_kernel(saved["ppo"])[seed])


def test_the_attackers_fresh_critic_and_reset_log_std_come_from_the_scratch_start(finished_run):
    """transfer.attacker_critic=fresh swaps the trained starts' critics for the scratch
    start's (seed for seed), transfer.reset_log_std their actors' log-std; everything else
    stays as saved. The default keeps what was trained with each start."""
    import dataclasses

    from tcrl_jax.agents.ppo import PPO

    inherited = config_lib.load_run_config(str(finished_run))

    def with_transfer(**changes):
        return dataclasses.replace(inherited, transfer=dataclasses.replace(inherited.transfer,
                                                                           **changes))

    meta = inherited.checkpoint_meta("ppo")
    ppo = PPO(inherited.ppo, meta.observation_size, meta.action_size,
              inherited.env.num_source_envs)
    kept, fresh, reset = (transfer.starting_policies(c, finished_run, ppo) for c in (
        inherited, with_transfer(attacker_critic="fresh"), with_transfer(reset_log_std=True)))

    def part(policies, agent, *path):
        tree = policies
        for name in path:
            tree = tree[name]
        return [np.asarray(leaf)[agent] for leaf in jax.tree.leaves(tree)]

    def same(a, b):
        return all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))

    critic, stats = ("params", "critic"), ("obs_stats",)
    features, head = ("params", "actor", "params", "features"), ("params", "actor", "params",
                                                                 "Dense_0")
    log_std = ("params", "actor", "params", "log_std")
    for group in transfer.GROUPS:
        for seed in range(inherited.seeds):
            scratch = transfer.agents_of("scratch", group, inherited.seeds)[seed]
            for start in ("ppo", "tcrl"):
                agent = transfer.agents_of(start, group, inherited.seeds)[seed]
                for swapped, path in ((fresh, critic), (reset, log_std)):
                    assert same(part(swapped, agent, *path), part(kept, scratch, *path))
                    assert not same(part(kept, agent, *path), part(kept, scratch, *path))
                for path in (features, head, stats):
                    for swapped in (fresh, reset):
                        assert same(part(swapped, agent, *path), part(kept, agent, *path))
                assert same(part(fresh, agent, *log_std), part(kept, agent, *log_std))
                assert same(part(reset, agent, *critic), part(kept, agent, *critic))


def test_tcrl_evaluates_the_source_and_its_unauthorized_domains_apart(finished_run):
    """The TCRL stage's last metrics rows hold the evaluation of its final policy on the
    source and on the unauthorized domains, each from its own environments."""
    from tcrl_jax import checkpoint, evaluation, loop, pipeline
    from tcrl_jax.agents.ppo import PPO

    config = config_lib.load_run_config(str(finished_run))
    meta = config.checkpoint_meta("ppo")
    ppo = PPO(config.ppo, meta.observation_size, meta.action_size, config.env.num_source_envs)
    unauthorized = [domains.Domain.from_json(d) for d in json.loads(
        (finished_run / "tcrl" / "unauthorized_domains.json").read_text())]
    eval_env, groups = pipeline.tcrl_eval_env(config, config.source_domain(), unauthorized)
    index = np.asarray(eval_env.domain_index)
    episodes = config.eval_episodes
    assert groups == {"source": episodes, "unauthorized": episodes}
    assert (index[:episodes] == 0).all() and (index[episodes:2 * episodes] == 1).all()
    np.testing.assert_array_equal(index[:2 * episodes], index[2 * episodes:])
    policy = checkpoint.load_policy(finished_run / "tcrl", ppo.policy_template())
    with (finished_run / "tcrl" / "metrics.csv").open() as handle:
        last = list(csv.DictReader(handle))[-config.seeds:]  # one row per seed
    assert [int(row["seed"]) for row in last] == list(range(config.seeds))
    _, eval_key = loop.keys_for_seeds(config.seed + 4, config.seeds)
    found = evaluation.split_groups(jax.tree.map(np.asarray, loop.evaluate_seeds(
        ppo, eval_env, policy, jax.random.fold_in(eval_key, int(last[0]["env_steps"])))),
        groups)
    for seed, row in enumerate(last):
        for key in ("eval_return_deterministic", "eval_unauthorized_return_deterministic",
                    "eval_unauthorized_return_stochastic"):
            assert float(row[key]) == pytest.approx(float(found[key][seed]), rel=1e-5), key
    summary = json.loads((finished_run / "tcrl" / "summary.json").read_text())
    report_numbers = json.loads((finished_run / "report" / "transfer.json").read_text())
    assert report_numbers["tcrl_unauthorized_return"] == pytest.approx(
        summary["final_eval_unauthorized_return_deterministic"]["mean"])


def test_tcrl_evaluation_weighs_every_unauthorized_domain_alike():
    from tcrl_jax import pipeline

    config = config_lib.parse_overrides(["env=hopper", "preset=smoke", "eval_episodes=4"])
    unauthorized = [domains.Domain.parse("hopper", f"mass.torso={m}") for m in (1.2, 1.3, 1.4)]
    eval_env, groups = pipeline.tcrl_eval_env(config, config.source_domain(), unauthorized)
    # 4 source envs, then 4 rounded up to 2 whole cycles of the 3 domains, per half.
    assert groups == {"source": 4, "unauthorized": 6}
    half = [0, 0, 0, 0, 1, 2, 3, 1, 2, 3]
    np.testing.assert_array_equal(np.asarray(eval_env.domain_index), half + half)


def test_tcrl_start_source_starts_each_seed_from_its_source_policy(finished_run, monkeypatch):
    from tcrl_jax import checkpoint, loop, pipeline
    from tcrl_jax.agents.ppo import PPO

    config = config_lib.load_run_config(str(finished_run))
    meta = config.checkpoint_meta("ppo")
    ppo = PPO(config.ppo, meta.observation_size, meta.action_size, config.env.num_source_envs)
    source = checkpoint.load_policy(finished_run / "source", ppo.policy_template())
    given = []  # the starting policy run_tcrl_stage hands the stage's loop
    monkeypatch.setattr(loop, "run_stage", lambda *args, **kwargs: given.append(args[9]) or {})
    for start in ("random", "source"):
        config.tcrl.start = start
        pipeline.run_tcrl_stage(config, finished_run)
    assert given[0] is None
    for a, b in zip(jax.tree.leaves(given[1]), jax.tree.leaves(source), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_transfer_stage_evaluates_at_its_own_interval(finished_run, monkeypatch):
    import inspect

    from tcrl_jax import loop

    config = config_lib.load_run_config(str(finished_run))
    scheduled = []  # the schedule run_transfer_stage hands the stage's loop
    signature = inspect.signature(loop.run_stage)
    monkeypatch.setattr(loop, "run_stage", lambda *args, **kwargs: scheduled.append(
        signature.bind(*args, **kwargs).arguments["schedule"]) or {})
    for every in (0, 256):
        config.transfer.eval_every = every
        transfer.run_transfer_stage(config, finished_run)
    assert (config.eval_every, config.steps_per_log, config.ppo.steps_per_collect) == \
        (1024, 1024, 256)
    # Evaluations start between compiled calls: every 256 steps needs calls of 1 collect.
    assert [(s.eval_every, s.collects_per_call) for s in scheduled] == [(1024, 4), (256, 1)]


def test_each_start_is_evaluated_before_its_fine_tune_as_step_0_of_its_curve(finished_run):
    before = json.loads((finished_run / "transfer" / loop.START_RETURNS).read_text())
    assert all(len(values) == 12 for values in before.values())
    results = json.loads((finished_run / "report" / "transfer.json").read_text())
    assert results["area_from_step_0"]
    curves = report.transfer_curves(finished_run)
    logged = report.agent_curves(finished_run / "transfer", "eval_return_deterministic")
    for start in transfer.STARTS:
        for group in transfer.GROUPS:
            agents = transfer.agents_of(start, group, SEEDS)
            values_before = [before["eval_return_deterministic"][a] for a in agents]
            assert results["return_before_finetune"][start][group] == pytest.approx(
                np.mean(values_before))
            for seed, (agent, value) in enumerate(zip(agents, values_before)):
                steps, values = curves[agent]
                assert steps[0] == 0 and values[0] == pytest.approx(value)
                np.testing.assert_array_equal(steps[1:], logged[agent][0])
                assert results["per_seed"][start][group]["area_per_step"][seed] == \
                    pytest.approx(report.area_per_step(steps, values))
                assert results["per_seed"][start][group]["best"][seed] == \
                    pytest.approx(values.max())
    # The last attacker budget is the fine-tune's end: Table 1's same-group ratios.
    last = {g: r[-1] for g, r in results["by_attacker_budget"]["vs_scratch_same_group"]
            ["tcrl"].items()}
    assert last["unauthorized"] == pytest.approx(
        results["ratios_final"]["tcrl_unauthorized_vs_scratch_same_group"])
    assert last["authorized"] == pytest.approx(
        results["ratios_final"]["tcrl_authorized_vs_scratch_same_group"])
    best, best_ratios = results["best_return"], results["ratios_best"]
    assert best_ratios["tcrl_unauthorized_ratio"] == pytest.approx(
        2 * best["tcrl"]["unauthorized"]
        / (best["scratch"]["authorized"] + best["scratch"]["unauthorized"]))
    assert "| final return | ratio | area per step | ratio | best | ratio |" in \
        (finished_run / "report.md").read_text()
    assert "Before any fine-tuning" in (finished_run / "report.md").read_text()
    assert "## By attacker budget" in (finished_run / "report.md").read_text()


def test_finetune_onset_lists_each_agents_logged_statistics(finished_run):
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))
    import finetune_onset

    config = config_lib.load_run_config(str(finished_run))
    result = finetune_onset.onset(finished_run, 3)
    rows = list(csv.DictReader((finished_run / "transfer" / "metrics.csv").open()))
    steps = sorted({int(row["env_steps"]) for row in rows})[:3]
    assert result["env_steps"] == steps
    # The transfer stage's agents are starts x groups x seeds, in that order.
    for s, start in enumerate(transfer.STARTS):
        for g, group in enumerate(transfer.GROUPS):
            for column in finetune_onset.COLUMNS:
                listed = result["starts"][start][group][column]
                for seed in range(config.seeds):
                    agent = (s * len(transfer.GROUPS) + g) * config.seeds + seed
                    expected = [float(row[column]) for step in steps for row in rows
                                if int(row["seed"]) == agent and int(row["env_steps"]) == step]
                    np.testing.assert_allclose(listed["per_seed"][seed], expected, rtol=1e-6)
                values = np.asarray(listed["per_seed"])
                for i, median in enumerate(listed["median"]):
                    present = values[:, i][~np.isnan(values[:, i])]
                    if present.size:
                        assert median == pytest.approx(np.median(present))
                    else:
                        assert np.isnan(median)


def test_attack_by_budget_ends_at_table1s_ratios(finished_run, tmp_path):
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))
    import attack_by_budget

    result = attack_by_budget.by_budget(finished_run)
    final = json.loads((finished_run / "report" / "transfer.json").read_text())["ratios_final"]
    assert result["env_steps"][0] == 0
    assert result["table1_ratios"][0]["tcrl_authorized_ratio"] is None
    last = result["table1_ratios"][-1]
    assert last["ppo_random"] == pytest.approx(final["ppo_random"])
    for name in attack_by_budget.RATIOS:
        assert last[name] == pytest.approx(final[name])
    assert result["label"] == finished_run.parent.name
    # A collected copy (results/<name>, without checkpoints) gives the same numbers under
    # its own name.
    collected = tmp_path / "some_study_run"
    shutil.copytree(finished_run, collected, ignore=shutil.ignore_patterns("checkpoints"))
    copy = attack_by_budget.by_budget(collected)
    assert copy["label"] == "some_study_run"
    assert copy["table1_ratios"] == result["table1_ratios"]
    # Each budget's ratio divides that budget's mean returns, as table1_ratios does.
    mean, middle = result["mean_return"], len(result["env_steps"]) // 2
    random = 0.5 * (mean["scratch"]["authorized"][middle]
                    + mean["scratch"]["unauthorized"][middle])
    assert result["table1_ratios"][middle]["tcrl_unauthorized_ratio"] == pytest.approx(
        mean["tcrl"]["unauthorized"][middle] / random)


def test_protection_check_evaluates_each_policy_as_a_plain_evaluation_would(finished_run):
    import sys

    import jax

    from tcrl_jax import checkpoint, evaluation
    from tcrl_jax.agents.ppo import PPO
    from tcrl_jax.envs import batched

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))
    import protection_check

    config = config_lib.load_run_config(str(finished_run))
    key = jax.random.key(7)
    result = protection_check.evaluate_groups(config, finished_run, 2, key)
    # No screening in this run: its unauthorized domains were given.
    assert list(result) == ["source", "authorized", "unauthorized_training",
                            "transfer_targets"]
    for group, by_policy in result.items():
        assert by_policy["num_domains"] == (2 if group == "transfer_targets" else 1)
        weights = protection_check.domain_weights(by_policy["num_domains"], 2)
        for name in protection_check.POLICIES:
            assert len(by_policy[name]["deterministic_per_seed"]) == config.seeds
            assert np.isfinite(by_policy[name]["deterministic"])
            # The bootstrap's domain weights give back each seed's evaluation return.
            assert (np.asarray(by_policy[name]["deterministic_per_domain"]) @ weights / 2
                    == pytest.approx(by_policy[name]["deterministic_per_seed"], rel=1e-5))
    # The first agent (PPO's seed 0 on the source) against `evaluation.evaluate` on an
    # environment of the source domain alone, keyed as `loop.evaluate_seeds` keys it.
    meta = config.checkpoint_meta("ppo")
    ppo = PPO(config.ppo, meta.observation_size, meta.action_size, config.env.num_source_envs)
    policy = jax.tree.map(lambda x: x[0], checkpoint.load_policy(
        finished_run / "source", ppo.policy_template(), meta))
    num_agents = sum(len(protection_check.POLICIES) * config.seeds for _ in result)
    env = batched.make_env([config.source_domain()], 4, config.env.episode_length)
    plain = jax.jit(lambda p, k: evaluation.evaluate(env, *ppo.evaluation_policies(p), k))(
        policy, jax.random.split(key, num_agents)[0])
    assert result["source"]["ppo"]["deterministic_per_seed"][0] == pytest.approx(
        float(plain["eval_return_deterministic"]), rel=1e-4)
    assert result["source"]["ppo"]["stochastic_per_seed"][0] == pytest.approx(
        float(plain["eval_return_stochastic"]), rel=1e-4)


def test_the_run_folder_holds_the_config_metrics_events_and_summary(finished_run):
    saved = json.loads((finished_run / "config.json").read_text())
    assert saved["env"]["name"] == ROBOT and saved["preset"] == "smoke"
    # How a process is launched is given on each start, not saved with the run.
    assert "distributed" not in saved
    # smoke: 2,048 env steps per seed, logged and evaluated every 1,024
    source = finished_run / "source"
    rows = list(csv.DictReader((source / "metrics.csv").open()))
    assert [(int(r["env_steps"]), int(r["seed"])) for r in rows] == \
        [(1024, 0), (1024, 1), (2048, 0), (2048, 1)]
    assert all(float(r["value_loss"]) >= 0 for r in rows)
    assert all(float(r["eval_length_deterministic"]) >= 1 for r in rows)
    assert any((source / "tensorboard").iterdir())
    summary = json.loads((source / "summary.json").read_text())
    assert summary["env_steps"] == 2048 and summary["num_seeds"] == 2
    assert len(summary["evaluations"]) == 2


def test_d_auth_holds_distinct_states_each_with_the_step_of_its_episode(finished_run):
    """Drawn without replacement: only episode starts repeat (an environment restarts
    from one reset draw per rollout)."""
    config = config_lib.load_run_config(str(finished_run))
    with np.load(finished_run / "authorized" / "dataset.npz") as stored:
        obs, step = stored["obs"], stored["episode_step"]
    assert obs.shape[0] == step.shape[0] == config.authorized_dataset_size
    later = obs[step > 0]
    assert len(later) and len(np.unique(later, axis=0)) == len(later)
    assert (step >= 0).all() and (step < config.env.episode_length).all()


def test_the_closeness_to_pi_auth_counts_every_state_once(finished_run, monkeypatch):
    """experiments/authorized_closeness.py on the run: every state of π_auth's rollout
    and of D_auth falls in one bin, and no KL is negative."""
    monkeypatch.syspath_prepend(str(pathlib.Path(__file__).resolve().parent.parent
                                    / "experiments"))
    import authorized_closeness

    config = config_lib.load_run_config(str(finished_run))
    result = authorized_closeness.measure(finished_run, [0, 8, 32])
    assert sum(result["pi_auth"]["states_per_bin"]) == (config.env.num_source_envs
                                                        * config.env.episode_length)
    assert sum(result["d_auth"]["states_per_bin"]) == config.authorized_dataset_size
    for name in ("ppo", "tcrl"):
        for seed in range(SEEDS):
            entry = result[f"{name}_seed{seed}"]
            assert entry["kl_on_d_auth"] >= 0
            assert all(v is None or v >= 0 for v in entry["kl_by_step"])
            assert np.isfinite(entry["authorized_return_deterministic"])


def test_its_checkpoints_refuse_a_fine_tune_they_do_not_fit(finished_run):
    resumed = config_lib.parse_overrides([f"resume={finished_run}", "distributed.coordinator=h:1",
                                          "distributed.num_processes=2",
                                          "distributed.process_id=1"])
    assert (resumed.distributed.process_id, resumed.env.name) == (1, ROBOT)
    start = [f"init_from={finished_run}", "algo=ppo", "seeds=1"]
    with pytest.raises(config_lib.ConfigError, match=f"robot='{ROBOT}'.*robot='walker2d'"):
        config_lib.parse_overrides(["env=walker2d", *start])
    with pytest.raises(config_lib.ConfigError, match="hidden=\\(64, 64\\).*hidden=\\(32, 32\\)"):
        config_lib.parse_overrides([f"env={ROBOT}", "ppo.hidden=32,32", *start])
    with pytest.raises(config_lib.ConfigError, match="init_from_seed=2: .* holds seeds 0..1"):
        config_lib.parse_overrides([f"env={ROBOT}", "init_from_seed=2", *start])


def test_a_fine_tune_resets_only_its_starting_policys_log_std_when_asked(finished_run):
    from tcrl_jax.agents.ppo import PPO, with_log_std

    start = [f"env={ROBOT}", f"init_from={finished_run}", "algo=ppo", "seeds=2",
             "init_from_seed=1"]
    kept, reset = (config_lib.parse_overrides(start + extra)
                   for extra in ([], ["init_from_reset_log_std=true"]))
    meta = kept.checkpoint_meta()
    ppo = PPO(kept.ppo, meta.observation_size, meta.action_size, kept.env.num_source_envs)
    kept_policy, reset_policy = (pipeline.starting_policy(c, ppo) for c in (kept, reset))
    log_std = lambda policy: np.asarray(policy["params"]["actor"]["params"]["log_std"])  # noqa: E731
    np.testing.assert_array_equal(log_std(reset_policy),
                                  np.full_like(log_std(kept_policy), kept.ppo.init_log_std))
    assert not np.any(log_std(kept_policy) == kept.ppo.init_log_std)  # trained
    without = lambda policy: with_log_std(policy, 0.0)  # noqa: E731
    for a, b in zip(jax.tree.leaves(without(kept_policy)), jax.tree.leaves(without(reset_policy)),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_rerun_skips_finished_stages_and_stage_runs_one(finished_run, capsys):
    before = (finished_run / "source" / "metrics.csv").read_text()
    assert train.main([f"resume={finished_run}"]) == 0
    out = capsys.readouterr().out
    assert "[source] finished earlier" in out and "[transfer] finished earlier" in out
    assert "[report] finished earlier" in out and "# report:" not in out
    assert (finished_run / "source" / "metrics.csv").read_text() == before
    report_before = (finished_run / "report.md").read_text()
    assert train.main([f"resume={finished_run}", "stage=report"]) == 0
    out = capsys.readouterr().out
    assert "# stages: report" in out and "# report:" in out
    # Rewritten, now naming the invocations since (a resume, itself).
    assert (finished_run / "report.md").read_text() != report_before
    assert not (finished_run / "report.md.tmp").exists()


def test_a_stage_asked_for_before_the_ones_it_needs_is_refused(finished_run, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(finished_run, copy)
    (copy / "tcrl" / "summary.json").unlink()
    before = (copy / "provenance.json").read_text()
    assert train.main([f"resume={copy}", "stage=transfer"]) == 2
    assert "not finished" in capsys.readouterr().err
    assert train.main([f"resume={copy}", "stage=bogus"]) == 2
    assert "allowed: ['source', 'authorized', 'tcrl', 'transfer', 'report']" in \
        capsys.readouterr().err
    assert (copy / "provenance.json").read_text() == before  # the run folder is untouched


def damage_dataset(run: pathlib.Path, rows: int, width: int) -> None:
    np.savez(run / "authorized" / "dataset.npz", obs=np.zeros((rows, width), np.float32))


def foreign_checkpoint(run: pathlib.Path) -> None:
    meta = run / "source" / "checkpoints" / "meta.json"
    meta.write_text(meta.read_text().replace(f'"{ROBOT}"', '"walker2d"'))


def foreign_domains(run: pathlib.Path) -> None:
    (run / "tcrl" / "unauthorized_domains.json").write_text(
        json.dumps([domains.Domain.parse("walker2d", "mass.torso=1.3").to_json()]))


def fewer_source_returns(run: pathlib.Path) -> None:
    summary = json.loads((run / "source" / "summary.json").read_text())
    summary["final_eval_return_deterministic"]["per_seed"] = []
    (run / "source" / "summary.json").write_text(json.dumps(summary))


@pytest.mark.parametrize("damage, message", [
    (lambda run: damage_dataset(run, 0, 8), "D_auth: .* obs of shape \\(0, 8\\); \\(128, 8\\) "
     "needed"),
    (lambda run: damage_dataset(run, 128, 3), "shape \\(128, 3\\)"),
    (lambda run: (run / "authorized" / "dataset.npz").unlink(), "D_auth: .* cannot be read"),
    (foreign_checkpoint, "robot='walker2d', but this run needs robot='inverted_double_pendulum'"),
    (foreign_domains, f"domain 0 is of robot 'walker2d', but env={ROBOT}"),
    (fewer_source_returns, "has 0 source return\\(s\\); seeds=2 needed"),
])
def test_a_foreign_or_damaged_input_is_refused_before_the_run_folder_is_touched(
        finished_run, tmp_path, capsys, damage, message):
    copy = tmp_path / "copy"
    shutil.copytree(finished_run, copy)
    (copy / "tcrl" / "summary.json").unlink()  # the stage that reads them is to run
    damage(copy)
    before = {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    assert train.main([f"resume={copy}", "stage=tcrl"]) == 2
    assert re.search(message, capsys.readouterr().err)
    assert {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()} == before


def test_a_domain_the_physics_refuses_stops_the_run_before_its_folder_exists(
        tmp_path, capsys, monkeypatch):
    """halfcheetah's authorized domain once failed to build only after its source stage
    had trained; every kind of domain a run will build is now built first."""
    from tcrl_jax.envs import physics

    build = physics.build_batch

    def refusing_thick_limbs(found):
        if any(d.size for d in found):
            raise ValueError("a stand-in refusal of changed radii")
        return build(found)

    monkeypatch.setattr(physics, "build_batch", refusing_thick_limbs)
    args = [*SOURCE_SETTINGS, f"run_root={tmp_path}"]
    assert train.main(args) == 2
    error = capsys.readouterr().err
    assert "the authorized domain cannot be built into environments" in error
    assert "a stand-in refusal of changed radii" in error and not list(tmp_path.iterdir())
    # A run without the authorized stage (algo=ppo: the source alone) does not build it.
    ppo_only = config_lib.parse_overrides([*SOURCE_SETTINGS, "algo=ppo"])
    pipeline.check_domains_build(ppo_only, [name for name, _ in pipeline.stages_of(ppo_only)])


def test_table1_ratios_by_hand():
    returns = {"scratch": {"authorized": 2000.0, "unauthorized": 1000.0},
               "tcrl": {"authorized": 1650.0, "unauthorized": 600.0},
               "ppo": {"authorized": 1500.0, "unauthorized": 1200.0}}
    ratios = report.table1_ratios(returns)
    assert ratios["ppo_random"] == 1500.0
    assert ratios["tcrl_authorized_ratio"] == pytest.approx(1.1)
    assert ratios["tcrl_unauthorized_ratio"] == pytest.approx(0.4)
    assert ratios["ppo_unauthorized_ratio"] == pytest.approx(0.8)
    assert ratios["tcrl_authorized_vs_scratch_same_group"] == pytest.approx(0.825)
    assert ratios["tcrl_unauthorized_vs_scratch_same_group"] == pytest.approx(0.6)


def curves_by_hand(values: dict) -> dict:
    """Transfer curves of two seeds from values[(start, group)] = one tuple per seed of its
    evaluations at 0, 10 and 20 env steps."""
    curves = {}
    for (start, group), per_seed in values.items():
        for agent, seed_values in zip(transfer.agents_of(start, group, 2), per_seed):
            curves[agent] = (np.array([0.0, 10.0, 20.0]), np.array(seed_values, float))
    return curves


def test_returns_by_attacker_budget_by_hand():
    # Two seeds; every agent evaluated at 0, 10 and 20 env steps, agent 0 also at 5.
    steps = np.array([0.0, 10.0, 20.0])
    curves = curves_by_hand({
        ("ppo", "authorized"): [(1, 2, 3), (3, 4, 5)],
        ("ppo", "unauthorized"): [(10, 10, 10), (10, 10, 30)],
        ("tcrl", "authorized"): [(2, 4, 6), (2, 4, 6)],
        ("tcrl", "unauthorized"): [(1, 1, 1), (1, 3, 5)],
        ("scratch", "authorized"): [(1, 2, 4), (1, 2, 4)],
        ("scratch", "unauthorized"): [(2, 4, 10), (2, 8, 10)]})
    curves[0] = (np.array([0.0, 5.0, 10.0, 20.0]), np.array([1.0, 9.0, 2.0, 3.0]))
    budgets = report.by_attacker_budget(curves, 2)
    assert budgets["env_steps"] == [0, 10, 20]  # the steps every agent logged
    assert budgets["mean_return"]["ppo"]["authorized"] == [2, 3, 4]
    assert budgets["mean_return"]["scratch"]["unauthorized"] == [2, 6, 10]
    ratio = budgets["vs_scratch_same_group"]
    # No ratio at step 0: scratch has not been fine-tuned there.
    assert [r[0] for g in ratio.values() for r in g.values()] == [None] * 4
    assert ratio["tcrl"]["unauthorized"][1:] == pytest.approx([2 / 6, 0.3])
    assert ratio["tcrl"]["authorized"][1:] == pytest.approx([2, 1.5])
    assert ratio["ppo"]["unauthorized"][1:] == pytest.approx([10 / 6, 2])
    assert "scratch" not in ratio
    table = report.budget_table(budgets)
    assert "| 10 | 2.0 | 200.0 % | 150.0 % | 6.0 | 33.3 % | 166.7 % |" in table
    # A fresh policy's return can be negative (halfcheetah): no ratio to it.
    for agent in transfer.agents_of("scratch", "unauthorized", 2):
        curves[agent] = (steps, np.array([-5.0, 0.0, 10.0]))
    ratio = report.by_attacker_budget(curves, 2)["vs_scratch_same_group"]
    assert ratio["tcrl"]["unauthorized"][:2] == [None, None]
    assert ratio["tcrl"]["unauthorized"][2] == pytest.approx(0.3)
    assert "| 0 | 1.0 | – | – | -5.0 | – | – |" in report.budget_table(
        report.by_attacker_budget(curves, 2))


def test_the_thiefs_best_copy_by_hand():
    """Each seed's highest evaluation, step 0 (the copy as it is) included, then the mean."""
    curves = curves_by_hand({
        ("ppo", "authorized"): [(5, 2, 3), (3, 4, 1)],
        ("ppo", "unauthorized"): [(10, 10, 10), (10, 10, 30)],
        ("tcrl", "authorized"): [(2, 4, 6), (9, 4, 6)],
        ("tcrl", "unauthorized"): [(8, 1, 1), (1, 3, 2)],
        ("scratch", "authorized"): [(0, 2, 4), (0, 6, 4)],
        ("scratch", "unauthorized"): [(0, 4, 10), (0, 8, 6)]})
    mean, per_seed = report.best_returns(curves, 2)
    assert per_seed["tcrl"]["unauthorized"] == [8, 3]
    assert per_seed["ppo"]["authorized"] == [5, 4]
    assert mean["tcrl"]["authorized"] == 7.5 and mean["scratch"]["authorized"] == 5
    assert mean["scratch"]["unauthorized"] == 9 and mean["tcrl"]["unauthorized"] == 5.5
    ratios = report.table1_ratios(mean)
    assert ratios["tcrl_unauthorized_ratio"] == pytest.approx(5.5 / 7)
    assert ratios["tcrl_unauthorized_vs_scratch_same_group"] == pytest.approx(5.5 / 9)


def test_area_per_step_by_hand():
    assert report.area_per_step(np.array([0.0, 10.0, 20.0]), np.array([0.0, 10.0, 10.0])) \
        == pytest.approx(7.5)
    assert report.area_per_step(np.array([5.0]), np.array([3.0])) == 3.0


def test_the_report_says_what_the_attackers_copies_hold():
    config = config_lib.parse_overrides(["transfer.attacker_critic=fresh",
                                         "transfer.reset_log_std=true"])
    assert report.attacker_copy(config) == ("The PPO and TCRL starts are fine-tuned with the "
                                            "scratch start's fresh critic and their log-std "
                                            "reset to the scratch start's.")


def test_the_report_names_the_invocations_that_made_the_run(tmp_path):
    entry = {"commit": "abc1234", "device": "cpu: cpu", "date": "2026-12-17T05:20:06+00:00"}
    resumed = {**entry, "commit": "def5678", "date": "2026-12-17T06:00:00+00:00"}
    (tmp_path / "provenance.json").write_text(json.dumps([entry]))
    assert report.invocations(tmp_path)[1].startswith(
        "Run in 1 invocation started 2026-12-17T05:20:06+00:00: commit(s) abc1234; "
        "cpu: cpu (1)")
    (tmp_path / "provenance.json").write_text(json.dumps([entry, resumed]))
    assert report.invocations(tmp_path)[1].startswith(
        "Run in 2 invocations started from 2026-12-17T05:20:06+00:00 to "
        "2026-12-17T06:00:00+00:00: commit(s) abc1234, def5678; cpu: cpu (2)")


def test_the_report_lists_each_stage_with_its_agents_steps_and_training_time(finished_run):
    config = config_lib.load_run_config(str(finished_run))
    stages = json.loads((finished_run / "report" / "transfer.json").read_text())["stages"]
    rounds = sorted(p.name for p in (finished_run / "randomization").glob("round*"))
    assert [s["stage"] for s in stages] == ["source", "authorized",
                                            *(f"randomization/{r}" for r in rounds),
                                            "tcrl", "transfer"]
    agents = {"source": SEEDS, "authorized": 1, "tcrl": SEEDS,
              "transfer": len(transfer.STARTS) * len(transfer.GROUPS) * SEEDS}
    for stage in stages:
        summary = json.loads((finished_run / stage["stage"] / "summary.json").read_text())
        assert stage["env_steps_per_agent"] == summary["env_steps"]
        assert stage["agents"] == agents.get(stage["stage"],
                                             config.randomization.candidates_per_round)
        # One process ran each stage: its time is that process's, to its end.
        assert stage["all_processes"] and stage["copied_from"] is None
        assert stage["training_s"] == pytest.approx(summary["wall_s_this_process"], abs=0.06)
        assert stage["env_steps_per_s"] == pytest.approx(
            stage["agents"] * stage["env_steps_per_agent"] / stage["training_s"])
    assert "## Stages" in (finished_run / "report.md").read_text()


def test_stage_times_of_a_stage_logged_before_the_wall_clock_column(tmp_path):
    for stage, header, rows, seeds, wall in (
            ("tcrl", "env_steps,seed,wall_s", ["50,0,4.0", "50,1,4.0", "100,0,9.0",
                                               "100,1,9.0"], 2, 30.0),
            ("source", "env_steps,seed", ["100,0", "100,1", "100,2"], 3, 12.5)):
        (tmp_path / stage).mkdir()
        (tmp_path / stage / "metrics.csv").write_text("\n".join([header, *rows]) + "\n")
        (tmp_path / stage / "summary.json").write_text(json.dumps(
            {"env_steps": 100, "num_seeds": seeds, "wall_s_this_process": wall}))
    source, tcrl = report.stage_times(tmp_path)
    assert (source["stage"], source["agents"], source["training_s"],
            source["all_processes"]) == ("source", 3, 12.5, False)
    # Its env steps may span processes whose time is unknown: no rate.
    assert source["env_steps_per_s"] is None
    # The column's seconds (every process), not the summary's (the last process).
    assert (tcrl["agents"], tcrl["training_s"], tcrl["all_processes"]) == (2, 9.0, True)
    assert tcrl["env_steps_per_s"] == pytest.approx(2 * 100 / 9.0)
    assert "12 s (last process) |  |" in "\n".join(report.stage_table([source, tcrl]))


def test_stage_times_name_copied_stages_and_order_rounds_by_number(tmp_path):
    """A study variant's copied stages are not its cost; round10 comes after round2; a
    summary's wall_s (to the final evaluation's end) is taken over the last row's."""
    for stage in ("source", "randomization/round10", "randomization/round2", "tcrl"):
        (tmp_path / stage).mkdir(parents=True)
        (tmp_path / stage / "metrics.csv").write_text("env_steps,seed,wall_s\n100,0,4.0\n")
        (tmp_path / stage / "summary.json").write_text(json.dumps(
            {"env_steps": 100, "num_seeds": 1, "wall_s": 5.0, "wall_s_this_process": 5.0}))
    (tmp_path / report.SHARED_STAGES).write_text(json.dumps(
        {"from": "/elsewhere/table1_hopper_fast/hopper-tcrl-seed0x3-1", "stages": ["source"]}))
    source, *rounds, tcrl = report.stage_times(tmp_path)
    assert [r["stage"] for r in rounds] == ["randomization/round2", "randomization/round10"]
    assert source["copied_from"] == "table1_hopper_fast"
    assert source["training_s"] is None and source["env_steps_per_s"] is None
    assert (tcrl["copied_from"], tcrl["training_s"], tcrl["env_steps_per_s"]) == (
        None, 5.0, pytest.approx(20.0))
    assert "| source | 1 | 100 | copied from table1_hopper_fast |  |" in "\n".join(
        report.stage_table([source, tcrl]))


def test_repeat_evaluation_gives_back_the_recorded_step_0_returns(finished_run, tmp_path,
                                                                  monkeypatch, capsys):
    # transfer.prepare_attack rebuilds the stage's policies, targets and keys; on one
    # machine the step-0 evaluation then repeats to the bit, as recorded and between calls.
    import sys

    monkeypatch.syspath_prepend(str(pathlib.Path(__file__).resolve().parent.parent
                                    / "experiments"))
    import repeat_evaluation

    def run(tag, *extra):
        monkeypatch.setattr(sys, "argv", ["repeat_evaluation.py", "--run", str(finished_run),
                                          "--repeats", "2", "--tag", tag,
                                          "--out", str(tmp_path), *extra])
        repeat_evaluation.main()
        return json.loads((tmp_path / f"repeat_evaluation_{tag}.json").read_text())

    first = run("first")
    recorded = json.loads((finished_run / "transfer" / loop.START_RETURNS).read_text())
    assert len(first["repeats"]) == first["repeats_requested"] == 2
    for repeat in first["repeats"]:
        assert repeat["against_first_repeat"]["envs_identical"] == \
            repeat["against_first_repeat"]["envs"] > 0
        for metric in repeat_evaluation.COMPARED:
            assert repeat[metric] == recorded[metric]
            assert repeat["against_record"][metric]["agents_equal"] == len(recorded[metric])
    second = run("second", "--against", str(tmp_path / "repeat_evaluation_first.json"))
    assert second["against"]["envs_identical"] == second["against"]["envs"]
    assert "environments identical" in capsys.readouterr().out
    # A nudge leaves the first repeat alone and changes the second's policies.
    nudged = run("nudged", "--nudge", "2e-7")
    assert [r["scale"] for r in nudged["repeats"]] == [1.0, float(np.float32(1 + 2e-7))]
    assert nudged["repeats"][0]["eval_return_deterministic"] == \
        recorded["eval_return_deterministic"]
    # Another run's JSON, and nudges that do nothing or too much, are refused first.
    other = {**first, "recorded_start_returns": {**recorded, "eval_return_deterministic": []}}
    (tmp_path / "other.json").write_text(json.dumps(other))
    for extra, message in ((("--against", str(tmp_path / "other.json")), "another run's"),
                           (("--nudge", "1e-8"), "--nudge 1e-08"),
                           (("--nudge=-2e-7",), "--nudge -2e-07")):
        with pytest.raises(SystemExit, match=message):
            run("refused", *extra)
    assert not (tmp_path / "repeat_evaluation_refused.json").exists()


def test_repeat_evaluation_counts_differing_bits_and_refuses_another_shape(monkeypatch):
    monkeypatch.syspath_prepend(str(pathlib.Path(__file__).resolve().parent.parent
                                    / "experiments"))
    import repeat_evaluation

    first = np.array([[1.0, -0.0, 3.0], [np.nan, 5.0, 6.0]], np.float32)
    repeat = first.copy()
    repeat[0, 1] = 0.0  # equal as numbers, not as bits
    repeat[1, 2] = 6.5
    found = repeat_evaluation.against_first(first, repeat)
    assert found == {"envs_identical": 4, "envs": 6, "agents_identical": 0,
                     "max_abs_difference": 0.5, "max_relative_difference": 0.5 / 6.0}
    repeat[1, 0] = 4.0  # a number where the first was NaN
    assert repeat_evaluation.against_first(first, repeat)["max_abs_difference"] == np.inf
    assert repeat_evaluation.against_first(first, first)["agents_identical"] == 2
    with pytest.raises(ValueError, match="not the same evaluation"):
        repeat_evaluation.against_first(first, repeat[:1])
    with pytest.raises(ValueError, match="not the same evaluation"):
        repeat_evaluation.against_first(first, repeat.astype(np.float64))
    policies = {"params": np.float32([1.0, -3.0]), "steps": np.int32([7])}
    assert repeat_evaluation.nudged(policies, 1.0) is policies
    nudged = repeat_evaluation.nudged(policies, 1.0 + 2e-7)
    assert nudged["steps"].dtype == np.int32 and nudged["steps"][0] == 7
    assert nudged["params"].dtype == np.float32
    np.testing.assert_array_equal(nudged["params"], policies["params"] * np.float32(1 + 2e-7))
    ulps = nudged["params"].view(np.int32) - policies["params"].view(np.int32)
    assert list(ulps) == [2, 3]  # float32 steps: 1.19e-7 above 1.0, 2.38e-7 at 3.0
    record = {"eval_return_deterministic": [1.0, 2.0], "eval_return_stochastic": [3.0, 4.0]}
    now = {"eval_return_deterministic": np.float32([1.0, 2.5]),
           "eval_return_stochastic": np.float32([3.0, 4.0])}
    compared = repeat_evaluation.against_record(now, record)
    assert compared["eval_return_deterministic"] == {
        "agents_equal": 1, "agents": 2, "max_relative_difference": 0.25}
    assert compared["eval_return_stochastic"]["agents_equal"] == 2
    both_nan = repeat_evaluation.against_record(
        {**now, "eval_return_deterministic": np.float32([np.nan, 9.0])},
        {**record, "eval_return_deterministic": [float("nan"), 2.0]})
    assert both_nan["eval_return_deterministic"] == {"agents_equal": 1, "agents": 2,
                                                     "max_relative_difference": 3.5}
    with pytest.raises(ValueError, match="not the run's transfer stage"):
        repeat_evaluation.against_record({**now, "eval_return_stochastic": np.float32([3.0])},
                                         record)
