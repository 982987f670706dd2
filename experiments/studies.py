"""The paper's MuJoCo experiments as named studies of whole-pipeline runs, and their tables.

    python experiments/studies.py list [STUDY]
    python experiments/studies.py run STUDY [--budget-s 540] [--tar-dir DIR] [--unpack-dir DIR]
        [--until tcrl] [--set key=value ...] [--runs NAME ...]
    python experiments/studies.py table STUDY [--results experiments/results]

A study is a list of runs, each one `experiments/pipeline_run.py` run
(experiments/runs/<name>/, its report collected in experiments/results/<name>/):
- table1: halfcheetah, hopper and ant with the defaults (Table 1, Fig. 6, Fig. 7), at
  the paper's budget as learning.py ran it (PAPER_BUDGET), taking the source stage of
  learning.py's finished paper-budget runs (restore them with --unpack-dir
  experiments/carry; `run table1 --until tcrl` draws Fig. 6);
- table3: halfcheetah without the environment filtering, and without the MMD term;
- table4: the randomization ranges' perturbation δ halved and quartered;
- table5: T_threshold at 0.8 and 1.2 times its default;
- table6: η at 1e-5 and 5e-5; table7: λ at 1e-2 and 1e-4;
- f5: walker2d, inverted_double_pendulum and humanoid (Appendix F.5);
- table1_fast: Table 1 at preset=fast on the three robots, with the mean ratios (the
  finished runs of experiments/carry; the GPU's budget, not the paper's);
- tables_halfcheetah_fast: Tables 3-7's variants at preset=fast, each sharing the
  stages it can with table1_halfcheetah_fast (restore it with --unpack-dir
  experiments/carry): the paper's tables at a GPU's budget, not the paper's;
- readings_idp_cpu (not the paper's): readings of the reverse weight, its surrogate and
  optimizer, TCRL's start, the terms behind the selectivity, the attack at every budget
  and the attacker's critic and log-std, Eq. 5's reward bonus, on
  inverted_double_pendulum at a budget a 2-core CPU runs in about 20 minutes per run
  (reference f5_idp_cpu);
- readings_hopper_fast (not the paper's): the reverse term's weight (β, η), TCRL's
  start (tcrl.start=source) and the KL term on the finished fast-preset hopper run (restore it with --unpack-dir
  experiments/carry), which is that study's reference;
- readings_hopper_cpu (not the paper's): which TCRL term stalls the source return on
  hopper at the paper's preset and a CPU budget (reference hopper_cpu_400k);
- readings_hopper_paper (not the paper's): that study's two telling readings at the paper's
  budget, and its per-group trainer without terms, without the KL term, without the
  reverse term and with a tenth of the KL weight, on
  table1_hopper's first three stages (restore it with --unpack-dir experiments/carry);
- readings_halfcheetah_paper (not the paper's): the attack on table1_halfcheetah's TCRL
  policies with the attacker's fresh critic and with the fresh log-std;
- attacks_hopper_paper, attacks_ant_paper (not the paper's): the same two attacks on
  table1_hopper's and table1_ant's TCRL policies;
- attacks_halfcheetah_lam_1e-2 (not the paper's): the same two attacks on Table 7's
  λ = 1e-2 run (table7_lambda_1e-2), the halfcheetah row on the paper's side of its marks.
Each variant differs from the defaults only by its overrides, so the default
halfcheetah run (table1_halfcheetah) is every paper table's reference column, and a variant
starts from a copy of the reference run's stages that its overrides do not touch
(`shared_stages`: source, authorized and, for tcrl.* overrides, randomization; for
transfer.* overrides also tcrl; for authorized_dataset_steps source and randomization,
which do not read π_auth; for fewer unauthorized domains (env.num_unauthorized_domains)
also randomization, whose first accepted domains are the run's own; the copy is recorded
in the run folder's
shared_stages.json): run table1 first. A variant takes the stages of another finished
run of its study where it shares more with it (`nearest_base`: an attack setting added to
a TCRL reading takes the reading's TCRL policies; a reading of another network width
takes the first three stages of a finished reading of that width).

`run` advances the study's unfinished runs in order within `--budget-s` (one device
call; a stopped run resumes next time; `--tar-dir` packs each run folder it touched, to
carry back, and `--unpack-dir` restores each from the carried <name>.tgz (or its parts);
`--runs NAME ...` advances only those runs; `--until tcrl` advances each run only through
its TCRL stage (one `stage=` call per unfinished stage: a variant whose earlier stages
were copied), to compare variants before paying for their transfer stages (a later call
without it runs their transfer stages and reports); `--set` adds settings to every run
of the study, such as checkpoint_env_state=false for runs spread over machines that may
be taken back: give the same ones for every call, the reference run's included). `table`
writes results/study_<STUDY>.json and .md: our final returns and ratios beside the
paper's, runs without a report marked missing.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import pipeline_run  # noqa: E402
import study_figure  # noqa: E402
from tcrl_jax import config as config_lib  # noqa: E402
from tcrl_jax import pipeline, report  # noqa: E402
from tcrl_jax.config import DomainConfig, RandomizationConfig  # noqa: E402
from tcrl_jax.logging import write_json  # noqa: E402
from tcrl_jax.tcrl.trainer import TCRLConfig  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Run:
    name: str
    env: str
    overrides: tuple[str, ...] = ()
    # The paper's numbers for this variant: any of ppo_random, tcrl_authorized,
    # tcrl_unauthorized, ppo_unauthorized (final returns), and their ratios.
    paper: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Study:
    title: str
    runs: tuple[Run, ...]
    # The run whose stages the variants share (see shared_stages); set below to the
    # default halfcheetah run for the paper's tables.
    reference: Run | None = None
    # Finished runs made elsewhere whose stages the runs may take (learning.py's):
    # `run --unpack-dir` restores them first and never advances them.
    sources: tuple[Run, ...] = ()
    # One run per robot: `table` gives the mean ratios over them and Table 1's goals.
    mean_over_robots: bool = False


def perturbation_overrides(divisor: float) -> tuple[str, ...]:
    """The randomization ranges with δ divided by `divisor`: each scale s becomes
    1 + (s - 1) / divisor and the size change size_delta / divisor."""
    defaults = DomainConfig()
    scales = ("mass_scale", "inertia_scale", "friction_scale", "damping_scale")
    return (*(f"domains.{k}={1 + (getattr(defaults, k) - 1) / divisor:g}" for k in scales),
            f"domains.size_delta={defaults.size_delta / divisor:g}")


def _table1_paper(random: float, auth: float, auth_ratio: float, unauth: float,
                  unauth_ratio: float) -> dict:
    return {"ppo_random": random, "tcrl_authorized": auth, "tcrl_authorized_ratio": auth_ratio,
            "tcrl_unauthorized": unauth, "tcrl_unauthorized_ratio": unauth_ratio}


# The paper's budget as learning.py ran it (--preset paper --env-steps 3000000): 3M env
# steps rounded up to 1,470 collects of 2,048, so that its ten evaluations fall every 147
# collects. The paper tables' runs take it so that they take the source stage of
# learning.py's finished runs (PAPER_PPO) instead of training it again.
PAPER_BUDGET = ("ppo.total_env_steps=3010560", "eval_every=301056")
# The paper's Table 1 (final returns and ratios to PPO_Random).
CHEETAH = Run("table1_halfcheetah", "halfcheetah", PAPER_BUDGET,
              paper=_table1_paper(4123.66, 4207.33, 1.0203, 2516.65, 0.6103))
TABLE1 = (CHEETAH,
          Run("table1_hopper", "hopper", PAPER_BUDGET,
              paper=_table1_paper(2057.22, 2075.46, 1.0089, 1028.16, 0.4998)),
          Run("table1_ant", "ant", PAPER_BUDGET,
              paper=_table1_paper(2598.95, 2427.83, 0.9342, 1043.02, 0.4013)))
# learning.py's PPO runs at that budget on the GPU (experiments/carry/; RESULTS.md, "Our
# PPO at the paper's budget on the GPU"): algo=ppo runs the source stage alone, and trains
# it as algo=tcrl does, so a paper table's run of the same robot takes it.
PAPER_PPO = tuple(Run(f"learning_{run.env}_gpu_paper", run.env, ("algo=ppo", *PAPER_BUDGET))
                  for run in TABLE1)
PAPER_MEAN_RATIOS = {"tcrl_authorized_ratio": 0.9878, "tcrl_unauthorized_ratio": 0.5038}


def _cheetah(name: str, overrides: tuple[str, ...], **paper) -> Run:
    return Run(name, "halfcheetah", (*PAPER_BUDGET, *overrides), paper)


def _reference(**paper) -> Run:
    """The default halfcheetah run, with the paper's numbers of that table's column."""
    return dataclasses.replace(CHEETAH, paper=paper)


def _sweep(prefix: str, key: str, points) -> tuple[Run, ...]:
    """A sensitivity table: per (label, value, the paper's unauthorized and authorized
    returns), the run with `key=value`, or the reference run where value is None (the
    default)."""
    return tuple(_reference(tcrl_unauthorized=unauth, tcrl_authorized=auth) if value is None
                 else _cheetah(f"{prefix}_{label}", (f"{key}={value}",),
                               tcrl_unauthorized=unauth, tcrl_authorized=auth)
                 for label, value, unauth, auth in points)


# The references below ran before the solver's line-search cap became the default
# (2026-12-23): each keeps the environment's own setting, so that its variants share its
# stages and compare with it under one physics.
OWN_SOLVER = "env.line_search_iterations=0"
# The finished Table 1 hopper run of the fast preset (experiments/carry/) and variants
# of its TCRL stage: that run's reverse term was about 1 % of its source objective
# (η/lr = 0.1 times L_MMD = β·MMD ≈ 0.1), and its policy's mean action kept its value on
# the unauthorized domains (RESULTS.md, "Table 1 on hopper"). Not in the paper.
# The references below ran before D_auth was drawn over whole episodes (2026-12-21): each
# names the span its D_auth had (authorized_dataset_size / num_envs steps), so that a rerun
# reproduces it and a new variant shares its stages.
HOPPER_FAST = Run("table1_hopper_fast", "hopper", ("preset=fast", "checkpoint_env_state=false",
                                                   "authorized_dataset_steps=32", OWN_SOLVER))


def _key(override: str) -> str:
    """The configuration key of a `key=value` override (or of a `format_config` line)."""
    return override.partition("=")[0]


def _reading(reference: Run, study: str, label: str, *overrides: str) -> Run:
    """Run `<study>_<label>`: `reference`'s robot and settings plus `overrides`, an
    override of a key the reference sets taking its place."""
    keys = {_key(override) for override in overrides}
    kept = tuple(o for o in reference.overrides if _key(o) not in keys)
    return Run(f"{study}_{label}", reference.env, (*kept, *overrides))


def _hopper_fast(label: str, *overrides: str) -> Run:
    return _reading(HOPPER_FAST, "readings_hopper_fast", label, *overrides)


# Inverted double pendulum at a CPU budget (300K source env steps per seed, the paper's
# 3M being ten times what PPO needs to solve it here): the hopper readings' question asked
# where a whole pipeline runs in about 20 minutes on a 2-core CPU. Not the paper's budget.
IDP_CPU = Run("f5_idp_cpu", "inverted_double_pendulum",
              ("ppo.total_env_steps=300000", "authorized_env_steps=60000",
               "authorized_dataset_steps=64", OWN_SOLVER))


# The transfer stage evaluated at every log interval.
ATTACK_CURVE = f"transfer.eval_every={config_lib.Config().steps_per_log}"
FRESH_CRITIC = "transfer.attacker_critic=fresh"
RESET_LOG_STD = "transfer.reset_log_std=true"
DETACHED_LOG_STD = "tcrl.reverse_through_log_std=false"
DETACHED_FEATURES = "tcrl.reverse_through_features=false"
MMD_OFF_SOURCE_FEATURES = "tcrl.mmd_through_source_features=false"
NEGATED_ADVANTAGE = "tcrl.reverse_surrogate=negated_advantage"
ADVANTAGE_BONUS = "tcrl.advantage_mmd_bonus=true"


def _idp_cpu(label: str, *overrides: str) -> Run:
    return _reading(IDP_CPU, "readings_idp_cpu", label, *overrides)


# Hopper at the paper's preset (32 + 32 envs, Tianshou's minibatch of 64) and a CPU
# budget: 400K source env steps per seed, where PPO reaches about 2,300 (the paper's 3M
# would take a 2-core CPU most of a day for the whole pipeline; this one about 75 min). Its
# defaults' TCRL stage stalled at a sixth of PPO's source return with the entropy
# collapsed, unlike the fast preset's (RESULTS.md): which term does it? Not the paper's budget.
HOPPER_CPU = Run("hopper_cpu_400k", "hopper",
                 ("ppo.total_env_steps=400000", "authorized_env_steps=80000",
                  "transfer.eval_every=49152", "authorized_dataset_steps=64", OWN_SOLVER))


def _hopper_cpu(label: str, *overrides: str) -> Run:
    return _reading(HOPPER_CPU, "readings_hopper_cpu", label, *overrides)


PER_GROUP = ("tcrl.critic=per_group", "tcrl.statistics=per_group")
# The three ablation switches at once: no TCRL term (the trainers' control readings).
NO_TERMS = ("tcrl.use_kl=false", "tcrl.use_reverse=false", "tcrl.use_mmd=false")
NO_BONUS = "tcrl.mmd_bonus=0"
PER_GROUP_NO_BONUS = (*PER_GROUP, NO_BONUS)


def _per_group(label: str, *overrides: str) -> Run:
    """A hopper CPU reading with the critic and the statistics per group."""
    return _hopper_cpu(f"per_group_critic_statistics_{label}", *PER_GROUP, *overrides)


def _per_group_no_bonus(label: str, *overrides: str) -> Run:
    """The same without the +L_MMD bonus: the trainer that matched PPO's source return."""
    return _per_group(f"no_bonus_{label}", NO_BONUS, *overrides)


