"""experiments/learning.py: brax's PPO is given our batch and update settings."""

import json
import os
import pathlib
import subprocess
import sys
import types

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))

import learning  # noqa: E402
from tcrl_jax import config as config_lib  # noqa: E402


@pytest.mark.parametrize("preset", ["fast", "paper", "smoke"])
def test_brax_collects_and_updates_as_our_preset_does(preset):
    config = config_lib.parse_overrides(["env=hopper", f"preset={preset}", "algo=ppo"])
    ppo, num_envs = config.ppo, config.env.num_source_envs
    settings = learning.brax_settings(ppo, num_envs)
    # brax: one training step unrolls batch_size x num_minibatches environment
    # sequences of unroll_length steps, from num_envs environments.
    per_update = settings["batch_size"] * settings["num_minibatches"] * settings["unroll_length"]
    assert per_update == ppo.steps_per_collect
    assert settings["batch_size"] * settings["num_minibatches"] == num_envs
    assert settings["batch_size"] * settings["unroll_length"] == ppo.minibatch_size
    assert settings["num_updates_per_batch"] == ppo.epochs
    assert (settings["learning_rate"], settings["discounting"], settings["clipping_epsilon"]) \
        == (ppo.learning_rate, ppo.gamma, ppo.clip_eps)
    assert settings["reward_scaling"] == 1.0  # brax's default unless asked otherwise


def test_a_minibatch_count_brax_cannot_form_is_refused():
    config = config_lib.parse_overrides(["env=hopper", "algo=ppo", "env.num_source_envs=48",
                                         "ppo.steps_per_collect=3072", "ppo.minibatch_size=96"])
    # 32 minibatches of 96 transitions: brax would need whole unrolls of 48 / 32 envs.
    with pytest.raises(ValueError, match="32 minibatches per collect must divide num_envs=48"):
        learning.brax_settings(config.ppo, config.env.num_source_envs)


def test_the_budget_is_whole_collects_between_evaluations_for_both():
    assert learning.equal_budget(3_000_000, 65536, 10) == (3_276_800, 327_680)
    assert learning.equal_budget(2048, 256, 2) == (2048, 1024)
    total, between = learning.equal_budget(1, 2048, 3)
    assert (total, between) == (6144, 2048)


def test_a_comparison_is_not_continued_under_other_settings(tmp_path, monkeypatch):
    import json

    import pipeline_run

    monkeypatch.setattr(pipeline_run, "RUNS", tmp_path)
    chosen = ["algo=ppo", "preset=smoke", "seeds=2", "ppo.total_env_steps=2048"]
    config = config_lib.parse_overrides(["env=hopper", *chosen])
    run_dir = tmp_path / "learning_hopper_t" / "run"
    run_dir.mkdir(parents=True)
    saved = config_lib.parse_overrides(["env=hopper", *chosen, f"run_root={run_dir.parent}"])
    raw = config_lib.to_dict(saved)
    del raw["transfer"]["eval_every"]  # saved by a version before that key: its default
    (run_dir / "config.json").write_text(json.dumps(raw))
    settings = learning.brax_settings(config.ppo, config.env.num_source_envs)
    learning.check_same_comparison({"overrides": chosen}, tmp_path / "r.json",
                                   "learning_hopper_t", config, chosen, settings)  # accepted
    other = ["algo=ppo", "preset=smoke", "seeds=3", "ppo.total_env_steps=2048"]
    with pytest.raises(SystemExit, match="holds a comparison with"):
        learning.check_same_comparison({"overrides": chosen}, tmp_path / "r.json",
                                       "learning_hopper_t", config, other, settings)
    with pytest.raises(SystemExit, match=r"started with other \['seeds'\]"):
        learning.check_same_comparison({}, tmp_path / "r.json", "learning_hopper_t",
                                       config_lib.parse_overrides(["env=hopper", *other]), other,
                                       settings)
    # brax seeds run with another reward factor are not mixed with new ones; a file
    # from before the factor was recorded ran with brax's default and continues.
    old_settings = {k: v for k, v in settings.items() if k != "reward_scaling"}
    with_brax = {"overrides": chosen, "brax_settings": old_settings,
                 "parts": {"brax": {"seeds": [{"seed": 0}]}}}
    learning.check_same_comparison(with_brax, tmp_path / "r.json", "learning_hopper_t",
                                   config, chosen, settings)
    scaled = learning.brax_settings(config.ppo, config.env.num_source_envs, reward_scaling=0.1)
    with pytest.raises(SystemExit, match="holds brax seeds run with"):
        learning.check_same_comparison(with_brax, tmp_path / "r.json", "learning_hopper_t",
                                       config, chosen, scaled)


