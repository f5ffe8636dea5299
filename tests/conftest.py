"""Tests run in float64 with strict dtype promotion, as diffrax's own suite does."""

import pathlib
import sys

import jax
import pytest

# The experiment scripts, importable by the tests of the experiments. The suite compiles
# with XLA's defaults, as users' code is: no compiler flags here.
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))


jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module. Every module compiles its own
    closed loops; kept for the whole session (430 tests) the executables' memory mappings
    grew past what the process may hold and XLA aborted mid-compile in the last module."""
    yield
    jax.clear_caches()


# Modules in the order of their measured run time, slowest first (compilation-bound: each
# compiles its own closed loops). With `-n 2 --dist loadfile` (the README's test command)
# each worker takes whole modules in this order, so the two finish close together rather
# than one starting the longest module last. Modules not listed follow in their own order.
SLOWEST_FIRST = (
    "test_smc_family",
    "test_simulate",
    "test_soromox",
    "test_sweep",
    "test_n_modules",
    "test_conditions",
    "test_tune",
    "test_robustness_sweep",
    "test_programs",
    "test_gradients",
    "test_rosenbrock",
    "test_reproduce_paper",
    "test_dynamics",
    "test_controllers",
    "test_precision",
)


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.stem, len(rank)))  # stable within a module