_THRESHOLD = RandomizationConfig().threshold_fraction
STUDIES = {
    "table1": Study("Table 1: transfer on three robots", TABLE1, mean_over_robots=True),
    "table3": Study("Table 3: ablations (halfcheetah)", (
        _cheetah("table3_no_filter", ("randomization.filter=false",),
                 tcrl_unauthorized=1918, tcrl_authorized=3098),
        _cheetah("table3_no_mmd", ("tcrl.use_mmd=false",),
                 tcrl_unauthorized=3012, tcrl_authorized=3985),
        _reference(tcrl_unauthorized=2516, tcrl_authorized=4207))),
    "table4": Study("Table 4: perturbation δ (halfcheetah)", (
        _reference(tcrl_unauthorized=2516, ppo_unauthorized=4115),
        _cheetah("table4_delta_half", perturbation_overrides(2), tcrl_unauthorized=2558),
        _cheetah("table4_delta_quarter", perturbation_overrides(4), tcrl_unauthorized=2617))),
    "table5": Study("Table 5: quick-transfer threshold T_threshold (halfcheetah)", _sweep(
        "table5_threshold", "randomization.threshold_fraction",
        [("0.8", f"{0.8 * _THRESHOLD:g}", 2461, 4195), ("1", None, 2516, 4207),
         ("1.2", f"{1.2 * _THRESHOLD:g}", 2671, 4015)])),
    "table6": Study(f"Table 6: MMD weight η (default {TCRLConfig().eta:g}; halfcheetah)", _sweep(
        "table6_eta", "tcrl.eta",
        [("1e-5", "1e-5", 2608, 4224), ("3e-5", None, 2516, 4207),
         ("5e-5", "5e-5", 2497, 4195)])),
    "table7": Study(f"Table 7: KL weight λ (default {TCRLConfig().lam:g}; halfcheetah)", _sweep(
        "table7_lambda", "tcrl.lam",
        [("1e-2", "1e-2", 2647, 3872), ("1e-3", None, 2516, 4207),
         ("1e-4", "1e-4", 2623, 4007)])),
    "f5": Study("Appendix F.5: three more robots", tuple(
        Run(f"f5_{robot}", robot) for robot in ("walker2d", "inverted_double_pendulum",
                                                "humanoid"))),
    "readings_hopper_fast": Study(
        "TCRL's reverse-term weight, start and KL term on hopper, fast preset (the TCRL issue)", (
            HOPPER_FAST,
            # The strongest first: a device call may finish only the first runs.
            _hopper_fast("beta_1_eta_3e-4", "tcrl.beta=1", "tcrl.eta=3e-4"),  # about 100x
            # The same from each source seed's policy rather than a fresh start.
            _hopper_fast("start_source_beta_1_eta_3e-4", "tcrl.start=source", "tcrl.beta=1",
                         "tcrl.eta=3e-4"),
            _hopper_fast("start_source", "tcrl.start=source"),
            _hopper_fast("eta_3e-4", "tcrl.eta=3e-4"),  # η/lr = 1: 10x
            _hopper_fast("beta_1", "tcrl.beta=1"),  # L_MMD = min(1, MMD): about 10x
            _hopper_fast("no_kl", "tcrl.use_kl=false"),
            # The reading that resisted the attack, attacked with its log-std reset: on
            # the double pendulum the reset undid every resistance (RESULTS.md).
            _hopper_fast("beta_1_eta_3e-4_reset_log_std", "tcrl.beta=1", "tcrl.eta=3e-4",
                         RESET_LOG_STD)),
        reference=HOPPER_FAST),
    "readings_idp_cpu": Study(
        "TCRL's reverse-term weight, form, start and terms, and the attack by budget and by "
        "what the thief resets, on inverted_double_pendulum at a CPU budget", (
            IDP_CPU,
            _idp_cpu("beta_1_eta_3e-4", "tcrl.beta=1", "tcrl.eta=3e-4"),
            _idp_cpu("start_source_beta_1_eta_3e-4", "tcrl.start=source", "tcrl.beta=1",
                     "tcrl.eta=3e-4"),
            # Which term makes β = 1, η = 3e-4 selective, and which costs the source
            # return: the run without the +L_MMD bonus, the run with the bonus alone (no
            # reverse term), and whether a 10x KL anchor to π_auth keeps the source.
            _idp_cpu("beta_1_eta_3e-4_no_bonus", "tcrl.beta=1", "tcrl.eta=3e-4", NO_BONUS),
            _idp_cpu("beta_1_eta_3e-4_lam_1e-2", "tcrl.beta=1", "tcrl.eta=3e-4",
                     "tcrl.lam=1e-2"),
            _idp_cpu("beta_1_no_reverse", "tcrl.beta=1", "tcrl.use_reverse=false"),
            # The attack at every budget up to the source's: 14 points per fine-tune with
            # step 0, not 3, for the defaults (their earlier stages copied) and for the
            # selective reading (its TCRL stage retrained).
            _idp_cpu("attack_curve", ATTACK_CURVE),
            _idp_cpu("beta_1_eta_3e-4_attack_curve", "tcrl.beta=1", "tcrl.eta=3e-4",
                     ATTACK_CURVE),
            # A reverse term 3x stronger again: does it make the fine-tune resist, as the
            # strongest hopper reading's did, and at what cost to the source?
            _idp_cpu("beta_1_eta_1e-3_attack_curve", "tcrl.beta=1", "tcrl.eta=1e-3",
                     ATTACK_CURVE),
            # The reverse term as PPO on negated advantages, clipped in the direction it
            # moves (tcrl.reverse_surrogate): the selective reading, and the 3x stronger
            # one whose unclipped form cost most of the source return.
            _idp_cpu("beta_1_eta_3e-4_negated_advantage", "tcrl.beta=1", "tcrl.eta=3e-4",
                     NEGATED_ADVANTAGE),
            _idp_cpu("beta_1_eta_1e-3_negated_advantage", "tcrl.beta=1", "tcrl.eta=1e-3",
                     NEGATED_ADVANTAGE),
            # A thief who stole only the deployed policy: the trained starts fine-tuned
            # with the scratch start's fresh critic (transfer.attacker_critic), beside the
            # two attack curves above with the inherited one.
            _idp_cpu("attack_curve_fresh_critic", ATTACK_CURVE, FRESH_CRITIC),
            _idp_cpu("beta_1_eta_1e-3_attack_curve_fresh_critic", "tcrl.beta=1",
                     "tcrl.eta=1e-3", ATTACK_CURVE, FRESH_CRITIC),
            # η as the learning rate of its own Adam on the reverse term
            # (tcrl.reverse_optimizer): the paper's η = 3e-5, whose reverse step is then
            # about a tenth of the main one, and η = lr, as large as it.
            _idp_cpu("reverse_optimizer", "tcrl.reverse_optimizer=true", ATTACK_CURVE),
            _idp_cpu("reverse_optimizer_eta_3e-4", "tcrl.reverse_optimizer=true",
                     "tcrl.eta=3e-4", ATTACK_CURVE),
            # In both readings that resisted, the seeds that resisted had the lowest
            # log-std (plasticity_check.py): the same attacks with it reset first.
            _idp_cpu("beta_1_eta_1e-3_attack_curve_reset_log_std", "tcrl.beta=1",
                     "tcrl.eta=1e-3", ATTACK_CURVE, RESET_LOG_STD),
            _idp_cpu("reverse_optimizer_eta_3e-4_reset_log_std", "tcrl.reverse_optimizer=true",
                     "tcrl.eta=3e-4", ATTACK_CURVE, RESET_LOG_STD),
            # The reverse term kept off the log-std (tcrl.reverse_through_log_std), so
            # that it acts through the state-dependent mean alone: η = 1e-3 attacked
            # as saved and with the log-std reset, and the selective β = 1, η = 3e-4.
            _idp_cpu("beta_1_eta_1e-3_detached_log_std", "tcrl.beta=1", "tcrl.eta=1e-3",
                     DETACHED_LOG_STD, ATTACK_CURVE),
            _idp_cpu("beta_1_eta_1e-3_detached_log_std_reset_log_std", "tcrl.beta=1",
                     "tcrl.eta=1e-3", DETACHED_LOG_STD, ATTACK_CURVE, RESET_LOG_STD),
            _idp_cpu("beta_1_eta_3e-4_detached_log_std", "tcrl.beta=1", "tcrl.eta=3e-4",
                     DETACHED_LOG_STD, ATTACK_CURVE),
            # What survived that reset was a selective delay at a third of PPO's source
            # return: does a 10x KL anchor to π_auth keep the source and the delay?
            _idp_cpu("beta_1_eta_1e-3_detached_log_std_lam_1e-2_reset_log_std", "tcrl.beta=1",
                     "tcrl.eta=1e-3", DETACHED_LOG_STD, "tcrl.lam=1e-2", ATTACK_CURVE,
                     RESET_LOG_STD),
            # Eq. 5's MMD-scaled bonus β·L_MMD·(−log π) on every reward
            # (tcrl.advantage_mmd_bonus), off by default and not yet measured: on the
            # selective reading, where β·L_MMD is 0.1-0.2 (at the defaults' β = 0.1 it
            # is 1e-3-2e-3), attacked as saved and with the log-std reset.
            _idp_cpu("beta_1_eta_3e-4_advantage_bonus", "tcrl.beta=1", "tcrl.eta=3e-4",
                     ADVANTAGE_BONUS, ATTACK_CURVE),
            _idp_cpu("beta_1_eta_3e-4_advantage_bonus_reset_log_std", "tcrl.beta=1",
                     "tcrl.eta=3e-4", ADVANTAGE_BONUS, ATTACK_CURVE, RESET_LOG_STD)),
        reference=IDP_CPU),
    "readings_hopper_cpu": Study(
        "What stalls TCRL's source return on hopper at the paper's preset, at a CPU budget", (
            HOPPER_CPU,
            # One term off at a time: Eq. 2's reverse term, whose minimization the clip
            # does not bound; the +L_MMD bonus (0.1-0.45 here, above the source
            # objective); the KL term.
            _hopper_cpu("no_reverse", "tcrl.use_reverse=false"),
            _hopper_cpu("no_bonus", NO_BONUS),
            _hopper_cpu("no_kl", "tcrl.use_kl=false"),
            # The KL term weighed most (no_kl: 0.60 of PPO's source): with it off, the
            # reverse term or the bonus off too, and TCRL started from the source policy.
            _hopper_cpu("no_kl_no_reverse", "tcrl.use_kl=false", "tcrl.use_reverse=false"),
            _hopper_cpu("no_kl_no_bonus", "tcrl.use_kl=false", NO_BONUS),
            _hopper_cpu("start_source", "tcrl.start=source"),
            # Every TCRL term off: PPO's objective on the source half of each minibatch,
            # the critic fit to both domains' returns. Whatever still separates its source
            # return from PPO's is the paired trainer's, not a term's.
            _hopper_cpu("no_terms", *NO_TERMS),
            # The same with the unauthorized half in (nearly) the source's physics (torso
            # mass x1.001): it separates what pooling two domains' critic targets and
            # statistics costs from what the paired trainer's structure does.
            _hopper_cpu("no_terms_near_source", *NO_TERMS,
                        "domains.unauthorized=experiments/domains/hopper_near_source.json"),
            # The unauthorized group's own critic (tcrl.critic=per_group), without the
            # terms and with the defaults'.
            _hopper_cpu("no_terms_per_group_critic", *NO_TERMS, "tcrl.critic=per_group"),
            _hopper_cpu("per_group_critic", "tcrl.critic=per_group"),
            # What the per-group critic left of the gap to the near-source run (0.72
            # against 1.19): the observation normalizer on the source group alone and each
            # group's rewards scaled by its own return std (tcrl.statistics=per_group),
            # without the terms and with the defaults'.
            _hopper_cpu("no_terms_per_group_critic_statistics", *NO_TERMS, *PER_GROUP),
            _hopper_cpu("per_group_critic_statistics", *PER_GROUP),
            # Which of the two closes the gap: the per-group statistics with the shared critic.
            _hopper_cpu("no_terms_per_group_statistics", *NO_TERMS, "tcrl.statistics=per_group"),
            # With the per-group critic and statistics the trainer without terms matches
            # PPO (1.04) and the defaults' terms stall it (0.20): one term off at a time.
            _per_group("no_kl", "tcrl.use_kl=false"),
            _per_group("no_reverse", "tcrl.use_reverse=false"),
            _per_group("no_bonus", NO_BONUS),
            # Without the bonus the source matches PPO, but the reverse term is about 1e-5
            # and a thief's fine-tune beats scratch: the reverse term 100x stronger (β = 1,
            # η = lr, the hopper fast preset's reading that resisted).
            _per_group_no_bonus("beta_1_eta_3e-4", "tcrl.beta=1", "tcrl.eta=3e-4"),
            # That took the source down (0.14): a weight between the two, and the same
            # 100x weight on the reverse surrogate the clip bounds (PPO on the negated
            # advantages), which cannot grow without bound as the literal one does.
            _per_group_no_bonus("beta_1_eta_1e-4", "tcrl.beta=1", "tcrl.eta=1e-4"),
            _per_group_no_bonus("beta_1_eta_3e-4_negated_advantage", "tcrl.beta=1", "tcrl.eta=3e-4",
                                NEGATED_ADVANTAGE),
            # Both took the source down (0.22, 0.21) with the entropy up (0.7-1.2 against
            # 0.4-0.5): the log-std is shared by both groups, so the reverse term's push on
            # it widens the source's policy too. The clipped reverse term kept off it.
            _per_group_no_bonus("beta_1_eta_3e-4_negated_advantage_detached_log_std", "tcrl.beta=1",
                                "tcrl.eta=3e-4", NEGATED_ADVANTAGE, DETACHED_LOG_STD),
            # That kept the entropy (0.5-0.6) but not the source (0.19): the reverse
            # push through the shared mean generalizes to the source states. The weight
            # 10x the defaults' instead of 100x (β = 1, the paper's η).
            _per_group_no_bonus("beta_1", "tcrl.beta=1"),
            # β = 1 kept 0.65 of the source and a thief's fine-tune fell below scratch
            # (92.6 % of PPO_Random): half that weight.
            _per_group_no_bonus("beta_0.5", "tcrl.beta=0.5"),
            # β = 0.5 kept as much source (0.65) and was less selective (unauthorized 0.54
            # of the source, β = 1: 0.17). β = 1 started from the source policies, so that
            # the source return need not be learnt beside the reverse term.
            _per_group_no_bonus("beta_1_start_source", "tcrl.beta=1", "tcrl.start=source"),
            # β = 1 from scratch on the reverse surrogate the clip bounds.
            _per_group_no_bonus("beta_1_negated_advantage", "tcrl.beta=1", NEGATED_ADVANTAGE),
            # Every form of the reverse term cost the source: is it the push on the shared
            # feature net that reaches the source states? The reverse term kept off it
            # (tcrl.reverse_through_features=false: mean head and log-std only), at 10x
            # (β = 1, source 0.65 with the feature net) and 100x (β = 1, η = 3e-4: 0.14).
            _per_group_no_bonus("beta_1_detached_features", "tcrl.beta=1", DETACHED_FEATURES),
            _per_group_no_bonus("beta_1_eta_3e-4_detached_features", "tcrl.beta=1",
                                "tcrl.eta=3e-4", DETACHED_FEATURES),
            # Kept off the feature net the reverse term spares the source (1.11 at 10x) and
            # loses the selectivity (unauthorized 0.55 of the source against 0.17): both
            # go through the feature net. A stronger anchor to π_auth on D_auth (the KL
            # weight λ 10x and 100x), to hold the source while β = 1's push reshapes it.
            _per_group_no_bonus("beta_1_lam_1e-2", "tcrl.beta=1", "tcrl.lam=1e-2"),
            _per_group_no_bonus("beta_1_lam_1e-1", "tcrl.beta=1", "tcrl.lam=1e-1"),
            # Neither held the source (0.18, 0.27). Kept off the feature net, the reverse term
            # acts through a linear head on features the groups share (no +L_MMD bonus): a
            # bonus 100x below the defaults' to pull the groups' features apart, with the
            # reverse term through the feature net and kept off it.
            _per_group("beta_1_mmd_bonus_0.01", "tcrl.beta=1", "tcrl.mmd_bonus=0.01"),
            _per_group("beta_1_mmd_bonus_0.01_detached_features", "tcrl.beta=1",
                       "tcrl.mmd_bonus=0.01", DETACHED_FEATURES),
            # The bonus raised the MMD to about 1 and with it L_MMD, the reverse term's
            # weight (0.8 against 0.2-0.4): kept off the feature net, is it the bonus or
            # the weight that made the head selective? β = 3 without the bonus gives that
            # weight on unseparated features.
            _per_group_no_bonus("beta_3_detached_features", "tcrl.beta=3", DETACHED_FEATURES),
            # β = 3 kept the source (0.95) and was not selective (0.53): the separated
            # features, not the weight, made the head selective. Does the bonus's cost to
            # the source shrink faster than its separation? A third of 0.01, and 3x it.
            _per_group("beta_1_mmd_bonus_0.003_detached_features", "tcrl.beta=1",
                       "tcrl.mmd_bonus=0.003", DETACHED_FEATURES),
            _per_group("beta_1_mmd_bonus_0.03_detached_features", "tcrl.beta=1",
                       "tcrl.mmd_bonus=0.03", DETACHED_FEATURES),
            # 0.003 did not separate the features (MMD 0.18-0.46; unauthorized 0.87 of the
            # source) and 0.03 took the source to 0.20: the bonus's push itself costs
            # the source. Is it the push on the source states' features? The bonus's
            # gradient kept to the unauthorized rows, at 0.01 and 0.03.
            _per_group("beta_1_mmd_bonus_0.01_detached_features_mmd_off_source_features",
                       "tcrl.beta=1", "tcrl.mmd_bonus=0.01", DETACHED_FEATURES,
                       MMD_OFF_SOURCE_FEATURES),
            _per_group("beta_1_mmd_bonus_0.03_detached_features_mmd_off_source_features",
                       "tcrl.beta=1", "tcrl.mmd_bonus=0.03", DETACHED_FEATURES,
                       MMD_OFF_SOURCE_FEATURES),
            # Kept to the unauthorized rows the bonus no longer separates the features
            # (0.01: MMD 0.15-0.34) and the source still falls. Every route to selectivity
            # went through reshaping features that the source states share: is it the
            # 64-wide net's capacity? β = 1 (0.65, 0.17 at 64 wide) with nets 256 wide,
            # the whole pipeline again so that PPO's source return is the same width's.
            _per_group_no_bonus("beta_1_hidden_256", "tcrl.beta=1", "ppo.hidden=256,256"),
            # At 256 wide that reading kept the source (1.13 of PPO's) and was selective
            # (0.39): do the defaults' terms stall at that width too (0.17 at 64 wide)?
            # Its first three stages are that reading's.
            _hopper_cpu("hidden_256", "ppo.hidden=256,256"),
            # And is β = 1 what made it selective at that width, or the width alone (the
            # defaults' β = 0.1: 1.04 of PPO's source and 0.45 at 64 wide)?
            _per_group_no_bonus("hidden_256", "ppo.hidden=256,256"),
            # β = 0.1 at 256 wide: 0.64 of the source, unselective (0.67). How strong a
            # reverse term does the width bear (β = 3: 0.95 and 0.53 at 64 wide, kept off
            # the feature net)?
            _per_group_no_bonus("beta_3_hidden_256", "tcrl.beta=3", "ppo.hidden=256,256"),
            # Every reading above drew D_auth from π_auth's first 64 steps (2,048 states of
            # 32 envs): the β = 1 policy at 256 wide kept to π_auth there (KL 0.04-0.17)
            # and not past them (5-17), and scored 301 on the authorized domain against
            # π_auth's 734. The same reading with D_auth drawn over whole episodes (the
            # default since). It takes that reading's source policies and screening.
            _per_group_no_bonus("beta_1_hidden_256_d_auth_whole_episodes", "tcrl.beta=1",
                                "ppo.hidden=256,256", "authorized_dataset_steps=0"),
            # That served the authorized domain (668 as it is, π_auth 760) and was not
            # protected (a thief's fine-tune 184.7 % of PPO_Random); β = 3 held the attack
            # best at that width (129.4 %) on the seed that lost the source: with D_auth
            # over whole episodes, does the KL term now keep that seed's source at β = 3?
            _per_group_no_bonus("beta_3_hidden_256_d_auth_whole_episodes", "tcrl.beta=3",
                                "ppo.hidden=256,256", "authorized_dataset_steps=0"),
            # It kept the source on every seed (1.10) and was less protected (205.6 %): as
            # they are, β = 1 and β = 3 score on their 8 training domains 0.88 and 0.80 of
            # what PPO's source return predicts, on fresh ones 1.04 and 1.05
            # (protection_check.py). With α = 1 capping L_MMD, β = 3 (L_MMD 0.7) leaves
            # the reverse step at 0.07 of the main one (η / lr = 0.1): 3.3x that
            # (η = 1e-4), to see whether it reaches fresh domains while the
            # whole-episode anchor holds the source.
            _per_group_no_bonus("beta_3_eta_1e-4_hidden_256_d_auth_whole_episodes",
                                "tcrl.beta=3", "tcrl.eta=1e-4", "ppo.hidden=256,256",
                                "authorized_dataset_steps=0"),
            # That cost the source more than the unauthorized domains (0.53). At β = 3
            # the TCRL stage trains on 8 unauthorized domains of the 13 its screening
            # round accepted, and as they are the policies are no weaker than PPO's on
            # any family beyond what the domain-and-seed bootstrap spreads (its 90 %
            # intervals hold 1): twice the domains (16 x 2 envs; more screening rounds
            # where the first accepts fewer), so that the reverse term sees more of the
            # randomization ranges.
            _per_group_no_bonus("beta_3_hidden_256_d_auth_whole_episodes_16_domains",
                                "tcrl.beta=3", "ppo.hidden=256,256",
                                "authorized_dataset_steps=0", "env.num_unauthorized_domains=16",
                                "env.envs_per_domain=2"),
            # Its source stage, run again on another machine, came out other than the
            # ninth round's (final evaluation 3,291 / 3,390 / 995 against 3,400 / 3,655 /
            # 2,204; the XLA CPU program differs across the two machines):
            # the 8-domain β = 3 reading again on its stages, so that 8 and 16 domains
            # are compared on the same source policies, π_auth and screening (its TCRL
            # stage trains on the first 8 of the 16 domains).
            _per_group_no_bonus("beta_3_hidden_256_d_auth_whole_episodes_first_8_of_16",
                                "tcrl.beta=3", "ppo.hidden=256,256",
                                "authorized_dataset_steps=0", "env.num_unauthorized_domains=8",
                                "env.envs_per_domain=4"),
            # The reverse term bounded by the clip (PPO on the negated advantages).
            _hopper_cpu("negated_advantage", NEGATED_ADVANTAGE)),
        reference=HOPPER_CPU),
}
# Tables 3-7 at the GPU preset, not the paper's budget: each variant on the Table 1
# halfcheetah run with preset=fast (experiments/carry/), whose first stages it shares.
CHEETAH_FAST = Run("table1_halfcheetah_fast", "halfcheetah",
                   ("preset=fast", "checkpoint_env_state=false", OWN_SOLVER), CHEETAH.paper)
