"""key=value parsing onto the typed config, presets, and refusal of bad input."""

import dataclasses
import json
import os
import subprocess
import sys

import pytest

from tcrl_jax import config as config_lib
from tcrl_jax import train
from tcrl_jax.envs import registry


def test_overrides_land_on_typed_fields():
    config = config_lib.parse_overrides(
        ["env=walker2d", "algo=ppo", "seed=3", "env.num_source_envs=16", "domains.mass_scale=1.2",
         "domains.randomize=mass,size"])
    assert config.env.name == "walker2d" and config.seed == 3
    assert config.env.num_source_envs == 16 and config.domains.mass_scale == 1.2
    assert config.domains.randomize == ("mass", "size")
    assert config.authorized_domain().size == {"torso_geom": 0.10}


def test_preset_applies_first_then_overrides_win():
    config = config_lib.parse_overrides(["env.num_source_envs=8", "preset=smoke", "algo=ppo"])
    assert config.preset == "smoke"
    assert config.env.num_source_envs == 8  # the user's value, whatever the order
    assert config.env.episode_length == config_lib.PRESETS["smoke"]["env.episode_length"]


def test_every_preset_is_a_valid_configuration_of_every_robot_and_algo():
    from tcrl_jax.envs import registry

    for robot in sorted(registry.ROBOTS):
        for preset in sorted(set(config_lib.PRESETS) - {"maze"}):
            for algo in config_lib.ALGOS:
                config = config_lib.parse_overrides([f"env={robot}", f"preset={preset}",
                                                     f"algo={algo}"])
                assert (config.env.name, config.preset, config.algo) == (robot, preset, algo)
    assert config_lib.parse_overrides(["env=maze"]).preset == "maze"


