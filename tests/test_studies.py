"""experiments/studies.py: the studies' overrides are valid configurations, and the
table puts a run's numbers beside the paper's (hand-made transfer.json files)."""

import dataclasses
import json
import pathlib
import shutil
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))

import studies  # noqa: E402
from tcrl_jax import config as config_lib  # noqa: E402


def test_every_run_of_every_study_is_a_valid_configuration():
    names = [run.name for study in studies.STUDIES.values() for run in study.runs]
    for study in studies.STUDIES.values():
        for run in study.runs:
            config_lib.parse_overrides([f"env={run.env}", *run.overrides])
    # A name is one run: the same name in two studies must be the same run.
    by_name = {}
    for study in studies.STUDIES.values():
        for run in study.runs:
            by_name.setdefault(run.name, set()).add((run.env, run.overrides))
    assert all(len(v) == 1 for v in by_name.values()), by_name
    assert len(set(names)) == 3 + 2 + 2 + 2 + 2 + 2 + 3 + 8 + 23 + 46 + 11 + 1 + 7 + 2 + 2 + 2 + 2


def test_halved_perturbation_halves_each_range():
    overrides = dict(o.split("=") for o in studies.perturbation_overrides(2))
    defaults = config_lib.DomainConfig()
    assert float(overrides["domains.mass_scale"]) == pytest.approx(1 + (defaults.mass_scale - 1) / 2)
    assert float(overrides["domains.size_delta"]) == pytest.approx(defaults.size_delta / 2)


def _report(results: pathlib.Path, name: str, auth: float, unauth: float, scratch: dict,
            source: dict, best: tuple[float, float] | None = None) -> None:
    """A report/transfer.json; `best`, the TCRL start's best-copy ratios (reports since
    35fe459), or none (reports before)."""
    random = 0.5 * (scratch["authorized"] + scratch["unauthorized"])
    final = {"tcrl": {"authorized": auth, "unauthorized": unauth},
             "ppo": {"authorized": 10.0, "unauthorized": 20.0}, "scratch": scratch}
    ratios = {"ppo_random": random, "tcrl_authorized_ratio": auth / random,
              "tcrl_unauthorized_ratio": unauth / random, "ppo_unauthorized_ratio": 20 / random}
    raw = {"final_return": final, "ratios_final": ratios, "source_return": source, "seeds": 3,
           "provenance": {"commit": "abc", "device": "gpu", "date": "d"}}
    if best:
        raw["ratios_best"] = {"tcrl_authorized_ratio": best[0],
                              "tcrl_unauthorized_ratio": best[1]}
    path = results / name / "report" / "transfer.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(raw))