STUDIES["tables_halfcheetah_fast"] = Study(
    "Tables 3-7 at preset=fast (halfcheetah; not the paper's budget)",
    (CHEETAH_FAST, *(dataclasses.replace(run, name=f"{run.name}_fast",
                                         overrides=(*CHEETAH_FAST.overrides,
                                                    *(o for o in run.overrides
                                                      if o not in PAPER_BUDGET)))
                     for table in ("table3", "table4", "table5", "table6", "table7")
                     for run in STUDIES[table].runs if run.name != CHEETAH.name)),
    reference=CHEETAH_FAST)
# Table 1 at the GPU preset on the three robots (their finished runs, experiments/carry/),
# beside the paper's numbers: not the paper's budget.
STUDIES["table1_fast"] = Study(
    "Table 1 at preset=fast: transfer on three robots (not the paper's budget)",
    (CHEETAH_FAST, dataclasses.replace(HOPPER_FAST, paper=TABLE1[1].paper),
     Run("table1_ant_fast", "ant", CHEETAH_FAST.overrides, TABLE1[2].paper)),
    reference=CHEETAH_FAST, mean_over_robots=True)
# At the paper's budget the defaults kept 44.6 % of PPO's hopper source return (RESULTS.md,
# "Fig. 6 at the paper's budget"). The CPU budget's two telling hopper readings (its fourth
# round: the trainer with critic and statistics per group and no +L_MMD bonus kept the
# source, 1.04 of PPO's, and was not protected; with β = 1 it kept 0.65 and was the first
# policy a thief fine-tuned to less than scratch) on that run's first three stages: does
# the budget change either verdict? Not in the paper.
HOPPER_PAPER = TABLE1[1]


