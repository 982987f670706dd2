"""The environment batch split over 4 simulated CPU devices trains as on one device.

jax fixes its device count when it starts, so each case runs in a fresh Python with
XLA_FLAGS=--xla_force_host_platform_device_count=4 and compares, in that process,
training on a one-device mesh with training on the four-device mesh.
"""

import os
import pathlib
import subprocess
import sys
import textwrap

import pytest

from tcrl_jax import sharding

ROOT = pathlib.Path(__file__).resolve().parent.parent

SCRIPT = textwrap.dedent("""
    import sys
    import jax, numpy as np
    from tcrl_jax import loop, sharding
    from tcrl_jax.agents.ppo import PPO, PPOConfig

    assert jax.device_count() == 4, jax.devices()
    task, num_seeds, num_envs = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    keys, _ = loop.keys_for_seeds(3, num_seeds)
    if task == "point":
        from point_reach import PointReach
        env = PointReach(num_envs)
        trainer = PPO(PPOConfig(steps_per_collect=num_envs * 8, minibatch_size=num_envs * 2,
                                epochs=2, hidden=(16, 16)), 2, 1, num_envs)
        fixed = {}
    else:  # TCRL: the first half of the environments "source", the second "unauthorized"
        from point_reach import PointReach
        from tcrl_jax.tcrl.trainer import TCRL, TCRLConfig, authorized_data
        env, half = PointReach(num_envs), num_envs // 2
        trainer = TCRL(PPOConfig(steps_per_collect=num_envs * 8, minibatch_size=8, epochs=2,
                                 hidden=(16, 16)), TCRLConfig(), 2, 1, half, half,
                       authorized_size=16)
        states = jax.random.normal(jax.random.key(6), (16, 2))
        auth = authorized_data(trainer.actor, trainer.init_policy(jax.random.key(5)), states,
                               trainer.normalize)
        fixed = {"authorized": jax.tree.map(lambda x: x[None], auth)}
    results = {}
    for devices in (1, 4):
        mesh = sharding.make_mesh(devices)
        state = sharding.place_state(loop.init_seeds(trainer, env, keys).replace(**fixed), mesh)
        for _ in range(2):  # the second call runs on the first call's output placement
            state, metrics = loop.train_chunk(trainer, env, state, 2)
        leaf = jax.tree.leaves(state.env_state)[0]
        results[devices] = (state, metrics, len(leaf.sharding.device_set))
    (one, one_metrics, one_devices), (four, four_metrics, four_devices) = results[1], results[4]
    assert one_devices == 1 and four_devices == 4, (one_devices, four_devices)
    for a, b in zip(jax.tree.leaves((one.params, one.obs_stats, one_metrics)),
                    jax.tree.leaves((four.params, four.obs_stats, four_metrics))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=2e-5)
    print(sharding.describe(four, sharding.make_mesh(4)))
""")


CASES = {"ppo_environments_split": ("point", "1", "8"),
         "ppo_seeds_split": ("point", "4", "2"),
         "tcrl_environments_split": ("tcrl", "1", "8")}


@pytest.fixture(scope="module")
def four_device_runs():
    """Every case's fresh Python started at once: each spends most of its time
    compiling, on one core, so on a 2-core machine they overlap."""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
           "JAX_PLATFORMS": "cpu",
           "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")])}
    jobs = {name: subprocess.Popen([sys.executable, "-c", SCRIPT, *args], env=env,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for name, args in CASES.items()}
    yield jobs
    for job in jobs.values():
        job.kill()
        job.communicate()


def output(jobs: dict, name: str) -> str:
    """The stdout of case `name`, once it finished without error."""
    stdout, stderr = jobs[name].communicate(timeout=600)
    assert jobs[name].returncode == 0, stderr[-3000:]
    return stdout


def test_ppo_with_environments_split_over_four_devices_equals_one_device(four_device_runs):
    assert "environments split 2 per device" in output(four_device_runs,
                                                       "ppo_environments_split")


def test_many_runs_of_few_environments_are_split_by_seed(four_device_runs):
    # 4 seeds of 2 environments: 2 does not divide by 4, so the seed axis is split.
    assert "seeds split 1 per device" in output(four_device_runs, "ppo_seeds_split")


def test_tcrl_split_over_four_devices_equals_one_device(four_device_runs):
    assert "environments split 2 per device" in output(four_device_runs,
                                                       "tcrl_environments_split")


def test_split_axis_and_mesh_size_checks():
    assert sharding.split_axis((4, 8, 3), 4) == 1
    assert sharding.split_axis((4, 6, 3), 4) == 0
    assert sharding.split_axis((3, 6), 4) is None
    with pytest.raises(ValueError, match="devices=99: this job has"):
        sharding.make_mesh(99)
