"""Policy evaluation: one full episode per environment, deterministic and stochastic.

The first half of the environments act deterministically (the policy's mean, or the
greedy action), the second half stochastically, in one rollout (MJX at small batch is
latency-bound, so two half-size rollouts would cost twice one). Each environment's
first episode is the one counted, and the rollout stops once every environment has
finished one: a policy that falls after 100 steps is evaluated in 100 sequential
steps, not `episode_length` (the physics step, not the batch, sets the time).

An evaluation can also run *alongside* training (`Alongside`): its environments join
the training rollout's physics batch, one step of it per training step, so on an
accelerator, where a step of a few thousand environments costs what a step of a few
dozen does, it costs almost nothing. A snapshot of the policy is evaluated through
the same keys as the separate evaluation, so the result is the same; it only comes
in later, once every environment has ended its episode.

An evaluation's environments may form groups (TCRL's source and unauthorized domains),
each half holding the groups in order: `split_groups` gives each group its returns.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


EVAL_KEYS = ("eval_return_deterministic", "eval_return_stochastic",
             "eval_length_deterministic", "eval_length_stochastic")


@struct.dataclass
class FirstEpisodes:
    """Each environment's first episode: its return and length once it has ended."""

    returns: jax.Array
    lengths: jax.Array
    finished: jax.Array  # bool

    @staticmethod
    def start(num_envs: int) -> "FirstEpisodes":
        return FirstEpisodes(jnp.zeros(num_envs), jnp.zeros(num_envs, jnp.int32),
                             jnp.zeros(num_envs, bool))

    def record(self, transition, counting: jax.Array | bool = True) -> "FirstEpisodes":
        """These episodes after one step's `transition` (ignored where not `counting`)."""
        done = transition.done & counting
        ends_first = done & ~self.finished
        return FirstEpisodes(jnp.where(ends_first, transition.episode_return, self.returns),
                             jnp.where(ends_first, transition.episode_length, self.lengths),
                             self.finished | done)

    def summary(self) -> dict[str, jax.Array]:
        """Mean return and length of the deterministic (first) and stochastic halves."""
        half = self.returns.shape[-1] // 2
        return {"eval_return_deterministic": self.returns[..., :half].mean(-1),
                "eval_return_stochastic": self.returns[..., half:].mean(-1),
                "eval_length_deterministic": self.lengths[..., :half].mean(-1),
                "eval_length_stochastic": self.lengths[..., half:].mean(-1),
                "eval_returns": self.returns, "eval_lengths": self.lengths}


def group_keys(groups: Sequence[str]) -> tuple[str, ...]:
    """The metrics of an evaluation over the environment groups `groups`: EVAL_KEYS for
    the first, the main one, and eval_<group>_return_{deterministic,stochastic} for each
    other."""
    return EVAL_KEYS + tuple(f"eval_{group}_return_{mode}" for group in groups[1:]
                             for mode in ("deterministic", "stochastic"))


def split_groups(result: dict, sizes: dict[str, int]) -> dict:
    """`result` (a `summary` on the host, leaves [..., envs]) over environment groups:
    each half (deterministic, then stochastic) holds `sizes[group]` environments of each
    group, in order. EVAL_KEYS become the first group's alone; each other group gains
    its `group_keys` returns."""
    returns, lengths = np.asarray(result["eval_returns"]), np.asarray(result["eval_lengths"])
    half = returns.shape[-1] // 2
    if sum(sizes.values()) != half:
        raise ValueError(f"groups {sizes} do not fill an evaluation half of {half} envs")
    split, first = dict(result), 0
    for index, (group, size) in enumerate(sizes.items()):
        prefix = "eval_" if index == 0 else f"eval_{group}_"
        measured = {"return": returns} if index else {"return": returns, "length": lengths}
        for mode, start in (("deterministic", first), ("stochastic", half + first)):
            for what, values in measured.items():
                split[f"{prefix}{what}_{mode}"] = values[..., start:start + size].mean(-1)
        first += size
    return split


