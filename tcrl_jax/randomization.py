"""Environment randomization (paper Algorithm 1, Section 4.2.1, Appendix E.1).

The unauthorized domains TCRL trains against should be the ones a thief would pick:
domains sampled around the source to which a source policy transfers *quickly*. Each
round samples `randomization.candidates_per_round` domains under `jit` and fine-tunes
a source policy (drawn from P_model, the source stage's seeds) on every candidate at
once, one set of weights per candidate, in one program (`loop.PerSeed`). A candidate
is accepted when its evaluation return reaches τ·r_source within T_threshold env steps
(`screen`), counted from an evaluation before the fine-tune (step 0: a candidate its
policy already masters converges at 0); rounds repeat until `env.num_unauthorized_domains`
are accepted.

The stage folder `randomization/` holds one `round<r>/` stage folder per sweep (metrics,
checkpoints, summary: a finished round is not rerun), `domains.json` (the artifact the
TCRL stage reads: accepted and rejected domains, converge times, f_r, the settings) and
`screening.png` (every candidate's fine-tune curve with τ·r_source and T_threshold).
The authorized transfer of Algorithm 1's lines 1–2 is `pipeline.run_authorized_stage`.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Any, Sequence

import jax
import numpy as np

from tcrl_jax import checkpoint, loop, sharding
from tcrl_jax import config as config_lib
from tcrl_jax.agents.ppo import PPO
from tcrl_jax.envs import domains as domains_lib
from tcrl_jax.logging import record_or_reuse_json, write_json

ARTIFACT = "domains.json"
CANDIDATES = "candidates.json"  # each round's, checked when a round resumes


class ScreeningError(RuntimeError):
    """Screening did not find the number of unauthorized domains asked for."""


def converge_time(steps: Sequence[float], returns: Sequence[float], level: float) -> int | None:
    """The first env step at which the evaluation return reaches `level`; None if never."""
    for step, value in zip(steps, returns):
        if value >= level:
            return int(step)
    return None


def screen(steps: Sequence[float], returns: Sequence[float], r_source: float, tau: float,
           threshold: int) -> dict[str, Any]:
    """Algorithm 1, lines 9–11, for one candidate's evaluation curve."""
    level = tau * r_source
    time = converge_time(steps, returns, level)
    r_target = float(returns[-1])
    accepted = time is not None and time <= threshold
    if time is None:
        reason = (f"never reached tau * r_source = {level:.1f} in {int(steps[-1]):,} env steps "
                  "(dissimilar)")
    elif not accepted:
        reason = f"reached it at {time:,} env steps > T_threshold = {threshold:,} (dissimilar)"
    else:
        reason = f"reached it at {time:,} <= T_threshold = {threshold:,} env steps"
    return {"accepted": accepted, "converge_time": time, "r_target": r_target,
            "f_r": r_target / r_source, "reason": reason}


def sample_domains(config: config_lib.Config, key: jax.Array, count: int
                   ) -> list[domains_lib.Domain]:
    """`count` domains in [ρ − δ, ρ + δ] (the `domains.*` ranges), drawn under jit."""
    params = domains_lib.sample(key, config.env.name,
                                domains_lib.to_params(config.source_domain()),
                                config.domains.randomization(), count)
    return [domains_lib.from_params(config.env.name, jax.tree.map(lambda x: x[i], params))
            for i in range(count)]


def sample_candidates(config: config_lib.Config, round_index: int) -> list[domains_lib.Domain]:
    """Round `round_index`'s `candidates_per_round` screening candidates."""
    return sample_domains(config, jax.random.fold_in(jax.random.key(config.seed + 3),
                                                     round_index),
                          config.randomization.candidates_per_round)


def threshold_steps(config: config_lib.Config) -> int:
    """T_threshold: `threshold_fraction` of the source stage's env steps from scratch,
    rounded down to whole collects (it is also the screening fine-tune's budget)."""
    spc = config.ppo.steps_per_collect
    return int(config.randomization.threshold_fraction * config.ppo.total_env_steps) // spc * spc