@pytest.mark.parametrize("args, message", [
    (["env=hoper"], "env='hoper' is not a known environment.*hopper"),
    (["preset=huge"], "unknown preset 'huge'.*smoke"),
    (["env.colour=red"], "unknown key 'env.colour'.*env.num_source_envs"),
    (["colour=red"], "unknown key 'colour'"),
    (["seed=one"], "seed='one': expected int"),
    (["ppo.minibatch_size=100"], "minibatch_size=100 must divide"),
    (["ppo.steps_per_collect=100"], "multiple of the number of environments"),
    (["ppo.hidden=64,x"], "ppo.hidden='64,x': expected int values separated by commas"),
    (["ppo.hidden=(64,64)"], "without brackets \\(e.g. ppo.hidden=64,64\\)"),
    (["ppo.hidden="], "ppo.hidden=\\(empty\\): expected one or more layer widths >= 1"),
    (["ppo.hidden=0,64"], "ppo.hidden=0,64: expected one or more layer widths >= 1"),
    (["tcrl.lam=nan"], "tcrl.lam='nan': expected a finite number"),
    (["tcrl.alpha=inf"], "tcrl.alpha='inf': expected a finite number"),
    (["ppo.learning_rate=-inf"], "ppo.learning_rate='-inf': expected a finite number"),
    (["domains.randomize="], "randomize=\\(empty\\) varies nothing"),
    (["domains.randomize=mass,damping", "domains.mass_scale=1", "domains.damping_scale=1"],
     "randomize=mass,damping varies nothing"),
    (["stage="], "stage= is empty: give stage=<stage name>"),
    (["resume="], "resume= is empty: give resume=<run folder>"),
    (["seed"], "expected key=value"),
    (["env.num_source_envs=0"], "num_source_envs=0 must be >= 1"),
    (["env.line_search_iterations=-1"], "env.line_search_iterations=-1 must be >= 1, or 0"),
    (["domains.damping_scale=0.9"], "damping_scale=0.9 must be >= 1"),
    (["domains.size_delta=0.06"], "size_delta=0.06 makes .* non-positive"),
    (["domains.authorized=size.torso=0.1"], "unknown sized geom 'torso'"),
    (["domains.authorized=mass.torso=1"], "equals the source domain"),
    (["algo=sac"], "algo='sac' is not known.*ppo"),
    (["seeds=0"], "seeds=0 must be >= 1"),
    (["eval_every=-1"], "eval_every=-1 must be >= 0"),
    (["eval_mode=async"], "eval_mode='async'; allowed: \\['auto', 'alongside', 'separate'\\]"),
    (["env=maze", "eval_mode=alongside"], "env=maze evaluates separately"),
    (["tcrl.start=pretrained"], "tcrl.start='pretrained'; allowed: \\['random', 'source'\\]"),
    (["env=maze", "tcrl.start=source"], "tcrl.start=source is for the MuJoCo robots"),
    (["tcrl.reverse_surrogate=clipped"], "tcrl.reverse_surrogate='clipped'; allowed: "
     "\\['literal', 'negated_advantage'\\]"),
    (["env=maze", "tcrl.reverse_surrogate=negated_advantage"], "is for the PPO version"),
    (["tcrl.reverse_optimizer=true", "tcrl.eta_is_learning_rate=false"],
     "cannot go with tcrl.eta_is_learning_rate=false"),
    (["env=maze", "tcrl.reverse_optimizer=true", "tcrl.eta_is_learning_rate=true"],
     "reverse_optimizer=true is for the PPO version"),
    (["env=maze", "tcrl.reverse_through_log_std=false"],
     "reverse_through_log_std=false is for the PPO version"),
    (["env=maze", "tcrl.reverse_through_features=false"],
     "reverse_through_features=false is for the PPO version"),
    (["env=maze", "tcrl.mmd_through_source_features=false"],
     "mmd_through_source_features=false is for the PPO version"),
    (["env=maze", "tcrl.advantage_mmd_bonus=true"],
     "advantage_mmd_bonus=true is for the PPO version"),
    (["env=maze", "tcrl.mmd_samples=32"], "mmd_samples=32 is for the PPO version"),
    (["steps_per_log=3000"], "steps_per_log=3000 must be a positive multiple"),
    (["authorized_dataset_steps=-1"], "authorized_dataset_steps=-1 must be 0 \\(one episode "
     "length\\) or, times env.num_source_envs=32, at least authorized_dataset_size=2048"),
    (["authorized_dataset_steps=63"], "authorized_dataset_steps=63 must be 0"),
    (["env=maze", "authorized_dataset_steps=31"], "env.num_source_envs=16, at least "
     "authorized_dataset_size=512"),
    (["resume=/nonexistent/run"], "resume=/nonexistent/run: no such run folder"),
    (["resume=/tmp", "seed=1"], "takes no other keys"),
    (["stage=report"], "stage=report runs one stage of an existing run: give resume="),
    (["transfer.num_unauthorized_domains=5"], "must be >= 1 and divide env.num_source_envs=32"),
    (["transfer.eval_domains=40"], "transfer.eval_domains=40 must be in \\[1, "),
    (["transfer.eval_every=-5"], "transfer.eval_every=-5 must be >= 0 \\(0: eval_every=150000\\)"),
    (["transfer.attacker_critic=none"], "transfer.attacker_critic='none'; allowed: "
     "\\['inherited', 'fresh'\\]"),
    (["env=maze", "transfer.attacker_critic=fresh"], "has no critic"),
    (["env=maze", "transfer.reset_log_std=true"], "has no log-std"),
    (["matmul_precision=tf32"], "matmul_precision='tf32'; allowed: \\['default', 'high', "
     "'highest'\\]"),
    (["init_from=/nonexistent/run"], "no checkpoint found at /nonexistent/run"),
    (["init_from_reset_log_std=true"], "give init_from=DIR too"),
    (["distributed.num_processes=2"], "coordinator='' \\(one process\\): give "
     "distributed.coordinator=HOST:PORT"),
    (["distributed.coordinator=auto", "distributed.process_id=1"], "found by jax"),
    (["distributed.coordinator=node0"], "'node0': expected HOST:PORT"),
    (["distributed.coordinator=node0:99999"], "a port in 1-65535"),
    (["distributed.coordinator=node0:1234", "distributed.num_processes=2",
      "distributed.process_id=2"], "process_id=2 must be in 0 .. 1"),
])
def test_bad_input_is_refused_naming_what_is_allowed(args, message):
    with pytest.raises(config_lib.ConfigError, match=message):
        config_lib.parse_overrides(args)


