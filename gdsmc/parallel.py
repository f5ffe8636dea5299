"""Whole programs side by side on a CPU's cores, from host threads.

XLA's CPU runtime spreads the kernels of one program across its thread pool. For programs
the size of gdsmc's (a 6-DOF model, batches of tens), that costs more in hand-offs than it
gains: on a 2-core machine a 64-sample sweep chunk ran 2x slower on both cores than on
one (`taskset -c 0`), and a 12-tangent forward-mode gradient 1.4x slower. Independent
programs dispatched side by side from host threads each keep a core busy with whole
kernels instead: two sweep chunks at once ran 3.7x faster than one after the other, two
6-tangent halves of a gradient 2x faster than the 12 tangents in one program
(`benchmarks/`). `sweep` splits its samples this way, `tune` its gradient's tangents or
finite-difference points.

Programs side by side share XLA's CPU thread pool. A kernel that hands work to that pool
and waits for it from inside a pool thread can deadlock two such programs: jaxlib's
batched LAPACK calls did (two noise-free sweep chunks, each with the batched LU of
`vmap(jnp.linalg.inv)`). gdsmc makes no batched LAPACK call (`linalg.inv`);
`tests/test_parallel.py` runs two such chunks side by side under a timeout.
"""

from __future__ import annotations

import concurrent.futures
import os
from collections.abc import Callable, Iterable, Iterator

import jax


def default_workers(devices=None) -> int:
    """How many programs to run side by side by default: on CPU devices, the cores this
    process may run on (`os.sched_getaffinity`: what `taskset` or a cluster's cgroup
    leaves it) divided by the device count, at least 1; on accelerators 1."""
    devices = jax.devices() if devices is None else list(devices)
    if any(d.platform != "cpu" for d in devices):
        return 1
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, (cores or 1) // len(devices))


def check_workers(where: str, workers) -> int:
    """`workers` as an int >= 1, or a ValueError naming `where`."""
    if isinstance(workers, bool) or int(workers) != workers or int(workers) < 1:
        raise ValueError(f"{where}: workers must be an integer >= 1, got {workers!r}")
    return int(workers)


def thread_map(fn: Callable, items: Iterable, workers: int) -> Iterator:
    """fn(item) for each item, in order, up to `workers` at a time on host threads (JAX
    releases the GIL while a program runs). One worker: a plain loop."""
    items = list(items)
    if workers <= 1 or len(items) <= 1:
        yield from map(fn, items)
        return
    with concurrent.futures.ThreadPoolExecutor(min(workers, len(items))) as pool:
        yield from pool.map(fn, items)
