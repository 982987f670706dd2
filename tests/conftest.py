import os
import warnings

# Tests run on the CPU with float32, as a user's laptop would.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
warnings.filterwarnings("ignore", message=".*not actively being.*maintained")

import gc  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop every compiled program after each test module. The full suite compiles
    hundreds of MJX programs in one process; without this, XLA's CPU compiler crashed
    (3 of 3 full runs, 2026-12-14) in test_randomization, which passes on its own."""
    yield
    import jax

    jax.clear_caches()
    gc.collect()