def test_table1_means_and_goals_from_hand_values(tmp_path):
    scratch = {"authorized": 100.0, "unauthorized": 300.0}  # PPO_Random 200
    _report(tmp_path, "table1_halfcheetah", 210, 80, scratch, {"ppo": 100, "tcrl": 97})
    partial = studies.table("table1", tmp_path)
    assert partial["rows"][1]["ours"] is None and "mean" not in partial
    assert "missing: not run yet" in (tmp_path / "study_table1.md").read_text()
    # A run advanced --until tcrl, its source stage copied: no report, its stages named.
    hopper = tmp_path / "table1_hopper"
    for stage in ("authorized", "tcrl"):
        (hopper / stage).mkdir(parents=True)
        (hopper / stage / "summary.json").write_text("{}")
    (hopper / "randomization").mkdir()
    (hopper / "randomization" / "domains.json").write_text('{"complete": true}')
    (hopper / studies.pipeline_run.SHARED).write_text(
        '{"from": "runs/learning_hopper_gpu_paper/run", "stages": ["source"]}')
    assert studies.table("table1", tmp_path)["rows"][1]["collected"] == list(studies.STAGES[:4])
    assert ("missing: no report yet, stages source, authorized, randomization, tcrl collected "
            "in results/table1_hopper/") in (tmp_path / "study_table1.md").read_text()
    _report(tmp_path, "table1_hopper", 190, 100, scratch, {"ppo": 100, "tcrl": 96},
            best=(1.2, 0.6))
    _report(tmp_path, "table1_ant", 200, 60, scratch, {"ppo": 100, "tcrl": 90}, best=(0.9, 0.3))
    # One report from before the best copy was kept: no mean of it.
    assert "tcrl_authorized_best_ratio" not in studies.table("table1", tmp_path)["mean"]["ours"]
    assert "| 120.00 % / 60.00 % |" in (tmp_path / "study_table1.md").read_text()
    shutil.rmtree(tmp_path / "table1_halfcheetah")
    _report(tmp_path, "table1_halfcheetah", 210, 80, scratch, {"ppo": 100, "tcrl": 97},
            best=(1.5, 0.3))
    result = studies.table("table1", tmp_path)
    assert result["mean"]["ours"]["tcrl_authorized_best_ratio"] == pytest.approx(1.2)
    assert result["mean"]["ours"]["tcrl_unauthorized_best_ratio"] == pytest.approx(0.4)
    assert "mean authorized ratio 120.00 %, mean unauthorized ratio 40.00 %" in \
        (tmp_path / "study_table1.md").read_text()
    mean = result["mean"]["ours"]
    assert mean["tcrl_authorized_ratio"] == pytest.approx((1.05 + 0.95 + 1.0) / 3)
    assert mean["tcrl_unauthorized_ratio"] == pytest.approx((0.4 + 0.5 + 0.3) / 3)
    assert mean["source_tcrl_over_ppo"] == pytest.approx((0.97 + 0.96 + 0.90) / 3)
    assert result["goals"] == {"authorized_ratio_at_least_paper": True,
                               "unauthorized_ratio_at_most_paper": True,
                               "source_within_5_percent_of_ppo": False}
    text = (tmp_path / "study_table1.md").read_text()
    assert "105.00 % / 102.03 %" in text  # halfcheetah's authorized ratio: ours / paper's
    assert json.loads((tmp_path / "study_table1.json").read_text())["rows"][0]["ours"][
        "tcrl_unauthorized"] == 80


def test_the_fast_table1_means_its_three_robots_beside_the_papers(tmp_path):
    scratch = {"authorized": 100.0, "unauthorized": 300.0}  # PPO_Random 200
    for name, unauth in (("table1_halfcheetah_fast", 180), ("table1_hopper_fast", 200),
                         ("table1_ant_fast", 220)):
        _report(tmp_path, name, 250, unauth, scratch, {"ppo": 100, "tcrl": 80})
    result = studies.table("table1_fast", tmp_path)
    assert [row["env"] for row in result["rows"]] == ["halfcheetah", "hopper", "ant"]
    assert result["mean"]["ours"]["tcrl_unauthorized_ratio"] == pytest.approx(1.0)
    assert result["goals"] == {"authorized_ratio_at_least_paper": True,
                               "unauthorized_ratio_at_most_paper": False,
                               "source_within_5_percent_of_ppo": False}
    assert "100.00 % / 49.98 %" in (tmp_path / "study_table1_fast.md").read_text()  # hopper


def test_the_study_figure_draws_the_measured_runs_labelled_by_what_they_vary(tmp_path):
    import matplotlib.image

    import study_figure

    sweep = studies.table("table6", tmp_path)
    assert study_figure.run_labels(sweep["rows"]) == ["tcrl.eta=1e-5", "defaults",
                                                      "tcrl.eta=5e-5"]
    assert study_figure.run_labels(studies.table("table1", tmp_path)["rows"]) == [
        "halfcheetah", "hopper", "ant"]
    # Nothing measured: no figure, and the table names none.
    assert not (tmp_path / "study_table6.png").exists()
    assert "as a figure" not in (tmp_path / "study_table6.md").read_text()
    scratch = {"authorized": 100.0, "unauthorized": 300.0}
    heights = []
    for name in ("table6_eta_1e-5", "table6_eta_5e-5"):
        _report(tmp_path, name, 210, 80, scratch, {"ppo": 100, "tcrl": 97})
        studies.table("table6", tmp_path)
        heights.append(matplotlib.image.imread(tmp_path / "study_table6.png").shape[0])
    assert "as a figure: `study_table6.png`" in (tmp_path / "study_table6.md").read_text()
    one_measured = studies.table("table6", tmp_path)
    one_measured["rows"][2]["ours"] = None  # as before table6_eta_5e-5 was collected
    assert study_figure.measured_rows(one_measured)[1] == ["tcrl.eta=1e-5"]
    # Nothing collected any more: the figure goes with the rows.
    for name in ("table6_eta_1e-5", "table6_eta_5e-5"):
        shutil.rmtree(tmp_path / name)
    assert "figure" not in studies.table("table6", tmp_path)
    assert not (tmp_path / "study_table6.png").exists()
    assert heights[1] > heights[0]  # one line per measured run, the unmeasured left out


