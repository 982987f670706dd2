"""The host loop of one training stage: compiled chunks, evaluation, logs, checkpoints.

A stage trains `num_seeds` independent agents in one compiled program (`vmap` over
a leading seed axis; one seed is the same program with an axis of 1), with the
environments split over every device of the job (`sharding.py`). Each call
runs `collects_per_call` iterations in one `lax.scan`, then the host writes one
metrics row per seed, evaluates when due, and checkpoints when due. Evaluations
alongside training (`EvaluationsAlongside`) come in calls after their step: a row
waits for its evaluation. A due checkpoint waits for nothing: it keeps the rows not
logged yet with the policies their evaluations evaluate, which a resume starts again
(same keys, same results) as the stage starts its own: alongside training, in slots
of their own, so that they cost no program of their own. A stage folder
with a `summary.json` is finished; one with checkpoints resumes from the latest,
dropping metrics rows logged after it, so a resumed run writes what an
uninterrupted one would. A stop asked for by a signal (`stopping.py`) ends the stage
after the chunk in flight, with a checkpoint of its step; the last chunk's checkpoint
is written before the stage's final evaluations run (on their own or alongside), so a
kill during them loses no training either.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import pathlib
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from tcrl_jax import checkpoint, evaluation, sharding, stopping
from tcrl_jax.agents.trainer import Evaluation
from tcrl_jax.logging import WALL_KEY, MetricsLogger, Progress, write_json

SUMMARY = "summary.json"
START_RETURNS = "start_returns.json"  # a stage's evaluation before it trains


@dataclasses.dataclass(frozen=True)
class Schedule:
    total_collects: int
    collects_per_call: int
    steps_per_collect: int
    eval_every: int  # env steps; 0: only at the end
    checkpoint_every: int  # env steps; 0: only at the end
    checkpoint_env_state: bool = True  # config.checkpoint_env_state
    eval_alongside: bool = False  # config.eval_mode resolved (Config.eval_alongside)

    @property
    def total_steps(self) -> int:
        return self.total_collects * self.steps_per_collect

    @staticmethod
    def _crossed(every: int, before: int, after: int) -> bool:
        return every > 0 and after // every > before // every


def collects_between_syncs(steps_per_log: int, eval_every: int, steps_per_collect: int) -> int:
    """A Schedule's collects per compiled call: a log interval's, or fewer where
    evaluations, which start between calls, are due more often (down to one collect)."""
    every = min(steps_per_log, eval_every or steps_per_log)
    return max(1, every // steps_per_collect)


def default_seed_batching() -> str:
    """How the seed axis is batched: `vmap` on accelerators; `map` (a `lax.map`, one
    seed after another inside the same program) on CPU, where XLA's CPU runtime in
    jax 0.10.2 deadlocks at random in vmapped MJX programs (hopper smoke runs with vmap
    over 2 seeds: 11 of 15 hung; docs/method.md)."""
    return "map" if jax.default_backend() == "cpu" else "vmap"


def map_seeds(fn, args: tuple, batching: str | None = None):
    """`fn` over the leading seed axis of every leaf of `args`. One seed runs `fn`
    itself (the axis dropped and restored), the program that never hung on CPU."""
    batching = batching or default_seed_batching()
    if jax.tree.leaves(args)[0].shape[0] == 1:
        one = fn(*jax.tree.map(lambda x: x[0], args))
        return jax.tree.map(lambda x: x[None], one)
    if batching == "vmap":
        return jax.vmap(fn)(*args)
    if batching == "map":
        return jax.lax.map(lambda a: fn(*a), args)
    raise ValueError(f"seed batching {batching!r}: allowed 'vmap' or 'map'")


@struct.dataclass
class PerSeed:
    """An environment with a leading seed axis on every leaf: seed i trains in
    `envs[i]` (screening fine-tunes, one domain per candidate)."""

    envs: Any

    @staticmethod
    def split(env, envs_per_seed: int) -> "PerSeed":
        """Seed i gets environments [i·n, (i+1)·n) of `env` (n = `envs_per_seed`)."""
        return PerSeed.from_indices(env, env.domain_index.reshape(-1, envs_per_seed))

    @staticmethod
    def from_indices(env, domain_index) -> "PerSeed":
        """Seed i runs environments of `env`'s domains `domain_index[i]` ([seeds, n])."""
        index = jnp.asarray(domain_index, jnp.int32)
        shared = jax.tree.map(lambda x: jnp.broadcast_to(x, (index.shape[0], *x.shape)),
                              env.replace(domain_index=index[0]))
        return PerSeed(shared.replace(domain_index=index))


