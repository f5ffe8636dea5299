"""The N-module arm: how the step test's cost grows with N, and the 3-module arm before and
after the general code, side by side in one process.

    python benchmarks/n_modules.py [--modules 3 6 12 24] [--t1 10] [--reps 5]
        [--gradient-mode forward [reverse]] [--json PATH]

Records (`records.record`; ratio = baseline_s / gdsmc_s):

- `n_modules_closed_form`: the default 3-module step test (benchmarks/problem.py), forward
  solve and one right-hand side, with the 3-module closed form that `ContinuumArm` runs for
  N = 3 (gdsmc_s) against the general N-module terms on the same arm (`GeneralArm`,
  baseline), in alternating rounds; the notes give the largest difference of the two
  trajectories.
- `n_modules_forward`, `n_modules_gradient`: for each N, the same body
  (`ArmParams.uniform(N)`) under the trial SMC with gains per coordinate (λ = 5, K = 50 on
  the lengths and 1 on the angles, φ = 0.2) on the same-body step (every length +6 cm / N,
  every angle +0.6 rad / N: the default step's totals), the forward solve and the exact
  gradient in all 4N gains as `tune` computes it (forward mode, tangents in groups side by
  side; with `--gradient-mode forward reverse` also `n_modules_gradient_reverse`, tune's
  `gradient="reverse"`, each N's two gradients in the same run); baseline N = 3 of the
  same record, so ratio < 1 is how many times N = 3's cost.
  The notes hold the steps, one right-hand side and its Jacobian (timed inside one
  compiled loop, no dispatch), the first call's extra time (compilation) and the cost
  ratios against N = 3.

Every time is the median of `--reps` calls after a first call.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from problem import PHI, step_test, tune_gradient  # noqa: E402
from records import record, timed  # noqa: E402

import gdsmc  # noqa: E402


class GeneralArm(gdsmc.ContinuumArm):
    """The arm with the general N-module terms even at N = 3 (no closed-form fast path)."""

    @property
    def _closed_form(self) -> bool:
        return False


RHS_CALLS = 2000  # right-hand sides per timed loop: long enough that dispatch is noise


def same_body(n):
    """(arm, reference, controller) of the N-module scan (see the module docstring)."""
    arm = gdsmc.ContinuumArm(gdsmc.ArmParams.uniform(n))
    ref = gdsmc.default_step(arm, np.repeat([0.06 / n, 0.6 / n], n))
    lam = jnp.full(2 * n, 5.0)
    K = jnp.concatenate([jnp.full(n, 50.0), jnp.full(n, 1.0)])
    return arm, ref, gdsmc.SlidingModeController(lam, K, PHI)


def rhs_costs(arm, ref, ctrl, repeats):
    """(seconds per right-hand side, seconds per Jacobian of it) of the closed loop at a
    state near the start, each inside one compiled loop of RHS_CALLS evaluations."""
    loop = gdsmc.ClosedLoop(arm, ctrl, ref)
    n = ref.q0.shape[0]
    y0 = jnp.concatenate([ref.q0 + 1e-3, jnp.full(n, 0.1), jnp.zeros(n)])

    def f(y):
        qd, qdd, e = loop.vector_field(0.1, (y[:n], y[n : 2 * n], y[2 * n :]), None)
        return jnp.concatenate([qd, qdd, e])

    def chain(step):
        # each evaluation feeds the next (scaled to nothing), so none is hoisted or dropped
        body = lambda _, y: y + 1e-30 * step(y)  # noqa: E731
        return jax.jit(lambda y: jax.lax.fori_loop(0, RHS_CALLS, body, y))

    rhs = chain(f)
    jac = chain(lambda y: jax.jacfwd(f)(y)[:, 0])
    _, s_rhs, _ = timed(lambda: rhs(y0), repeats)
    _, s_jac, _ = timed(lambda: jac(y0), repeats)
    return s_rhs / RHS_CALLS, s_jac / RHS_CALLS


def closed_form_record(t1, reps):
    """The default 3-module step test, the closed form against the general terms."""
    arm, ref, ctrl = step_test()
    runs = {"closed": arm, "general": GeneralArm(arm.params, arm.rotation)}
    solve = {k: (lambda a=a: gdsmc.simulate(a, ctrl, ref, t1)) for k, a in runs.items()}
    trs = {k: jax.block_until_ready(fn()) for k, fn in solve.items()}  # compile both
    times = {k: [] for k in runs}
    for _ in range(reps):  # alternating rounds: both see the same machine load
        for k, fn in solve.items():
            times[k].append(timed(fn, 1)[1])
    s = {k: statistics.median(v) for k, v in times.items()}
    rhs = {k: rhs_costs(a, ref, ctrl, reps) for k, a in runs.items()}
    diff = float(jnp.abs(trs["general"].q - trs["closed"].q).max())
    steps = {k: int(tr.stats["num_steps"]) for k, tr in trs.items()}
    return record(
        "n_modules_closed_form",
        s["closed"],
        "general-N",
        s["general"],
        1,
        f"default 3-module step test, {t1:g} s; forward solve (medians of {reps} alternating "
        f"rounds) closed form {s['closed'] * 1e3:.2f} ms, general {s['general'] * 1e3:.2f} ms; "
        f"one RHS closed form {rhs['closed'][0] * 1e6:.2f} µs, general "
        f"{rhs['general'][0] * 1e6:.2f} µs (ratio {rhs['general'][0] / rhs['closed'][0]:.2f}); "
        f"its Jacobian {rhs['closed'][1] * 1e6:.1f} µs vs {rhs['general'][1] * 1e6:.1f} µs "
        f"(ratio {rhs['general'][1] / rhs['closed'][1]:.2f}); steps {steps['closed']} vs "
        f"{steps['general']}; max |q diff| {diff:.1e}",
    )


def scan_records(modules, t1, reps, gradient_modules=(), modes=("forward",)):
    """`n_modules_forward` records for each N in `modules`, and for each N in
    `gradient_modules` one gradient record per mode in `modes`: `n_modules_gradient`
    ("forward", as `tune` runs it by default) and `n_modules_gradient_reverse` ("reverse")."""
    rows = {}
    for n in modules:
        arm, ref, ctrl = same_body(n)
        first, s_fwd, tr = timed(lambda a=arm, r=ref, c=ctrl: gdsmc.simulate(a, c, r, t1), reps)
        s_rhs, s_jac = rhs_costs(arm, ref, ctrl, reps)
        row = dict(
            fwd=s_fwd,
            fwd_compile=first - s_fwd,
            steps=int(tr.stats["num_steps"]),
            rejected=int(tr.stats["num_rejected_steps"]),
            rhs=s_rhs,
            jac=s_jac,
            ok=bool(tr.ok),
        )
        for mode in modes if n in gradient_modules else ():
            grad = tune_gradient(arm, ref, ctrl, t1, mode=mode)
            g_first, s_grad, (_, _, g_ok) = timed(grad, max(1, reps // 2))
            row[mode] = dict(s=s_grad, compile=g_first - s_grad, ok=bool(g_ok))
        rows[n] = row
        print(n, row, flush=True)
    base = rows[modules[0]]
    out = []
    for n, r in rows.items():
        notes = (
            f"uniform arm, {2 * n} coordinates, {t1:g} s; {r['steps']} steps "
            f"({r['rejected']} rejected), ok={r['ok']}; one RHS {r['rhs'] * 1e6:.2f} µs "
            f"({r['rhs'] / base['rhs']:.2f}x N={modules[0]}), its Jacobian {r['jac'] * 1e6:.1f} µs "
            f"({r['jac'] / base['jac']:.2f}x); per step {r['fwd'] / r['steps'] * 1e6:.0f} µs; "
            f"first call +{r['fwd_compile']:.1f} s"
        )
        out.append(record("n_modules_forward", r["fwd"], f"N={modules[0]}", base["fwd"], n, notes))
        for mode in modes:
            if mode not in r:
                continue
            g_base = next(rows[m][mode] for m in modules if mode in rows[m])
            g = r[mode]
            out.append(
                record(
                    "n_modules_gradient" + ("_reverse" if mode == "reverse" else ""),
                    g["s"],
                    f"N={modules[0]}",
                    g_base["s"],
                    n,
                    f"{4 * n} gains, {mode} mode as tune runs it; {g['s'] / r['fwd']:.1f} "
                    f"forward solves; first call +{g['compile']:.1f} s; "
                    f"ok (finite, solves successful)={g['ok']}",
                )
            )
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--modules", type=int, nargs="+", default=[3, 6, 12, 24])
    parser.add_argument("--t1", type=float, default=10.0, help="horizon of every solve [s]")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument(
        "--gradient-modules", type=int, nargs="*", default=None, help="default: --modules"
    )
    parser.add_argument(
        "--gradient-mode",
        choices=("forward", "reverse"),
        nargs="+",
        default=["forward"],
        help="one or both: each N's gradient in every mode named, in the same run",
    )
    parser.add_argument("--json", type=pathlib.Path, help="write the records here")
    args = parser.parse_args(argv)
    records = [closed_form_record(args.t1, args.reps)]
    print(records[-1], flush=True)
    grads = args.modules if args.gradient_modules is None else args.gradient_modules
    records += scan_records(args.modules, args.t1, args.reps, grads, tuple(args.gradient_mode))
    for r in records:
        print(
            f"{r['name']:<22} {r['baseline']:<14} n={r['n']:<3} {r['gdsmc_s']:9.4f} "
            f"{r['baseline_s']:9.4f} {r['ratio']:7.3f}  {r['notes']}"
        )
    if args.json:
        tmp = args.json.with_suffix(".tmp")
        tmp.write_text(json.dumps({"records": records}, indent=2))
        tmp.replace(args.json)


if __name__ == "__main__":
    main()