def test_a_variant_shares_the_stages_before_the_first_one_its_overrides_reach():
    runs = {run.name: run for study in studies.STUDIES.values() for run in study.runs}
    two, three = ("source", "authorized"), ("source", "authorized", "randomization")
    assert studies.shared_stages(runs["table3_no_filter"]) == two
    assert studies.shared_stages(runs["table3_no_mmd"]) == three
    assert studies.shared_stages(runs["table4_delta_half"]) == two
    assert studies.shared_stages(runs["table7_lambda_1e-2"]) == three
    assert studies.shared_stages(runs["table1_halfcheetah"]) == ()
    assert studies.shared_stages(runs["f5_walker2d"]) == ()
    unknown = studies.Run("x", "halfcheetah", ("tcrl.eta=1e-5", "ppo.learning_rate=1e-4"))
    assert studies.shared_stages(unknown) == ()  # ppo.* reaches the source stage
    idp = studies.STUDIES["readings_idp_cpu"].reference
    assert studies.shared_stages(runs["readings_idp_cpu_attack_curve"], idp) == (*three, "tcrl")
    assert studies.shared_stages(runs["readings_idp_cpu_beta_1_eta_3e-4_attack_curve"],
                                 idp) == three  # the earliest stage its overrides reach
    # Given unauthorized domains replace the screening: the variant trains its own.
    assert studies.shared_stages(runs["readings_hopper_cpu_no_terms_near_source"],
                                 studies.HOPPER_CPU) == two
    # A study with its own reference: the overrides it shares with it are not its own.
    readings = ("readings_hopper_fast", "readings_idp_cpu", "readings_hopper_cpu",
                "readings_hopper_paper")
    attacks = ("readings_halfcheetah_paper", "attacks_hopper_paper", "attacks_ant_paper")
    fast = studies.STUDIES["tables_halfcheetah_fast"]
    own = (*readings, *attacks[1:], "attacks_halfcheetah_lam_1e-2", "tables_halfcheetah_fast",
           "table1_fast")
    assert all(studies.STUDIES[name].reference == studies.CHEETAH
               for name in studies.STUDIES if name not in own)
    # The paper tables at preset=fast share with the fast reference what the paper
    # preset's share with theirs.
    assert fast.reference == fast.runs[0] == studies.CHEETAH_FAST
    assert len(fast.runs) == 11
    for run in fast.runs[1:]:
        paper_preset = runs[run.name.removesuffix("_fast")]
        assert studies.shared_stages(run, fast.reference) == studies.shared_stages(paper_preset)
    for name in readings:
        study = studies.STUDIES[name]
        assert study.reference == study.runs[0]
        assert studies.shared_stages(study.reference, study.reference) == ()
        assert all(studies.shared_stages(run, study.reference) == three
                   for run in study.runs[1:] if "attack_curve" not in run.name
                   and not any(o.startswith(("domains.unauthorized=", "ppo."))
                               for o in run.overrides))
        assert studies.shared_stages(study.runs[1]) == ()  # not a halfcheetah variant
    # An attack reading takes every stage of its Table 1 run but the transfer stage.
    for name, robot in zip(attacks, ("halfcheetah", "hopper", "ant")):
        study = studies.STUDIES[name]
        assert study.reference == study.runs[0] == runs[f"table1_{robot}"]
        assert [studies.shared_stages(run, study.reference) for run in study.runs[1:]] == [
            (*three, "tcrl")] * 2
        assert {o for run in study.runs[1:] for o in run.overrides} - set(
            study.reference.overrides) == {studies.FRESH_CRITIC, studies.RESET_LOG_STD}
    # The attacks on Table 7's λ = 1e-2 take its TCRL policies, and its first stages come
    # from table1_halfcheetah, which a call restores before it.
    lam = studies.STUDIES["attacks_halfcheetah_lam_1e-2"]
    assert lam.reference == lam.runs[0] == runs["table7_lambda_1e-2"]
    assert studies.CHEETAH in lam.sources
    assert [studies.shared_stages(run, lam.reference) for run in lam.runs[1:]] == [
        (*three, "tcrl")] * 2
    assert [studies.shared_stages(run, studies.CHEETAH) for run in lam.runs[1:]] == [three] * 2
    # Fewer unauthorized domains take a run's screening (its first accepted ones), more
    # do not; another number of environments per domain reaches the TCRL stage.
    sixteen = runs["readings_hopper_cpu_per_group_critic_statistics_no_bonus_beta_3_hidden_256_"
                   "d_auth_whole_episodes_16_domains"]
    eight = runs["readings_hopper_cpu_per_group_critic_statistics_no_bonus_beta_3_hidden_256_"
                 "d_auth_whole_episodes_first_8_of_16"]
    assert studies.shared_stages(eight, sixteen) == three
    assert studies.shared_stages(sixteen, eight) == two
    # Another network width reaches the source stage: the whole pipeline runs again.
    assert studies.shared_stages(
        runs["readings_hopper_cpu_per_group_critic_statistics_no_bonus_beta_1_hidden_256"],
        studies.HOPPER_CPU) == ()


