"""Accuracy against speed for the noisy 10 s step test (40% band-limited input noise,
5 ms samples: run.py's `forward_disturbed`), in one process, with numba's RK4 at 0.1 ms
(the `numba-RK4-0.1ms` baseline) timed in the same run.

    python benchmarks/noisy_curve.py [--reps 3] [--json out.json] [--match RKC "rtol 1e-06"]

For each solver and tolerance: the median of `reps` solves after a compiling one, the
steps, and the headline metrics' (rms_error, overshoot_pct, control_rms, cost) largest
relative difference from a tight reference (Tsit5, rtol 1e-10, atol 1e-12).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from problem import LAM, PHI, T1, K, step_test
from records import record, save

METRICS = ("rms_error", "overshoot_pct", "control_rms")


def _median(fn, reps):
    out, times = fn(), []
    for _ in range(reps):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times)), out


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--json")
    p.add_argument("--match", nargs="+", help="only the solvers whose label contains one of these")
    args = p.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import diffrax
    import numba_arm

    import gdsmc

    arm, ref, ctrl = step_test()
    noise = gdsmc.relative_noise(arm, ctrl, ref, T1, key=jax.random.key(1))
    cost = gdsmc.TrackingCost()

    def headline(tr):
        m = gdsmc.metrics.summary(tr, ref)
        return {**{k: float(m[k]) for k in METRICS}, "cost": float(cost(tr, ref))}

    def solve(solver, rtol, max_steps=500_000):
        tr = gdsmc.simulate(
            arm,
            ctrl,
            ref,
            T1,
            disturbance=noise,
            solver=solver,
            rtol=rtol,
            atol=rtol * 1e-2,
            max_steps=max_steps,
            ts=np.linspace(0, T1, 1001),
        )
        tr.q.block_until_ready()
        return tr

    truth = headline(solve(diffrax.Tsit5(), 1e-10, 4_000_000))
    # numba RK4 at 0.1 ms on the same noise samples
    Ts = noise.sample_time
    table = np.asarray(jax.vmap(noise)(Ts * (np.arange(int(T1 / Ts) + 2) + 0.5)))
    packed = numba_arm.pack(arm.params)
    q0, qf = np.asarray(ref.q0), np.asarray(ref.qf)
    y0 = np.concatenate([q0, np.zeros(12)])
    dt = 1e-4

    def numba_run():
        return numba_arm.rk4(
            packed, packed, LAM, K, PHI, qf, y0, dt, round(T1 / dt), table, Ts, round(0.01 / dt)
        )

    numba_s, _ = _median(numba_run, args.reps)
    configs = [(f"Tsit5 rtol {r:g}", diffrax.Tsit5(), r) for r in (1e-6, 1e-5, 1e-4, 1e-3)]
    configs += [(f"Rodas5P rtol {r:g}", gdsmc.Rodas5P(), r) for r in (1e-6, 1e-4, 1e-3)]
    configs += [
        (f"FixedStep({h:g})", gdsmc.FixedStep(h, hold=False), 1e-6) for h in (1e-4, 1.25e-4)
    ]
    # RKC at steps dividing the 5 ms noise samples, stages for the loop's ~20,000/s
    rkc = [
        (2.5e-4, 5, 3.0),
        (2.5e-4, 4, 1.0),
        (2e-4, 4, 3.0),
        (1 / 6000, 4, 3.0),
        (1.25e-4, 3, 3.0),
        (6.25e-4, 9, 8.0),
        (1.25e-3, 10, 3.0),
    ]
    configs += [
        (f"RKC({st}, {ep:g}) {h:g}", gdsmc.FixedStep(h, False, gdsmc.RKC(st, ep)), 1e-6)
        for h, st, ep in rkc
    ]
    if args.match:
        configs = [c for c in configs if any(m in c[0] for m in args.match)]
    recs = []
    for label, solver, rtol in configs:
        s, tr = _median(lambda solver=solver, rtol=rtol: solve(solver, rtol), args.reps)
        got = headline(tr)
        diff = max(abs(got[k] - truth[k]) / abs(truth[k]) for k in truth)
        steps = int(tr.stats["num_steps"]) if tr.stats.get("num_steps") is not None else -1
        recs.append(
            record(
                "noisy_curve",
                s,
                "numba-RK4-0.1ms",
                numba_s,
                1,
                f"{label}: {steps} steps, metrics max rel diff {diff:.1e} from Tsit5 at rtol 1e-10",
            )
        )
        print(
            f"{label:26s} {s:8.3f} s  {numba_s / s:6.3f}x numba ({numba_s:.3f} s)  "
            f"{steps:7d} steps  max rel diff {diff:.1e}",
            flush=True,
        )
    save(args.json, recs)
    return recs


if __name__ == "__main__":
    main()
