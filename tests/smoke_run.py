"""The settings test_pipeline and test_randomization share.

The robot: the pipeline does not depend on it, and inverted_double_pendulum's MJX programs
compile in about 60 % of hopper's time (a PPO smoke run: 60-70 s against 95-118 s on 2 CPU
cores, 2026-12-16), which decides most of those modules' time; its authorized domain
changes a geom's size, as hopper's does. One source stage: test_randomization's reads
test_pipeline's compiled programs back from the session's compilation cache (conftest),
which is one per pytest process: under pytest-xdist the two modules share a worker.
"""

import pytest

SAME_WORKER = pytest.mark.xdist_group("smoke_run")  # with `--dist loadgroup`

ROBOT = "inverted_double_pendulum"
SEEDS = 2
SOURCE_SETTINGS = [f"env={ROBOT}", "preset=smoke", "algo=tcrl", f"seeds={SEEDS}",
                   "env.num_unauthorized_domains=1", "env.envs_per_domain=4"]