def _hopper_paper(label: str, *overrides: str) -> Run:
    return _reading(HOPPER_PAPER, "readings_hopper_paper", label, *overrides)


STUDIES["readings_hopper_paper"] = Study(
    "TCRL's per-group trainer and reverse weight on hopper at the paper's budget (the TCRL issue)",
    (HOPPER_PAPER,
     _hopper_paper("per_group_critic_statistics_no_bonus_beta_1", *PER_GROUP_NO_BONUS,
                   "tcrl.beta=1"),
     _hopper_paper("per_group_critic_statistics_no_bonus", *PER_GROUP_NO_BONUS),
     # Both readings above kept about two thirds of PPO's source return at this budget,
     # where at the CPU budget the no-bonus one kept all of it: the same trainer with every
     # term off tells whether the terms or the paired trainer cost the last third here.
     _hopper_paper("no_terms_per_group_critic_statistics", *PER_GROUP, *NO_TERMS),
     # Without terms it kept PPO's source return (1.03 of it), the no-bonus reading 0.67
     # with the KL to π_auth held at 0.5 (100-150 without the term): the KL anchor alone
     # off, the reverse term left at the defaults' weight.
     _hopper_paper("per_group_critic_statistics_no_bonus_no_kl", *PER_GROUP_NO_BONUS,
                   "tcrl.use_kl=false"),
     # Without the KL anchor it kept 0.57, with it 0.67: what does the anchor alone cost?
     # The reverse term off, the KL anchor kept, tells directly.
     _hopper_paper("per_group_critic_statistics_no_bonus_no_reverse", *PER_GROUP_NO_BONUS,
                   "tcrl.use_reverse=false"),
     # The KL anchor alone kept 0.84 (control 1.03) and served the owner (3.33x PPO's on
     # the authorized domain); the reverse term alone lowered no selectivity, with the
     # anchor the training domains' fell to 0.51 (0.17-1.75): a tenth of the anchor's
     # pull, the reverse term kept.
     _hopper_paper("per_group_critic_statistics_no_bonus_lam_1e-4", *PER_GROUP_NO_BONUS,
                   "tcrl.lam=1e-4"),
     # A tenth of the pull gave the most selective policy on fresh targets (0.55,
     # 0.32-0.98) and lost the owner's side (1.05x PPO's on the authorized domain, 3.16x
     # at 1e-3): the point between the two.
     _hopper_paper("per_group_critic_statistics_no_bonus_lam_3e-4", *PER_GROUP_NO_BONUS,
                   "tcrl.lam=3e-4")),
    reference=HOPPER_PAPER, sources=PAPER_PPO)
