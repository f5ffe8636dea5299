"""gdsmc against scipy and finite differences, side by side in one process.

    python benchmarks/run.py [--quick] [--json PATH]

Every gdsmc number is the median of repeated runs after a warm-up call (compilation is
timed separately); ratio = baseline_s / gdsmc_s (> 1: gdsmc is faster).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import diffrax  # noqa: E402
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
import compile_times  # noqa: E402
import numpy_arm  # noqa: E402
import sweep_scaling  # noqa: E402
from problem import LAM, PHI, T1, K, gain_cost, step_test, tune_gradient, tune_layout  # noqa: E402
from records import record, timed  # noqa: E402

try:
    import numba_arm  # noqa: E402
except ImportError as err:  # numba is the `bench` extra, not a runtime dependency
    raise SystemExit(f"benchmarks/run.py needs numba: pip install -e '.[bench]' ({err})") from err

import gdsmc  # noqa: E402
from gdsmc.simulate import DEFAULT_SAVE_POINTS  # noqa: E402

RTOL, ATOL = 1e-6, 1e-8
# numba-RK4 at the 1 ms, and at 0.1 ms: with these gains the loop's fastest
# eigenvalue is ~-20000/s, so 1 ms is outside RK4's stability region (a wrong answer,
# see the notes' |q diff|); 0.1 ms is stable and as accurate as the adaptive solve.
NUMBA_DTS = {"numba-RK4": 1e-3, "numba-RK4-0.1ms": 1e-4}


LSODA_BUDGET = 20_000  # RHS calls: 10x a normal noise-free LSODA solve


class _Stopped(Exception):
    pass


def scipy_fastest(rhs, y0, method, t_eval, starts):
    """(solution, seconds, number stopped) of the fastest of `starts` solve_ivp runs, the
    first from y0 and the others from q0 perturbed by 1e-15 relative; with starts > 1 a
    run past LSODA_BUDGET right-hand-side calls is stopped and not counted (with one
    start the right-hand side is passed as it is, with no counting layer)."""
    rng = np.random.default_rng(0)
    best, stopped = None, 0
    for k in range(starts):
        y = y0.copy()
        if k:
            y[:6] *= 1 + 1e-15 * rng.standard_normal(6)
        calls = [0]

        def counted(t, x, calls=calls):
            calls[0] += 1
            if calls[0] > LSODA_BUDGET:
                raise _Stopped
            return rhs(t, x)

        fun = counted if starts > 1 else rhs
        t = time.perf_counter()
        try:
            sol = solve_ivp(fun, (0, T1), y, method=method, rtol=RTOL, atol=ATOL, t_eval=t_eval)
        except _Stopped:
            stopped += 1
            continue
        s_s = time.perf_counter() - t
        if best is None or s_s < best[1]:
            best = (sol, s_s)
    if best is None:
        raise RuntimeError(f"scipy {method}: every one of {starts} starts passed the budget")
    return best[0], best[1], stopped


def markdown(results) -> str:
    """The records as benchmarks/README.md's table."""
    rows = ["| record | baseline | gdsmc s | baseline s | ratio | n | notes |"]
    rows.append("|---|---|---|---|---|---|---|")
    for r in results["records"]:
        notes = r["notes"].replace("|", "\\|")
        rows.append(
            f"| {r['name']} | {r['baseline']} | {r['gdsmc_s']:.4g} | {r['baseline_s']:.4g} | "
            f"{r['ratio']:.3g} | {r['n']} | {notes} |"
        )
    return "\n".join(rows)


