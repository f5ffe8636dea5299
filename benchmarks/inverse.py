"""W⁻¹ without a batched LAPACK call: `gdsmc.linalg.inv` (LAPACK for one matrix, the
pure-XLA Gauss-Jordan loop under vmap) against `jnp.linalg.inv` (jaxlib's batched LU under
vmap), for one solve and for a noise-free (Rodas5P) sweep, in one process, interleaved.

    python benchmarks/inverse.py [--n 256] [--t1 1.0] [--rounds 3] [--json out.json]

The baseline is `Rodas5P` traced with rosenbrock's inverse replaced by `jnp.linalg.inv`
(one chunk at a time: side by side it deadlocks); gdsmc's is `gdsmc.linalg.inv` with 1 and
2 chunks side by side. Also an 18 x 18 inverse's cost inside a loop, single and batched.
"""

from __future__ import annotations

import argparse
import contextlib
import time

import numpy as np
from problem import T1, step_test
from records import record, save


def _median_time(fn, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def _inverse_in_a_loop(inverse, batch, reps=500):
    """Seconds per inverse of an 18 x 18 W = I + 0.3 N(0, 1) inside a fori_loop."""
    import jax
    import jax.numpy as jnp

    W = np.eye(18) + 0.3 * np.random.default_rng(0).standard_normal((max(batch, 1), 18, 18))

    def run(A):
        body = lambda i, acc: acc + inverse(A + 1e-9 * acc)  # noqa: E731
        return jax.lax.fori_loop(0, reps, body, jnp.zeros_like(A))

    fn = jax.jit(jax.vmap(run)) if batch else jax.jit(run)
    x = jnp.asarray(W if batch else W[0])
    fn(x).block_until_ready()
    return _median_time(lambda: fn(x).block_until_ready(), 5) / reps


class _Patched:
    """rosenbrock's inverse replaced by `jnp.linalg.inv` while tracing (the baseline)."""

    def __enter__(self):
        import jax.numpy as jnp

        from gdsmc import rosenbrock

        self.saved, rosenbrock.inv = rosenbrock.inv, jnp.linalg.inv

    def __exit__(self, *exc):
        from gdsmc import rosenbrock

        rosenbrock.inv = self.saved


def run(n: int, t1: float, rounds: int) -> list[dict]:
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import gdsmc
    from gdsmc import linalg

    class LapackRodas5P(gdsmc.Rodas5P):  # its own trace: traced with the patched inverse
        pass

    arm, ref, ctrl = step_test()
    kw = dict(n=n, key=jax.random.key(2), uncertainty=0.2, chunk=128)
    configs = {  # name -> (solver, workers, patched)
        "lapack": (LapackRodas5P(), 1, True),
        "xla-1": (gdsmc.Rodas5P(), 1, False),
        "xla-2": (gdsmc.Rodas5P(), 2, False),
    }

    def call(name, what):
        solver, workers, patched = configs[name]
        with _Patched() if patched else contextlib.nullcontext():
            if what == "solve":
                return gdsmc.simulate(arm, ctrl, ref, T1, solver=solver).q.block_until_ready()
            return gdsmc.sweep(arm, ctrl, ref, t1, solver=solver, workers=workers, **kw)

    first = {name: call(name, "sweep") for name in configs}  # compile
    for name in ("lapack", "xla-1"):
        call(name, "solve")
    times = {(name, what): [] for name in configs for what in ("sweep", "solve")}
    for _ in range(rounds):  # interleaved, so that the machine's load hits all alike
        for name in configs:
            for what in ("sweep", "solve") if name != "xla-2" else ("sweep",):
                times[name, what].append(_median_time(lambda n=name, w=what: call(n, w), 1))
    med = {key: float(np.median(v)) for key, v in times.items() if v}
    base = first["lapack"].metrics
    diff = max(
        float(np.nanmax(np.abs(first["xla-2"].metrics[k] - base[k]) / np.abs(base[k])))
        for k in ("rms_error", "cost", "overshoot_pct")
    )
    notes = (
        f"{n} noise-free {t1:g} s samples (uncertainty 0.2), chunk 128, median of {rounds} "
        f"interleaved; rms_error, cost, overshoot max rel diff {diff:.1e}; failed "
        f"{first['lapack'].n_failed}, {first['xla-2'].n_failed}"
    )
    single = _inverse_in_a_loop(jnp.linalg.inv, 0), _inverse_in_a_loop(linalg.inv, 0)
    batched = _inverse_in_a_loop(jnp.linalg.inv, 128), _inverse_in_a_loop(linalg.inv, 128)
    return [
        record(
            "inverse",
            single[1],
            "jnp.linalg.inv",
            single[0],
            1,
            "one 18x18 inverse in a loop (both LAPACK)",
        ),
        record(
            "inverse",
            batched[1],
            "jnp.linalg.inv",
            batched[0],
            128,
            "128 18x18 inverses in a loop, per matrix: Gauss-Jordan vs batched LU",
        ),
        *(
            record(
                "inverse",
                med[name, what] / per,
                "jnp.linalg.inv",
                med["lapack", what] / per,
                per,
                note,
            )
            for name, what, per, note in (
                ("xla-1", "solve", 1, "10 s step test, one Rodas5P solve (both LAPACK)"),
                ("xla-1", "sweep", n, "sweep per sample, 1 worker each; " + notes),
                (
                    "xla-2",
                    "sweep",
                    n,
                    "sweep per sample, 2 workers (batched LU: 1, it deadlocks); " + notes,
                ),
            )
        ),
    ]


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=256)
    p.add_argument("--t1", type=float, default=1.0)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--json")
    args = p.parse_args(argv)
    recs = run(args.n, args.t1, args.rounds)
    for r in recs:
        print(
            f"{r['baseline']} {r['baseline_s']:.3e} s, gdsmc {r['gdsmc_s']:.3e} s, "
            f"ratio {r['ratio']:.2f}, n={r['n']}: {r['notes']}"
        )
    save(args.json, recs)
    return recs


if __name__ == "__main__":
    main()