def sweep(config: config_lib.Config, stage_dir: pathlib.Path, candidates, policies: dict,
          key: jax.Array) -> tuple[dict, dict]:
    """Fine-tune policy i (leading axis) on candidate i for T_threshold env steps, all
    candidates in one program. Returns each policy's evaluation on its candidate before
    the fine-tune (step 0 of the screening curves, kept in `stage_dir`/
    `loop.START_RETURNS`) and the stage summary (with its evaluations)."""
    per_candidate = config.env.num_source_envs
    env = config.env.make(candidates, per_candidate)
    eval_env = config.env.make(candidates, 2 * config.eval_episodes)
    budget = threshold_steps(config)
    ppo_config = dataclasses.replace(config.ppo, total_env_steps=budget)
    ppo = PPO(ppo_config, env.observation_size, env.action_size, per_candidate)
    spc = ppo_config.steps_per_collect
    # Host syncs no further apart than the evaluations, which set the converge-time
    # resolution.
    per_call = loop.collects_between_syncs(config.steps_per_log,
                                           config.randomization.eval_every, spc)
    schedule = loop.Schedule(budget // spc, per_call, spc,
                             config.randomization.eval_every, config.checkpoint_every,
                             config.checkpoint_env_state, config.eval_alongside())
    train_key, eval_key = jax.random.split(key)
    eval_env = loop.PerSeed.split(eval_env, 2 * config.eval_episodes)
    before = loop.evaluate_before_training(stage_dir, ppo, eval_env, policies, eval_key)
    return before, loop.run_stage(stage_dir, f"randomization/{stage_dir.name}", ppo,
                          loop.PerSeed.split(env, per_candidate), eval_env, schedule,
                          config.checkpoint_meta("ppo", len(candidates)),
                          jax.random.split(train_key, len(candidates)), eval_key, policies)


def round_folder(stage_dir: pathlib.Path, round_index: int) -> pathlib.Path:
    """Where screening round `round_index` keeps its candidates, checkpoints and metrics."""
    return stage_dir / f"round{round_index}"