def first_episodes(env, state, key: jax.Array, policy) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(return, length, finished) of each environment's first episode from `state`,
    stepping `policy` through the keys `env.rollout(state, key, policy,
    env.episode_length)` would use, until every environment has finished one episode
    or `episode_length` steps have run."""
    step, step_keys = env.policy_steps(key, policy, env.episode_length)

    def unfinished(carry):
        t, _, episodes = carry
        return (t < step_keys.shape[0]) & ~episodes.finished.all()

    def advance(carry):
        t, state, episodes = carry
        state, transition = step(state, step_keys[t])
        return t + 1, state, episodes.record(transition)

    start = (jnp.int32(0), state, FirstEpisodes.start(env.num_envs))
    _, _, episodes = jax.lax.while_loop(unfinished, advance, start)
    return episodes.returns, episodes.lengths, episodes.finished


def mixed_policy(deterministic, stochastic, num_envs: int):
    """(obs, key) -> actions: `deterministic` in the first half of `num_envs`
    environments, `stochastic` in the second (a policy's mean and its samples, or
    greedy and ε-greedy)."""
    first_half = jnp.arange(num_envs) < num_envs // 2

    def act(obs, step_key):
        chosen, sampled = deterministic(obs, step_key), stochastic(obs, step_key)
        mask = first_half.reshape((-1,) + (1,) * (chosen.ndim - 1))
        return jnp.where(mask, chosen, sampled)

    return act


def evaluate(env, deterministic, stochastic, key: jax.Array) -> dict[str, jax.Array]:
    """Mean first-episode return and length over `env`'s environments, the first half
    acting with `deterministic(obs, key)`, the second half with `stochastic(obs, key)`.
    `env.num_envs` must be even."""
    reset_key, rollout_key = jax.random.split(key)
    returns, lengths, finished = first_episodes(
        env, env.reset(reset_key), rollout_key,
        mixed_policy(deterministic, stochastic, env.num_envs))
    return FirstEpisodes(returns, lengths, finished).summary()


# An evaluation's policy, from the snapshot it evaluates: (snapshot) -> (obs, key) -> action.
Acting = Callable[[Any], Callable[[jax.Array, jax.Array], jax.Array]]


@struct.dataclass
class InFlight:
    """Evaluations in progress, one per slot (leaves [slots, ...]): slot s steps the
    snapshot `policy[s]` from `env_state[s]` through `step_keys[s]`; `t[s]` steps so
    far. A slot is complete once every environment has ended an episode or
    `episode_length` steps have run; an idle slot is complete."""

    env_state: Any
    policy: Any
    step_keys: jax.Array
    t: jax.Array
    episodes: FirstEpisodes

    @staticmethod
    def idle(env, policy, num_slots: int) -> "InFlight":
        """`num_slots` idle slots for evaluations on `env` of policies shaped as `policy`."""
        key = jax.random.key(0)
        slots = lambda tree: jax.tree.map(
            lambda x: jnp.broadcast_to(x, (num_slots, *jnp.shape(x))), tree)
        return InFlight(slots(env.reset(key)), slots(policy),
                        jax.random.split(key, (num_slots, env.episode_length)),
                        jnp.full(num_slots, env.episode_length, jnp.int32),
                        slots(FirstEpisodes.start(env.num_envs)))

    @property
    def num_slots(self) -> int:
        return self.t.shape[0]

    @property
    def episode_length(self) -> int:
        return self.step_keys.shape[-1]

    def start(self, slot: jax.Array, env, policy, key: jax.Array) -> "InFlight":
        """`policy` evaluated in `slot` with `key`: the reset states and step keys that
        `evaluate(env, ..., key)` uses."""
        reset_key, rollout_key = jax.random.split(key)
        _, step_keys = env.step_keys(rollout_key, self.episode_length)
        fresh = InFlight(env.reset(reset_key), policy, step_keys, jnp.int32(0),
                         FirstEpisodes.start(env.num_envs))
        return jax.tree.map(lambda all_slots, one: all_slots.at[slot].set(one), self, fresh)

    def complete(self) -> jax.Array:
        """[slots] bool."""
        return (self.t >= self.episode_length) | self.episodes.finished.all(-1)

    def actions(self, acting: Acting, obs: jax.Array) -> jax.Array:
        """Every slot's actions at its current step for observations `obs`
        [slots, envs, ...]."""
        index = jnp.minimum(self.t, self.episode_length - 1)
        keys = jax.vmap(lambda k, i: k[i])(self.step_keys, index)
        return jax.vmap(lambda p, o, k: acting(p)(o, k))(self.policy, obs, keys)

    def advance(self, transition) -> "InFlight":
        """After one step of every slot (`transition` leaves [slots, envs, ...])."""
        counting = (self.t < self.episode_length)[:, None]
        return self.replace(t=jnp.minimum(self.t + 1, self.episode_length),
                            episodes=self.episodes.record(transition, counting))

    def flush(self, env, acting: Acting, slots: jax.Array | None = None) -> "InFlight":
        """Every slot stepped on its own (`env`: one slot's environments) until those in
        `slots` ([slots] bool; default all) are complete: the rest of those evaluations,
        at a separate evaluation's cost (the other slots advance with them)."""
        slots = jnp.ones(self.num_slots, bool) if slots is None else slots
        tiled = env.tiled(self.num_slots)

        def advance(flight: InFlight) -> InFlight:
            state = _merge_slots(flight.env_state)
            actions = flight.actions(acting, flight.env_state.obs)
            state, transition = tiled.step(state, _merge_slots(actions), state)
            return flight.advance(_split_slots(transition, flight.num_slots)).replace(
                env_state=_split_slots(state, flight.num_slots))

        return jax.lax.while_loop(lambda f: ~(f.complete() | ~slots).all(), advance, self)


# Sizes spelled out, not -1: some physics leaves have a dimension of 0.
def _merge_slots(tree):
    return jax.tree.map(lambda x: x.reshape((x.shape[0] * x.shape[1], *x.shape[2:])), tree)


def _split_slots(tree, num_slots: int):
    return jax.tree.map(lambda x: x.reshape((num_slots, x.shape[0] // num_slots,
                                             *x.shape[1:])), tree)


def _concat(first, second):
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), first, second)