def test_a_variant_starts_from_a_copy_of_the_reference_stages(tmp_path, monkeypatch):
    from tcrl_jax import pipeline

    monkeypatch.setattr(studies.pipeline_run, "RUNS", tmp_path)
    runs = {run.name: run for study in studies.STUDIES.values() for run in study.runs}
    variant = runs["table3_no_mmd"]
    assert studies.start_from_nearest(variant) is None  # no reference run yet
    reference = _run_dir(tmp_path, studies.CHEETAH)
    for stage in ("source", "authorized"):
        (reference / stage).mkdir()
        (reference / stage / "summary.json").write_text("{}")
    assert studies.start_from_nearest(variant) is None  # its randomization is unfinished
    (reference / "randomization").mkdir()
    (reference / "randomization" / "domains.json").write_text('{"complete": true}')
    saved = json.loads((reference / "config.json").read_text())
    (reference / "config.json").write_text(json.dumps({**saved, "seed": 5}))
    with pytest.raises(SystemExit, match="differently from table3_no_mmd in \\['seed'\\]"):
        studies.start_from_nearest(variant)
    # A key both runs override must hold their value there too.
    (reference / "config.json").write_text(json.dumps({**saved, "eval_every": 150_000}))
    with pytest.raises(SystemExit, match="in \\['eval_every'\\]"):
        studies.start_from_nearest(variant)
    (reference / "config.json").write_text(json.dumps(saved))
    run_dir = studies.start_from_nearest(variant)
    assert sorted(p.name for p in run_dir.iterdir() if p.is_dir()) == [
        "authorized", "randomization", "source"]
    assert json.loads((run_dir / "config.json").read_text())["tcrl"]["use_mmd"] is False
    assert json.loads((run_dir / studies.pipeline_run.SHARED).read_text())["stages"] == [
        "source", "authorized", "randomization"]
    assert all(pipeline.is_finished(run_dir, s) for s in ("source", "authorized", "randomization"))
    assert studies.start_from_nearest(variant) is None  # started already: left as it is


