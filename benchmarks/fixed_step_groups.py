"""`FixedStep` with its steps grouped (the default) against stepping one by one
(`group=False`), in one process: the noisy step test (40% band-limited input noise, 5 ms
samples) saved every 10 ms, each solve the median of `reps` interleaved calls after a
compiling one; the states' largest difference between the two.

    python benchmarks/fixed_step_groups.py [--t1 4] [--reps 5] [--sweep N] [--json out.json]

Run it pinned to one core (`taskset -c 0`) for the single-solve numbers of
benchmarks/README.md. `--sweep N`: also `gdsmc.sweep` of N noisy (40%), ±20%-perturbed
10 s runs (run.py's sweep) with RK4 at 0.1 ms and RKC(4) at 0.2 ms, grouped and not, one
call each after a compiling one, seconds per trajectory (unpinned: the sweep's workers
use every core).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from problem import step_test
from records import record, save


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--t1", type=float, default=4.0)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--sweep", type=int, default=0)
    p.add_argument("--json")
    args = p.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import gdsmc

    arm, ref, ctrl = step_test()
    noise = gdsmc.relative_noise(arm, ctrl, ref, args.t1, key=jax.random.key(1))
    ts = np.linspace(0.0, args.t1, int(round(args.t1 / 0.01)) + 1)
    methods = {
        "RKC(4, 3) at 0.2 ms": (2e-4, False, gdsmc.RKC(4, 3.0)),
        "RK4 at 0.1 ms": (1e-4, False, gdsmc.RK4()),
        "RK4 at 0.1 ms, control held": (1e-4, True, gdsmc.RK4()),
    }
    recs = []
    for label, (dt, hold, method) in methods.items():
        solvers = {g: gdsmc.FixedStep(dt, hold, method, group=g) for g in (True, False)}
        calls = {
            group: lambda solver=solver: gdsmc.simulate(
                arm, ctrl, ref, args.t1, disturbance=noise, ts=ts, solver=solver
            )
            for group, solver in solvers.items()
        }
        runs = {group: fn() for group, fn in calls.items()}  # compiles
        times = {group: [] for group in calls}
        for _ in range(args.reps):
            for group, fn in calls.items():
                start = time.perf_counter()
                jax.block_until_ready(fn().q)
                times[group].append(time.perf_counter() - start)
        grouped, single = (statistics.median(times[g]) for g in (True, False))
        dq = float(np.max(np.abs(np.asarray(runs[True].q) - np.asarray(runs[False].q))))
        note = f"{label}, {args.t1:g} s noisy, 10 ms saves; max |q diff| {dq:.1e}"
        recs.append(record("fixed_step_groups", grouped, "group=False", single, 1, note))
        print(
            f"{label:30s} grouped {grouped:.3f} s, one by one {single:.3f} s "
            f"({single / grouped:.2f}x), max |q diff| {dq:.1e}",
            flush=True,
        )
    if args.sweep:
        recs += _sweeps(arm, ref, ctrl, args.sweep)
    save(args.json, recs)
    return recs


def _sweeps(arm, ref, ctrl, n) -> list[dict]:
    import jax

    import gdsmc

    t1, recs = 10.0, []
    kw = {"key": jax.random.key(2), "uncertainty": 0.2, "noise_level": 0.4}
    ts = np.linspace(0.0, t1, 1001)
    for label, (dt, method) in {
        "RK4 at 0.1 ms": (1e-4, gdsmc.RK4()),
        "RKC(4, 3) at 0.2 ms": (2e-4, gdsmc.RKC(4, 3.0)),
    }.items():
        per, res = {}, {}
        for group in (True, False):
            solver = gdsmc.FixedStep(dt, False, method, group=group)
            gdsmc.sweep(arm, ctrl, ref, t1, n=n, solver=solver, ts=ts, **kw)  # compiles
            start = time.perf_counter()
            res[group] = gdsmc.sweep(arm, ctrl, ref, t1, n=n, solver=solver, ts=ts, **kw)
            per[group] = (time.perf_counter() - start) / n
        diff = max(
            float(np.nanmax(np.abs(np.asarray(res[True].metrics[m]) / res[False].metrics[m] - 1)))
            for m in ("rms_error", "overshoot_pct", "cost")
        )
        note = f"sweep, {label}, {n} noisy perturbed 10 s runs; metrics max rel diff {diff:.1e}"
        recs.append(
            record("fixed_step_groups_sweep", per[True], "group=False", per[False], n, note)
        )
        print(
            f"sweep {label:24s} grouped {per[True] * 1e3:.1f} ms, one by one "
            f"{per[False] * 1e3:.1f} ms per trajectory ({per[False] / per[True]:.2f}x), "
            f"metrics max rel diff {diff:.1e}",
            flush=True,
        )
    return recs


if __name__ == "__main__":
    main()
