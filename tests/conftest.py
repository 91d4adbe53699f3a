"""Test-session setup: a shared compilation cache and the test helpers on sys.path.

The session runs on one CPU device; the sharding tests start subprocesses with
XLA_FLAGS=--xla_force_host_platform_device_count=8, so the rest of the suite is not slowed by
eight fake devices sharing two cores.
"""

import os
import sys
from pathlib import Path

os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")
sys.path.insert(0, str(Path(__file__).resolve().parent))  # test helpers: random_store, official_fixtures

import jax  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def _compilation_cache(tmp_path_factory):
    # Many tests compile the same tiny train step; a persistent cache turns repeats into loads.
    jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.mktemp("jax_cache")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    yield