def test_settings_given_to_every_run_are_the_reference_runs_too(tmp_path, monkeypatch):
    """`studies.py run --set checkpoint_env_state=false`: a variant shares the reference's
    stages only if the reference was started with the same launch settings."""
    from tcrl_jax import pipeline

    monkeypatch.setattr(studies.pipeline_run, "RUNS", tmp_path)
    variant = next(run for study in studies.STUDIES.values() for run in study.runs
                   if run.name == "table3_no_mmd")
    launch = ("checkpoint_env_state=false",)
    reference = pipeline.run_dir_for(config_lib.parse_overrides(
        ["env=halfcheetah", f"run_root={tmp_path / 'table1_halfcheetah'}",
         *studies.CHEETAH.overrides, *launch]))
    for stage in ("source", "authorized"):
        (reference / stage).mkdir()
        (reference / stage / "summary.json").write_text("{}")
    (reference / "randomization").mkdir()
    (reference / "randomization" / "domains.json").write_text('{"complete": true}')
    with pytest.raises(SystemExit, match="in \\['checkpoint_env_state'\\]"):
        studies.start_from_nearest(variant)  # the call forgot the reference's settings
    run_dir = studies.start_from_nearest(variant, launch)
    assert json.loads((run_dir / "config.json").read_text())["checkpoint_env_state"] is False


def test_a_reference_saved_before_the_solver_cap_shares_with_its_pinned_variants(
        tmp_path, monkeypatch):
    """table1_halfcheetah_fast ran the environment's own solver setting and saved no
    env.line_search_iterations: its variants pin that setting (studies.OWN_SOLVER) and
    share its stages; a variant at today's default shares none."""
    study, runs, bases = _study_here(tmp_path, monkeypatch, "tables_halfcheetah_fast")
    reference = _run_dir(tmp_path, study.reference)
    saved = json.loads((reference / "config.json").read_text())
    assert saved["env"].pop("line_search_iterations") == 0
    (reference / "config.json").write_text(json.dumps(saved))
    _finished_stages(reference, ("source", "authorized", "randomization"))
    variant = runs["table3_no_mmd_fast"]
    assert studies.OWN_SOLVER in variant.overrides
    unpinned = dataclasses.replace(variant, name="unpinned", overrides=tuple(
        o for o in variant.overrides if o != studies.OWN_SOLVER))
    assert studies.shared_stages(unpinned, study.reference) == ()  # other physics: none
    _start_copied(variant, bases, reference, ("source", "authorized", "randomization"))


def _finished_stages(run_dir: pathlib.Path, stages) -> None:
    """Hand-made finished stages (`pipeline.is_finished` reads these markers)."""
    for stage in stages:
        (run_dir / stage).mkdir()
        marker = "domains.json" if stage == "randomization" else "summary.json"
        (run_dir / stage / marker).write_text('{"complete": true}' if marker == "domains.json"
                                              else "{}")


def _run_dir(tmp_path: pathlib.Path, run: studies.Run) -> pathlib.Path:
    """`run`'s folder under tmp_path, created with its configuration."""
    from tcrl_jax import pipeline

    return pipeline.run_dir_for(config_lib.parse_overrides(
        [f"env={run.env}", f"run_root={tmp_path / run.name}", *run.overrides]))


def _study_here(tmp_path: pathlib.Path, monkeypatch,
                name: str) -> tuple[studies.Study, dict, tuple]:
    """Study `name` with its run folders under tmp_path: the study, its runs by name and
    the runs it takes stages from (its reference first)."""
    monkeypatch.setattr(studies.pipeline_run, "RUNS", tmp_path)
    study = studies.STUDIES[name]
    return study, {run.name: run for run in study.runs}, (study.reference, *study.runs)


def _start_copied(run: studies.Run, bases: tuple, source: pathlib.Path,
                  stages: tuple[str, ...]) -> pathlib.Path:
    """`run`'s folder as `start_from_nearest` creates it, checked to hold `stages`
    finished and recorded as copied from `source`."""
    from tcrl_jax import pipeline

    run_dir = studies.start_from_nearest(run, (), bases)
    assert json.loads((run_dir / studies.pipeline_run.SHARED).read_text()) == {
        "from": str(source), "stages": list(stages)}
    assert all(pipeline.is_finished(run_dir, s) for s in stages)
    return run_dir