@struct.dataclass
class AlongsideState:
    """The training environments' state and the evaluations stepped with them."""

    train: Any
    in_flight: InFlight


@struct.dataclass
class Alongside:
    """`train` with evaluations stepped in the same physics batch, `joint`: the training
    environments, then every slot's evaluation environments. Training sees `train`
    alone: `rollout` returns the training environments' transitions, through the keys
    `train.rollout` uses. `BatchedEnv`s, or anything with its `reset`, `step`,
    `step_keys`, `joined` and `tiled`."""

    train: Any
    joint: Any
    acting: Acting = struct.field(pytree_node=False)

    @staticmethod
    def of(train, evals, num_slots: int, acting: Acting) -> "Alongside":
        """`train` beside `num_slots` slots of `evals` (one slot's environments)."""
        return Alongside(train, train.joined(evals.tiled(num_slots)), acting)

    def rollout(self, state: AlongsideState, key: jax.Array, policy, num_steps: int):
        flight, count, joint = state.in_flight, self.train.num_envs, self.joint
        reset_key, step_keys = self.train.step_keys(key, num_steps)
        train_reset = self.train.reset(reset_key)

        def step(carry, step_key):
            joint_state, flight = carry
            evals = jax.tree.map(lambda x: x[count:], joint_state)
            eval_actions = flight.actions(self.acting,
                                          _split_slots(evals.obs, flight.num_slots))
            actions = jnp.concatenate([policy(joint_state.obs[:count], step_key),
                                       _merge_slots(eval_actions)])
            # Evaluation environments never restart: only their first episode counts.
            joint_state, transition = joint.step(joint_state, actions,
                                                 _concat(train_reset, evals))
            flight = flight.advance(_split_slots(
                jax.tree.map(lambda x: x[count:], transition), flight.num_slots))
            return (joint_state, flight), jax.tree.map(lambda x: x[:count], transition)

        start = _concat(state.train, _merge_slots(flight.env_state))
        (joint_state, flight), transitions = jax.lax.scan(step, (start, flight), step_keys)
        evals = jax.tree.map(lambda x: x[count:], joint_state)
        flight = flight.replace(env_state=_split_slots(evals, flight.num_slots))
        return AlongsideState(jax.tree.map(lambda x: x[:count], joint_state),
                              flight), transitions
