"""The adaptive stabilised explicit solver (`gdsmc.rkc.AdaptiveRKC`) against the default
noisy solver (Tsit5, `gdsmc.simulate.default_solver(noisy=True)`) and numba's RK4 at 0.1 ms,
side by side in one run, on the noisy step test (benchmarks/problem.py's loop, 40%
band-limited input noise at 5 ms samples: run.py's `forward_disturbed`) and on a noisy,
±20%-perturbed sweep (run.py's `sweep`).

    python benchmarks/stabilized.py [--quick] [--repeats 3] [--n 128] [--json PATH]
    python benchmarks/stabilized.py --accuracy [--t1 1.0]   (no timing: accuracy and counts)

Timed records (`records.record`, ratio = baseline_s / gdsmc_s, > 1: AdaptiveRKC faster):
`stabilized/single` the median of `repeats` 10 s solves after a compiling one, against
the default solver and numba; `stabilized/sweep` seconds per trajectory of one `sweep` of
`n` samples after a compiling one, against the default solver's sweep and numba's
single-core loop over the first 64 of the same samples. numba is skipped when it is not
installed (the `bench` extra).

`--accuracy`: no timing. On a `t1`-second noisy solve, each solver's headline metrics
(rms_error, overshoot_pct, control_rms) against a tight reference (Tsit5 at rtol 1e-9,
atol 1e-11), its steps, and its right-hand-side evaluations, counted by a host callback
in the vector field (`Counted`): every evaluation a step makes, rejected steps included,
and AdaptiveRKC's Jacobian-vector products apart (one `jax.linearize` a step, whose
primal evaluation the callback sees). Saved as `stabilized/rhs_count` records whose
"seconds" are counts (say so in their notes).

--quick: a smoke check at tiny size (t1 0.1 s, n = 2, one repeat).
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)
import diffrax  # noqa: E402
import equinox as eqx  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from problem import LAM, PHI, T1, K, step_test  # noqa: E402
from records import record, save, timed  # noqa: E402

try:
    import numba_arm  # noqa: E402
except ImportError:  # numba is the `bench` extra
    numba_arm = None

METRICS = ("rms_error", "overshoot_pct", "control_rms")
RKC_LABEL = "AdaptiveRKC()"
DEFAULT_LABEL = "Tsit5 (default)"
NUMBA_DT = 1e-4
NUMBA_SAMPLES = 64  # the sweep samples numba's loop runs, as run.py's


class Cell:
    """A mutable count, hashed by identity (so that it can sit in a static field)."""

    def __init__(self):
        self.n = 0

    def bump(self):
        self.n += 1


class _Tally(diffrax.AbstractTerm):
    """`term` with a host callback that counts the evaluations of its vector field."""

    term: diffrax.AbstractTerm
    counter: Cell = eqx.field(static=True)

    def vf(self, t, y, args):
        jax.debug.callback(self.counter.bump)
        return self.term.vf(t, y, args)

    def contr(self, t0, t1, **kwargs):
        return self.term.contr(t0, t1, **kwargs)

    def prod(self, vf, control):
        return self.term.prod(vf, control)


class Counted(diffrax.AbstractAdaptiveSolver):
    """`solver` with every right-hand-side evaluation counted in `counter.n` (a host
    callback in the vector field: it runs only for the stages a `lax.cond` takes)."""

    solver: diffrax.AbstractSolver
    counter: Cell = eqx.field(static=True)

    @property
    def term_structure(self):
        return self.solver.term_structure

    @property
    def interpolation_cls(self):
        return self.solver.interpolation_cls

    def _terms(self, terms):
        return _Tally(terms, self.counter)

    def order(self, terms):
        return self.solver.order(terms)

    def error_order(self, terms):
        return self.solver.error_order(terms)

    def init(self, terms, t0, t1, y0, args):
        return self.solver.init(self._terms(terms), t0, t1, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        return self.solver.step(self._terms(terms), t0, t1, y0, args, solver_state, made_jump)

    def func(self, terms, t0, y0, args):
        return self.solver.func(self._terms(terms), t0, y0, args)


def _noisy(t1):
    import gdsmc

    arm, ref, ctrl = step_test()
    noise = gdsmc.relative_noise(arm, ctrl, ref, t1, key=jax.random.key(1))
    return arm, ref, ctrl, noise


def _solve(loop, t1, solver, rtol=1e-6, atol=1e-8, max_steps=500_000):
    import gdsmc

    arm, ref, ctrl, noise = loop
    return gdsmc.simulate(
        arm, ctrl, ref, t1, disturbance=noise, solver=solver, rtol=rtol, atol=atol,
        max_steps=max_steps, throw=False,
    )  # fmt: skip


def _headline(tr, ref):
    import gdsmc

    m = gdsmc.metrics.summary(tr, ref)
    return {k: float(m[k]) for k in METRICS}


def _relative(got, truth):
    """|got - truth| / |truth| (absolute where truth is 0: no overshoot on a short run)."""
    return np.abs(got - truth) / np.where(truth != 0, np.abs(truth), 1.0)


def accuracy(t1, configs=None) -> list[dict]:
    """Metrics, steps and counted right-hand sides of each (label, solver, rtol, atol) on
    a `t1`-second noisy solve, against Tsit5 at rtol 1e-9 (no timing)."""
    from gdsmc.rkc import AdaptiveRKC

    loop = _noisy(t1)
    ref = loop[1]
    truth = _headline(_solve(loop, t1, diffrax.Tsit5(), 1e-9, 1e-11, 4_000_000), ref)
    configs = configs or [
        (DEFAULT_LABEL, diffrax.Tsit5(), 1e-6, 1e-8),
        (RKC_LABEL, AdaptiveRKC(), 1e-6, 1e-8),
    ]
    if configs[0][0] != DEFAULT_LABEL:
        configs = [(DEFAULT_LABEL, diffrax.Tsit5(), 1e-6, 1e-8), *configs]
    rows, counts = [], {}
    for label, solver, rtol, atol in configs:
        counter = Cell()
        tr = _solve(loop, t1, Counted(solver, counter), rtol, atol)
        got = _headline(tr, ref)
        steps = int(tr.stats["num_steps"])
        power = isinstance(solver, AdaptiveRKC) and solver.spectral_radius is None
        linearize = steps + 1 if power else 0  # one a step (rejected too), one at init
        diffs = {k: _relative(got[k], truth[k]) for k in METRICS}
        counts[label] = counter.n - linearize
        rows.append(
            dict(label=label, ok=bool(tr.ok), steps=steps,
                 rejected=int(tr.stats["num_rejected_steps"]),
                 rhs=counter.n - linearize, jvp_linearizations=linearize, **diffs)
        )  # fmt: skip
        print(f"{label:28s} ok {bool(tr.ok)} {steps:7d} steps "
              f"({rows[-1]['rejected']} rejected) {rows[-1]['rhs']:8d} RHS + {linearize} "
              "linearizations; rel diff " + ", ".join(f"{k} {v:.1e}" for k, v in diffs.items()),
              flush=True)  # fmt: skip
    base = counts[DEFAULT_LABEL]
    return [
        record(
            "stabilized/rhs_count",
            r["rhs"],
            DEFAULT_LABEL,
            base,
            1,
            f"COUNTS, not seconds: right-hand-side evaluations on the {t1:g} s noisy step "
            f"test, {r['label']}: {r['steps']} steps ({r['rejected']} rejected), "
            f"{r['jvp_linearizations']} Jacobian linearizations besides; metrics rel diff "
            f"from Tsit5 rtol 1e-9: " + ", ".join(f"{k} {r[k]:.1e}" for k in METRICS),
        )  # fmt: skip
        for r in rows
    ]


def _numba_single(loop, t1, repeats):
    """Median seconds of numba's RK4 at 0.1 ms on the same noise samples (None: no numba)."""
    if numba_arm is None:
        return None
    arm, ref, _, noise = loop
    Ts = noise.sample_time
    table = np.asarray(jax.vmap(noise)(Ts * (np.arange(int(t1 / Ts) + 2) + 0.5)))
    packed = numba_arm.pack(arm.params)
    y0 = np.concatenate([np.asarray(ref.q0), np.zeros(12)])
    qf = np.asarray(ref.qf)
    n_steps, every = round(t1 / NUMBA_DT), max(1, round(0.01 / NUMBA_DT))
    run = lambda: numba_arm.rk4(  # noqa: E731
        packed, packed, LAM, K, PHI, qf, y0, NUMBA_DT, n_steps, table, Ts, every
    )
    return timed(run, repeats)[1]