def _map_with_env(fn, env, args: tuple, batching: str | None):
    """`fn(env, *args)` over the seed axis; a `PerSeed` env is mapped alongside."""
    return _map_with_envs(fn, (env,), args, batching)


def _map_with_envs(fn, envs: tuple, args: tuple, batching: str | None):
    """`fn(*envs, *args)` over the seed axis; `PerSeed` envs are mapped alongside."""
    mapped = [i for i, env in enumerate(envs) if isinstance(env, PerSeed)]

    def call(*values):
        given = list(envs)
        for i, env in zip(mapped, values):
            given[i] = env
        return fn(*given, *values[len(mapped):])

    return map_seeds(call, (*[envs[i].envs for i in mapped], *args), batching)


def envs_per_agent(env) -> int:
    """The environments each agent (seed) of `env` runs."""
    return env.envs.domain_index.shape[1] if isinstance(env, PerSeed) else env.num_envs


def env_episode_length(env) -> int:
    """The episode length of `env` (a `PerSeed` env's too)."""
    return (env.envs if isinstance(env, PerSeed) else env).episode_length


@functools.partial(jax.jit, static_argnums=(0, 3, 4))
def train_chunk(trainer, env, state, num_collects: int, batching: str | None = None):
    """`num_collects` iterations of every seed: (state, metrics [seeds, num_collects])."""
    return _map_with_env(lambda e, s: trainer.steps(e, s, num_collects), env, (state,),
                         batching)


@functools.partial(jax.jit, static_argnums=(0, 5, 6))
def train_chunk_alongside(trainer, env, eval_env, state, in_flight: evaluation.InFlight,
                          num_collects: int, batching: str | None = None):
    """`train_chunk` with the evaluations `in_flight` stepped in its rollouts:
    (state, in_flight, metrics)."""

    def chunk(env, eval_env, state, in_flight):
        # Joined once per call, outside the collects' scan.
        joint = evaluation.Alongside.of(env, eval_env, in_flight.num_slots,
                                        trainer.acting(eval_env.num_envs))
        state = state.replace(env_state=evaluation.AlongsideState(state.env_state, in_flight))
        state, metrics = trainer.steps(joint, state, num_collects)
        return state.replace(env_state=state.env_state.train), state.env_state.in_flight, metrics

    return _map_with_envs(chunk, (env, eval_env), (state, in_flight), batching)


def evaluate_seeds(trainer, env, policy, key, batching: str | None = None):
    """`trainer.evaluate` for every seed's policy (a state's `policy()`, leading seed axis)."""
    return _evaluate_seeds(Evaluation(trainer), env, policy, key, batching)


@functools.partial(jax.jit, static_argnums=(0, 4))
def _evaluate_seeds(evaluator: Evaluation, env, policy, key, batching: str | None):
    keys = jax.random.split(key, jax.tree.leaves(policy)[0].shape[0])
    return _map_with_env(evaluator.trainer.evaluate, env, (policy, keys), batching)


def evaluate_at(trainer, eval_env, policy, eval_key: jax.Array, step: int) -> dict:
    """`evaluate_seeds` on its own, keyed as a stage keys its evaluation at `step`, on
    the host."""
    return sharding.to_host(evaluate_seeds(trainer, eval_env, policy,
                                           jax.random.fold_in(eval_key, step)))