def test_d_auth_is_drawn_from_one_episode_length_or_the_steps_given_and_never_fewer():
    config = config_lib.parse_overrides([])
    assert config.authorized_rollout_steps(1000) == 1000  # 0: the episode length
    assert config.authorized_rollout_steps(10) == 2048 // 32  # enough for the size
    assert config_lib.parse_overrides(["authorized_dataset_steps=64"]).authorized_rollout_steps(
        1000) == 64


def test_a_configuration_saved_before_the_d_auth_span_existed_reads_as_its_span():
    """Runs made before `authorized_dataset_steps` drew D_auth from a rollout's first
    size / num_envs steps; their saved configuration reads as that span, and a saved
    value is kept."""
    saved = config_lib.to_dict(config_lib.parse_overrides(["env=maze"]))
    assert config_lib.from_dict(saved).authorized_dataset_steps == 0
    del saved["authorized_dataset_steps"]
    assert config_lib.from_dict(saved).authorized_dataset_steps == 512 // 16


def test_a_configuration_saved_before_the_solver_cap_existed_reads_as_the_own_setting():
    """Runs made before `env.line_search_iterations` ran each environment's own solver
    setting (0), not today's default cap; a saved value is kept, the maze takes the
    default and refuses any other."""
    assert config_lib.Config().env.line_search_iterations == 4
    saved = config_lib.to_dict(config_lib.parse_overrides(["env=halfcheetah"]))
    assert config_lib.from_dict(saved).env.line_search_iterations == 4
    del saved["env"]["line_search_iterations"]
    assert config_lib.from_dict(saved).env.line_search_iterations == 0
    config_lib.parse_overrides(["env=maze"])
    maze = config_lib.to_dict(config_lib.parse_overrides(["env=maze"]))
    del maze["env"]["line_search_iterations"]
    config_lib.from_dict(maze).validate()  # a maze run saved before the key resumes
    with pytest.raises(config_lib.ConfigError, match="env.line_search_iterations is for the"):
        config_lib.parse_overrides(["env=maze", "env.line_search_iterations=0"])


def test_bad_files_named_by_the_configuration_are_refused(tmp_path):
    source_equal = tmp_path / "source_equal.json"
    source_equal.write_text('[{"robot": "hopper", "mass": {"torso": 2.0}}, {"robot": "hopper"}]')
    artifact = tmp_path / "artifact.json"
    artifact.write_text('{"robot": "hopper", "rejected": []}')
    tcrl = ["env=hopper", "env.num_unauthorized_domains=2", "env.envs_per_domain=16"]
    with pytest.raises(config_lib.ConfigError, match="domain 1 equals the source domain"):
        config_lib.parse_overrides([*tcrl, f"domains.unauthorized={source_equal}"])
    with pytest.raises(config_lib.ConfigError, match="keys \\['rejected', 'robot'\\]"):
        config_lib.parse_overrides([*tcrl, f"domains.unauthorized={artifact}"])
    run = tmp_path / "run"
    run.mkdir()
    (run / config_lib.RUN_CONFIG).write_text('{"seeds": 2, "env": {"colour": 1}')
    with pytest.raises(config_lib.ConfigError, match="not a configuration this version can read"):
        config_lib.parse_overrides([f"resume={run}"])
    (run / config_lib.RUN_CONFIG).write_text('{"env": {"colour": 1}}')
    with pytest.raises(config_lib.ConfigError, match="unknown key 'colour'"):
        config_lib.parse_overrides([f"resume={run}"])
    # A checkpoints folder whose first save never completed (its metadata comes first):
    # refused before the run starts.
    unfinished = tmp_path / "unfinished" / "checkpoints"
    unfinished.mkdir(parents=True)
    meta = dataclasses.asdict(config_lib.Config().checkpoint_meta("ppo"))
    (unfinished / "meta.json").write_text(json.dumps({**meta, "shapes": {}}))
    with pytest.raises(config_lib.ConfigError, match="init_from=.*no completed checkpoint step"):
        config_lib.parse_overrides(["env=hopper", "algo=ppo", f"init_from={unfinished}"])