def test_a_comparison_recorded_before_a_default_changed_continues_only_as_it_ran(tmp_path):
    chosen = ["algo=ppo", "preset=smoke", "seeds=2", "ppo.total_env_steps=2048"]
    recorded = config_lib.to_dict(config_lib.parse_overrides(["env=hopper", *chosen]))
    del recorded["env"]["line_search_iterations"]  # before the key: the own solver setting
    previous = {"overrides": chosen, "config": recorded}
    now = config_lib.parse_overrides(["env=hopper", *chosen])
    settings = learning.brax_settings(now.ppo, now.env.num_source_envs)
    assert now.env.line_search_iterations != 0  # the default changed since
    with pytest.raises(SystemExit, match=r"configured with other \['env'\]"):
        learning.check_same_comparison(previous, tmp_path / "r.json", "learning_hopper_t",
                                       now, chosen, settings)
    pinned = [*chosen, "env.line_search_iterations=0"]
    learning.check_same_comparison(previous, tmp_path / "r.json", "learning_hopper_t",
                                   config_lib.parse_overrides(["env=hopper", *pinned]), pinned,
                                   settings)  # other overrides, the configuration it ran


def test_brax_seeds_left_are_run_at_most_per_call():
    finished = [{"seed": 1}]
    assert learning.brax_seeds_to_run(finished, 3, 0) == [0, 2]
    assert learning.brax_seeds_to_run(finished, 3, 1) == [0]
    assert learning.brax_seeds_to_run([{"seed": s} for s in range(3)], 3, 2) == []


def test_a_brax_seed_starts_only_where_the_longest_so_far_fits_in_the_budget_left():
    assert learning.brax_seed_fits([], 1.0)
    assert not learning.brax_seed_fits([], 0.0)
    finished = [{"seed": 0, "wall_s": 475.0}, {"seed": 1, "wall_s": 300.0}]
    assert learning.brax_seed_fits(finished, 475.0)
    assert not learning.brax_seed_fits(finished, 474.0)
    # A seed's final evaluation runs within the call too.
    evaluated = [{"seed": 0, "wall_s": 400.0, "final_evaluation_s": 50.0}]
    assert learning.brax_seed_fits(evaluated, 450.0)
    assert not learning.brax_seed_fits(evaluated, 449.0)


@pytest.mark.parametrize("flag, value", [("--brax-reward-scaling", "0"),
                                         ("--brax-reward-scaling", "nan"),
                                         ("--brax-reward-scaling", "inf"),
                                         ("--seeds", "0"),
                                         ("--eval-reserve-s", "-1"),
                                         ("--eval-reserve-s", "nan"),
                                         ("--eval-reserve-s", "540.0")])
