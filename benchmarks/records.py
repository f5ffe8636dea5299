"""The record format of every benchmark (run.py, compile_times.py, sweep_scaling.py), and
the one `timed` they share (here, not in run.py, whose import needs numba)."""

import statistics
import time


def record(name, gdsmc_s, baseline, baseline_s, n=1, notes=""):
    """One comparison: ratio = baseline_s / gdsmc_s (> 1: gdsmc is faster)."""
    return {
        "name": name,
        "gdsmc_s": gdsmc_s,
        "baseline": baseline,
        "baseline_s": baseline_s,
        "ratio": baseline_s / gdsmc_s,
        "n": n,
        "notes": notes,
    }


def save(path, records):
    """Write `records` as JSON to `path` (nothing if `path` is None), atomically
    (`gdsmc.checkpoint.write_atomic`): an interrupted run leaves the old file whole."""
    import json

    from gdsmc.checkpoint import write_atomic

    if path:
        write_atomic(path, json.dumps(records, indent=1).encode())


def timed(fn, repeats):
    """(compile-or-first-call seconds, median of `repeats` further calls, last result)."""
    import jax

    t = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return first, statistics.median(times), out
