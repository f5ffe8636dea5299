"""Where the first call of `gdsmc.simulate` goes: trace, lower and XLA compile of its one
program, and how much of each is the saved-grid outputs (F, u, S, e after the solve).

    python benchmarks/first_call_stages.py {soromox,arm} [--repeat 1]

A fresh process per plant (run it once per plant). `simulate` is called once with its
`_solve` replaced by a recorder, to get the exact arguments it passes; then the jitted
`_solve` is staged by hand, `jax.jit(...).trace(...)`, `.lower()`, `.compile()`, each
timed (wall and process CPU), and the same for the saved-grid outputs alone
(`simulate._outputs` on the saved states, jitted by itself: an upper bound of what they
add to the whole program). Also counts how often the plant's terms are traced (Python
calls of `mass_matrix`, `bias` and `dynamics`/`dynamics_terms` during the trace).

Problems: `soromox` is `soromox_speed.py`'s (a 2-segment full-strain PlanarPCS, Rodas5P,
2 s, 1001 points), `arm` the default step test (`problem.step_test`, 10 s).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "experiments"))


def _timed(fn):
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t, time.process_time() - c


def _stages(jitted, args) -> tuple[dict, object]:
    """Trace, lower and compile `jitted` (an `eqx.filter_jit`) on `args`, timed."""
    from equinox._jit import _postprocess, _preprocess

    info = (
        jitted._signature,
        jitted._dynamic_fun,
        jitted._static_fun,
        jitted.donate_first,
        jitted.donate_rest,
    )
    dd, dn, st = _preprocess(info, args, {}, return_static=True)
    traced, tw, tc = _timed(lambda: jitted._cached.trace(dd, dn, st))
    lowered, lw, lc = _timed(traced.lower)
    compiled, cw, cc = _timed(lowered.compile)
    out = {"trace": [tw, tc], "lower": [lw, lc], "compile": [cw, cc]}
    out["eqns"] = len(traced.jaxpr.eqns)
    return out, lambda: _postprocess(compiled(dd, dn))


class _Counter:
    """Counts Python calls of a plant's methods (each one is a trace of it)."""

    def __init__(self, cls, names):
        self.counts = dict.fromkeys(names, 0)
        for name in names:
            original = getattr(cls, name)

            def wrapped(*a, _name=name, _original=original, **k):
                self.counts[_name] += 1
                return _original(*a, **k)

            setattr(cls, name, wrapped)


def problem(which):
    import gdsmc

    if which == "soromox":
        import soromox_speed

        plant, ctrl, ref = soromox_speed.problem()
        return plant, ctrl, ref, soromox_speed.T1
    from problem import T1, step_test

    plant, ref, ctrl = step_test()
    assert isinstance(plant, gdsmc.ContinuumArm)
    return plant, ctrl, ref, T1


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("which", choices=("soromox", "arm"))
    parser.add_argument(
        "--no-outputs",
        action="store_true",
        help="the solve with the saved-grid outputs replaced by zeros (what they add)",
    )
    args = parser.parse_args(argv)
    os.environ.setdefault("EQX_ON_ERROR", "nan")
    import jax

    jax.config.update("jax_enable_x64", True)
    import equinox as eqx
    import jax.numpy as jnp

    import gdsmc

    gs = sys.modules["gdsmc.simulate"]

    plant, ctrl, ref, t1 = problem(args.which)
    names = [n for n in ("mass_matrix", "bias", "dynamics") if hasattr(type(plant), n)]
    counter = _Counter(type(plant), names)
    if args.which == "soromox":
        import soromox

        inner = _Counter(soromox.PlanarPCS, ["dynamics_terms", "inertia_matrix"])
    recorded = {}
    solve, outputs = gs._solve, gs._outputs
    if args.no_outputs:
        gs._outputs = lambda loop, ts, ys: (jnp.zeros_like(ys[0]),) * 4
    gs._solve = lambda *a: recorded.setdefault("args", a)
    gdsmc.simulate(plant, ctrl, ref, t1, throw=False)
    gs._solve = solve
    out = {"which": args.which, "no_outputs": args.no_outputs}
    out["solve"], run = _stages(solve, recorded["args"])
    out["plant_traces"] = dict(counter.counts)
    if args.which == "soromox":
        out["soromox_traces"] = dict(inner.counts)
    traj, rw, rc = _timed(lambda: jax.block_until_ready(run()))
    out["run"] = [rw, rc]
    loop, ts = recorded["args"][0], traj.ts
    ys = gs._pack(traj.q, traj.qd, traj.z, traj.controller_state)
    alone = eqx.filter_jit(lambda loop, ts, ys: outputs(loop, ts, ys))
    out["outputs"], _ = _stages(alone, (loop, ts, ys))
    out["num_steps"] = int(traj.stats["num_steps"])
    out["q_final"] = [float(x) for x in jnp.asarray(traj.q[-1])]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