def test_cli_prints_the_resolved_config_and_rejects_bad_keys(capsys, tmp_path):
    assert train.main(["env=hopper", "seed=7", "dry_run=true", f"run_root={tmp_path}"]) == 0
    out = capsys.readouterr().out
    assert "env.name=hopper" in out and "seed=7" in out
    assert train.main(["env.bogus=1", f"run_root={tmp_path}"]) == 2
    assert "unknown key 'env.bogus'" in capsys.readouterr().err
    assert train.main(["ppo.minibatch_size=100", f"run_root={tmp_path}"]) == 2
    assert "minibatch_size=100 must divide" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # bad input leaves no run folder behind


def test_the_compile_cache_is_a_launch_setting_given_again_on_resume(tmp_path):
    config = config_lib.parse_overrides(["env=hopper", f"compile_cache={tmp_path / 'c'}"])
    assert config.compile_cache == str(tmp_path / "c")
    saved = config_lib.to_dict(config)
    assert "compile_cache" not in saved  # not what the run computes
    (tmp_path / config_lib.RUN_CONFIG).write_text(json.dumps(saved))
    resumed = config_lib.parse_overrides([f"resume={tmp_path}", "compile_cache="])
    assert resumed.compile_cache == "" and resumed.resume == str(tmp_path)
    assert config_lib.parse_overrides([f"resume={tmp_path}"]).compile_cache == \
        config_lib.DEFAULT_COMPILE_CACHE
    with pytest.raises(config_lib.ConfigError, match="but stage=, compile_cache= and "
                       "distributed.\\* \\(got \\['seed'\\]\\)"):
        config_lib.parse_overrides([f"resume={tmp_path}", "seed=1"])