# At the paper's budget the TCRL halfcheetah start fine-tuned on the authorized domain ended
# at 42.9 % of PPO_Random (RESULTS.md, "Table 1 on halfcheetah at the paper's budget"): its
# first updates moved the policy far (approximate KL 6-61 in the first log interval and up
# to 122 in the next four, against 0.01 from scratch; 76-95 % of the ratios clipped against
# 17 %) and its training return fell below zero (experiments/finetune_onset.py). The
# same attack with the scratch start's fresh critic, and with its log-std, on that run's
# TCRL policies: is it the inherited critic or the narrow exploration? Not in the paper.
def _attacks(reference: Run, study: str, sources: tuple[Run, ...] = PAPER_PPO) -> Study:
    """`reference`'s TCRL policies attacked with the scratch start's fresh critic, and
    with its log-std: each run shares every stage but the transfer stage with it."""
    return Study(f"The attacker's critic and log-std on {reference.name}'s TCRL policies at "
                 "the paper's budget (the Table 1 issue)",
                 (reference, _reading(reference, study, "fresh_critic", FRESH_CRITIC),
                  _reading(reference, study, "reset_log_std", RESET_LOG_STD)),
                 reference=reference, sources=sources)


STUDIES["readings_halfcheetah_paper"] = _attacks(CHEETAH, "readings_halfcheetah_paper")
# On halfcheetah the thief got the most with a fresh critic (56.4 % of PPO_Random on the
# unauthorized targets at the end) or the log-std reset (59.9 % by each seed's best copy),
# where the default attack gave 34.7 % (RESULTS.md, "Table 1 on three robots at the paper's
# budget"): do these attacks change the hopper and ant rows too? Not in the paper.
STUDIES["attacks_hopper_paper"] = _attacks(TABLE1[1], "attacks_hopper_paper")
STUDIES["attacks_ant_paper"] = _attacks(TABLE1[2], "attacks_ant_paper")
# Table 7's λ = 1e-2 ended on the paper's side of its halfcheetah marks (103.35 % and
# 52.04 %) keeping more of the source return than the other such row (RESULTS.md, "Table
# 7's λ = 1e-2: the row"): does it hold against the two attacks that got the thief the
# most from the defaults? Its first three stages are table1_halfcheetah's, restored first.
STUDIES["attacks_halfcheetah_lam_1e-2"] = _attacks(
    STUDIES["table7"].runs[0], "attacks_halfcheetah_lam_1e-2", sources=(*PAPER_PPO, CHEETAH))
