"""Child process for tests/test_programs.py, as the experiments run: EQX_ON_ERROR=nan
(equinox's runtime checks are host callbacks, which jax.export cannot serialise), JAX's
persistent cache and gdsmc's program cache in DIR.

    python tests/programs_child.py {first,again,damaged} DIR

first: the plain jit path (cache off) and the kept path; saves the plain results.
again, damaged (the simulate program overwritten with junk first): the kept path only,
counting traces of the closed loop's vector field and of the objective's loss.
Prints one JSON line.

The arm has one module: what is kept, read and replaced does not depend on the arm's size,
and the "first" run compiles its simulate and gradient programs twice (plain, exported),
which the default arm's three modules make several times longer.
"""

import json
import os
import pathlib
import sys

os.environ["EQX_ON_ERROR"] = "nan"
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import gdsmc  # noqa: E402
from gdsmc import objective, programs  # noqa: E402
from gdsmc.simulate import ClosedLoop  # noqa: E402

mode, directory = sys.argv[1], pathlib.Path(sys.argv[2])
jax.config.update("jax_compilation_cache_dir", str(directory / "jax"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

ARM = gdsmc.ContinuumArm(gdsmc.ArmParams.uniform(1))
REF = gdsmc.default_step(ARM)
T1 = 0.3
TS = np.linspace(0.0, T1, 31)
CTRL = gdsmc.SlidingModeController(lam=5.0, K=jnp.array([50.0, 1.0]), phi=0.2)
FIELDS = ("ts", "q", "qd", "z", "F", "u", "S", "e")

traces = [0]
_original = ClosedLoop.vector_field


def _counting(self, t, y, args):
    traces[0] += 1
    return _original(self, t, y, args)


ClosedLoop.vector_field = _counting


def run():
    """The trajectory's arrays and stats, and the gradient in λ, as numpy."""
    traj = gdsmc.simulate(ARM, CTRL, REF, T1, ts=TS)
    obj = gdsmc.Objective(ARM, CTRL, REF, T1, tunable=("lam",), ts=TS, workers=1)
    c, g, ok = obj.evaluate(obj.params)
    out = {name: np.asarray(getattr(traj, name)) for name in FIELDS}
    out.update({k: np.asarray(v) for k, v in traj.stats.items()})
    out.update(cost=np.asarray(c), grad=np.asarray(g["lam"]), ok=np.asarray(ok and bool(traj.ok)))
    return out


kept_dir = directory / "programs"
if mode == "first":
    np.savez(directory / "plain.npz", **run())
programs.enable_program_cache(kept_dir)
if mode == "damaged":
    for path in kept_dir.glob("simulate-*.jaxexport"):
        path.write_bytes(b"not a program")
traces[0], loss_before = 0, objective._TRACES[0]
kept = run()
plain = np.load(directory / "plain.npz")
print(
    json.dumps(
        {
            "differ": sorted(k for k in plain.files if not np.array_equal(plain[k], kept[k])),
            "ok": bool(kept["ok"]),
            "vector_field_traces": traces[0],
            "loss_traces": objective._TRACES[0] - loss_before,
            "files": sorted(p.name.split("-")[0] for p in kept_dir.iterdir()),
            "valid": [
                bool(jax.export.deserialize(bytearray(p.read_bytes())))
                for p in sorted(kept_dir.iterdir())
            ],
        }
    )
)