def test_a_compile_cache_that_cannot_be_made_is_refused_before_anything_is_built(
        capsys, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    runs = tmp_path / "runs"
    assert train.main(["env=hopper", f"compile_cache={blocker / 'cache'}",
                       f"run_root={runs}"]) == 2
    assert f"compile_cache='{blocker / 'cache'}': cannot create it" in capsys.readouterr().err
    assert not runs.exists()


def test_the_default_compile_cache_yields_to_jax_s_own_and_an_unusable_one_is_a_note(
        capsys, monkeypatch, tmp_path):
    import jax

    before = jax.config.jax_compilation_cache_dir
    assert before  # tests/conftest.py's session cache
    train.set_compile_cache(config_lib.DEFAULT_COMPILE_CACHE)
    assert jax.config.jax_compilation_cache_dir == before
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    monkeypatch.setattr(config_lib, "DEFAULT_COMPILE_CACHE", str(blocker / "cache"))
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        train.set_compile_cache(str(blocker / "cache"))  # the default, unusable here
        assert jax.config.jax_compilation_cache_dir is None
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
    assert f"# no compile cache in {blocker / 'cache'}: cannot create it" in \
        capsys.readouterr().out


def test_the_compile_cache_is_set_before_the_first_program_compiles(tmp_path):
    # Validating a configuration compiles small programs; a cache named after that would
    # be ignored by jax, which fixes its cache at the first compile.
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    cache = tmp_path / "cache"
    result = subprocess.run([sys.executable, "-m", "tcrl_jax.train", "env=hopper",
                             "dry_run=true", f"compile_cache={cache}"], env=env,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert any(cache.iterdir())


def test_deterministic_ops_is_saved_with_the_run_and_read_back_before_a_resume_starts(
        tmp_path):
    config = config_lib.parse_overrides(["env=hopper", "deterministic_ops=true"])
    saved = config_lib.to_dict(config)
    assert saved["deterministic_ops"] is True  # how the run computes, like matmul_precision
    assert config_lib.launch_settings(["env=hopper", "deterministic_ops=true"]).deterministic_ops
    assert not config_lib.launch_settings(["env=hopper"]).deterministic_ops
    (tmp_path / config_lib.RUN_CONFIG).write_text(json.dumps(saved))
    # A resume takes it from the folder, before parse_overrides validates (and so starts
    # jax's backend), and cannot change it.
    assert config_lib.launch_settings([f"resume={tmp_path}"]).deterministic_ops
    assert config_lib.parse_overrides([f"resume={tmp_path}"]).deterministic_ops
    with pytest.raises(config_lib.ConfigError, match="got \\['deterministic_ops'\\]"):
        config_lib.parse_overrides([f"resume={tmp_path}", "deterministic_ops=false"])
    del saved["deterministic_ops"]  # a folder saved before the key
    (tmp_path / config_lib.RUN_CONFIG).write_text(json.dumps(saved))
    assert not config_lib.launch_settings([f"resume={tmp_path}"]).deterministic_ops
    assert not config_lib.launch_settings([f"resume={tmp_path / 'missing'}"]).deterministic_ops


def test_deterministic_ops_cannot_be_set_once_jax_s_backend_has_started(monkeypatch):
    import jax

    jax.numpy.zeros(1).block_until_ready()  # this test process's backend is running
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_deterministic_ops=false")
    with pytest.raises(config_lib.ConfigError, match="backend has started in this process"):
        train.set_deterministic_ops(True)
    assert os.environ["XLA_FLAGS"] == "--xla_gpu_deterministic_ops=false"
    train.set_deterministic_ops(False)  # leaves XLA_FLAGS as it is
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_deterministic_ops=true")
    train.set_deterministic_ops(True)  # already there: nothing to do
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_deterministic_ops=true "
                       "--xla_gpu_deterministic_ops=false")  # XLA takes the last
    with pytest.raises(config_lib.ConfigError, match="backend has started"):
        train.set_deterministic_ops(True)


def test_a_resume_of_a_deterministic_run_in_a_running_backend_is_refused(
        capsys, monkeypatch, tmp_path):
    import jax

    jax.numpy.zeros(1).block_until_ready()
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    saved = config_lib.to_dict(config_lib.parse_overrides(["env=hopper",
                                                           "deterministic_ops=true"]))
    (tmp_path / config_lib.RUN_CONFIG).write_text(json.dumps(saved))
    assert train.main([f"resume={tmp_path}"]) == 2
    assert "deterministic_ops=true: jax's backend has started" in capsys.readouterr().err
    assert "XLA_FLAGS" not in os.environ


def test_deterministic_ops_reaches_xla_before_the_backend_starts():
    # XLA aborts a process whose XLA_FLAGS it does not know, so the program run at the
    # end shows the flag was read and accepted, here on a CPU.
    code = ("import os, jax; from tcrl_jax import train; "
            "assert train.main(['env=hopper', 'dry_run=true', 'deterministic_ops=true']) == 0; "
            "print('flags:', os.environ['XLA_FLAGS']); "
            "print('sum:', float(jax.numpy.ones(3).sum()))")
    env = {**os.environ, "XLA_FLAGS": "--xla_gpu_deterministic_ops=false"}
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "flags: --xla_gpu_deterministic_ops=true\n" in result.stdout
    assert "deterministic_ops=True" in result.stdout  # the resolved configuration
    assert "sum: 3.0" in result.stdout


def test_algo_ppo_runs_the_source_stage_only_and_tcrl_every_stage():
    # What each stage writes is checked on a finished run in test_pipeline.
    from tcrl_jax import pipeline

    def names(args):
        return [name for name, _ in pipeline.stages_for(config_lib.parse_overrides(args))]

    assert names(["env=hopper", "algo=ppo"]) == ["source"]
    assert names(["env=hopper"]) == ["source", "authorized", "randomization", "tcrl",
                                     "transfer", "report"]


def test_module_entry_point_runs():
    result = subprocess.run([sys.executable, "-m", "tcrl_jax.train", "--help"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and "env=NAME" in result.stdout


def test_eval_mode_auto_evaluates_alongside_only_on_one_accelerator(monkeypatch):
    import jax

    parse = config_lib.parse_overrides
    assert not parse(["env=hopper"]).eval_alongside()  # these tests run on the CPU
    assert parse(["env=hopper", "eval_mode=alongside"]).eval_alongside()
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert parse(["env=hopper"]).eval_alongside()
    assert not parse(["env=hopper", "eval_mode=separate"]).eval_alongside()
    assert not parse(["env=maze"]).eval_alongside()
    monkeypatch.setattr(jax, "device_count", lambda: 2)  # devices split the training envs
    assert not parse(["env=hopper"]).eval_alongside()


def test_cpu_rates_cover_every_robot():
    from tcrl_jax import pipeline

    assert set(pipeline.CPU_RATES) == set(registry.ROBOTS)


def test_the_cpu_rate_is_the_solver_setting_s():
    from tcrl_jax import pipeline

    capped, own, tcrl_capped, compile_s = pipeline.CPU_RATES["halfcheetah"]
    assert own < capped
    default = config_lib.parse_overrides(["env=halfcheetah"])
    own_setting = config_lib.parse_overrides(["env=halfcheetah",
                                              "env.line_search_iterations=0"])
    assert pipeline.cpu_rate(default) == (capped, compile_s)
    assert pipeline.cpu_rate(default, "transfer") == (capped, compile_s)
    assert pipeline.cpu_rate(own_setting) == (own, compile_s)
    assert pipeline.cpu_rate(default, "tcrl") == (tcrl_capped, compile_s)
    # The own setting's TCRL step: the capped TCRL step plus the own setting's extra
    # physics time, 1 / (1/4300 + 1/1600 - 1/4800) = 1540.3 env steps/s.
    assert pipeline.cpu_rate(own_setting, "tcrl") == (1540, compile_s)


def test_a_tcrl_env_step_costs_more_than_a_ppo_one_on_the_cpu():
    from tcrl_jax import pipeline

    for robot, rate in pipeline.CPU_RATES.items():
        assert rate.tcrl_capped < rate.capped, robot


def test_cpu_notice_counts_the_stages_left_to_run(tmp_path):
    from tcrl_jax import loop, pipeline

    config = config_lib.parse_overrides(["env=inverted_double_pendulum",
                                         "ppo.total_env_steps=300000"])
    names = [name for name, _ in pipeline.stages_for(config)]
    planned = pipeline.planned_env_steps(config)
    fresh = pipeline.cpu_notice(config, names, tmp_path / "not-started")
    assert f"runs {sum(planned.values()):,} env steps, about" in fresh  # every stage
    capped, _, tcrl_rate, compile_s = pipeline.CPU_RATES["inverted_double_pendulum"]
    seconds = len(planned) * compile_s + sum(
        steps / (tcrl_rate if name == "tcrl" else capped) for name, steps in planned.items())
    assert f"about {pipeline.duration(seconds)} on a 2-core CPU (inverted_double_pendulum: " \
        f"~{capped:,} env steps/s, TCRL ~{tcrl_rate:,}, and ~{compile_s} s of compilation " \
        "per stage" in fresh
    for stage in ("source", "authorized"):
        (tmp_path / stage).mkdir()
        (tmp_path / stage / loop.SUMMARY).write_text("{}")
    left = sum(planned[name] for name in ("randomization", "tcrl", "transfer"))
    assert (f"runs {left:,} env steps in its unfinished stages (randomization, tcrl, "
            "transfer)") in pipeline.cpu_notice(config, names, tmp_path)
    assert f"runs {planned['tcrl']:,} env steps in its unfinished stages (tcrl)" in \
        pipeline.cpu_notice(config, ["tcrl"], tmp_path)  # stage=tcrl
    assert pipeline.cpu_notice(config, ["source", "report"], tmp_path) is None
    # A stage stopped midway costs what its last complete checkpoint leaves; orbax's
    # temporary folder of a save cut short does not count.
    seeds, each = pipeline.planned_stages(config)["tcrl"]
    (tmp_path / "tcrl" / "checkpoints" / "12288").mkdir(parents=True)
    (tmp_path / "tcrl" / "checkpoints" / "24576.orbax-checkpoint-tmp-1").mkdir()
    assert (f"runs {seeds * (each - 12288):,} env steps in its unfinished stages (tcrl from "
            f"its checkpoint at 12,288 of {each:,} env steps per agent)") in \
        pipeline.cpu_notice(config, ["tcrl"], tmp_path)
