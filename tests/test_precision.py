"""`simulate` warns, once, when the state's dtype cannot resolve the tolerances asked."""

import importlib
import os
import subprocess
import sys
import warnings

import jax.numpy as jnp
import pytest

simulate_module = importlib.import_module("gdsmc.simulate")  # gdsmc.simulate is the function


@pytest.fixture
def fresh(monkeypatch):
    monkeypatch.setattr(simulate_module, "_warned_precision", set())
    return simulate_module.check_precision


def test_the_rule_and_once(fresh):
    with pytest.warns(UserWarning, match=r"rtol=1e-06, atol=1e-08 .* float32 .* rtol >= 2\.4e-06"):
        assert not fresh(jnp.float32, 1e-6, 1e-8)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any warning fails from here on
        assert not fresh(jnp.float32, 1e-6, 1e-8)  # once: the same tolerances again
        assert fresh(jnp.float32, 1e-5, 1e-8)
        assert fresh(jnp.float32, 1e-7, 1e-4, scale=10.0)  # atol carries it
        assert fresh(jnp.float64, 1e-6, 1e-8)
    with pytest.warns(UserWarning, match="float64"):
        assert not fresh(jnp.float64, 1e-15, 1e-17)


# JAX's default float32, no x64: the warning comes with the crawl it warns of.
FLOAT32 = """
import warnings
import jax.numpy as jnp
import gdsmc

arm = gdsmc.ContinuumArm()
ref = gdsmc.default_step(arm)
ctrl = gdsmc.SlidingModeController(5.0, jnp.array([50.0, 50, 50, 1, 1, 1]), 0.2)
for rtol in (1e-6, 1e-6, 1e-5):
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        tr = gdsmc.simulate(arm, ctrl, ref, 1.0, rtol=rtol, throw=False)
    hits = sum("float32" in str(w.message) for w in seen)
    print(rtol, tr.q.dtype, int(tr.stats["num_steps"]), bool(tr.ok), hits)
"""


def test_float32_warns_once_where_it_crawls():
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    env["PYTHONPATH"] = os.pathsep.join(sys.path)
    done = subprocess.run(
        [sys.executable, "-c", FLOAT32], capture_output=True, text=True, timeout=600, env=env
    )
    assert done.returncode == 0, done.stderr[-2000:]
    rows = [line.split() for line in done.stdout.strip().splitlines()]
    (_, dt1, low, ok1, w1), (_, _, again, _, w2), (_, dt2, high, ok2, w3) = rows
    assert dt1 == dt2 == "float32" and ok1 == ok2 == "True", rows
    assert (w1, w2, w3) == ("1", "0", "0"), rows  # warned at 1e-6, once; not at 1e-5
    assert int(low) == int(again) and int(low) > 3 * int(high), rows  # the crawl (330 against 94)