def evaluate_before_training(stage_dir: pathlib.Path, trainer, eval_env, policy,
                             eval_key: jax.Array) -> dict[str, list[float]]:
    """Every seed's starting `policy` evaluated before `run_stage` trains it, keyed as
    that stage keys its evaluation at step 0 (per metric, one value per seed): step 0 of
    the stage's curves. Computed once and kept in `stage_dir`/START_RETURNS, so a
    finished stage can gain it too."""
    path = stage_dir / START_RETURNS
    if path.exists():
        return json.loads(path.read_text())
    found = evaluate_at(trainer, eval_env, policy, eval_key, 0)
    result = {metric: [float(v) for v in values] for metric, values in found.items()
              if metric not in ("eval_returns", "eval_lengths")}
    stage_dir.mkdir(parents=True, exist_ok=True)
    write_json(path, result)
    return result


@functools.partial(jax.jit, static_argnums=(2, 3))
def _idle_flights(eval_env, policy, num_slots: int, batching: str | None = None):
    return _map_with_env(lambda e, p: evaluation.InFlight.idle(e, p, num_slots), eval_env,
                         (policy,), batching)


@functools.partial(jax.jit, static_argnums=(5,))
def _start_flights(eval_env, in_flight, slot, policy, key, batching: str | None = None):
    """Every seed's `policy` evaluated in `slot`, keyed as `evaluate_seeds` keys it."""
    keys = jax.random.split(key, jax.tree.leaves(policy)[0].shape[0])
    return _map_with_env(lambda e, f, p, k: f.start(slot, e, p, k), eval_env,
                         (in_flight, policy, keys), batching)


@functools.partial(jax.jit, static_argnums=(0, 4))
def _flush_flights(evaluator: Evaluation, eval_env, in_flight, slots,
                   batching: str | None = None):
    return _map_with_env(lambda e, f: f.flush(e, evaluator.trainer.acting(e.num_envs), slots),
                         eval_env, (in_flight,), batching)


@jax.jit
def _flight_results(in_flight: evaluation.InFlight):
    return in_flight.complete(), in_flight.episodes.summary()


class SeparateEvaluations:
    """Each evaluation run on its own, after the chunk that reached its step."""

    def __init__(self, trainer, eval_env):
        self.trainer, self.eval_env = trainer, eval_env
        self._done: dict[int, dict] = {}

    def train(self, env, state, num_collects: int):
        return train_chunk(self.trainer, env, state, num_collects)

    def start(self, policy, key: jax.Array, step: int) -> None:
        """Evaluate every seed's `policy` (a state's `policy()`) for the row at `step`."""
        self._done[step] = sharding.to_host(evaluate_seeds(self.trainer, self.eval_env,
                                                           policy, key))

    def completed(self) -> dict[int, dict]:
        """The results that came in since the last call, by the step they evaluate."""
        done, self._done = self._done, {}
        return done

    def flush(self) -> None:
        """Finish every evaluation in progress (on their own)."""

    @property
    def in_progress(self) -> bool:
        return False