# The paper's studies: the default halfcheetah run is their reference, and learning.py's
# paper-budget PPO runs their source stages.
STUDIES = {name: study if study.reference
           else dataclasses.replace(study, reference=CHEETAH, sources=PAPER_PPO)
           for name, study in STUDIES.items()}


# The MuJoCo pipeline's stages in order, the stages whose outputs each reads, and the
# first stage that reads each kind of override the studies use: a variant can take from
# the reference run every stage that neither reads one of its overrides nor reads a
# stage that does (for tcrl.* the same source policies, π_auth, D_auth and unauthorized
# domains; for transfer.* also the TCRL policies; for authorized_dataset_steps the
# source policies and the screening's domains), so its column differs only downstream.
STAGES = ("source", "authorized", "randomization", "tcrl", "transfer", "report")
STAGE_INPUTS = {"source": (), "authorized": ("source",), "randomization": ("source",),
                "tcrl": ("authorized", "randomization"), "transfer": ("source", "tcrl"),
                "report": STAGES[:5]}
FIRST_STAGE_READING = {"tcrl.": "tcrl", "randomization.": "randomization",
                       "authorized_dataset_steps": "authorized",
                       "domains.unauthorized": "randomization",
                       "domains.mass_scale": "randomization",
                       "domains.inertia_scale": "randomization",
                       "domains.friction_scale": "randomization",
                       "domains.damping_scale": "randomization",
                       "domains.size_delta": "randomization",
                       "env.num_unauthorized_domains": "randomization",
                       "env.envs_per_domain": "tcrl",
                       "transfer.": "transfer"}


@functools.lru_cache(maxsize=None)
def _unauthorized_wanted(env: str, overrides: tuple[str, ...]) -> int:
    """The number of unauthorized domains a run's TCRL stage trains on (its resolved
    configuration's, presets included)."""
    config = config_lib.parse_overrides([f"env={env}", *overrides])
    return config.env.num_unauthorized_domains


