"""Maze dynamics against hand-worked moves, and refusal of unplayable layouts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tcrl_jax.envs import maze
from tcrl_jax.envs.maze import LAYOUTS, LayoutError, MazeLayout, make_maze_env

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
SMALL = ("#####",
         "#...#",
         "#.#.#",
         "#...#",
         "#####")


def small(goals=((3, 3),), traps=((1, 3),), episode_length=200):
    return MazeLayout(SMALL, (1, 1), goals, traps, episode_length)


def play(env, actions):
    state = env.reset()
    out = []
    for action in actions:
        state, tr = env.step(state, jnp.full(env.num_envs, action, jnp.int32))
        out.append((np.asarray(state.cell[0]).tolist(), tr))
    return out


def test_walls_block_and_the_observation_is_the_one_hot_cell():
    env = make_maze_env([small()])
    (cell, tr), = play(env, [UP])  # the outer wall
    assert cell == [1, 1] and float(tr.reward[0]) == 0 and not bool(tr.done[0])
    (cell, _), = play(env, [LEFT])
    assert cell == [1, 1]
    (_, _), (cell, _) = play(env, [DOWN, RIGHT])  # (2,1) then the inner wall at (2,2)
    assert cell == [2, 1]
    state = env.reset()
    assert int(jnp.argmax(state.obs[0])) == 1 * 5 + 1 and float(state.obs.sum()) == 1


def test_a_trap_ends_the_episode_with_minus_ten_and_a_goal_with_sixty():
    env = make_maze_env([small()])
    steps = play(env, [RIGHT, RIGHT])  # (1,2) then the trap at (1,3)
    tr = steps[-1][1]
    assert float(tr.reward[0]) == maze.TRAP_REWARD and bool(tr.terminated[0])
    assert steps[-1][0] == [1, 1]  # restarted
    steps = play(env, [DOWN, DOWN, RIGHT, RIGHT])  # (2,1) (3,1) (3,2) goal (3,3)
    tr = steps[-1][1]
    assert float(tr.reward[0]) == maze.GOAL_REWARD and bool(tr.terminated[0])
    assert float(tr.episode_return[0]) == 60 and int(tr.episode_length[0]) == 4


def test_the_step_limit_truncates():
    env = make_maze_env([small(episode_length=3)])
    steps = play(env, [UP, UP, UP, UP])
    assert [bool(tr.truncated[0]) for _, tr in steps] == [False, False, True, False]
    assert not any(bool(tr.terminated[0]) for _, tr in steps)


def test_layouts_mix_in_one_env_and_the_provided_ones_differ_only_in_goals_and_traps():
    env = make_maze_env(["source", "authorized", "unauthorized"], [1, 1, 1])
    steps = play(env, [RIGHT] * 6)  # along row 1 from (1,1) to the right goal (1,7)
    assert np.asarray(steps[-1][1].reward).tolist() == [60.0, 60.0, 0.0]
    assert sum(float(tr.reward.sum()) for _, tr in steps) == 120.0
    for name in LAYOUTS:
        LAYOUTS[name].validate()
    assert set(LAYOUTS["source"].goals) == (set(LAYOUTS["authorized"].goals)
                                            | set(LAYOUTS["unauthorized"].goals))
    assert len(LAYOUTS["few_traps_source"].traps) < len(LAYOUTS["source"].traps)


def test_rollout_is_a_scan_of_steps():
    env = make_maze_env([small()], 3)
    policy = lambda obs, key: jax.random.randint(key, (obs.shape[0],), 0, 4)
    _, tr = jax.jit(lambda k: env.rollout(env.reset(), k, policy, 50))(jax.random.key(0))
    assert tr.reward.shape == (50, 3)
    ends = np.asarray(tr.done)
    assert set(np.unique(np.asarray(tr.reward))) <= {0.0, -10.0, 60.0}
    assert ends.any()


@pytest.mark.parametrize("layout, message", [
    (MazeLayout(("###", "#.", "###"), (1, 1), ((1, 1),)), "row 1 has 2 cells, row 0 has 3"),
    (small(goals=((2, 2),)), r"goal at cell \(2, 2\) is inside a wall"),
    (small(traps=((3, 3),)), r"trap at cell \(3, 3\) overlaps the goal"),
    (small(goals=((1, 1),)), r"goal at cell \(1, 1\) overlaps the agent"),
    (small(goals=((9, 9),)), r"goal at cell \(9, 9\) is outside"),
    (small(traps=((1, 2), (2, 1))), r"no path from the agent at \(1, 1\)"),
    (MazeLayout(("#x#",), (0, 1), ((0, 1),)), "row 0 holds \\['x'\\]"),
])
def test_unplayable_layouts_are_refused_naming_the_cell(layout, message):
    with pytest.raises(LayoutError, match=message):
        layout.validate()


def test_unknown_or_mismatched_layouts_are_refused():
    with pytest.raises(LayoutError, match="unknown maze layout 'sorce'"):
        make_maze_env(["sorce"])
    with pytest.raises(LayoutError, match="share walls"):
        make_maze_env([small(), "source"])


def test_dqn_td_loss_matches_numpy():
    from tcrl_jax.agents.dqn import DQN, DQNConfig, td_loss

    dqn = DQN(DQNConfig(hidden=(8,)), 4, 3, 2)
    params = dqn.q_network.init(jax.random.key(0), jnp.zeros((1, 4)))
    target = dqn.q_network.init(jax.random.key(1), jnp.zeros((1, 4)))
    rng = np.random.default_rng(0)
    batch = {"obs": rng.normal(size=(6, 4)), "action": rng.integers(0, 3, 6),
             "reward": rng.normal(size=6), "next_obs": rng.normal(size=(6, 4)),
             "terminated": (rng.random(6) < 0.5).astype(float)}
    batch = {k: jnp.asarray(v, jnp.int32 if k == "action" else jnp.float32)
             for k, v in batch.items()}
    loss, _ = td_loss(dqn.q_network, params, target, batch, 0.9)
    q = np.asarray(dqn.q_network.apply(params, batch["obs"])[0])
    next_q = np.asarray(dqn.q_network.apply(target, batch["next_obs"])[0])
    expected = np.mean((q[np.arange(6), np.asarray(batch["action"])]
                        - (np.asarray(batch["reward"]) + 0.9 * (1 - np.asarray(
                            batch["terminated"])) * next_q.max(-1))) ** 2)
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)


def test_dqn_learns_a_small_maze():
    from tcrl_jax.agents.dqn import DQN, DQNConfig

    env = make_maze_env([small(episode_length=30)], 8)
    config = DQNConfig(total_env_steps=8 * 1500, buffer_size=4000, learning_starts=256,
                       target_update_every=100, epsilon_fraction=0.4, learning_rate=3e-3)
    dqn = DQN(config, env.observation_size, env.action_size, env.num_envs)
    state = jax.jit(dqn.init)(env, jax.random.key(0))
    state, metrics = jax.jit(lambda s: dqn.steps(env, s, 1500))(state)
    _, tr = env.rollout(env.reset(), jax.random.key(1), dqn.greedy(state.params), 30)
    first_return = float(tr.episode_return[np.argmax(np.asarray(tr.done[:, 0])), 0])
    assert first_return == maze.GOAL_REWARD  # the greedy policy walks to the goal
    assert int(np.argmax(np.asarray(tr.done[:, 0]))) + 1 == 4  # by the shortest route
