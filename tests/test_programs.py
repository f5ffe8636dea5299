"""gdsmc.programs: traced programs kept on disk. A kept program computes exactly what the
plain `jit` path computes, a later process reads it instead of tracing, a damaged file is
traced again and replaced, and nothing is kept whose code or values the key does not pin.
The disk round trips run in child processes (`programs_child.py`), as the experiments do."""

import json
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gdsmc
from gdsmc import programs
from gdsmc.simulate import ClosedLoop

CHILD = pathlib.Path(__file__).with_name("programs_child.py")


def _child(mode, directory):
    proc = subprocess.run(
        [sys.executable, str(CHILD), mode, str(directory)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    directory = tmp_path_factory.mktemp("programs")
    return {mode: _child(mode, directory) for mode in ("first", "again", "damaged")}


def test_kept_programs_equal_the_plain_path_bit_for_bit(runs):
    first = runs["first"]
    assert first["ok"] and first["differ"] == []
    assert first["files"] == ["simulate", "tangents"]  # one program each, no temporaries


def test_a_new_process_reads_the_programs_instead_of_tracing(runs):
    again = runs["again"]
    assert again["ok"] and again["differ"] == []
    assert again["vector_field_traces"] == 0 and again["loss_traces"] == 0
    assert again["files"] == ["simulate", "tangents"]


def test_a_damaged_program_is_traced_again_and_replaced(runs):
    damaged = runs["damaged"]
    assert damaged["ok"] and damaged["differ"] == []
    assert damaged["vector_field_traces"] > 0  # simulate traced again
    assert damaged["loss_traces"] == 0  # the gradient's program was still good
    assert damaged["valid"] == [True, True]


ARM = gdsmc.ContinuumArm()
REF = gdsmc.default_step(ARM)
CTRL = gdsmc.SlidingModeController(lam=5.0, K=jnp.array([50.0, 50, 50, 1, 1, 1]), phi=0.2)


class MyStep(gdsmc.Step):
    """A reference whose code lives outside gdsmc: its programs are not kept."""


def _args(controller=CTRL, reference=REF, y0=None):
    y0 = (REF.q0, jnp.zeros(6), jnp.zeros(6)) if y0 is None else y0
    ts = jnp.linspace(0.0, 0.3, 31)
    return (ClosedLoop(ARM, controller, reference), y0, ts, 0.3, gdsmc.Rodas5P())


def test_the_key_pins_structure_static_values_and_shapes_not_values():
    key = programs.program_key("simulate", _args())
    assert key is not None
    other_gains = gdsmc.SlidingModeController(lam=2.0, K=jnp.array([9.0, 9, 9, 2, 2, 2]), phi=0.1)
    assert programs.program_key("simulate", _args(other_gains)) == key
    sat = gdsmc.SlidingModeController(lam=5.0, K=CTRL.K, phi=0.2, switching="sat")
    assert programs.program_key("simulate", _args(sat)) != key
    pid = gdsmc.SlidingModeController(lam=5.0, K=CTRL.K, phi=0.2, surface="pid")
    assert programs.program_key("simulate", _args(pid)) != key
    f32 = tuple(jnp.zeros(6, jnp.float32) for _ in range(3))
    assert programs.program_key("simulate", _args(y0=f32)) != key
    assert programs.program_key("other", _args()) != key
    mine = MyStep(REF.start, REF.qf, REF.t0)
    assert programs.program_key("simulate", _args(reference=mine)) is None


def test_not_kept_under_a_trace_or_with_an_unpinned_value():
    seen = []
    jax.make_jaxpr(lambda lam: seen.append(programs.program_key("f", (lam, 1.0))) or lam)(1.0)
    assert seen == [None]
    assert programs.program_key("f", (jnp.ones(2), lambda x: x)) is None  # an address
    assert programs.program_key("f", (jnp.ones(2), np.arange(2000.0))) is not None
    assert programs.program_key("f", (jnp.ones(2), 1.0)) is not None


def test_off_by_default_and_bad_directory():
    assert programs.program_cache_dir() is None
    with pytest.raises((OSError, ValueError)):
        programs.enable_program_cache("/proc/gdsmc-not-writable")