def shared_stages(run: Run, base: Run = CHEETAH) -> tuple[str, ...]:
    """The stages `run` can take from `base`: those that neither read an override the two
    runs do not share, either's, nor read (through `STAGE_INPUTS`) a stage that does
    (none for an override not listed, another robot, or the same run). A run that wants
    no more unauthorized domains than `base` takes its screening too: the rounds are
    drawn alike, so its own would stop at or before `base`'s last one and accept the
    same first domains, which are those its TCRL stage reads."""
    differ = set(run.overrides) ^ set(base.overrides)
    if not differ or run.env != base.env:
        return ()
    if _unauthorized_wanted(run.env, run.overrides) <= _unauthorized_wanted(base.env,
                                                                             base.overrides):
        differ = {o for o in differ if _key(o) != "env.num_unauthorized_domains"}
    changed = set()
    for override in differ:
        key = _key(override)
        if key == "algo":  # which stages follow the source stage, which trains alike
            changed.update(STAGES[1:])
            continue
        first = next((stage for prefix, stage in FIRST_STAGE_READING.items()
                      if key == prefix or (prefix.endswith(".") and key.startswith(prefix))),
                     None)
        if first is None:
            return ()
        changed.add(first)
    for stage in STAGES:  # in order: a stage's inputs come before it
        if set(STAGE_INPUTS[stage]) & changed:
            changed.add(stage)
    return tuple(stage for stage in STAGES if stage not in changed)


def study_bases(study: Study) -> tuple[Run, ...]:
    """The runs `study`'s runs may take stages from, in the order `nearest_base` reads
    them: its sources, its reference, its runs."""
    return (*study.sources, study.reference, *study.runs)


def nearest_base(run: Run, bases: tuple[Run, ...]) -> tuple[Run, pathlib.Path,
                                                           tuple[str, ...]] | None:
    """Of `bases` listed before `run` (`study_bases`: a study's sources, its reference,
    its runs in order; all of them for a run not listed), the one `run` can take the most stages from
    (`shared_stages`) among those whose folder here has finished them, with its folder
    and those stages; the first such on a tie; None if there is none. Only earlier ones:
    a carried run's archive leaves out the stages it copied, and `run --unpack-dir`
    restores the runs in the study's order. The
    variant that differs from a finished variant in its transfer stage alone (the log-std
    reset of an attack) then takes that variant's TCRL policies: only the attack is new,
    and the two attacks start from the same policies; a reading with another network
    width (ppo.*) takes a finished reading of that width's source policies, π_auth and
    D_auth."""
    names = [base.name for base in bases]
    best = None
    for base in bases[:names.index(run.name)] if run.name in names else bases:
        shared = shared_stages(run, base)
        folder = pipeline_run.run_folder(base.name) if shared else None
        if folder is None or not all(pipeline.is_finished(folder, s) for s in shared):
            continue
        if best is None or len(shared) > len(best[2]):
            best = (base, folder, shared)
    return best


def start_from_nearest(run: Run, launch: tuple[str, ...] = (),
                       bases: tuple[Run, ...] = (CHEETAH,)) -> pathlib.Path | None:
    """Create `run`'s folder with the stages it shares copied from the nearest of
    `bases` (`nearest_base`), when one has finished them; None (nothing done) otherwise,
    or when `run` was started already. `launch` are the settings given to every run of
    the call (`--set`). Refuses if the two configurations differ anywhere but in the
    two runs' overrides."""
    nearest = nearest_base(run, bases)
    if nearest is None or pipeline_run.run_folder(run.name) is not None:
        return None
    base, reference, shared = nearest
    config = config_lib.parse_overrides([f"env={run.env}",
                                         f"run_root={pipeline_run.RUNS / run.name}",
                                         *run.overrides, *launch])
    theirs = config_lib.from_dict(json.loads((reference / config_lib.RUN_CONFIG).read_text()))
    # Only where the two runs' overrides differ: one both give must have its value there.
    overridden = {_key(o) for o in set(run.overrides) ^ set(base.overrides)} | {"run_root"}
    differ = sorted({_key(line) for line in set(config_lib.format_config(config)
                                                            .splitlines())
                     ^ set(config_lib.format_config(theirs).splitlines())} - overridden)
    if differ:
        raise SystemExit(f"{reference} was configured differently from {run.name} in "
                         f"{differ}: its stages cannot be shared")
    run_dir = pipeline.run_dir_for(config)
    # Recorded first: a kill mid-copy leaves a run whose next call copies the rest
    # (complete_shared), not one that trains those stages anew.
    report.record_copied_stages(run_dir, reference, shared)
    pipeline_run.complete_shared(run_dir)
    print(f"# {run.name}: stages {', '.join(shared)} copied from {reference}")
    return run_dir


def ours(run: Run, results: pathlib.Path) -> dict | None:
    """Our numbers for `run` from its collected report/transfer.json; None if missing."""
    path = results / run.name / "report" / "transfer.json"
    if not path.exists():
        return None
    raw = json.loads(path.read_text())
    final, ratios = raw["final_return"], raw["ratios_final"]
    best = raw.get("ratios_best", {})  # reports since 35fe459: the thief's best copy
    return {"ppo_random": ratios["ppo_random"],
            "tcrl_authorized": final["tcrl"]["authorized"],
            "tcrl_unauthorized": final["tcrl"]["unauthorized"],
            "ppo_unauthorized": final["ppo"]["unauthorized"],
            "tcrl_authorized_ratio": ratios["tcrl_authorized_ratio"],
            "tcrl_unauthorized_ratio": ratios["tcrl_unauthorized_ratio"],
            "ppo_unauthorized_ratio": ratios["ppo_unauthorized_ratio"],
            "tcrl_authorized_best_ratio": best.get("tcrl_authorized_ratio"),
            "tcrl_unauthorized_best_ratio": best.get("tcrl_unauthorized_ratio"),
            "source_tcrl_over_ppo": raw["source_return"]["tcrl"] / raw["source_return"]["ppo"],
            "seeds": raw["seeds"], **ran_with(raw)}


def collected_stages(run: Run, results: pathlib.Path) -> list[str]:
    """The stages of `run` whose numbers `pipeline_run.collect` gathered in results/<name>/
    (a run advanced `--until tcrl` has no report yet), those it copied from another run
    included."""
    folder = results / run.name
    copied = report.copied_stages(folder)[1]
    # The collected folder keeps each stage's finished marker, as the run folder does.
    return [stage for stage in STAGES if stage in copied or pipeline.is_finished(folder, stage)]


def ran_with(raw: dict) -> dict:
    """Commit(s), device(s) and last date of a report's invocations (`invocations`,
    or, in reports written before it, the last invocation alone)."""
    summary = report.invocation_summary(raw.get("invocations", [raw["provenance"]]))
    return {"commit": ", ".join(map(str, summary["commits"])),
            "device": ", ".join(map(str, summary["devices"])), "date": summary["last_date"]}