def single(t1, repeats) -> list[dict]:
    """The noisy solve: AdaptiveRKC against the default solver and numba, medians."""
    from gdsmc.rkc import AdaptiveRKC

    loop = _noisy(t1)
    out = {}
    for label, solver in ((DEFAULT_LABEL, None), (RKC_LABEL, AdaptiveRKC())):

        def run(solver=solver):
            tr = _solve(loop, t1, solver)
            return tr.q, tr.stats["num_steps"], tr.ok

        first, med, (_, steps, ok) = timed(run, repeats)
        out[label] = (first, med, int(steps), "ok" if bool(ok) else "FAILED")
        print(f"single {label:20s} first {first:.2f} s, median {med:.4f} s, "
              f"{out[label][2]} steps, {out[label][3]}", flush=True)  # fmt: skip
    numba_s = _numba_single(loop, t1, repeats)
    f_r, m_r, n_r, ok_r = out[RKC_LABEL]
    notes = (
        f"{t1:g} s noisy step test, median of {repeats}; AdaptiveRKC {n_r} steps, {ok_r}, "
        f"first {f_r:.1f} s"
    )
    recs = [
        record("stabilized/single", m_r, DEFAULT_LABEL, out[DEFAULT_LABEL][1], repeats,
               notes + f"; default {out[DEFAULT_LABEL][2]} steps, {out[DEFAULT_LABEL][3]}"),
    ]  # fmt: skip
    if numba_s is not None:
        recs.append(record("stabilized/single", m_r, "numba-RK4-0.1ms", numba_s, repeats, notes))
    return recs