class EvaluationsAlongside(SeparateEvaluations):
    """Evaluations stepped in the training rollouts' physics batch (`evaluation.
    Alongside`), up to `num_slots` at once; when none is free, the oldest runs to its
    end on its own, and at the end of a stage all of them do (`flush`)."""

    def __init__(self, trainer, eval_env, policy, num_slots: int):
        super().__init__(trainer, eval_env)
        self.in_flight = _idle_flights(eval_env, policy, num_slots)
        self.num_slots = num_slots
        self._started: dict[int, int] = {}  # slot -> the step it evaluates

    def train(self, env, state, num_collects: int):
        state, self.in_flight, metrics = train_chunk_alongside(
            self.trainer, env, self.eval_env, state, self.in_flight, num_collects)
        return state, metrics

    def start(self, policy, key: jax.Array, step: int) -> None:
        self._collect()
        free = [s for s in range(self.num_slots) if s not in self._started]
        if not free:  # the oldest runs to its end on its own (the others step with it)
            oldest = min(self._started, key=self._started.get)
            self._finish(np.arange(self.num_slots) == oldest)
            free = [oldest]
        self.in_flight = _start_flights(self.eval_env, self.in_flight, np.int32(free[0]),
                                        policy, key)
        self._started[free[0]] = step

    def _collect(self) -> None:
        """Move the results of complete slots to `_done`, freeing the slots."""
        if not self._started:
            return
        complete, results = sharding.to_host(_flight_results(self.in_flight))
        for slot, step in list(self._started.items()):
            if complete[:, slot].all():
                self._done[step] = {k: v[:, slot] for k, v in results.items()}
                del self._started[slot]

    def completed(self) -> dict[int, dict]:
        self._collect()
        return super().completed()

    def flush(self) -> None:
        if self._started:
            self._finish(np.ones(self.num_slots, bool))

    def _finish(self, slots: np.ndarray) -> None:
        """Step the evaluations on their own until those in `slots` [num_slots] are complete."""
        self.in_flight = _flush_flights(Evaluation(self.trainer), self.eval_env, self.in_flight,
                                        slots)
        self._collect()

    @property
    def in_progress(self) -> bool:
        return bool(self._started)


def evaluation_slots(schedule: "Schedule", envs: int, episode_length: int,
                     restarted: int = 0) -> int:
    """Evaluations in progress at once alongside training: those started while one
    runs its episode (`episode_length` steps of `envs` environments per agent). The
    `restarted` ones a resume starts again start at once and end together, as that one
    does: a slot more for each beyond the first, so a resume with none or one (a stop's
    checkpoint holds the one in flight) has a fresh start's slots. (On an H100 such a
    resume with one still compiles its chunk again, for another reason: PERFORMANCE.md,
    Change 8.)"""
    spacing = max(schedule.eval_every or schedule.total_steps,
                  schedule.collects_per_call * schedule.steps_per_collect)
    return math.ceil(episode_length * envs / spacing) + 1 + max(restarted - 1, 0)


@functools.partial(jax.jit, static_argnums=(0, 4))
def init_seeds(trainer, env, keys, policy=None, batching: str | None = None):
    """Fresh states for each key; `policy` (leading seed axis) sets the starting policy."""
    if policy is None:
        return _map_with_env(trainer.init, env, (keys,), batching)
    return _map_with_env(trainer.init, env, (keys, policy), batching)


def _finite_mean(values: np.ndarray) -> float:
    """The mean of the finite values; NaN (without a warning) when there are none."""
    finite = np.asarray(values, float)[np.isfinite(values)]
    return float(finite.mean()) if finite.size else float("nan")


def _seed_rows(metrics: dict[str, np.ndarray], last_return: np.ndarray,
               eval_keys: tuple[str, ...] = evaluation.EVAL_KEYS) -> list[dict]:
    """One row per seed: means over the call's iterations; the episode return is the
    mean over the episodes finished in this call (the previous value if none did)."""
    rows = []
    for seed in range(metrics["episodes"].shape[0]):
        finished = metrics["episodes"][seed].sum()
        if finished > 0:
            last_return[seed] = float(np.nansum(metrics["episode_return"][seed]
                                                * metrics["episodes"][seed]) / finished)
        row = {"seed": seed}
        row.update({k: _finite_mean(v[seed]) for k, v in metrics.items()
                    if k not in ("env_steps", "episodes")})
        row["episodes"] = int(finished)
        row["episode_return"] = float(last_return[seed])
        row.update(dict.fromkeys(eval_keys, float("nan")))  # filled when evaluated
        rows.append(row)
    return rows


