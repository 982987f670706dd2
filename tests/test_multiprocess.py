"""One stage over 2 processes x 2 simulated CPU devices (jax.distributed, gloo) trains,
logs, checkpoints and resumes as one process on one device does.

Each process is a fresh Python (jax fixes its devices when it starts). The two-process
job is stopped by a SIGTERM that only process 0 receives, after 2 of 4 iterations: both
processes must stop there with one checkpoint (process 0's signal is broadcast), and a
second job resumes from it and finishes; a one-process run trains the 4 iterations
straight through.
Two layouts: 1 seed of 8 environments (environments split over the 4 devices) and
4 seeds of 2 environments (seeds split, so the host gathers the metrics from the
other process's devices).
"""

import csv
import json
import os
import pathlib
import socket
import subprocess
import sys
import textwrap

import jax
import numpy as np

from tcrl_jax import checkpoint
from tcrl_jax.agents.ppo import PPO, PPOConfig

ROOT = pathlib.Path(__file__).resolve().parent.parent
# (seeds, environments per seed): environments split over the 4 devices; seeds split.
LAYOUTS = [(1, 8), (4, 2)]

SCRIPT = textwrap.dedent("""
    import pathlib, signal, sys
    from tcrl_jax import sharding
    out, collects, stop_after, coordinator, processes, rank = sys.argv[1:7]
    sharding.initialize(coordinator, int(processes), int(rank))
    import jax
    from point_reach import PointReach
    from tcrl_jax import checkpoint, logging, loop, stopping
    from tcrl_jax.agents.ppo import PPO, PPOConfig

    stop_at = None  # the env step after which process 0 alone receives SIGTERM
    update = logging.Progress.update
    def update_then_signal(self, step, episode_return):
        update(self, step, episode_return)
        if rank == "0" and step == stop_at:  # as the chunk that reached it ends
            signal.raise_signal(signal.SIGTERM)
    logging.Progress.update = update_then_signal

    assert jax.device_count() == (2 * int(processes) if int(processes) > 1 else 1)
    for num_seeds, num_envs in LAYOUTS:
        config = PPOConfig(steps_per_collect=num_envs * 8, minibatch_size=num_envs * 2,
                           epochs=2, hidden=(16, 16))
        ppo = PPO(config, 2, 1, num_envs)
        keys, eval_key = loop.keys_for_seeds(3, num_seeds)
        # Checkpoints only at the end: a stopped job's is the one its stop writes.
        schedule = loop.Schedule(int(collects), 1, config.steps_per_collect, 0, 0)
        meta = checkpoint.CheckpointMeta("point", 2, 1, (16, 16), num_seeds, "ppo")
        stop_at = int(stop_after) * config.steps_per_collect or None
        try:
            with stopping.requests():
                loop.run_stage(pathlib.Path(out) / f"{num_seeds}x{num_envs}", "mp", ppo,
                               PointReach(num_envs), PointReach(4), schedule, meta, keys,
                               eval_key)
        except stopping.Stopped as stop:
            assert (stop.env_steps, stop.signum) == (stop_at, signal.SIGTERM), stop
            print(f"stopped at {stop.env_steps}")
""")

def start(out: pathlib.Path, collects: int, processes: int,
          stop_after: int = 0) -> list[subprocess.Popen]:
    """Start SCRIPT as a job of `processes` processes (2 CPU devices each; one process:
    1 device), in which process 0 receives a SIGTERM after `stop_after` iterations of
    each layout (0: none). The resuming job loads the first one's compiled programs
    from jax's persistent cache, beside `out` (process 0's: only it writes there)."""
    devices = 2 if processes > 1 else 1
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}",
           "JAX_PLATFORMS": "cpu", "JAX_COMPILATION_CACHE_DIR": str(out.parent / "xla_cache"),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
           "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")])}
    coordinator = ""
    if processes > 1:
        with socket.socket() as probe:  # a free port for process 0's coordinator
            probe.bind(("localhost", 0))
            coordinator = f"localhost:{probe.getsockname()[1]}"
    script = f"LAYOUTS = {LAYOUTS!r}\n" + SCRIPT
    return [subprocess.Popen([sys.executable, "-c", script, str(out), str(collects),
                              str(stop_after), coordinator, str(processes), str(rank)],
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True)
            for rank in range(processes)]


def wait(jobs: list[subprocess.Popen]) -> list[str]:
    """Each process's output, once all have exited without error."""
    outputs = []
    for rank, job in enumerate(jobs):
        output, _ = job.communicate(timeout=600)
        assert job.returncode == 0, f"process {rank}:\n{output[-3000:]}"
        outputs.append(output)
    return outputs


def metrics(stage_dir: pathlib.Path) -> list[dict]:
    with (stage_dir / "metrics.csv").open() as handle:
        return list(csv.DictReader(handle))


def policy_meta(num_seeds: int) -> checkpoint.CheckpointMeta:
    return checkpoint.CheckpointMeta("point", 2, 1, (16, 16), num_seeds, "ppo")


def final_policy(stage_dir: pathlib.Path, num_seeds: int, num_envs: int) -> dict:
    ppo = PPO(PPOConfig(hidden=(16, 16)), 2, 1, num_envs)
    return checkpoint.load_policy(stage_dir, ppo.policy_template(), policy_meta(num_seeds))


def test_two_processes_resumed_equal_one_process(tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    # The reference and the first two-process job side by side: compilation, mostly
    # on one core per process, is most of their time.
    reference = start(one, 4, processes=1)
    stopped = wait(start(two, 4, processes=2, stop_after=2))
    wait(reference)
    for num_seeds, num_envs in LAYOUTS:
        stage = two / f"{num_seeds}x{num_envs}"
        step = 2 * num_envs * 8
        for output in stopped:  # process 1 stopped where process 0 was signalled
            assert f"stopped at {step}" in output
        assert not (stage / "summary.json").exists()
        assert checkpoint.Checkpoints(stage, policy_meta(num_seeds)).latest_step() == step
        assert [int(r["env_steps"]) for r in metrics(stage)][-1] == step
    wait(start(two, 4, processes=2))

    for num_seeds, num_envs in LAYOUTS:
        stage_one, stage_two = (d / f"{num_seeds}x{num_envs}" for d in (one, two))
        assert not list(stage_two.glob("*.tmp")), "a second writer left a temporary file"
        rows_one, rows_two = metrics(stage_one), metrics(stage_two)
        # One row per seed and iteration: a second process appending would double them.
        assert [r["env_steps"] for r in rows_two] == [r["env_steps"] for r in rows_one]
        assert len(rows_one) == 4 * num_seeds
        for a, b in zip(rows_one, rows_two):
            for key in ("seed", "value_loss", "policy_objective", "episode_return"):
                np.testing.assert_allclose(float(b[key]), float(a[key]), rtol=2e-4, atol=2e-5,
                                           err_msg=key)
        finals = [json.loads((d / "summary.json").read_text())["final_eval_return_deterministic"]
                  ["per_seed"] for d in (stage_one, stage_two)]
        np.testing.assert_allclose(finals[1], finals[0], rtol=2e-4, atol=2e-5)
        policies = [jax.tree.leaves(final_policy(d, num_seeds, num_envs))
                    for d in (stage_one, stage_two)]
        for a, b in zip(*policies):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=2e-4, atol=2e-5)
