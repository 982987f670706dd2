"""The vmapped environment: domains take effect, batching equals one-by-one runs,
and auto-reset keeps termination, truncation and episode statistics right.

Few compilations: MJX compiles slowly on a CPU, so each test reuses one function.
"""

import jax
import jax.extend.core
import jax.numpy as jnp
import numpy as np
import pytest

from tcrl_jax import provenance, train
from tcrl_jax.envs import batched, physics, registry
from tcrl_jax.envs.domains import Domain

DOMAINS = [Domain("hopper"), Domain.parse("hopper", "mass.torso=2.0"),
           Domain.parse("hopper", "size.thigh_geom=0.10"),
           Domain.parse("hopper", "friction.foot_geom=0.4,damping.leg_joint=1.3")]
STEPS = 40
# A line-search cap that none of the searches of these STEPS steps exceeds (measured over
# longer runs of these robots: experiments/solver_cost.py).
CAP_THAT_FITS = 12


@jax.jit
def run_fixed_actions(env, keys, actions):
    """Reset env i with keys[i], then apply actions[t] with no reset (long episodes)."""
    state = env.reset_from_keys(keys)

    def body(state, action):
        state, transition = env.step(state, action, state)
        return state, transition

    return jax.lax.scan(body, state, actions)[1]


@pytest.fixture(scope="module")
def mixed_run():
    env = batched.make_env(DOMAINS, 1, episode_length=10_000)
    keys = jnp.stack([jax.random.key_data(jax.random.key(5))] * len(DOMAINS))
    keys = jax.random.wrap_key_data(keys)
    actions = jax.random.uniform(jax.random.key(6), (STEPS, 1, 3), minval=-1, maxval=1)
    actions = jnp.repeat(actions, len(DOMAINS), axis=1)  # every env gets the same actions
    return env, keys, actions, run_fixed_actions(env, keys, actions)


def test_domain_parameters_change_the_trajectory(mixed_run):
    _, _, _, transitions = mixed_run
    obs = np.asarray(transitions.next_obs)  # [T, domain, obs]
    np.testing.assert_allclose(np.asarray(transitions.obs)[0, 1:], np.asarray(transitions.obs)[0, :1].repeat(3, 0), atol=1e-6)
    for other in (1, 2, 3):  # heavier torso, thicker thigh, slippery foot + damping
        gap = np.abs(obs[-1, other] - obs[-1, 0]).max()
        assert gap > 1e-2, (DOMAINS[other], gap)


def test_batched_rollout_equals_single_domain_rollouts(mixed_run):
    env, keys, actions, transitions = mixed_run
    for index in range(len(DOMAINS)):
        # The same compiled function on a one-domain slice of the batch.
        single = batched.BatchedEnv(
            physics.DomainBatch({p: v[index:index + 1] for p, v in env.batch.leaves.items()},
                                env.batch.robot, 1),
            jnp.zeros(1, jnp.int32), env.episode_length)
        alone = run_fixed_actions(single, keys[index:index + 1], actions[:, index:index + 1])
        for field in ("next_obs", "reward", "terminated"):
            np.testing.assert_allclose(np.asarray(getattr(alone, field))[:, 0],
                                       np.asarray(getattr(transitions, field))[:, index],
                                       rtol=1e-4, atol=1e-4, err_msg=f"{field}, domain {index}")


def test_joined_environments_step_as_the_batch_of_all_their_domains(mixed_run):
    env, keys, actions, transitions = mixed_run
    joined = batched.make_env(DOMAINS[:2], 1, env.episode_length).joined(
        batched.make_env(DOMAINS[2:], 1, env.episode_length))
    np.testing.assert_array_equal(joined.domain_index, env.domain_index)
    again = run_fixed_actions(joined, keys, actions)
    for got, expected in zip(jax.tree.leaves(again), jax.tree.leaves(transitions)):
        np.testing.assert_array_equal(got, expected)
    tiled = batched.make_env(DOMAINS[:2], 1).tiled(3)
    assert np.asarray(tiled.domain_index).tolist() == [0, 1] * 3
    with pytest.raises(ValueError, match="episode_length 10000 and 25 cannot share"):
        env.joined(batched.make_env(DOMAINS[:1], 1, 25))
    with pytest.raises(ValueError, match="line_search_iterations 0 and 8 cannot share"):
        env.joined(batched.make_env(DOMAINS[:1], 1, env.episode_length, 8))


def equations(jaxpr):
    """Every equation of `jaxpr`, those of nested jaxprs included."""
    for eqn in jaxpr.eqns:
        yield eqn
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            yield from equations(sub)


def scan_lengths(jaxpr) -> set[int]:
    """The lengths of every `lax.scan` in `jaxpr`, nested ones included."""
    return {eqn.params["length"] for eqn in equations(jaxpr) if eqn.primitive.name == "scan"}