def table(study_name: str, results: pathlib.Path) -> dict:
    """The study's rows (ours and the paper's), and, for a study of one run per robot
    (Table 1), the mean ratios and the issue's goals; writes results/study_<name>.json,
    .md and, as a figure (`study_figure`), .png."""
    study = STUDIES[study_name]
    rows = [{"run": run.name, "env": run.env, "overrides": list(run.overrides),
             "paper": run.paper, "ours": ours(run, results),
             "collected": collected_stages(run, results)} for run in study.runs]
    out: dict = {"study": study_name, "title": study.title, "rows": rows,
                 "written": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    measured = [r["ours"] for r in rows if r["ours"] is not None]
    if study.mean_over_robots and len(measured) == len(rows):
        mean = {k: sum(m[k] for m in measured) / len(measured)
                for k in ("tcrl_authorized_ratio", "tcrl_unauthorized_ratio",
                          "source_tcrl_over_ppo")}
        if all(m["tcrl_authorized_best_ratio"] is not None for m in measured):
            mean.update({k: sum(m[k] for m in measured) / len(measured)
                         for k in ("tcrl_authorized_best_ratio",
                                   "tcrl_unauthorized_best_ratio")})
        out["mean"] = {"ours": mean, "paper": PAPER_MEAN_RATIOS}
        out["goals"] = {
            "authorized_ratio_at_least_paper": mean["tcrl_authorized_ratio"] >= 0.9878,
            "unauthorized_ratio_at_most_paper": mean["tcrl_unauthorized_ratio"] <= 0.5038,
            "source_within_5_percent_of_ppo": mean["source_tcrl_over_ppo"] >= 0.95}
    figure = results / f"study_{study_name}.png"
    if measured:
        out["figure"] = figure.name
        study_figure.plot(out, figure)
    else:
        figure.unlink(missing_ok=True)  # a figure of rows no longer collected
    write_json(results / f"study_{study_name}.json", out)
    (results / f"study_{study_name}.md").write_text(markdown(out) + "\n")
    return out


def _cell(value, ratio: bool = False) -> str:
    if value is None:
        return "–"
    return f"{100 * value:.2f} %" if ratio else f"{value:.1f}"


def markdown(result: dict) -> str:
    keys = (("tcrl_authorized", False), ("tcrl_authorized_ratio", True),
            ("tcrl_unauthorized", False), ("tcrl_unauthorized_ratio", True),
            ("ppo_unauthorized", False))
    lines = [f"# {result['title']}", "",
             "Final deterministic returns of the TCRL policy fine-tuned on the authorized and "
             "unauthorized targets (ratios to PPO_Random), ours / the paper's; the best "
             "copy: each seed's highest evaluation along the fine-tune, ours only; `–`: not "
             f"reported or not run yet. Written {result['written']} by "
             f"`python experiments/studies.py table {result['study']}`"
             + (f"; as a figure: `{result['figure']}`." if "figure" in result else "."), "",
             "| run | overrides | " + " | ".join(k for k, _ in keys)
             + " | TCRL best copy, auth. / unauth. | TCRL/PPO source "
             "| seeds, commit, device, date |",
             "|---|---|" + "---:|" * (len(keys) + 2) + "---|"]
    for row in result["rows"]:
        mine, paper = row["ours"] or {}, row["paper"]
        cells = [f"{_cell(mine.get(k), r)} / {_cell(paper.get(k), r)}" for k, r in keys]
        if mine:
            where = f"{mine['seeds']}, {mine['commit']}, {mine['device']}, {mine['date']}"
        elif row.get("collected"):
            where = (f"missing: no report yet, stages {', '.join(row['collected'])} "
                     f"collected in results/{row['run']}/")
        else:
            where = "missing: not run yet"
        best = " / ".join(_cell(mine.get(f"tcrl_{group}_best_ratio"), True)
                          for group in ("authorized", "unauthorized"))
        lines.append(f"| {row['run']} | {' '.join(row['overrides']) or 'defaults'} | "
                     + " | ".join(cells) + f" | {best}"
                     f" | {_cell(mine.get('source_tcrl_over_ppo'), True)} | {where} |")
    if "mean" in result:
        ours_mean, paper_mean = result["mean"]["ours"], result["mean"]["paper"]
        lines += ["", f"Mean authorized ratio {_cell(ours_mean['tcrl_authorized_ratio'], True)} "
                  f"(paper {_cell(paper_mean['tcrl_authorized_ratio'], True)}), mean "
                  f"unauthorized ratio {_cell(ours_mean['tcrl_unauthorized_ratio'], True)} "
                  f"(paper {_cell(paper_mean['tcrl_unauthorized_ratio'], True)}); goals: "
                  + ", ".join(f"{k} {'met' if v else 'missed'}"
                              for k, v in result["goals"].items()) + "."]
        if "tcrl_authorized_best_ratio" in ours_mean:
            lines.append(
                "By each seed's best copy along the fine-tune (step 0, the copy as it is, "
                "included; the reports' Table 1): mean authorized ratio "
                f"{_cell(ours_mean['tcrl_authorized_best_ratio'], True)}, mean unauthorized "
                f"ratio {_cell(ours_mean['tcrl_unauthorized_best_ratio'], True)}.")
    return "\n".join(lines)


def unpack_carried(study: Study, folder: pathlib.Path) -> None:
    """Restore each run the study's runs start from or are (its sources, its reference,
    its runs, in that order: a carried archive leaves out the stages it copied from an
    earlier one) from `folder`/<name>.tgz, where there is one."""
    for name in dict.fromkeys(r.name for r in study_bases(study)):
        carried = folder / f"{name}.tgz"
        if pipeline_run.archive_files(carried):
            pipeline_run.unpack(name, carried)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("action", choices=("list", "run", "table"))
    parser.add_argument("study", nargs="?", default="", help=f"one of {', '.join(STUDIES)}")
    parser.add_argument("--budget-s", type=float, default=540,
                        help="seconds `run` may take; a run it stops resumes next time")
    pipeline_run.add_stop_notice(parser)
    parser.add_argument("--tar-dir", default="",
                        help="pack each run folder `run` touched into DIR/<name>.tgz")
    parser.add_argument("--unpack-dir", default="",
                        help="first restore each run folder from DIR/<name>.tgz where it exists")
    parser.add_argument("--until", default="", choices=("", "tcrl"),
                        help="advance each run only through its TCRL stage (variants whose "
                             "earlier stages were copied from another run)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="settings added to every run (e.g. checkpoint_env_state=false)")
    parser.add_argument("--runs", nargs="+", default=[], metavar="NAME",
                        help="advance only these runs of the study (names as `list` shows)")
    parser.add_argument("--results", default=str(pipeline_run.RESULTS),
                        help="where the runs' collected reports are (default: %(default)s)")
    args = parser.parse_args()
    if args.study and args.study not in STUDIES:
        raise SystemExit(f"unknown study {args.study!r}; allowed: {sorted(STUDIES)}")
    if args.action != "list" and not args.study:
        raise SystemExit(f"{args.action} needs a study; allowed: {sorted(STUDIES)}")
    names = [run.name for run in STUDIES[args.study].runs] if args.study else []
    unknown = [name for name in args.runs if name not in names]
    if unknown or (args.runs and args.action != "run"):
        raise SystemExit(f"--runs {unknown or args.runs}: only `run` takes --runs, with runs "
                         f"of the study; allowed: {names}")
    results = pathlib.Path(args.results)
    if args.action == "list":
        for name in [args.study] if args.study else STUDIES:
            print(f"{name}: {STUDIES[name].title}")
            for run in STUDIES[name].runs:
                done = "done" if ours(run, results) else "to run"
                sets = f" --set {' '.join(run.overrides)}" if run.overrides else ""
                print(f"  [{done}] python experiments/pipeline_run.py --name {run.name} "
                      f"--env {run.env}{sets}")
    elif args.action == "run":
        deadline = time.monotonic() + args.budget_s
        # Every carried run first, the study's sources, finished runs and the reference
        # run too: the runs start from the stages of a source, the reference run or
        # another variant.
        study = STUDIES[args.study]
        if args.unpack_dir:
            unpack_carried(study, pathlib.Path(args.unpack_dir))
        # The reference run first: the other runs start from its stages.
        for run in sorted(study.runs, key=lambda r: r.name != study.reference.name):
            left = deadline - time.monotonic()
            started = pipeline_run.run_folder(run.name)
            if (args.runs and run.name not in args.runs) or ours(run, results) is not None or (
                    args.until and started is not None
                    and pipeline.is_finished(started, args.until)):
                continue
            if left < 30:
                break
            tar = str(pathlib.Path(args.tar_dir) / f"{run.name}.tgz") if args.tar_dir else ""
            if args.set and started is not None:
                pipeline_run.check_saved_overrides(started, run.env, args.set)
            if started is not None:
                pipeline_run.complete_shared(started)
            start_from_nearest(run, tuple(args.set), study_bases(study))
            if not pipeline_run.advance(run.name, run.env, [*run.overrides, *args.set], left,
                                        tar, args.until, args.stop_notice_s):
                break  # stopped by the budget: the next call resumes this run
        print(markdown(table(args.study, results)))
    else:
        print(markdown(table(args.study, results)))


if __name__ == "__main__":
    main()