def test_a_variant_takes_the_stages_of_the_finished_variant_it_extends(tmp_path, monkeypatch):
    """The log-std reset of the β = 1, η = 3e-4 hopper reading takes that reading's TCRL
    stage once it is finished, the reference's first three stages before; also from a
    reading saved before `authorized_dataset_steps` existed (as the carried one was),
    whose D_auth span the study names."""
    study, runs, bases = _study_here(tmp_path, monkeypatch, "readings_hopper_fast")
    reading = runs["readings_hopper_fast_beta_1_eta_3e-4"]
    reset = runs["readings_hopper_fast_beta_1_eta_3e-4_reset_log_std"]
    assert studies.shared_stages(reset, reading) == studies.STAGES[:4]
    assert studies.shared_stages(reading, reset) == studies.STAGES[:4]  # either's overrides
    assert studies.shared_stages(runs["readings_hopper_fast_beta_1"], reading) == (
        studies.STAGES[:3])  # they differ in tcrl.eta alone
    assert studies.nearest_base(reset, bases) is None  # nothing here yet

    _finished_stages(_run_dir(tmp_path, study.reference), studies.STAGES[:3])
    reading_dir = _run_dir(tmp_path, reading)
    _finished_stages(reading_dir, studies.STAGES[:3])
    (reading_dir / "tcrl").mkdir()  # started, not finished
    base, where, shared = studies.nearest_base(reset, bases)
    assert (base, shared) == (study.reference, studies.STAGES[:3])
    (reading_dir / "tcrl" / "summary.json").write_text("{}")
    saved = json.loads((reading_dir / "config.json").read_text())
    del saved["authorized_dataset_steps"]
    (reading_dir / "config.json").write_text(json.dumps(saved))
    assert studies.nearest_base(reset, bases) == (reading, reading_dir, studies.STAGES[:4])
    run_dir = _start_copied(reset, bases, reading_dir, studies.STAGES[:4])
    config = json.loads((run_dir / "config.json").read_text())
    assert config["transfer"]["reset_log_std"] is True
    assert config["authorized_dataset_steps"] == 65536 // 2048


def test_a_reading_of_another_width_takes_the_stages_of_one_of_that_width(tmp_path,
                                                                          monkeypatch):
    """The defaults at 256 wide share no stage with the 64-wide reference run and the first
    three with the 256-wide reading whose TCRL overrides they lack; the copy's
    configuration is the defaults', not that reading's."""
    study, runs, bases = _study_here(tmp_path, monkeypatch, "readings_hopper_cpu")
    wide = runs["readings_hopper_cpu_per_group_critic_statistics_no_bonus_beta_1_hidden_256"]
    defaults = runs["readings_hopper_cpu_hidden_256"]
    assert studies.shared_stages(defaults, study.reference) == ()
    assert studies.shared_stages(defaults, wide) == studies.STAGES[:3]
    reference_dir = _run_dir(tmp_path, study.reference)
    _finished_stages(reference_dir, studies.STAGES[:4])
    assert studies.nearest_base(defaults, bases) is None  # no run of that width yet
    wide_dir = _run_dir(tmp_path, wide)
    _finished_stages(wide_dir, studies.STAGES[:3])
    run_dir = _start_copied(defaults, bases, wide_dir, studies.STAGES[:3])
    config, narrow = (json.loads((d / "config.json").read_text())
                      for d in (run_dir, reference_dir))
    assert config["tcrl"] == narrow["tcrl"]  # the defaults' terms
    assert config["ppo"] == {**narrow["ppo"], "hidden": [256, 256]}


def test_a_reading_of_another_d_auth_takes_the_stages_that_do_not_read_pi_auth(tmp_path,
                                                                              monkeypatch):
    """D_auth drawn over other steps changes the authorized stage and those that read it
    (tcrl, transfer, report), not the screening, which reads only the source policies:
    the reading takes the source and screening stages of the reading it varies, and its
    configuration differs from that reading's in the D_auth span alone."""
    study, runs, bases = _study_here(tmp_path, monkeypatch, "readings_hopper_cpu")
    wide = runs["readings_hopper_cpu_per_group_critic_statistics_no_bonus_beta_1_hidden_256"]
    whole = runs["readings_hopper_cpu_per_group_critic_statistics_no_bonus_beta_1_hidden_256_"
                 "d_auth_whole_episodes"]
    assert studies.shared_stages(whole, wide) == ("source", "randomization")
    wide_dir = _run_dir(tmp_path, wide)
    _finished_stages(wide_dir, studies.STAGES[:4])
    run_dir = _start_copied(whole, bases, wide_dir, ("source", "randomization"))
    assert not (run_dir / "authorized").exists()
    ours, theirs = (json.loads((d / "config.json").read_text()) for d in (run_dir, wide_dir))
    assert ours["authorized_dataset_steps"] == 0
    assert (ours["tcrl"], ours["ppo"]) == (theirs["tcrl"], theirs["ppo"])