def run_stage(stage_dir: pathlib.Path, name: str, trainer, env, eval_env, schedule: Schedule,
              meta: checkpoint.CheckpointMeta, keys: jax.Array, eval_key: jax.Array,
              policy: dict | None = None, fixed: dict | None = None,
              eval_groups: dict[str, int] | None = None) -> dict[str, Any]:
    """Train (or resume, or skip if finished) one stage; returns its summary.

    `keys` [num_seeds] seed the agents; `policy` (leading seed axis), when given, is
    the starting policy (a fine-tune); `fixed` sets state fields that training reads
    but does not change (TCRL's D_auth), on a fresh start and on a resume: checkpoints
    leave them out (at hopper's fast preset D_auth is 65,536 states x 17 floats x 3 seeds,
    12.75 MiB, nearly all of a TCRL state without environments), so the caller must give
    the same values again.
    `eval_groups` (`evaluation.split_groups`'s sizes) splits each evaluation of
    `eval_env` into groups, the first reported as EVAL_KEYS.
    Evaluation keys derive from `eval_key` and the step, so evaluating more or less
    often does not change training.
    """
    stage_dir.mkdir(parents=True, exist_ok=True)
    summary_path = stage_dir / SUMMARY
    if summary_path.exists():
        print(f"[{name}] finished earlier: {summary_path}")
        return json.loads(summary_path.read_text())
    ckpts = checkpoint.Checkpoints(stage_dir, meta)
    resumed_at = ckpts.latest_step()
    num_seeds = keys.shape[0]
    fixed = fixed or {}
    not_saved = dict.fromkeys(fixed, None)
    if not schedule.checkpoint_env_state:
        not_saved["env_state"] = None
    if resumed_at is None:
        state = init_seeds(trainer, env, keys, policy).replace(**fixed)
    else:
        template = jax.eval_shape(lambda k: init_seeds(trainer, env, k, policy), keys)
        state = ckpts.restore(template.replace(**not_saved), resumed_at).replace(**fixed)
        if not schedule.checkpoint_env_state:  # fresh episodes, keyed by the step
            state = state.with_episodes_of(init_seeds(trainer, env, jax.vmap(
                jax.random.fold_in, (0, None))(keys, resumed_at), policy))
        print(f"[{name}] resuming from the checkpoint at {resumed_at:,} env steps")
    mesh = sharding.make_mesh()
    state = sharding.place_state(state, mesh)
    env, eval_env, eval_key = sharding.replicate((env, eval_env, eval_key), mesh)
    if mesh.devices.size > 1 and sharding.is_primary():
        print(f"[{name}] {sharding.describe(state, mesh)}")
    logger = MetricsLogger(stage_dir, resume_after=resumed_at, rows_per_step=num_seeds)
    progress = Progress(name, schedule.total_steps, agents=num_seeds)
    last_return = np.full(num_seeds, np.nan)
    eval_keys = evaluation.group_keys(list(eval_groups)) if eval_groups else evaluation.EVAL_KEYS
    previous = logger.previous_rows()
    evals = _evaluations(previous, eval_keys)
    # Rows not logged yet, in order (step, rows, evaluated): an evaluation alongside
    # training comes in calls after the chunk that reached its step. A checkpoint keeps
    # them with the policies their evaluations evaluate (`evaluating`), so that neither
    # a checkpoint nor a stop waits for an evaluation.
    waiting: list[tuple[int, list[dict], bool]] = []
    results: dict[int, dict] = {}
    evaluating: dict[int, Any] = {}
    if resumed_at is not None:
        # Every process evaluates the same rows again: process 0's log decides which.
        waiting, evaluating = _unlogged_rows(
            ckpts, resumed_at, jax.eval_shape(lambda t: t.policy(), template),
            sharding.agree(int(previous[-1]["env_steps"]) if previous else -1))
        evaluating = sharding.replicate(evaluating, mesh)
    # wall_s counts this stage's training time over every process that ran it (a resume
    # continues from the last kept row), so that speed reads off metrics.csv.
    wall_before = 0.0
    if latest := (waiting[-1][1] if waiting else previous[-num_seeds:]):
        last_return[:] = [r["episode_return"] for r in latest]
        wall_before = float(latest[-1].get(WALL_KEY, 0.0))
    if schedule.eval_alongside:
        evaluator = EvaluationsAlongside(trainer, eval_env, state.policy(), evaluation_slots(
            schedule, envs_per_agent(env), env_episode_length(eval_env), len(evaluating)))
    else:
        evaluator = SeparateEvaluations(trainer, eval_env)

    def save(step: int, state) -> None:
        """A checkpoint of `state` at `step`, with the rows not logged yet."""
        ckpts.save(step, state.replace(**not_saved), *_unlogged_record(waiting, evaluating))

    def log_ready() -> None:
        """Log the waiting rows up to the first whose evaluation is still in progress."""
        while waiting and (not waiting[0][2] or waiting[0][0] in results):
            step, rows, evaluated = waiting.pop(0)
            if evaluated:
                result = results.pop(step)
                if eval_groups:
                    result = evaluation.split_groups(result, eval_groups)
                for seed, row in enumerate(rows):
                    row.update({k: float(result[k][seed]) for k in eval_keys})
                evals.append({"env_steps": step,
                              **{k: np.asarray(result[k]).tolist() for k in eval_keys}})
            logger.log(step, rows)

    started = time.perf_counter()
    collects = int(sharding.to_host(state.collects).reshape(-1)[0])
    try:
        for step, policy in evaluating.items():  # a resume's, keyed as before
            evaluator.start(policy, jax.random.fold_in(eval_key, step), step)
            if signum := stopping.asked():  # its checkpoint still holds them all
                raise stopping.Stopped(name, resumed_at, signum)
        results.update(evaluator.completed())
        log_ready()
        while collects < schedule.total_collects:
            before = collects * schedule.steps_per_collect
            chunk = min(schedule.collects_per_call, schedule.total_collects - collects)
            state, metrics = evaluator.train(env, state, chunk)
            collects += chunk
            step = collects * schedule.steps_per_collect
            rows = _seed_rows(sharding.to_host(metrics), last_return, eval_keys)
            wall = round(wall_before + time.perf_counter() - started, 3)
            for row in rows:
                row[WALL_KEY] = wall
            progress.update(step, _finite_mean(last_return))
            last = collects == schedule.total_collects
            signum = 0 if last else stopping.asked()
            evaluated = last or Schedule._crossed(schedule.eval_every, before, step)
            if evaluated:
                evaluating[step] = state.policy()
            waiting.append((step, rows, evaluated))
            if last:
                # Written before the stage's last evaluations run (on their own, or those
                # in flight to their end: programs of their own; on an H200 a kill 30 s
                # after halfcheetah's last transfer chunk lost 160K steps of 18 fine-tunes).
                save(step, state)
            if evaluated:
                evaluator.start(evaluating[step], jax.random.fold_in(eval_key, step), step)
            results.update(evaluator.completed())
            log_ready()
            evaluating = {s: p for s, p in evaluating.items()
                          if any(s == w[0] for w in waiting)}
            if signum or (not last and Schedule._crossed(schedule.checkpoint_every, before,
                                                         step)):
                save(step, state)
            if signum:  # its checkpoint is written: the stop loses nothing
                raise stopping.Stopped(name, step, signum)
        # Every row logged before the stage ends: the evaluations still in flight (or
        # those a resume from the last checkpoint started again) run to their end.
        evaluator.flush()
        results.update(evaluator.completed())
        log_ready()
    finally:
        progress.close()
        logger.close()
        ckpts.close()
    summary = summarize(evals, last_return, collects * schedule.steps_per_collect)
    this_process = time.perf_counter() - started
    summary["wall_s_this_process"] = round(this_process, 1)
    # Every process's time to the final evaluation's end (the last row's wall_s is taken
    # before it): what the report's Stages section counts.
    summary[WALL_KEY] = round(wall_before + this_process, 3)
    write_json(summary_path, summary)
    return summary


