"""Test-session setup: a shared compilation cache, strict jax numerics, and the test helpers on sys.path.

The session runs on one CPU device; the sharding tests start subprocesses with
XLA_FLAGS=--xla_force_host_platform_device_count=8, so the rest of the suite is not slowed by
eight fake devices sharing two cores.

Two checks hold for every test: implicit rank promotion is an error (a (B,) + (B, 1) that
silently broadcasts to (B, B) is a bug), and the training and evaluation tests run under
``jax.transfer_guard("disallow")``, so a hidden host <-> device copy (a numpy array fed to a
jitted function, a ``float()`` of a device value) fails instead of slowing every step.
"""

import os
import sys
from pathlib import Path

os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")
sys.path.insert(0, str(Path(__file__).resolve().parent))  # test helpers: random_store, official_fixtures

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

# Test modules of the training and evaluation layers: every transfer there must be explicit.
TRANSFER_GUARDED = {"test_training.py", "test_train_golden.py", "test_checkpoint_safety.py", "test_evaluation.py"}


@pytest.fixture(scope="session", autouse=True)
def _compilation_cache(tmp_path_factory):
    # Many tests compile the same tiny train step; a persistent cache turns repeats into loads.
    jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.mktemp("jax_cache")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    yield


@pytest.fixture(autouse=True)
def _transfer_guard(request):
    if request.node.path.name in TRANSFER_GUARDED:
        with jax.transfer_guard("disallow"):
            yield
    else:
        yield


# ----------------------------------------------------------------------------- skips that are counted

PARITY_SKIP = "torch"  # the parity tests importorskip torch (jax2onnx, rosbags, onnx and chromium are optional too)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    # A skip caused by this project's own module failing to import would hide a broken module:
    # such a skip becomes a failure. Only optional third-party tools (torch, jax2onnx, ...) may be absent.
    outcome = yield
    report = outcome.get_result()
    if report.skipped and call.excinfo is not None and "urbannav_jax" in str(call.excinfo.value):
        report.outcome = "failed"
        report.longrepr = f"a project module could not be imported, which must fail, not skip: {call.excinfo.value}"


def pytest_terminal_summary(terminalreporter):
    skipped = terminalreporter.stats.get("skipped", [])
    parity = [r for r in skipped if PARITY_SKIP in str(r.longrepr)]
    if parity:
        terminalreporter.write_line(
            f"{len(parity)} torch parity tests skipped: torch is not installed "
            "(pip install torch==2.13.0 runs them)")
    onnx = [r for r in skipped if "jax2onnx" in str(r.longrepr)]
    if onnx:
        terminalreporter.write_line(
            f"{len(onnx)} ONNX export tests skipped: jax2onnx is not installed "
            "(pip install -e '.[export]' runs them)")
