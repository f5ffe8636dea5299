"""gdsmc.parallel: programs side by side finish, the ordered thread map, the default workers."""

import os
import subprocess
import sys
import threading

import jax
import pytest

from gdsmc import parallel

# Two 128-sample chunks of noise-free (Rodas5P) solves, side by side from two threads: with
# the batched LU that `vmap(jnp.linalg.inv)` makes, this hung jaxlib on 2 cores (both pool
# threads waiting inside the LAPACK kernel); checked to hang with that inverse put back.
SIDE_BY_SIDE = """
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
import gdsmc

arm = gdsmc.ContinuumArm()
ref = gdsmc.default_step(arm)
ctrl = gdsmc.SlidingModeController(5.0, jnp.array([50.0, 50, 50, 1, 1, 1]), 0.2)
kw = dict(n=256, chunk=128, key=jax.random.key(0), uncertainty=0.2, ts=np.linspace(0, 0.3, 4))
two = gdsmc.sweep(arm, ctrl, ref, 0.3, workers=2, **kw)
assert two.n_failed == 0, two.n_failed
print("finished", float(np.max(two.metrics["rms_error"])))
"""


def test_noise_free_chunks_side_by_side_finish():
    """Fails, rather than hangs, if two noise-free sweep chunks side by side deadlock."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    try:
        done = subprocess.run(
            [sys.executable, "-c", SIDE_BY_SIDE],
            capture_output=True,
            text=True,
            timeout=300,
            env=env,
        )
    except subprocess.TimeoutExpired:
        pytest.fail("two noise-free sweep chunks side by side did not finish in 300 s")
    assert done.returncode == 0, done.stderr[-2000:]
    assert "finished" in done.stdout


def test_thread_map_keeps_the_order_and_uses_threads():
    seen = set()

    def f(x):
        seen.add(threading.get_ident())
        return x * x

    assert list(parallel.thread_map(f, range(20), 3)) == [x * x for x in range(20)]
    assert threading.get_ident() not in seen
    seen.clear()
    assert list(parallel.thread_map(f, range(5), 1)) == [x * x for x in range(5)]
    assert seen == {threading.get_ident()}  # one worker: a plain loop


def test_default_workers_is_the_cores_per_device():
    cores = len(os.sched_getaffinity(0))
    assert parallel.default_workers() == max(1, cores // len(jax.devices()))


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_check_workers_names_the_value(bad):
    with pytest.raises(ValueError, match=f"sweep: workers must be an integer >= 1, got {bad!r}"):
        parallel.check_workers("sweep", bad)