def _unlogged_record(waiting: list[tuple[int, list[dict], bool]],
                     evaluating: dict[int, Any]) -> tuple[dict | None, Any]:
    """What a checkpoint keeps of the rows not logged yet: the rows, and the policies
    of their evaluations stacked in the order of their steps (None, None: none)."""
    if not waiting:
        return None, None
    steps = [step for step, _, evaluated in waiting if evaluated]
    policies = jax.tree.map(lambda *p: jnp.stack(p), *(evaluating[s] for s in steps)
                            ) if steps else None
    return {"rows": [[step, rows, evaluated] for step, rows, evaluated in waiting],
            "evaluated": steps}, policies


def _unlogged_rows(ckpts: checkpoint.Checkpoints, step: int, policy_template,
                   logged_up_to: int) -> tuple[list[tuple[int, list[dict], bool]],
                                               dict[int, Any]]:
    """The rows the checkpoint at `step` holds unlogged, past `logged_up_to` (a kill
    after the save may have logged some), and the policies their evaluations evaluate,
    by step: started again with the same keys, they give the same results."""
    record = ckpts.restore_unlogged(step)
    if record is None:
        return [], {}
    steps = record["evaluated"]
    policies = ckpts.restore_unlogged_policies(step, jax.tree.map(
        lambda x: jax.ShapeDtypeStruct((len(steps), *x.shape), x.dtype), policy_template)
    ) if steps else None
    waiting = [(s, rows, evaluated) for s, rows, evaluated in record["rows"]
               if s > logged_up_to]
    return waiting, {s: jax.tree.map(lambda x: x[i], policies)
                     for i, s in enumerate(steps) if s > logged_up_to}


