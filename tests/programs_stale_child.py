"""Child process for tests/test_programs.py: the cases where a key that missed something
would run a stale program. Each run is a fresh process that reads DIR's programs from disk.

    python tests/programs_stale_child.py {keep,check,eqx-raise} DIR [PROBLEMS_JSON]

keep: a one-module arm's `Objective.value` with a user sampler `Heavier(f=1)` and a noisy
  `simulate`, cache on (the programs a later process could wrongly reuse); then, equinox
  imported with EQX_ON_ERROR=nan, a failing `eqx.error_if` through `programs.call` with
  the cache on in DIR/eqx (a NaN program is kept there alone).
check: in a fresh process, `Heavier(f=3)`'s value, then, with `jax_threefry_partitionable`
  flipped, the noisy `simulate`: each with the cache off, then on; then each problem of
  PROBLEMS_JSON (a list of dicts: `problem`'s arguments and `partitionable`, the
  `jax_threefry_partitionable` it runs under), its `Objective.value` with the cache off,
  then on, in order, in DIR with the programs kept so far.
eqx-raise: equinox imported with EQX_ON_ERROR=raise, then os.environ set to nan; the
  error check with the cache off, then on in DIR (each either raises or returns a value).

Prints one JSON line.
"""

import json
import os
import pathlib
import sys

mode, directory = sys.argv[1], pathlib.Path(sys.argv[2])
os.environ["EQX_ON_ERROR"] = "raise" if mode == "eqx-raise" else "nan"
import diffrax  # noqa: E402
import equinox as eqx  # noqa: E402
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import gdsmc  # noqa: E402
from gdsmc import programs  # noqa: E402

os.environ["EQX_ON_ERROR"] = "nan"  # after equinox read it: must not change what runs

ARM = gdsmc.ContinuumArm(gdsmc.ArmParams.uniform(1))
REF = gdsmc.default_step(ARM)
T1 = 0.1
TS = np.linspace(0.0, T1, 3)
SOLVER = diffrax.Tsit5()


class Heavier(eqx.Module):
    """A user's sampler (its class lives here, not in gdsmc): the arm with its mass
    scaled by f, an array."""

    f: jax.Array

    def __call__(self, key):
        return eqx.tree_at(lambda arm: arm.params.m, ARM, ARM.params.m * self.f)


def controller(switching="tanh", lam=5.0):
    return gdsmc.SlidingModeController(lam=lam, K=jnp.full(2, 20.0), phi=0.2, switching=switching)


def problem(switching="tanh", points=3, noise=False, f=None, lam=5.0):
    """The objective of one drawn problem: its static switch, save points, noise, the
    user sampler's f (None: no sampler) and λ."""
    conditions = gdsmc.Conditions(sampler=None if f is None else Heavier(jnp.asarray(f)))
    noisy = gdsmc.BandLimitedWhiteNoise(4.0, 0.01, jax.random.key(3), 2) if noise else None
    obj = gdsmc.Objective(
        ARM,
        controller(switching, lam),
        REF,
        T1,
        tunable=("lam",),
        conditions=conditions,
        disturbance=noisy,
        ts=np.linspace(0.0, T1, points),
        solver=SOLVER,
        workers=1,
    )
    return obj


def value(f):
    obj = problem(f=f)
    return obj.value(obj.params)


def noisy_q():
    noise = gdsmc.BandLimitedWhiteNoise(4.0, 0.01, jax.random.key(3), 2)
    traj = gdsmc.simulate(ARM, controller(), REF, T1, ts=TS, solver=SOLVER, disturbance=noise)
    return np.asarray(traj.q).tolist()


def off_then_on(fn):
    """fn() with the cache off, then on (every program read from disk)."""
    programs.disable_program_cache()
    plain = fn()
    programs.enable_program_cache(directory)
    return plain, fn()


@eqx.filter_jit
def checked(x):
    return (eqx.error_if(x, x > 0, "x is positive"),)


def error_check():
    """The error check's result, or the name of what it raised."""
    try:
        return float(programs.call(checked, (jnp.asarray(1.0),), programs.tuple_tree(1))[0])
    except Exception as err:
        return type(err).__name__


def run_problems(specs):
    out = []
    for spec in specs:
        jax.config.update("jax_threefry_partitionable", spec.pop("partitionable", True))
        obj = problem(**spec)
        out.append(off_then_on(lambda obj=obj: obj.value(obj.params)))
    return out


def kept_files(folder):
    return sorted(p.name.split("-")[0] for p in folder.glob("*.jaxexport"))


if mode == "keep":
    programs.enable_program_cache(directory)
    result = {"value": value(1.0), "q": noisy_q()}
    programs.enable_program_cache(directory / "eqx")
    result.update(check=error_check(), eqx_files=kept_files(directory / "eqx"))
elif mode == "check":
    result = {"value": off_then_on(lambda: value(3.0))}
    jax.config.update("jax_threefry_partitionable", not jax.config.jax_threefry_partitionable)
    result["q"] = off_then_on(noisy_q)
    result["values"] = run_problems(json.loads(sys.argv[3]))
else:
    result = {"check": off_then_on(error_check)}
result["files"] = kept_files(directory)
print(json.dumps(result))
