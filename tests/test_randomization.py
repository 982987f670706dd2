"""Algorithm 1: the screening rule, the vectorized sweep against sequential fine-tunes,
the domains artifact and its checks."""

import json

import jax
import numpy as np
import pytest

from tcrl_jax import checkpoint, loop, pipeline, randomization
from tcrl_jax import config as config_lib
from tcrl_jax.agents.ppo import PPO
from tcrl_jax.envs import batched
from smoke_run import SAME_WORKER, ROBOT, SOURCE_SETTINGS

pytestmark = SAME_WORKER

STEPS = [100, 200, 300, 400]


@pytest.mark.parametrize("returns, accepted, time, reason", [
    ([10, 50, 85, 90], True, 300, "reached it at 300 <= T_threshold"),
    ([10, 20, 30, 85], False, 400, "reached it at 400 env steps > T_threshold = 300"),
    ([10, 20, 30, 40], False, None, "never reached tau \\* r_source = 80.0"),
])
def test_the_screening_rule_on_synthetic_curves(returns, accepted, time, reason):
    decision = randomization.screen(STEPS, returns, r_source=100.0, tau=0.8, threshold=300)
    assert decision["accepted"] is accepted and decision["converge_time"] == time
    assert decision["f_r"] == pytest.approx(returns[-1] / 100.0)
    assert pytest.approx(decision["r_target"]) == returns[-1]
    assert __import__("re").search(reason, decision["reason"])


def test_a_candidate_its_policy_already_masters_converges_at_step_0():
    decision = randomization.screen([0, *STEPS], [85, 60, 90, 90, 95], r_source=100.0,
                                    tau=0.8, threshold=300)
    assert decision["accepted"] and decision["converge_time"] == 0


def tiny_config(**changes) -> config_lib.Config:
    args = [*SOURCE_SETTINGS, "randomization.candidates_per_round=2",
            "randomization.max_rounds=1", "randomization.threshold_fraction=1.0",
            "randomization.eval_every=512"]
    return config_lib.parse_overrides(args + [f"{k}={v}" for k, v in changes.items()])


@pytest.fixture(scope="module")
def screened(tmp_path_factory):
    config = tiny_config()
    run_dir = tmp_path_factory.mktemp("run")
    pipeline.run_source_stage(config, run_dir)
    try:
        artifact = randomization.run_randomization_stage(config, run_dir)
    except randomization.ScreeningError:  # none accepted: the artifact is still written
        artifact = json.loads((run_dir / "randomization" / randomization.ARTIFACT).read_text())
    return config, run_dir, artifact


def test_the_sweep_equals_sequential_fine_tunes_with_the_same_keys(screened):
    config, run_dir, artifact = screened
    candidates = randomization.sample_candidates(config, 0)
    entries = sorted(artifact["accepted"] + artifact["rejected"],
                     key=lambda e: [d.to_json() for d in candidates].index(e["domain"]))
    assert len(entries) == 2 and [e["domain"] for e in entries] == [d.to_json()
                                                                    for d in candidates]
    n = config.env.num_source_envs
    ppo = PPO(config.ppo, *randomization._sizes(config), n)
    swept = checkpoint.load_policy(run_dir / "randomization" / "round0",
                                   ppo.policy_template())
    pool = checkpoint.load_policy(run_dir / "source", ppo.policy_template())
    key = jax.random.fold_in(jax.random.key(config.seed + 6), 0)
    keys = jax.random.split(jax.random.split(jax.random.fold_in(key, 1))[0], 2)
    for i, (domain, entry) in enumerate(zip(candidates, entries)):
        env = batched.make_env([domain], n, config.env.episode_length)
        start = jax.tree.map(lambda x: x[entry["policy_seed"]][None], pool)
        state = loop.init_seeds(ppo, env, keys[i:i + 1], start)
        collects = config.ppo.total_env_steps // config.ppo.steps_per_collect
        state, _ = loop.train_chunk(ppo, env, state, collects)
        for got, want in zip(jax.tree.leaves(swept["params"]), jax.tree.leaves(state.params)):
            np.testing.assert_allclose(np.asarray(got[i]), np.asarray(want[0]), rtol=2e-4,
                                       atol=2e-5)
    assert (run_dir / "randomization" / "screening.png").stat().st_size > 5_000


