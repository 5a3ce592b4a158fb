"""Shared test settings: strict numerics, x64 where a test asks for it.

XLA:CPU's multi-threaded Eigen pool can wedge on batched (vmap) while-loop
programmes with every thread waiting (seen with JAX 0.10.2 on 2 cores; see
the README's troubleshooting note), so the suite runs with single-threaded
Eigen. The flag must be set before JAX creates its CPU backend.
"""

import os

_FLAG = "--xla_cpu_multi_thread_eigen=false"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()

import jax  # noqa: E402
import pytest

jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def x64():
    """Run a test in float64 (reference comparisons at tight tolerances)."""
    with jax.enable_x64(True):
        yield