def test_bad_arguments_are_refused_before_anything_runs(monkeypatch, tmp_path, flag, value):
    monkeypatch.setattr(sys, "argv", ["learning.py", flag, value, "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match=f"{flag}={value}"):
        learning.main()
    assert not any(tmp_path.iterdir())


def test_a_call_starts_no_brax_seed_its_budget_cannot_hold(monkeypatch, tmp_path):
    clock = {"now": 0.0}
    ran = []

    def fake_seed(config, settings, seed, env_steps, evals):
        ran.append(seed)
        clock["now"] += 400.0  # each seed takes 400 s of the call
        final = {"eval_return_deterministic": 1.0, "eval_return_stochastic": 1.0}
        return {"seed": seed, "wall_s": 400.0, "final": final, "curve": [], "env_steps": 0}

    monkeypatch.setattr(learning, "time",
                        types.SimpleNamespace(perf_counter=lambda: clock["now"]))
    monkeypatch.setattr(learning, "run_brax_seed", fake_seed)
    monkeypatch.setattr(learning, "plot", lambda result, path: None)
    monkeypatch.setattr(sys, "argv", ["learning.py", "--parts", "brax", "--preset", "smoke",
                                      "--seeds", "3", "--budget-s", "700",
                                      "--out", str(tmp_path), "--tag", "t"])
    learning.main()
    assert ran == [0]  # 300 s left after seed 0: seed 1 would overrun the call
    learning.main()  # the next call runs the next seed, then stops again
    assert ran == [0, 1]
    result = json.loads((tmp_path / "learning_hopper_t.json").read_text())
    assert [run["seed"] for run in result["parts"]["brax"]["seeds"]] == [0, 1]


def test_our_run_gets_the_budget_less_the_evaluation_reserve_the_stop_notice_and_travels_packed(
        monkeypatch, tmp_path):
    clock = {"now": 0.0}
    calls = []
    carry, out = tmp_path / "carry", tmp_path / "out"
    carry.mkdir()
    (carry / "learning_hopper_t.tgz").write_bytes(b"an earlier call's archive")

    def fake_run_ours(config, overrides, name, budget_s, tar, notice_s):
        calls.append(("run", name, budget_s, tar, notice_s))
        return None  # not finished in this call

    monkeypatch.setattr(learning, "time",
                        types.SimpleNamespace(perf_counter=lambda: clock["now"]))
    monkeypatch.setattr(learning.pipeline_run, "unpack",
                        lambda name, carried: calls.append(("unpack", name, carried)))
    monkeypatch.setattr(learning, "run_ours", fake_run_ours)
    monkeypatch.setattr(learning, "plot", lambda result, path: None)
    monkeypatch.setattr(sys, "argv", ["learning.py", "--parts", "ours", "--preset", "smoke",
                                      "--budget-s", "500", "--eval-reserve-s", "120",
                                      "--stop-notice-s", "90",
                                      "--unpack-dir", str(carry), "--tar-dir", str(out),
                                      "--out", str(out), "--tag", "t"])
    learning.main()
    assert calls == [("unpack", "learning_hopper_t", carry / "learning_hopper_t.tgz"),
                     ("run", "learning_hopper_t", 380.0, str(out / "learning_hopper_t.tgz"), 90.0)]


def test_deterministic_ops_is_set_before_jax_starts_in_a_fresh_process(tmp_path):
    # A fresh process: this one's jax has started, which deterministic_ops=true refuses.
    code = """import os, sys
sys.path.insert(0, "experiments")
import learning

def reached(*args):
    raise SystemExit("reached brax with XLA_FLAGS=" + os.environ.get("XLA_FLAGS", ""))

learning.run_brax_seed = reached
sys.argv = ["learning.py", "--parts", "brax", "--preset", "smoke", "--seeds", "1",
            "--out", sys.argv[1], "--set", "deterministic_ops=true"]
learning.main()
"""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    result = subprocess.run([sys.executable, "-c", code, str(tmp_path)], env=env,
                            cwd=pathlib.Path(__file__).resolve().parent.parent,
                            capture_output=True, text=True, timeout=300)
    assert "reached brax with XLA_FLAGS=--xla_gpu_deterministic_ops=true" in result.stderr, \
        result.stderr[-2000:]
