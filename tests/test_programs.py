"""gdsmc.programs: traced programs kept on disk. A kept program computes exactly what the
plain `jit` path computes, a later process reads it instead of tracing, a damaged file is
traced again and replaced, and nothing is kept whose code or values the key does not pin.
The disk round trips run in child processes (`programs_child.py`, `programs_stale_child.py`),
as the experiments do: each starts fresh and reads the programs from disk."""

import json
import math
import os
import pathlib
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

import gdsmc
from gdsmc import programs
from gdsmc.simulate import ClosedLoop

CHILD = pathlib.Path(__file__).with_name("programs_child.py")
STALE = pathlib.Path(__file__).with_name("programs_stale_child.py")


def _child(mode, directory, *extra, script=CHILD):
    proc = subprocess.run(
        [sys.executable, str(script), mode, str(directory), *extra],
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
    assert programs.program_key("f", (jnp.ones(2), lambda x: x)) is None  # a lambda
    assert programs.program_key("f", (jnp.ones(2), np.arange(2000.0))) is not None
    assert programs.program_key("f", (jnp.ones(2), 1.0)) is not None


def test_off_by_default_and_bad_directory():
    assert programs.program_cache_dir() is None
    with pytest.raises((OSError, ValueError)):
        programs.enable_program_cache("/proc/gdsmc-not-writable")


class Heavier(eqx.Module):
    """A user's sampler: its class, and what its value does, live outside gdsmc."""

    f: jax.Array

    def __call__(self, key):
        return ARM


def _users_sampler(key):
    return ARM


def _with(conditions):
    """Arguments that hold a `Conditions` (whose sampler is a static field)."""
    return (*_args(), conditions)


@pytest.mark.filterwarnings("ignore:A JAX array is being set as static")
def test_a_static_value_the_key_cannot_pin_is_not_kept():
    """A sampler is a static field of `Conditions`: what it holds is walked, not its repr."""
    samplers = {
        "a user class (its repr pins f, not its code)": Heavier(3.0),
        "a user class whose repr Heavier(f=weak_f64[]) hides f": Heavier(jnp.asarray(3.0)),
        "gdsmc's class holding arrays inside a static field": gdsmc.Step(REF.start, REF.qf),
        "a lambda": lambda key: ARM,
        "a user's function": _users_sampler,
    }
    assert programs.program_key("value", _with(gdsmc.Conditions())) is not None
    kept = [
        why
        for why, sampler in samplers.items()
        if programs.program_key("value", _with(gdsmc.Conditions(sampler=sampler))) is not None
    ]
    assert kept == []


@pytest.mark.filterwarnings("ignore:A JAX array is being set as static")
def test_static_values_are_pinned_recursively_by_value_and_by_name():
    def key(**kwargs):
        return programs.program_key("value", _with(gdsmc.Conditions(**kwargs)))

    by_function = {key(sampler=fn) for fn in (gdsmc.default_step, gdsmc.simulate)}
    assert None not in by_function and len(by_function) == 2  # gdsmc's functions, by name
    noises = [
        gdsmc.BandLimitedWhiteNoise(1.0, ts, jax.random.key(0), 2)  # a static sample time
        for ts in (np.float64(0.01), np.float64(0.02), 0.01)
    ]
    by_scalar = {programs.program_key("f", (jnp.ones(2), noise)) for noise in noises}
    assert None not in by_scalar and len(by_scalar) == 3  # numpy scalars by dtype and bits
    assert programs.program_key("f", (jnp.ones(2), (1.0, (2, "a")))) != programs.program_key(
        "f", (jnp.ones(2), (1.0, (2, "b")))
    )


def test_the_key_holds_every_jax_setting_and_equinox_s_own_settings(monkeypatch):
    """Every boolean `jax.config` value, flipped alone, changes the key; so do equinox's
    EQX_ON_ERROR as equinox holds it, not the environment variable after import."""
    args = (jnp.ones(2),)  # made before any flag changes (one forbids running anything)
    key = programs.program_key("f", args)
    same = []
    for name, value in sorted(jax.config.values.items()):
        if type(value) is not bool:
            continue
        try:
            jax.config.update(name, not value)
            if programs.program_key("f", args) == key:
                same.append(name)
        finally:
            jax.config.update(name, value)
    assert same == []
    assert programs.program_key("f", args) == key
    with jax.default_matmul_precision("highest"):  # a thread's own setting
        assert programs.program_key("f", args) != key
    monkeypatch.setenv("EQX_ON_ERROR", "breakpoint" if os.environ.get("EQX_ON_ERROR") else "nan")
    assert programs.program_key("f", args) == key
    errors = sys.modules["equinox._errors"]
    monkeypatch.setattr(errors, "EQX_ON_ERROR", "off" if errors.EQX_ON_ERROR != "off" else "nan")
    assert programs.program_key("f", args) != key


PROBLEMS = st.fixed_dictionaries(
    {
        "switching": st.sampled_from(["tanh", "sat"]),
        "points": st.sampled_from([2, 3]),
        "noise": st.booleans(),
        "f": st.one_of(st.none(), st.sampled_from([0.5, 2.0, 3.0])),
        "partitionable": st.booleans(),
        "lam": st.floats(2.0, 8.0),
    }
)


def _twin(spec):
    """The same problem changed only where a key that missed a value would not see it:
    the user sampler's f, else (noisy) the PRNG flag, else λ (an array: one program)."""
    twin = dict(spec)
    if spec["f"] is not None:
        twin["f"] = spec["f"] + 1.0
    elif spec["noise"]:
        twin["partitionable"] = not spec["partitionable"]
    else:
        twin["lam"] = spec["lam"] + 1.0
    return twin


@pytest.fixture(scope="module")
def stale_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("stale")


@pytest.fixture(scope="module")
def kept(stale_dir):
    """The first process of the stale cases, the cache on: the user sampler's value and
    the noisy simulate in stale_dir, then the NaN-on-error check, kept alone in
    stale_dir/eqx."""
    return _child("keep", stale_dir, script=STALE)


@pytest.fixture(scope="module")
def drawn():
    """Drawn problems (a static switch, the save points, noise, a user sampler's field, a
    JAX flag), each followed by its twin."""
    out = []

    @settings(max_examples=4, deadline=None, database=None, phases=[Phase.generate])
    @given(PROBLEMS)
    def draw(spec):
        out.extend([spec, _twin(spec)])

    draw()
    return out


@pytest.fixture(scope="module")
def stale(stale_dir, kept, drawn):
    """The second process: the stale cases, then the drawn problems."""
    return kept, _child("check", stale_dir, json.dumps(drawn), script=STALE)


def test_a_user_sampler_gets_its_own_value_not_a_kept_program_of_another(stale):
    """Conditions(sampler=Heavier(f=3)) after a process kept f = 1's: the uncached cost."""
    keep, check = stale
    plain, cached = check["value"]
    assert abs(plain - keep["value"]) > 1e-3  # f = 3 costs other than f = 1: stale would show
    assert cached == plain


def test_a_flipped_jax_flag_gets_a_fresh_trace_not_the_kept_program(stale):
    """jax_threefry_partitionable flipped after a noisy simulate was kept: the fresh noise."""
    keep, check = stale
    plain, cached = check["q"]
    assert not np.allclose(plain, keep["q"])  # the flag changes the noise
    np.testing.assert_array_equal(cached, plain)


def test_equinox_settings_are_what_equinox_read_at_import(kept, stale_dir):
    """A NaN-on-error program kept by one process is not run by a process whose equinox
    read EQX_ON_ERROR=raise at import (and whose os.environ says nan afterwards)."""
    assert math.isnan(kept["check"]) and kept["eqx_files"] == ["checked"]
    plain, cached = _child("eqx-raise", stale_dir / "eqx", script=STALE)["check"]
    assert plain == "EquinoxRuntimeError"
    assert cached == plain


def test_random_problems_give_their_uncached_values_with_the_cache_on(stale, drawn):
    """The drawn problems, each with its twin, run in order in one process (the stale
    cases' second, its cache holding the first's programs): every cached cost equals the
    same process's uncached one."""
    values = stale[1]["values"]
    wrong = [(spec, v) for spec, v in zip(drawn, values, strict=True) if v[0] != v[1]]
    assert wrong == []
