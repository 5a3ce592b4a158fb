"""Shared test settings: strict numerics, x64 where a test asks for it."""

import jax
import pytest

jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def x64():
    """Run a test in float64 (reference comparisons at tight tolerances)."""
    with jax.enable_x64(True):
        yield