def test_each_decision_counts_from_the_starting_policys_evaluation(screened):
    """Step 0 of a screening curve is the policy drawn from P_model, evaluated on its
    candidate before the fine-tune, as the sweep's own evaluations are keyed."""
    config, run_dir, artifact = screened
    round_dir = run_dir / "randomization" / "round0"
    before = json.loads((round_dir / loop.START_RETURNS).read_text())
    candidates = randomization.sample_candidates(config, 0)
    ppo = PPO(config.ppo, *randomization._sizes(config), config.env.num_source_envs)
    pool = checkpoint.load_policy(run_dir / "source", ppo.policy_template())
    entries = sorted(artifact["accepted"] + artifact["rejected"],
                     key=lambda e: [d.to_json() for d in candidates].index(e["domain"]))
    starts = jax.tree.map(lambda x: x[np.array([e["policy_seed"] for e in entries])], pool)
    eval_env = loop.PerSeed.split(batched.make_env(candidates, 2 * config.eval_episodes,
                                                   config.env.episode_length),
                                  2 * config.eval_episodes)
    key = jax.random.fold_in(jax.random.key(config.seed + 6), 0)
    eval_key = jax.random.split(jax.random.fold_in(key, 1))[1]
    plain = loop.evaluate_seeds(ppo, eval_env, starts, jax.random.fold_in(eval_key, 0))
    np.testing.assert_allclose(before["eval_return_deterministic"],
                               np.asarray(plain["eval_return_deterministic"]), rtol=1e-5)
    summary = json.loads((round_dir / loop.SUMMARY).read_text())
    steps = [0] + [e["env_steps"] for e in summary["evaluations"]]
    for i, entry in enumerate(entries):
        returns = [before["eval_return_deterministic"][i]] + [
            e["eval_return_deterministic"][i] for e in summary["evaluations"]]
        decision = randomization.screen(steps, returns, entry["r_source"], artifact["tau"],
                                        artifact["threshold_env_steps"])
        assert {k: entry[k] for k in decision} == decision


def test_the_artifact_records_every_candidate_and_round_trips(screened, tmp_path):
    config, run_dir, artifact = screened
    assert artifact["robot"] == ROBOT and artifact["tau"] == 0.7
    assert artifact["threshold_env_steps"] == 2048
    for entry in artifact["accepted"] + artifact["rejected"]:
        assert {"domain", "converge_time", "f_r", "reason", "policy_seed", "round"} <= set(entry)
    # Rerun: finished rounds are read back, not retrained; the decisions are the same.
    if artifact["complete"]:
        again = randomization.run_randomization_stage(config, run_dir)
        assert again["accepted"] + again["rejected"] == artifact["accepted"] + artifact["rejected"]
    else:
        with pytest.raises(randomization.ScreeningError, match="accepted 0 of"):
            randomization.run_randomization_stage(config, run_dir)
    # filter=false: the first candidates, unscreened; the TCRL stage reads them.
    unscreened = tiny_config(**{"randomization.filter": "false"})
    randomization.run_randomization_stage(unscreened, tmp_path)
    (domain,) = randomization.accepted_domains(tmp_path, ROBOT, 1)
    assert domain == randomization.sample_candidates(unscreened, 0)[0]
    path = tmp_path / "randomization" / randomization.ARTIFACT
    loaded = tiny_config(**{"domains.unauthorized": str(path)}).unauthorized_domains()
    assert loaded == [domain]
    with pytest.raises(randomization.ScreeningError, match=f"robot '{ROBOT}', but env=walker2d"):
        randomization.accepted_domains(tmp_path, "walker2d", 1)
    with pytest.raises(randomization.ScreeningError, match="1 accepted domains; 3 needed"):
        randomization.accepted_domains(tmp_path, ROBOT, 3)
    with pytest.raises(config_lib.ConfigError, match=f"domain 0 is of robot '{ROBOT}', but env=walker2d"):
        tiny_config(**{"env": "walker2d", "domains.unauthorized": str(path)})


@pytest.mark.parametrize("changes, message", [
    ({"randomization.tau": "1.5"}, r"randomization.tau=1.5 must be in \(0, 1\]"),
    ({"randomization.threshold_fraction": "0"}, "threshold_fraction=0.0 gives T_threshold=0"),
    ({"seeds": "1"}, "seeds=1, at least 2 needed"),
    ({"randomization.filter": "false", "env.num_unauthorized_domains": "4",
      "env.envs_per_domain": "1"}, "candidates_per_round=2 must be >= "
                                   "env.num_unauthorized_domains=4"),
    ({"randomization.max_rounds": "0"}, "randomization.max_rounds=0 must be >= 1"),
    ({"domains.mass_scale": "0.5"}, "mass_scale"),
])
def test_bad_screening_settings_are_refused_before_compilation(changes, message):
    with pytest.raises(config_lib.ConfigError, match=message):
        tiny_config(**changes)