def _evaluations(rows: list[dict],
                 eval_keys: tuple[str, ...] = evaluation.EVAL_KEYS) -> list[dict]:
    """The evaluation history in metrics rows (one row per seed, in seed order); a key
    missing from rows written before it existed reads NaN."""
    by_step: dict[int, list[dict]] = {}
    for row in rows:
        # The length is finite whenever a row was evaluated, even if its return is NaN.
        if math.isfinite(row["eval_length_deterministic"]):
            by_step.setdefault(row["env_steps"], []).append(row)
    return [{"env_steps": step, **{k: [r.get(k, float("nan")) for r in seed_rows]
                                   for k in eval_keys}}
            for step, seed_rows in by_step.items()]


def mean_std(values) -> dict:
    """Mean and standard deviation over seeds, and the values themselves."""
    values = np.asarray(values, float)
    return {"mean": float(np.mean(values)), "std": float(np.std(values)),
            "per_seed": values.tolist()}


def summarize(evals: list[dict], last_return: np.ndarray, env_steps: int) -> dict[str, Any]:
    """Final and best evaluation returns over seeds (mean ± std) and the last
    training episode return."""
    summary: dict[str, Any] = {"env_steps": env_steps,
                               "num_seeds": len(last_return),
                               "final_train_episode_return": mean_std(last_return)}
    if evals:
        final = evals[-1]
        for key in (k for k in final if "_return_" in k):  # each group's too
            summary[f"final_{key}"] = mean_std(final[key])
            best = np.nanmax(np.asarray([e[key] for e in evals], float), axis=0)
            summary[f"best_{key}"] = mean_std(best)
        summary["final_eval_length_deterministic"] = mean_std(
            final["eval_length_deterministic"])
    summary["evaluations"] = evals
    return summary


def keys_for_seeds(seed: int, num_seeds: int) -> tuple[jax.Array, jax.Array]:
    """(training keys [num_seeds], evaluation key) of a run's seed."""
    train_key, eval_key = jax.random.split(jax.random.key(seed))
    return jax.random.split(train_key, num_seeds), eval_key


def broadcast_seeds(tree, num_seeds: int):
    """One policy copied along a new leading seed axis."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (num_seeds, *x.shape)), tree)