def traced_reset_and_step(env, keys, action):
    """env's reset and step traced, not run: MJX's eager reset takes a minute."""
    def reset_and_step(keys):
        state = env.reset_from_keys(keys)
        return env.step(state, action, state)

    return jax.make_jaxpr(reset_and_step)(keys).jaxpr


def test_line_search_iterations_reach_the_solver_and_a_sufficient_cap_keeps_the_physics(
        mixed_run):
    """Hopper's brax environment runs 50 line-search steps, most of them no-ops: with a
    cap the solver's scan has the cap's length, and one that every search of these steps
    fits in gives the same trajectory bit for bit."""
    env, keys, actions, transitions = mixed_run
    capped = batched.make_env(DOMAINS, 1, env.episode_length,
                              line_search_iterations=CAP_THAT_FITS)
    assert env.domain_model(0).opt.ls_iterations == 50
    assert capped.domain_model(2).opt.ls_iterations == CAP_THAT_FITS

    own_lengths = scan_lengths(traced_reset_and_step(env, keys, actions[0]))
    capped_lengths = scan_lengths(traced_reset_and_step(capped, keys, actions[0]))
    assert 50 in own_lengths and CAP_THAT_FITS not in own_lengths
    assert CAP_THAT_FITS in capped_lengths and 50 not in capped_lengths
    np.testing.assert_array_equal(run_fixed_actions(capped, keys, actions).next_obs,
                                  transitions.next_obs)
    with pytest.raises(ValueError, match="line_search_iterations=-2 must be >= 1, or 0"):
        batched.make_env(DOMAINS, 1, line_search_iterations=-2)
    # brax's own trainers get a copy with the cap; the cached environment stays.
    assert registry.brax_env_with_line_search("hopper", 4).sys.opt.ls_iterations == 4
    assert registry.brax_env_with_line_search("hopper", 0) is registry.make_brax_env("hopper")
    assert registry.make_brax_env("hopper").sys.opt.ls_iterations == 50


def test_auto_reset_keeps_termination_truncation_and_returns():
    env = batched.make_mixed_env(DOMAINS[0], DOMAINS[1:], num_source_envs=4,
                                 envs_per_unauthorized_domain=2, episode_length=25)
    assert np.asarray(env.domain_index).tolist() == [0] * 4 + [1, 1, 2, 2, 3, 3]

    def policy(obs, key):
        return jax.random.uniform(key, (obs.shape[0], 3), minval=-1, maxval=1)

    # The reset inside the jit: run eagerly, MJX's reset compiles op by op (a minute).
    rollout = jax.jit(lambda env, reset_key, key: env.rollout(env.reset(reset_key), key,
                                                              policy, 60))
    _, tr = rollout(env, jax.random.key(0), jax.random.key(1))
    tr = jax.tree.map(np.asarray, tr)
    assert tr.truncated.any() and tr.terminated.any()
    assert not (tr.truncated & tr.terminated).any()
    np.testing.assert_array_equal(tr.episode_length[tr.truncated], 25)
    assert (tr.episode_length[tr.terminated] <= 25).all()  # a fall at the limit is a fall
    for e in range(env.num_envs):  # a plain loop over each environment's episodes
        running, length = 0.0, 0
        for t in range(60):
            running += tr.reward[t, e]
            length += 1
            np.testing.assert_allclose(tr.episode_return[t, e], running, rtol=1e-4, atol=1e-4)
            assert tr.episode_length[t, e] == length
            if tr.done[t, e]:
                running, length = 0.0, 0
                if t + 1 < 60:  # the next step starts from a fresh state, not next_obs
                    assert not np.allclose(tr.obs[t + 1, e], tr.next_obs[t, e])
            elif t + 1 < 60:
                np.testing.assert_array_equal(tr.obs[t + 1, e], tr.next_obs[t, e])


def test_matmul_precision_reaches_every_matrix_product_of_the_physics(mixed_run):
    """`matmul_precision=highest` (full float32 where a GPU would use TF32) is in force in
    every product MJX traces, and the run's provenance records it; `default` leaves
    jax's setting."""
    env, keys, actions, _ = mixed_run

    def precisions() -> set:
        return {eqn.params["precision"] for eqn in
                equations(traced_reset_and_step(env, keys, actions[0]))
                if eqn.primitive.name == "dot_general"}

    assert precisions() == {None}
    try:
        train.set_matmul_precision("highest")
        highest = jax.lax.Precision.HIGHEST
        assert precisions() == {(highest, highest)}
        assert provenance.provenance()["matmul_precision"] == "highest"
        train.set_matmul_precision("default")
        assert precisions() == {(highest, highest)}
    finally:
        jax.config.update("jax_default_matmul_precision", None)
    assert provenance.provenance()["matmul_precision"] == "default"