def sweep(t1, n) -> list[dict]:
    """Seconds per trajectory of a noisy, perturbed sweep of `n`: AdaptiveRKC against the
    default solver (each one call after a compiling one) and numba's loop."""
    import gdsmc
    from gdsmc.rkc import AdaptiveRKC

    arm, ref, ctrl = step_test()
    key = jax.random.key(2)
    kw = dict(key=key, uncertainty=0.2, noise_level=0.4)
    per = {}
    for label, extra in ((DEFAULT_LABEL, {}), (RKC_LABEL, {"solver": AdaptiveRKC()})):
        _, med, res = timed(
            lambda extra=extra: gdsmc.sweep(arm, ctrl, ref, t1, n=n, **kw, **extra), 1
        )
        per[label] = (med / n, res)
        print(f"sweep  {label:20s} {med / n:.4f} s per trajectory, {res.n_failed} failed",
              flush=True)  # fmt: skip
    (rkc_s, rkc), (def_s, dflt) = per[RKC_LABEL], per[DEFAULT_LABEL]
    diff = {
        m: float(np.nanmax(_relative(np.asarray(rkc.metrics[m]), np.asarray(dflt.metrics[m]))))
        for m in ("rms_error", "overshoot_pct", "control_rms")
    }
    notes = (f"{t1:g} s noisy (40%), ±20%-perturbed trajectories, per trajectory; "
             f"{rkc.n_failed} failed; metrics max rel diff from the default sweep: "
             + ", ".join(f"{k} {v:.1e}" for k, v in diff.items()))  # fmt: skip
    recs = [record("stabilized/sweep", rkc_s, DEFAULT_LABEL, def_s, n, notes)]
    if numba_arm is not None:
        recs.append(
            record(
                "stabilized/sweep", rkc_s, "numba-RK4-0.1ms", _numba_sweep(arm, t1, key), n, notes
            )
        )
    return recs


def _numba_sweep(arm, t1, key):
    """numba's single-core loop over the sweep's first samples, seconds per trajectory."""
    import gdsmc

    _, ref, ctrl = step_test()
    noise = gdsmc.relative_noise(arm, ctrl, ref, t1, key=jax.random.key(1))
    drawn = gdsmc.Conditions(0.2, 0.4, noise.sample_time, noise_std=noise.std)
    conditions = [drawn.draw(arm, key, i)[::2] for i in range(NUMBA_SAMPLES)]
    Ts = noise.sample_time
    rows = Ts * (np.arange(int(t1 / Ts) + 2) + 0.5)
    tables = np.stack([np.asarray(jax.vmap(d)(rows)) for _, d in conditions])
    plants = numba_arm.pack_many([p.params for p, _ in conditions])
    nominal = numba_arm.pack(arm.params)
    y0 = np.concatenate([np.asarray(ref.q0), np.zeros(12)])
    n_steps, every = round(t1 / NUMBA_DT), max(1, round(0.01 / NUMBA_DT))
    run = lambda: numba_arm.rk4_many(  # noqa: E731
        plants, nominal, LAM, K, PHI, np.asarray(ref.qf), y0, NUMBA_DT, n_steps, tables, Ts, every
    )
    return timed(run, 3)[1] / NUMBA_SAMPLES


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--accuracy", action="store_true", help="no timing: accuracy and counts")
    p.add_argument("--t1", type=float, default=None)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--n", type=int, default=128, help="sweep samples")
    p.add_argument("--rtols", type=float, nargs="+", help="--accuracy: AdaptiveRKC at these rtol")
    p.add_argument("--json")
    a = p.parse_args(argv)
    if a.accuracy:
        configs = None
        if a.rtols:
            from gdsmc.rkc import AdaptiveRKC

            configs = [(f"{RKC_LABEL} rtol {r:g}", AdaptiveRKC(), r, r * 1e-2) for r in a.rtols]
        recs = accuracy(a.t1 or (0.1 if a.quick else 1.0), configs)
    else:
        t1, repeats, n = (0.1, 1, 2) if a.quick else (a.t1 or T1, a.repeats, a.n)
        recs = single(t1, repeats) + sweep(t1, n)
    for r in recs:
        print(f"{r['name']:22s} {r['gdsmc_s']:.4g} vs {r['baseline']} {r['baseline_s']:.4g}: "
              f"ratio {r['ratio']:.2f}; {r['notes']}")  # fmt: skip
    save(a.json, recs)
    return recs


if __name__ == "__main__":
    main()
