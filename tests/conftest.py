"""Tests run in float64 with strict dtype promotion, as diffrax's own suite does."""

import os
import pathlib
import sys

# Compilation is most of the suite's time (XLA's CPU backend ~60% of it). With the legacy
# CPU fusion emitters XLA compiles the closed loops in 25-45% less time, and they run about as
# fast (benchmarks/README.md, "The test suite"). The tests compare against analytic
# results, independent integrations and finite differences to tolerances, so which of
# XLA's code generators runs them does not matter to what they check; the library, the
# full experiment runs and the benchmarks keep XLA's defaults. The rule is the
# experiments' (`common.use_legacy_emitters`, which `--quick` runs use too).
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
from common import (  # noqa: E402
    DEFAULT_EMITTERS,
    LEGACY_EMITTERS,
    legacy_emitters_known,
    use_legacy_emitters,
)

_KNOWN = legacy_emitters_known()
use_legacy_emitters()


def default_xla_env(**extra) -> dict:
    """The environment for a child process that runs on XLA's default code generators,
    as users run gdsmc, with `extra` variables set. The default is named, not left out,
    so that a child importing this file keeps it."""
    flags = os.environ.get("XLA_FLAGS", "").replace(LEGACY_EMITTERS, "")
    flags = f"{flags} {DEFAULT_EMITTERS}" if _KNOWN else flags
    return {**os.environ, "XLA_FLAGS": flags.strip(), **extra}


import jax  # noqa: E402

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