def test_a_run_takes_stages_only_from_one_listed_before_it(monkeypatch):
    """`run --unpack-dir` restores the carried runs in the study's order, and a run's
    archive leaves out the stages it copied: the run it copied them from must come
    before it. With every run of every study finished, each takes its stages from its
    reference or an earlier run, never a later one it shares more with."""
    monkeypatch.setattr(studies.pipeline_run, "run_folder", lambda name: pathlib.Path(name))
    monkeypatch.setattr(studies.pipeline, "is_finished", lambda folder, stage: True)
    for study in studies.STUDIES.values():
        bases = studies.study_bases(study)
        names = [base.name for base in bases]
        for run in study.runs:
            nearest = studies.nearest_base(run, bases)
            if run.name == study.reference.name:  # the reference takes only a source's
                assert nearest is None or nearest[0] in study.sources
            elif nearest is not None:
                assert names.index(nearest[0].name) < names.index(run.name), run.name
    fast = {run.name: run for run in studies.STUDIES["readings_hopper_fast"].runs}
    reading = fast["readings_hopper_fast_beta_1_eta_3e-4"]
    reset = fast["readings_hopper_fast_beta_1_eta_3e-4_reset_log_std"]
    bases = (studies.HOPPER_FAST, *fast.values())
    assert studies.shared_stages(reading, reset) == studies.STAGES[:4]  # listed after it
    assert studies.nearest_base(reading, bases)[0] == studies.HOPPER_FAST
    assert studies.nearest_base(reset, bases)[0] == reading


def test_a_paper_table_run_takes_the_source_stage_of_learning_pys_run(tmp_path, monkeypatch):
    """learning.py's paper-budget run (algo=ppo) trains the source stage alone, as algo=tcrl
    trains it: the paper tables' run of its robot takes that stage and no other, and its
    configuration stays algo=tcrl's."""
    study, runs, _ = _study_here(tmp_path, monkeypatch, "table1")
    hopper = runs["table1_hopper"]
    learned = next(source for source in study.sources if source.env == "hopper")
    assert studies.shared_stages(hopper, learned) == ("source",)
    assert studies.shared_stages(runs["table1_ant"], learned) == ()  # another robot
    variant = next(run for run in studies.STUDIES["table3"].runs if run.name == "table3_no_mmd")
    cheetah = next(source for source in study.sources if source.env == "halfcheetah")
    assert studies.shared_stages(variant, cheetah) == ("source",)
    learned_dir = _run_dir(tmp_path, learned)
    assert studies.nearest_base(hopper, studies.study_bases(study)) is None  # unfinished
    _finished_stages(learned_dir, ("source",))
    run_dir = _start_copied(hopper, studies.study_bases(study), learned_dir, ("source",))
    assert json.loads((run_dir / "config.json").read_text())["algo"] == "tcrl"


def test_unpack_carried_restores_the_studys_archives_in_its_order(tmp_path, monkeypatch):
    """The carried runs a study's runs start from come back in the study's order (its
    sources, its reference, its runs; here the reference sorts after its readings), each
    once; a run without an archive is skipped (shared by `run --unpack-dir` and
    replicate_tcrl.py's)."""
    study = studies.STUDIES["readings_hopper_fast"]
    carried = ["table1_hopper_fast", "readings_hopper_fast_beta_1_eta_3e-4",
               "readings_hopper_fast_beta_1_eta_3e-4_reset_log_std"]
    for name in carried:
        (tmp_path / f"{name}.tgz").write_bytes(b"")
    unpacked = []
    monkeypatch.setattr(studies.pipeline_run, "archive_files", lambda path: [path] if path.exists()
                        else [])
    monkeypatch.setattr(studies.pipeline_run, "unpack", lambda name, path: unpacked.append(name))
    studies.unpack_carried(study, tmp_path)
    assert study.reference.name == "table1_hopper_fast" and unpacked == carried
