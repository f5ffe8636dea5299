"""Monte-Carlo robustness sweeps: many noise seeds and perturbed plants, vmapped and sharded.

Sample i is `Conditions.draw(plant, key, i)` (`gdsmc.conditions`, the one place a
condition is drawn; robust tuning draws there too): its perturbed plant and its noise key
come from `fold_in(key, i)` alone, so the
numbers depend on (key, i) only: not on the chunk size, the device count or the process
count (beyond rounding: XLA rounds fused multiply-adds differently for different batch
shapes, ~1e-14 relative, which can grow to the solver tolerance where it flips an
adaptive step; tests/test_sweep.py). Samples run in fixed-size chunks (one compilation),
each chunk's batch axis sharded across all visible devices over a 1-D `jax.sharding.Mesh`
on the sample axis; only per-sample metrics are kept, never trajectories, so memory is
bounded by the chunk.

Multi-host: call `jax.distributed.initialize()` (or pass `distributed=True`) in every
process before the sweep; the mesh then spans every process's devices, each process
computes the chunks' shards on its own devices, and the metrics are all-gathered so every
process returns the whole `SweepResult`. Launch one process per host with the usual
`JAX_COORDINATOR_ADDRESS`, `JAX_NUM_PROCESSES`, `JAX_PROCESS_ID` environment (or your
cluster's auto-detection, e.g. SLURM).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from jaxtyping import PRNGKeyArray

from . import metrics as metrics_lib
from .conditions import Conditions, as_conditions, check_noise_or_measurement
from .controllers import AbstractController
from .cost import TrackingCost
from .dynamics import Plant
from .parallel import check_workers, default_workers, thread_map
from .references import AbstractReference
from .simulate import check_closed_loop

DEFAULT_METRICS = metrics_lib.HEADLINE_KEYS
DEFAULT_CHUNK = 128
DEFAULT_COST = TrackingCost()


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """Per-sample metrics of a sweep.

    - `metrics`: dict of (n,) arrays (`cost` and the `summary` keys asked for); NaN where a
      sample failed, and where an ok sample never reached a metric of
      `gdsmc.metrics.UNREACHED_KEYS` (never settled).
    - `ok`: (n,) bool, the sample's solve succeeded and every value is finite (or not
      reached, for those metrics).
    - `keys`: (n,) the per-sample PRNG keys (`fold_in(key, i)`).
    """

    metrics: dict[str, np.ndarray]
    ok: np.ndarray
    keys: jax.Array

    @property
    def n_failed(self) -> int:
        return int(np.sum(~self.ok))

    def summary(self) -> dict:
        """Per metric: mean, std, p5, p50, p95 over the ok samples (failed samples are
        excluded, never averaged in as NaN), `count` (the ok samples) and `reached` (the
        fraction of them with a value), with the counts of ok and failed samples.

        A metric an ok sample never reaches (NaN: `settling_time` of a run that has not
        settled by t1, `reaching_time`; `gdsmc.metrics.UNREACHED_KEYS`) counts as +inf,
        later than t1: it ranks above every reached value in the percentiles, the mean is
        then inf and the std NaN. So 2 settled samples of 10 give p50 = inf and reached =
        0.2, not the statistics of the 2. No ok sample: every statistic NaN, reached NaN.
        """
        out = {}
        for name, values in self.metrics.items():
            v = np.asarray(values, dtype=float)[self.ok]
            out[name] = _statistics(np.where(np.isfinite(v), v, np.inf))
        out["n_ok"] = int(self.ok.sum())
        out["n_failed"] = self.n_failed
        return out


def _statistics(v: np.ndarray) -> dict:
    """`SweepResult.summary`'s statistics of one metric's ok values, +inf where not
    reached."""
    names = ("mean", "std", "p5", "p50", "p95")
    if v.size == 0:
        return {**dict.fromkeys(names, float("nan")), "count": 0, "reached": float("nan")}
    finite = np.isfinite(v)
    moments = (v.mean(), v.std()) if finite.all() else (np.inf, np.nan)
    values = (*moments, *(_percentile(v, p) for p in (5, 50, 95)))
    stats = {k: float(x) for k, x in zip(names, values, strict=True)}
    return {**stats, "count": int(v.size), "reached": float(finite.mean())}


def _percentile(v: np.ndarray, p: float) -> float:
    """numpy's (linear) p-th percentile of `v`, where +inf ranks above every finite value
    (numpy's own interpolation next to an inf gives NaN: inf - inf, 0 × inf)."""
    if np.isfinite(v).all():
        return float(np.percentile(v, p))
    s = np.sort(v)
    x = p / 100 * (s.size - 1)
    lo, hi = int(np.floor(x)), int(np.ceil(x))
    if np.isinf(s[hi]):
        return float("inf")
    return float(s[lo] + (s[hi] - s[lo]) * (x - lo))


class _Sampler(eqx.Module):
    """Everything one sample needs; `__call__(index)` returns its metrics and ok flag."""

    plant: Plant
    controller: AbstractController
    reference: AbstractReference
    model: Plant | None
    conditions: Conditions
    key: PRNGKeyArray
    cost: Callable
    simulate_kwargs: dict
    t1: float = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)

    def __call__(self, index):
        traj = self.conditions.run(
            self.plant,
            self.controller,
            self.reference,
            self.t1,
            self.key,
            index,
            model=self.model,
            **self.simulate_kwargs,
        )
        m = metrics_lib.summary(traj, self.reference)
        out = {name: m[name] for name in self.names}
        out["cost"] = self.cost(traj, self.reference)
        # a metric not reached (NaN) on a good run is a value, not a failure
        unreached = metrics_lib.UNREACHED_KEYS
        ok = traj.ok & jnp.all(
            jnp.stack([jnp.isfinite(v) | (name in unreached) for name, v in out.items()])
        )
        return {name: jnp.where(ok, v, jnp.nan) for name, v in out.items()}, ok


