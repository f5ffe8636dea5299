"""The digital loop against the continuous one, side by side in one run: the 10 s default
step test (benchmarks/problem.py: the nominal arm, the trial-and-error SMC) at 1 kHz
(`simulate(..., sample_time=1e-3)`: the law sampled and held, no delay, no hardware) and
in the continuous loop, noise-free and with the paper's 40% input noise; the forward solve
and the forward-mode gradient of the `TrackingCost` in the 12 gains (`Objective.evaluate`,
what `tune` runs).

    python benchmarks/digital.py [--quick] [--repeats 5] [--rate 1000] [--json PATH]

Each record: gdsmc_s = the 1 kHz loop's median, baseline_s = the continuous loop's
(ratio > 1: the sampled loop is faster; the target is a forward ratio ≥ 0.5, "within 2x").
The first call (tracing and compilation) is reported in the notes, with the steps taken.
Default solvers throughout (the continuous loop: Rodas5P, Tsit5 with noise; the sampled
loop: Tsit5 per interval). --quick: a 2 s test, 2 repeats.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import problem
from records import record, save, timed


def _loops(arm, ref, ctrl, t1, rate):
    """{(loop, noise): simulate keywords}."""
    import gdsmc

    noise = gdsmc.relative_noise(arm, ctrl, ref, t1, level=0.4, key=jax.random.key(1))
    out = {}
    for level, d in (("noise-free", None), ("40% noise", noise)):
        out[("continuous", level)] = {"disturbance": d}
        out[("sampled", level)] = {"disturbance": d, "sample_time": 1.0 / rate}
    return out


def _forward(arm, ref, ctrl, t1, kw):
    import gdsmc

    return lambda: gdsmc.simulate(arm, ctrl, ref, t1, throw=False, **kw)


def _gradient(arm, ref, ctrl, t1, kw):
    import gdsmc

    obj = gdsmc.Objective(arm, ctrl, ref, t1, tunable=("lam", "K"), **kw)
    theta, key = obj.params, jax.random.key(0)
    return lambda: obj.evaluate(theta, key)


def _floor(arm, ref, ctrl, t1, rate):
    """() -> q at the samples: the least a sampled loop costs in XLA, hand-written: one
    `lax.scan` over the samples, each the law at t_k (the paper's PD-surface SMC has no
    state) and one RK4 step of the plant under the held F, no error control, no saves off
    the samples, no failure checks. Not a solver gdsmc offers: the floor under one."""
    from gdsmc.dynamics import forward_dynamics
    from gdsmc.linalg import matvec
    from gdsmc.simulate import ClosedLoop

    loop, T, n = ClosedLoop(arm, ctrl, ref), 1.0 / rate, int(round(t1 * rate))
    zero = jnp.zeros_like(ref.q0)

    def rhs(y, F):
        q, qd = y
        return qd, forward_dynamics(arm, q, qd, matvec(arm.input_matrix(q), F))

    def sample(y, k):
        F = loop.law(k * T, (y[0], y[1], zero))[0]
        k1 = rhs(y, F)
        k2 = rhs(jax.tree.map(lambda a, b: a + T / 2 * b, y, k1), F)
        k3 = rhs(jax.tree.map(lambda a, b: a + T / 2 * b, y, k2), F)
        k4 = rhs(jax.tree.map(lambda a, b: a + T * b, y, k3), F)
        y = jax.tree.map(
            lambda a, b, c, d, e: a + T / 6 * (b + 2 * c + 2 * d + e), y, k1, k2, k3, k4
        )
        return y, y[0]

    run = jax.jit(lambda y0: jax.lax.scan(sample, y0, jnp.arange(n))[1])
    return lambda: run((ref.q0, zero))


def main(argv=None):
    jax.config.update("jax_enable_x64", True)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    t1, repeats = (2.0, 2) if a.quick else (problem.T1, a.repeats)
    arm, ref, ctrl = problem.step_test()
    loops = _loops(arm, ref, ctrl, t1, a.rate)
    records = []
    for what, make in (("forward", _forward), ("gradient", _gradient)):
        for level in ("noise-free", "40% noise"):
            times = {}
            for kind in ("continuous", "sampled"):
                first, med, out = timed(make(arm, ref, ctrl, t1, loops[(kind, level)]), repeats)
                steps = int(out.stats["num_steps"]) if what == "forward" else None
                times[kind] = (first, med, steps)
                print(f"{what:8s} {level:10s} {kind:10s} first {first:.2f} s, median {med:.4f} s"
                      + (f", {steps} steps" if steps is not None else ""), flush=True)  # fmt: skip
            (f_s, m_s, n_s), (f_c, m_c, n_c) = times["sampled"], times["continuous"]
            notes = f"t1 {t1:g} s, {repeats} repeats; first call sampled {f_s:.1f} s, "
            notes += f"continuous {f_c:.1f} s"
            if n_s is not None:
                notes += f"; steps sampled {n_s}, continuous {n_c}"
            records.append(
                record(
                    f"digital/{what}/{level}/{a.rate:g} Hz", m_s, "continuous", m_c, repeats, notes
                )  # fmt: skip
            )
    first, med, q = timed(_floor(arm, ref, ctrl, t1, a.rate), repeats)
    import gdsmc

    grid = np.arange(len(q) + 1) / a.rate
    ref_q = gdsmc.simulate(arm, ctrl, ref, t1, ts=grid, **loops[("sampled", "noise-free")]).q
    gap = float(np.max(np.abs(np.asarray(q) - np.asarray(ref_q)[1:])))
    notes = f"a hand-written scan, one RK4 step a sample; first call {first:.1f} s; "
    notes += f"max |q - gdsmc's sampled q| at the samples {gap:.1e}"
    print(f"floor (bare scan, RK4)          median {med:.4f} s; {notes}", flush=True)
    cont = next(
        r["baseline_s"] for r in records if r["name"].startswith("digital/forward/noise-free")
    )
    records.append(
        record(f"digital/floor/noise-free/{a.rate:g} Hz", med, "continuous", cont, repeats, notes)
    )
    for r in records:
        print(f"{r['name']:36s} sampled {r['gdsmc_s']:.4f} s, continuous "
              f"{r['baseline_s']:.4f} s, ratio {r['ratio']:.2f}; {r['notes']}")  # fmt: skip
    save(a.json, records)
    return records


if __name__ == "__main__":
    main()