def run_randomization_stage(config: config_lib.Config, run_dir: pathlib.Path) -> dict:
    """Rounds of sampling and screening until `env.num_unauthorized_domains` domains are
    accepted; writes and returns the artifact. With `randomization.filter=false` the
    first sampled candidates are used unscreened (the paper's "w/o Env Filtering")."""
    settings = config.randomization
    wanted = config.env.num_unauthorized_domains
    stage_dir = run_dir / "randomization"
    stage_dir.mkdir(parents=True, exist_ok=True)
    if (stage_dir / ARTIFACT).exists():
        finished = json.loads((stage_dir / ARTIFACT).read_text())
        if finished["complete"]:
            print(f"[randomization] finished earlier: {stage_dir / ARTIFACT}")
            return finished
    tau = settings.resolved_tau(config.env.name)
    threshold = threshold_steps(config)
    artifact = {"robot": config.env.name, "settings": dataclasses.asdict(settings),
                "tau": tau, "threshold_env_steps": threshold, "seed": config.seed,
                "randomization": dataclasses.asdict(config.domains), "accepted": [],
                "rejected": []}
    if not settings.filter:
        artifact["accepted"] = [{"domain": d.to_json(), "reason": "unscreened (filter=false)"}
                                for d in sample_candidates(config, 0)[:wanted]]
        artifact["complete"] = len(artifact["accepted"]) == wanted
    else:
        source_summary = json.loads((run_dir / "source" / loop.SUMMARY).read_text())
        r_source = np.asarray(source_summary["final_eval_return_deterministic"]["per_seed"])
        if not (r_source > 0).all():
            raise ScreeningError(f"source evaluation returns {r_source.tolist()}: screening "
                                 "compares fine-tunes with tau * r_source and needs positive "
                                 "source returns; train the source stage longer")
        template = PPO(config.ppo, *_sizes(config), config.env.num_source_envs).policy_template()
        pool = checkpoint.load_policy(run_dir / "source", template, config.checkpoint_meta("ppo"))
        curves = []
        for round_index in range(settings.max_rounds):
            round_dir = round_folder(stage_dir, round_index)
            candidates = [domains_lib.Domain.from_json(d) for d in record_or_reuse_json(
                round_dir / CANDIDATES, [d.to_json() for d in sample_candidates(
                    config, round_index)], ScreeningError, "candidates")]
            key = jax.random.fold_in(jax.random.key(config.seed + 6), round_index)
            picks = np.asarray(jax.random.randint(jax.random.fold_in(key, 0),
                                                  (len(candidates),), 0, config.seeds))
            policies = jax.tree.map(lambda x: x[picks], pool)
            before, summary = sweep(config, round_dir, candidates, policies,
                                    jax.random.fold_in(key, 1))
            # From step 0: a candidate its policy already masters converges at 0 env steps.
            steps = [0] + [e["env_steps"] for e in summary["evaluations"]]
            for i, domain in enumerate(candidates):
                returns = [before["eval_return_deterministic"][i]] + [
                    e["eval_return_deterministic"][i] for e in summary["evaluations"]]
                decision = screen(steps, returns, float(r_source[picks[i]]), tau, threshold)
                entry = {"domain": domain.to_json(), "round": round_index,
                         "policy_seed": int(picks[i]), "r_source": float(r_source[picks[i]]),
                         **decision}
                artifact["accepted" if decision["accepted"] else "rejected"].append(entry)
                curves.append((steps, np.asarray(returns) / entry["r_source"],
                               decision["accepted"]))
            if len(artifact["accepted"]) >= wanted:
                break
        artifact["complete"] = len(artifact["accepted"]) >= wanted
        if sharding.is_primary():
            plot_screening(stage_dir / "screening.png", curves, tau, threshold)
    write_json(stage_dir / ARTIFACT, artifact)
    if not artifact["complete"]:
        raise ScreeningError(
            f"screening accepted {len(artifact['accepted'])} of the "
            f"env.num_unauthorized_domains={wanted} domains wanted after "
            f"{settings.max_rounds} rounds of {settings.candidates_per_round} candidates "
            f"({stage_dir / ARTIFACT} lists them with the reasons). To widen the search: "
            "raise randomization.max_rounds, narrow the randomization (domains.*_scale, "
            "domains.size_delta: closer domains transfer faster), lower randomization.tau, "
            "or raise randomization.threshold_fraction")
    return artifact



def _sizes(config: config_lib.Config) -> tuple[int, int]:
    meta = config.checkpoint_meta("ppo")
    return meta.observation_size, meta.action_size


def accepted_domains(run_dir: pathlib.Path, robot: str, count: int) -> list[domains_lib.Domain]:
    """The first `count` accepted domains of a run's artifact, checked against `robot`."""
    path = run_dir / "randomization" / ARTIFACT
    raw = json.loads(path.read_text())
    if raw.get("robot") != robot:
        raise ScreeningError(f"{path} lists domains of robot {raw.get('robot')!r}, but "
                             f"env={robot}")
    found = [domains_lib.Domain.from_json(item["domain"]) for item in raw["accepted"][:count]]
    if len(found) < count:
        raise ScreeningError(f"{path} has {len(found)} accepted domains; {count} needed")
    domains_lib.check_robot(found, robot)
    return found


def plot_screening(path: pathlib.Path, curves, tau: float, threshold: int) -> None:
    """Each candidate's evaluation curve (steps, return / r_source of the policy it was
    fine-tuned from, accepted), against the acceptance level τ and T_threshold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for steps, fraction, accepted in curves:
        ax.plot(steps, fraction, color="tab:green" if accepted else "tab:red", alpha=0.6, lw=1)
    ax.axhline(tau, color="k", ls="--", lw=1, label=f"τ = {tau:g}")
    ax.axvline(threshold, color="k", ls=":", lw=1, label="T_threshold")
    ax.plot([], [], color="tab:green", label="accepted")
    ax.plot([], [], color="tab:red", label="rejected")
    ax.set(xlabel="fine-tune env steps",
           ylabel="evaluation return / r_source of its policy",
           title="Screening fine-tunes (Algorithm 1)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