@eqx.filter_jit
def _run_chunk(sampler: _Sampler, indices, mesh: Mesh):
    """The samples `indices`, vmapped, their batch axis sharded across the mesh's devices.

    GSPMD partitioning of the jitted vmap rather than `shard_map`: lineax (inside the
    implicit solvers' Newton steps) rejects shard_map's per-device array types.
    """
    sharding = NamedSharding(mesh, P("samples"))
    indices = jax.lax.with_sharding_constraint(indices, sharding)
    values, ok = jax.vmap(sampler)(indices)
    return jax.lax.with_sharding_constraint((values, ok), sharding)


def _compiled_chunk(sampler: _Sampler, indices, mesh: Mesh):
    """`_run_chunk` compiled for this sampler, once, in the calling thread before the
    workers start (they would each compile it; through the jitted function a sweep's
    first chunks were seen to run one at a time). A later sweep of the same structure
    (other gains, another noise seed) reuses the program through JAX's own caches of
    traces, lowerings and compilations (`tests/test_sweep.py`)."""
    return _run_chunk.lower(sampler, indices, mesh).compile()


def sweep(
    plant: Plant,
    controller: AbstractController,
    reference: AbstractReference,
    t1: float,
    *,
    n: int,
    key: PRNGKeyArray,
    conditions: Conditions | None = None,
    uncertainty: float = 0.0,
    noise_level: float | None = None,
    noise_sample_time: float | None = None,
    model: Plant | None = None,
    chunk: int | None = None,
    metrics: tuple[str, ...] | None = None,
    cost: Callable = DEFAULT_COST,
    devices: list | None = None,
    workers: int | None = None,
    distributed: bool = False,
    progress: bool | Callable[[int, int], None] = False,
    **simulate_kwargs,
) -> SweepResult:
    """Monte-Carlo robustness of `controller`: `n` closed-loop runs, each on its own
    perturbed arm and noise realisation.

    **Arguments:**

    - `plant`, `controller`, `reference`, `t1`: the closed loop (extra keywords go to
      `simulate`).
    - `n`: number of samples; `key`: the sweep's PRNG key.
    - `conditions`: a `gdsmc.Conditions`, what varies between samples: sample i is
      `conditions.draw(plant, key, i)` (its plant, the controller's model, its noise). The
      shorthands `uncertainty` (the plant's `perturbed(key, rel)`: for a `ContinuumArm`,
      m, I, k, c scaled by U[1-rel, 1+rel]), `noise_level` (band-limited input noise with
      std = level × RMS of u in the nominal undisturbed loop, `relative_noise`) and
      `noise_sample_time` (default 0.005 s) build one. With a perturbed plant the
      controller's model is the nominal `plant` (the paper's partly uncertain arm) unless
      `model` is given. `Conditions(measurement_std=...)` gives each sample its own
      measurement noise; a `measurement=` among the extra keywords is one realisation that
      every sample shares.
    - `chunk`: samples per compiled batch (default 128, or fewer so that every worker
      gets one; rounded up to a multiple of the device count): memory is O(chunk), not
      O(n). A later sweep of the same structure (another controller of the same laws
      and shapes, another key, another noise level or uncertainty, the same chunk)
      reuses the compiled chunk program through JAX's own caches rather than compiling
      it again: the levels are array leaves of `Conditions`; only noise or none, and a
      perturbed plant or not, select the program.
    - `metrics`: the `gdsmc.metrics.summary` keys kept (default rms_error, overshoot_pct,
      settling_time, control_rms, chattering, iae, control_peak); `cost` is always kept.
    - `devices`: the devices to shard over (default all of `jax.devices()`).
    - `workers`: how many chunks are computed at once, each from its own host thread.
      Default: on CPU devices, the cores this process may run on divided by the device
      count (at least 1); on accelerators, and with several processes, 1. XLA's CPU
      runtime spreads the small kernels of one chunk across its threads at a loss; whole
      chunks side by side keep every core busy instead (`gdsmc.parallel`). Memory is
      `workers` chunks'.
    - `distributed`: call `jax.distributed.initialize()` first (multi-host).
    - `progress`: True for a tqdm bar per chunk, or a callable `(done, n)`.
    - extra keywords go to `simulate` (`solver`, `rtol`, `ts`, ...): the default solver is
      adaptive; `solver=FixedStep(dt, hold=False)` is ~2x faster here but only right for
      dt·|λ| < 2.78 over the loop's eigenvalues (0.1 ms with the experiments' gains, not
      1 ms: see `FixedStep`), and its default `ts` is every step (pass the grid you want
      the metrics on).

    **Returns:** a `SweepResult`.
    """
    if int(n) < 1:
        raise ValueError(f"sweep: n must be >= 1, got {n}")
    conditions = as_conditions("sweep", conditions, uncertainty, noise_level, noise_sample_time)
    check_closed_loop("sweep", plant, controller, reference, t1, model=model, **simulate_kwargs)
    conditions.check(plant, reference.q0)
    measurement = simulate_kwargs.get("measurement")
    check_noise_or_measurement("sweep", conditions.measurement_std, measurement)
    if chunk is not None and int(chunk) < 1:
        raise ValueError(f"sweep: chunk must be >= 1, got {chunk}")
    if workers is not None:
        workers = check_workers("sweep", workers)
    names = tuple(DEFAULT_METRICS if metrics is None else metrics)
    for name in names:
        if name not in metrics_lib.SUMMARY_KEYS or name == "rms_error_joint":
            raise ValueError(
                f"sweep: unknown metric {name!r}; choose from "
                f"{[k for k in metrics_lib.SUMMARY_KEYS if k != 'rms_error_joint']}"
            )
    if distributed:
        jax.distributed.initialize()
    devices = jax.devices() if devices is None else list(devices)
    mesh = Mesh(np.asarray(devices), ("samples",))
    n, ndev = int(n), len(devices)
    # Several processes run each chunk's program together (and all-gather its metrics):
    # their chunks must go in the same order, one at a time.
    workers = default_workers(devices) if workers is None else workers
    workers = 1 if jax.process_count() > 1 else workers
    # by default, small sweeps are split so that every worker has a chunk
    chunk = min(DEFAULT_CHUNK, -(-n // workers)) if chunk is None else int(chunk)
    chunk = min(chunk, -(-n // ndev) * ndev)
    chunk = -(-chunk // ndev) * ndev
    conditions = conditions.calibrated(
        plant, controller, reference, t1, model=model, **simulate_kwargs
    )
    sampler = _Sampler(
        plant, controller, reference, model, conditions, key, cost, simulate_kwargs,
        float(t1), names,
    )  # fmt: skip
    report = _progress(progress, n)
    sharding = NamedSharding(mesh, P("samples"))

    def indices(start):  # the last chunk is padded
        return jax.device_put(np.arange(start, start + chunk, dtype=np.int32), sharding)

    def run(start):
        values, ok = compiled(sampler, indices(start), mesh)
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            values, ok = multihost_utils.process_allgather((values, ok), tiled=True)
        keep = min(chunk, n - start)
        return {k: np.asarray(v)[:keep] for k, v in values.items()}, np.asarray(ok)[:keep]

    report(0, "compiling the closed loop (first call)...")
    compiled = _compiled_chunk(sampler, indices(0), mesh)
    report(0, "")
    parts, oks = [], []
    for values, ok in thread_map(run, range(0, n, chunk), workers):
        parts.append(values)
        oks.append(ok)
        report(sum(map(len, oks)))
    result = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n))
    return SweepResult(metrics=result, ok=np.concatenate(oks), keys=keys)


def _progress(progress, n):
    """`report(done, note=None)`: a user's callable gets `(done, n)` after each chunk; a
    tqdm bar also shows `note` (what the wait before the first chunk is)."""
    if callable(progress):
        return lambda done, note=None: None if note is not None else progress(done, n)
    if not progress:
        return lambda done, note=None: None
    from tqdm.auto import tqdm

    bar = tqdm(total=n, desc="sweep", unit="sample")

    def report(done, note=None):
        if note is not None:
            bar.set_postfix_str(note, refresh=True)
            return
        bar.update(done - bar.n)
        if done >= n:
            bar.close()

    return report
