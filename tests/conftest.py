import os
import shutil
import tempfile
import warnings

# Tests run on the CPU with float32, as a user's laptop would.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
warnings.filterwarnings("ignore", message=".*not actively being.*maintained")

import gc  # noqa: E402

import pytest  # noqa: E402

_CACHE_DIR = ""


def pytest_configure(config):
    """Keep the session's compiled programs in jax's persistent cache (a fresh folder,
    removed at the end): a program compiled again in a later module, after
    `_release_compiled_programs` dropped it, is read back instead of compiled (MJX
    programs take 10-50 s each on 2 CPU cores)."""
    global _CACHE_DIR
    import jax

    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return  # the user's own cache
    _CACHE_DIR = tempfile.mkdtemp(prefix="tcrl-jax-test-xla-cache-")
    jax.config.update("jax_compilation_cache_dir", _CACHE_DIR)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def pytest_unconfigure(config):
    if _CACHE_DIR:
        shutil.rmtree(_CACHE_DIR, ignore_errors=True)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop every compiled program after each test module. The full suite compiles
    hundreds of MJX programs in one process; without this, XLA's CPU compiler crashed
    (3 of 3 full runs, 2026-12-14) in test_randomization, which passes on its own."""
    yield
    import jax

    jax.clear_caches()
    gc.collect()
