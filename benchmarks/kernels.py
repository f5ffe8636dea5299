"""Kernels per right-hand side: how many kernels XLA's CPU backend runs for one evaluation
of the closed loop's vector field (`gdsmc.simulate.ClosedLoop`, what every solver stage
calls).

XLA's CPU runtime has a fixed cost per kernel (a thunk: a fusion, a library call, a
copy), and the 6-DOF arm is a few hundred flops, so the kernel count, not the flops, sets
the floor of a right-hand side's cost (about 2 µs, against numba's 0.48 µs). The count is
read from the compiled program's entry computation (XLA's defaults): every instruction
that runs as a kernel, i.e. all but parameters, constants, tuples, tuple elements and
bitcasts. The problem is the default step test (benchmarks/problem.py) noise-free and
with the paper's 40% input noise (`BandLimitedWhiteNoise`: 5 ms samples held, each drawn
in the right-hand side from its counter-based key, `fold_in(key, k)`).

One attempt to cut the noisy count, measured side by side: the same samples tabulated
once per solve (`Tabulated`: the right-hand side indexes a table instead of hashing the
key), its kernel count and the noisy 10 s solve's median time against the default's.

    python benchmarks/kernels.py [--repeats 5] [--json PATH]
"""

from __future__ import annotations

import argparse
import collections
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import problem
from records import save, timed

FREE = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast"}


def kernels(fn, *args) -> collections.Counter:
    """The kernels of the compiled `fn(*args)`'s entry computation, by opcode."""
    text = jax.jit(fn).lower(*args).compile().as_text()
    entry = text[text.index("\nENTRY") :]
    entry = entry[: entry.index("\n}")]
    ops = re.findall(r"=\s*[^=]*?\s([a-z][a-z0-9\-]*)\(", entry)
    return collections.Counter(op for op in ops if op not in FREE)


class Tabulated(eqx.Module):
    """`noise`'s samples over [0, t1] as a table: d(t) = table[k], k = noise.sample_index(t),
    the same values (each sample drawn once, as `noise` draws it)."""

    table: jax.Array
    noise: eqx.Module

    def __init__(self, noise, t1):
        Ts = noise.sample_time
        k = jnp.arange(int(np.ceil(t1 / Ts)) + 1)
        self.table = jax.vmap(noise)((k + 0.5) * Ts)
        self.noise = noise

    def __call__(self, t):
        k = jnp.clip(self.noise.sample_index(t), 0, self.table.shape[0] - 1)
        return self.table[k]

    def jump_ts(self, t1):
        return self.noise.jump_ts(t1)


def loops():
    """{name: (ClosedLoop, y0)}: the step test's loop, noise-free and noisy."""
    import gdsmc
    from gdsmc.simulate import ClosedLoop, _pack

    arm, ref, ctrl = problem.step_test()
    noise = gdsmc.relative_noise(arm, ctrl, ref, problem.T1, level=0.4, key=jax.random.key(1))
    q0 = ref.q0
    y0 = _pack(q0, jnp.zeros_like(q0), jnp.zeros_like(q0), ctrl.init_state(q0.shape[0]))
    return {
        "noise-free": (ClosedLoop(arm, ctrl, ref), y0),
        "40% noise": (ClosedLoop(arm, ctrl, ref, disturbance=noise), y0),
        "40% noise, tabulated": (
            ClosedLoop(arm, ctrl, ref, disturbance=Tabulated(noise, problem.T1)),
            y0,
        ),
    }


def solve_times(cases, repeats) -> dict:
    """{name: (median s, steps, max |q - the default noise's q|)}: the noisy 10 s solve
    (default solver, Tsit5) with each noise, alternating within each repeat."""
    import gdsmc

    arm, ref, ctrl = problem.step_test()
    runs = {name: cases[name][0].disturbance for name in ("40% noise", "40% noise, tabulated")}

    def solve(d):
        return jax.block_until_ready(gdsmc.simulate(arm, ctrl, ref, problem.T1, disturbance=d))

    first = {name: solve(d) for name, d in runs.items()}  # compiles
    times = {name: [] for name in runs}
    for _ in range(repeats):
        for name, d in runs.items():
            times[name].append(timed(lambda d=d: solve(d), 1)[1])
    q0 = np.asarray(first["40% noise"].q)
    return {
        name: (float(np.median(times[name])), int(first[name].stats["num_steps"]),
               float(np.max(np.abs(np.asarray(first[name].q) - q0))))
        for name in runs
    }  # fmt: skip


def main(argv=None):
    jax.config.update("jax_enable_x64", True)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    out, cases = {}, loops()
    for name, (loop, y0) in cases.items():
        count = kernels(lambda t, y, loop=loop: loop.vector_field(t, y, None), jnp.asarray(0.5), y0)
        out[name] = {"kernels": dict(count)}
        top = ", ".join(f"{op} {k}" for op, k in count.most_common())
        print(f"{name:22s}: {sum(count.values())} kernels per right-hand side ({top})")
    for name, (med, steps, gap) in solve_times(cases, a.repeats).items():
        out[name].update(median_s=med, steps=steps, max_q_diff=gap)
        print(f"{name:22s}: 10 s noisy solve median {med:.3f} s ({a.repeats} repeats), "
              f"{steps} steps, max |q - default noise's q| {gap:.1e}")  # fmt: skip
    save(a.json, out)


if __name__ == "__main__":
    main()
