"""Tests run in float64 with strict dtype promotion, as diffrax's own suite does."""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")


import pytest  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module. Every module compiles its own
    closed loops; kept for the whole session (430 tests) the executables' memory mappings
    grew past what the process may hold and XLA aborted mid-compile in the last module."""
    yield
    jax.clear_caches()