def noise_table(d, t1):
    """The samples of band-limited noise `d` as a numpy table, row k = the sample held over
    [k Ts, (k + 1) Ts): what the numpy and numba loops look the noise up in."""
    Ts = d.sample_time
    return np.asarray(jax.vmap(d)(Ts * (np.arange(int(t1 / Ts) + 2) + 0.5)))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="under 4 min: no RK45, noisy scipy, reverse mode"
    )
    parser.add_argument("--json", type=pathlib.Path, help="write the records here")
    parser.add_argument(
        "--markdown",
        type=pathlib.Path,
        help="print the records of this JSON as a table, run nothing",
    )
    args = parser.parse_args(argv)
    if args.markdown:
        print(markdown(json.loads(args.markdown.read_text())))
        return
    reps = 5

    arm, ref, ctrl = step_test()
    noise = gdsmc.relative_noise(arm, ctrl, ref, T1, key=jax.random.key(1))
    hand = numpy_arm.HandArm(arm.params)
    q0, qf = np.asarray(ref.q0), np.asarray(ref.qf)
    y0 = np.concatenate([q0, np.zeros(12)])
    records = []

    # forward, with and without noise
    nominal = numba_arm.pack(arm.params)
    no_noise = np.zeros((1, 6))
    for name, dist in (("forward", None), ("forward_disturbed", noise)):
        compile_s, g_s, tr = timed(
            lambda d=dist: gdsmc.simulate(arm, ctrl, ref, T1, disturbance=d), reps
        )
        steps = int(tr.stats["num_steps"])
        rejected = int(tr.stats["num_rejected_steps"])
        solver = type(gdsmc.default_solver(dist is not None)).__name__
        gd_notes = f"gdsmc {solver}: {steps} steps ({rejected} rejected), compile {compile_s:.1f} s"
        np_noise, table, Ts = None, no_noise, 0.005
        if dist is not None:  # a numpy table of the same samples, held per sample time
            Ts, table = dist.sample_time, noise_table(dist, T1)

            def np_noise(t, table=table, Ts=Ts):
                return table[int(t / Ts + 1e-9)]

        def q_err(q, tr=tr):
            return float(np.abs(np.asarray(q) - np.asarray(tr.q)).max())

        rhs = numpy_arm.hand_closed_loop(hand, hand, LAM, K, PHI, qf, np_noise)
        # --quick: noise-free LSODA only (RK45 takes ~40 s, the noisy solves ~100 s each)
        methods = ("RK45", "LSODA") if not args.quick else ("LSODA",) * (dist is None)
        for method in methods:
            # LSODA's cost without noise is bimodal in the initial state: 1e-15 changes of
            # q0 send it either to ~1,500 RHS calls (0.15 s) or, switched to its non-stiff
            # mode at the stability limit, to 170,000-195,000 (16-19 s), about half the
            # time each here. Its baseline is the fastest of several such starts, the
            # case most favourable to scipy; starts past a call budget are stopped.
            starts = 5 if method == "LSODA" and dist is None else 1
            sol, s_s, stopped = scipy_fastest(rhs, y0, method, np.asarray(tr.ts), starts)
            err = q_err(sol.y[:6].T) if sol.success else np.nan
            extra = (
                f"; fastest of {starts} starts with q0 perturbed by 1e-15 relative, "
                f"{stopped} stopped past {LSODA_BUDGET} RHS calls"
                if starts > 1
                else ""
            )
            records.append(
                record(
                    name,
                    g_s,
                    f"scipy-{method}",
                    s_s,
                    notes=f"{gd_notes}; scipy: {sol.nfev} RHS calls, success={sol.success}, "
                    f"max |q diff| {err:.1e}{extra}",
                )
            )
            print(records[-1], flush=True)
        for label, dt in NUMBA_DTS.items():
            n_steps, every = round(T1 / dt), round(0.01 / dt)  # saved on gdsmc's 10 ms grid

            def numba_run(dt=dt, n_steps=n_steps, every=every, table=table, Ts=Ts):
                return numba_arm.rk4(
                    nominal, nominal, LAM, K, PHI, qf, y0, dt, n_steps, table, Ts, every
                )

            c_s, n_s, ys = timed(numba_run, reps)
            records.append(
                record(
                    name,
                    g_s,
                    label,
                    n_s,
                    notes=f"{gd_notes}; numba: fixed dt {dt:g} s, {4 * n_steps} RHS calls, "
                    f"compile {c_s:.1f} s, max |q diff| {q_err(ys[:, :6]):.1e}",
                )
            )
            print(records[-1], flush=True)

    # gradient of the cost w.r.t. the 12 gains
    n_before = len(records)
    loss = gain_cost(arm, ref, ctrl)
    workers = gdsmc.parallel.default_workers()
    fwd, fwd_one = tune_gradient(arm, ref, ctrl), tune_gradient(arm, ref, ctrl, workers=1)
    fd = tune_gradient(arm, ref, ctrl, mode="fd")
    rev = eqx.filter_jit(
        lambda lam, Kg: jax.grad(lambda p: loss(*p, diffrax.RecursiveCheckpointAdjoint()))(
            (lam, Kg)
        )
    )
    one = eqx.filter_jit(lambda lam, Kg: loss(lam, Kg, diffrax.RecursiveCheckpointAdjoint()))
    # gdsmc_s: forward mode as tune(gradient="autodiff") runs it, its tangents in `workers`
    # groups side by side; baseline "one-program": all 12 tangents in one (jax.jacfwd)
    c_fwd, s_fwd, _ = timed(fwd, reps)
    _, s_one, _ = timed(lambda: one(ctrl.lam, ctrl.K), reps)
    c_fd, s_fd, _ = timed(fd, reps)
    if not args.quick:  # all 12 tangents in one program, and reverse mode: full run only
        c_one, s_fwd_one, _ = timed(fwd_one, reps)
        records.append(
            record(
                "gradient",
                s_fwd,
                "one-program",
                s_fwd_one,
                12,
                f"forward mode, the 12 tangents {tune_layout('forward', workers)} (compile "
                f"{c_fwd:.0f} s) against all 12 in one program (jax.jacfwd; compile "
                f"{c_one:.0f} s)",
            )
        )
        c_rev, s_rev, _ = timed(lambda: rev(ctrl.lam, ctrl.K), reps)
        records.append(
            record(
                "gradient",
                s_fwd,
                "reverse-mode",
                s_rev,
                12,
                f"forward mode {s_fwd:.3f} s (compile {c_fwd:.0f} s), reverse mode "
                f"{s_rev:.3f} s (compile {c_rev:.0f} s)",
            )
        )
    records.append(
        record(
            "gradient",
            s_fwd,
            "forward-solve",
            s_one,
            12,
            "ratio < 1: what one gradient costs in forward solves",
        )
    )
    records.append(
        record(
            "gradient",
            s_fwd,
            "gdsmc-FD",
            s_fd,
            12,
            f"tune(gradient='fd'): central differences, 25 solves vmapped, "
            f"{tune_layout('fd', workers)} (compile {c_fd:.0f} s); approximate, where autodiff "
            "is exact",
        )
    )
    lsoda = next(r for r in records if r["name"] == "forward" and r["baseline"] == "scipy-LSODA")
    records.append(
        record(
            "gradient",
            s_fwd,
            "scipy-LSODA-FD",
            24 * lsoda["baseline_s"],
            12,
            "24 scipy LSODA solves, extrapolated from the fastest single solve above "
            "(FD's perturbed gains would send about half of them to its slow mode)",
        )
    )
    rk45 = [r for r in records if r["name"] == "forward" and r["baseline"] == "scipy-RK45"]
    if rk45:
        records.append(
            record(
                "gradient",
                s_fwd,
                "scipy-RK45-FD",
                24 * rk45[0]["baseline_s"],
                12,
                "24 scipy RK45 solves, extrapolated from the single solve above",
            )
        )
    for r in records[n_before:]:
        print(r, flush=True)

    # sweep: noisy (40%), ±20%-perturbed 10 s trajectories; seconds per trajectory
    n_before = len(records)
    sizes = [256] if args.quick else [1000, 10_000]  # --quick: see benchmarks/README.md
    n_loop = 64  # the samples the loops (numba, simulate) run, per trajectory
    key = jax.random.key(2)
    kw = {"key": key, "uncertainty": 0.2, "noise_level": 0.4}
    devices = len(jax.devices())

    def sweep_s(n, **extra):
        """(seconds per trajectory, compile seconds, result) of one sweep call: its XLA
        compilation, timed by JAX's own events, is taken out (its tracing is left in)."""
        with compile_times.CompileClock() as clock:
            t = time.perf_counter()
            res = gdsmc.sweep(arm, ctrl, ref, T1, n=n, **kw, **extra)
            wall = time.perf_counter() - t
        return (wall - clock.seconds) / n, clock.seconds, res

    sweeps = {n: sweep_s(n) for n in sizes}
    adaptive = sweeps[sizes[0]][2]
    rk4_dt, n_rk4 = NUMBA_DTS["numba-RK4-0.1ms"], 128
    if not args.quick:  # on the adaptive sweep's grid: the metrics depend on the grid
        grid = np.linspace(0.0, T1, DEFAULT_SAVE_POINTS)
        rk4_s, _, rk4 = sweep_s(n_rk4, solver=gdsmc.FixedStep(rk4_dt, hold=False), ts=grid)
    # the same samples, drawn as the sweep draws them, for the loops
    drawn = gdsmc.Conditions(0.2, 0.4, noise.sample_time, noise_std=noise.std)
    conditions = [drawn.draw(arm, key, i)[::2] for i in range(n_loop)]
    loop_n = 4
    t = time.perf_counter()
    for plant, d in conditions[:loop_n]:
        jax.block_until_ready(gdsmc.simulate(plant, ctrl, ref, T1, model=arm, disturbance=d).q)
    loop_s = (time.perf_counter() - t) / loop_n
    Ts = noise.sample_time
    tables = np.stack([noise_table(d, T1) for _, d in conditions])
    plants = numba_arm.pack_many([p.params for p, _ in conditions])
    numba_s = {}
    for label, dt in NUMBA_DTS.items():
        n_steps, every = round(T1 / dt), round(0.01 / dt)

        def numba_loop(dt=dt, n_steps=n_steps, every=every):
            return numba_arm.rk4_many(
                plants, nominal, LAM, K, PHI, qf, y0, dt, n_steps, tables, Ts, every
            )

        _, loop_s_numba, (_, numba_rms) = timed(numba_loop, 3)
        rel = np.abs(numba_rms / np.asarray(adaptive.metrics["rms_error"][:n_loop]) - 1).max()
        numba_s[label] = (
            loop_s_numba / n_loop,
            f"numba: {n_loop} samples, one core, rms_error vs the adaptive sweep's: max rel "
            f"diff {rel:.1e}",
        )

    def rel_diff(name):
        a, b = np.asarray(adaptive.metrics[name][:n_rk4]), np.asarray(rk4.metrics[name])
        return float(np.nanmax(np.abs(b / a - 1)))

    common = f"per trajectory; {devices} device(s), {workers} worker(s)"
    baselines = [
        ("loop-simulate", loop_s, f"loop of {loop_n} compiled simulate calls"),
        *[(label, *numba_s[label]) for label in NUMBA_DTS],
    ]
    lsoda_fd = [r for r in records if r["name"] == "forward_disturbed" and "LSODA" in r["baseline"]]
    if lsoda_fd:
        baselines.append(("scipy-LSODA-loop", lsoda_fd[0]["baseline_s"], "from forward_disturbed"))
    for n, (per_s, compile_s, res) in sweeps.items():
        for label, b_s, note in baselines:
            records.append(
                record(
                    "sweep",
                    per_s,
                    label,
                    b_s,
                    n,
                    f"{common}; gdsmc adaptive (Tsit5, rtol 1e-6), one sweep call, its "
                    f"XLA compile ({compile_s:.1f} s) taken out; {res.n_failed} failed; {note}",
                )
            )
    if not args.quick:  # gdsmc's own RK4 at the step numba needs, on the same samples
        diffs = ", ".join(f"{m} {rel_diff(m):.1e}" for m in ("rms_error", "overshoot_pct", "cost"))
        for label, b_s, note in (
            ("numba-RK4-0.1ms", numba_s["numba-RK4-0.1ms"][0], "the same algorithm and step"),
            ("gdsmc-adaptive", sweeps[sizes[0]][0], "the default sweep above"),
        ):
            records.append(
                record(
                    "sweep_rk4",
                    rk4_s,
                    label,
                    b_s,
                    n_rk4,
                    f"{common}; gdsmc.sweep(solver=FixedStep({rk4_dt:g}, hold=False)); "
                    f"{rk4.n_failed} failed; max rel diff of its metrics from the adaptive sweep: "
                    f"{diffs}; {note}",
                )
            )
    for r in records[n_before:]:
        print(r, flush=True)

    # controller_step: one jitted SMC call (a 1 kHz loop has 1000 µs) against numpy
    q, qd = jnp.asarray(q0 + 0.01), jnp.full(6, 0.1)
    zeros = jnp.zeros(6)
    # jax.jit over the arrays, the controller and model closed over: what a real-time loop
    # would call (eqx.filter_jit re-flattens the module pytrees on every call)
    step = jax.jit(lambda q, qd: ctrl(arm, q, qd, ref.qf, zeros, zeros))
    _, ctrl_s, _ = timed(lambda: step(q, qd), 2000)
    qn, qdn = np.asarray(q), np.asarray(qd)

    def numpy_law():
        S = qdn + LAM * (qn - qf)
        u = hand.mass_matrix(qn) @ (-LAM * qdn) + hand.bias(qn, qdn) - K * np.tanh(S / PHI)
        return np.linalg.solve(hand.input_matrix(qn), u)

    t = time.perf_counter()
    for _ in range(2000):
        numpy_law()
    np_s = (time.perf_counter() - t) / 2000
    records.append(
        record(
            "controller_step",
            ctrl_s,
            "numpy",
            np_s,
            1,
            "one call, dispatch included (jitted, on the host)",
        )
    )
    print(records[-1], flush=True)

    # a whole tuning run, compilation included, against the same iterations with FD
    steps = 3 if args.quick else 20
    for mode in ("autodiff", "fd"):
        jax.clear_caches()  # the gradient records above compiled these programs
        t = time.perf_counter()
        res = gdsmc.tune(arm, ctrl, ref, T1, steps=steps, gradient=mode, progress=False)
        dt = time.perf_counter() - t
        if mode == "autodiff":
            ad_s, ad_cost = dt, res.best_cost
        else:
            records.append(
                record(
                    "tune",
                    ad_s,
                    "gdsmc-FD",
                    dt,
                    steps,
                    f"{steps} iterations incl. compilation; final cost "
                    f"autodiff {ad_cost:.5g}, FD {res.best_cost:.5g}",
                )
            )
    print(records[-1], flush=True)

    # first-call compile, cold and warm cache; sweep throughput against n and devices (each
    # configuration in fresh processes: nothing left over in this one's caches)
    scaling = [] if args.quick else sweep_scaling.scaling_records()
    for r in compile_times.compile_records(args.quick) + scaling:
        records.append(r)
        print(r, flush=True)

    print(f"\n{'record':<18} {'baseline':<16} {'gdsmc s':>9} {'baseline s':>11} {'ratio':>8}")
    for r in records:
        print(
            f"{r['name']:<18} {r['baseline']:<16} {r['gdsmc_s']:9.4f} {r['baseline_s']:11.4f} "
            f"{r['ratio']:8.2f}"
        )
    if args.json:
        machine = {
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "python": platform.python_version(),
            "jax": jax.__version__,
            "diffrax": diffrax.__version__,
            "numpy": np.__version__,
            "scipy": scipy.__version__,
        }
        args.json.write_text(json.dumps({"machine": machine, "records": records}, indent=2))


if __name__ == "__main__":
    main()
