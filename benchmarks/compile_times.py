"""First-call compile time of simulate, of the gradient and of the sweep, cold and warm.

    python benchmarks/compile_times.py [--quick] [--json PATH]
    python benchmarks/compile_times.py --worker {simulate,gradient,sweep} --cache DIR

Each measurement is a fresh Python process (a worker), so nothing is left over in JAX's
in-memory caches: per WHAT, one empty temporary cache directory, a first worker (cold:
everything traced, lowered and compiled by XLA, then written to the cache) and a second
worker on the same directory (warm: XLA's compile replaced by a cache read; JAX's tracing
and lowering are redone, the persistent cache does not hold them). The cache is set up as
`experiments/common.py::enable_compilation_cache` does it (EQX_ON_ERROR=nan before
equinox is imported, as JAX refuses to cache programs with host callbacks), but with
`jax_persistent_cache_min_compile_time_secs = 0` so that every program is cached.

The worker times the first call (wall, `jax.block_until_ready`) and a second call (the
run alone), and splits the first call with JAX's own monitoring events:
trace (`jaxpr_trace_duration`: Python through diffrax to a jaxpr), lower
(`jaxpr_to_mlir_module_duration`: jaxpr to StableHLO), backend
(`backend_compile_duration`: XLA's compile, or on a cache hit the cache key's hash, the
read and the deserialisation, `cache_retrieval_time_sec` of it); other = first - second -
(trace + lower + backend): equinox's argument filtering, eager ops, dispatch. Each is
given as wall seconds and, in brackets, process CPU seconds: pinned to one core that
others share, the wall is inflated by the sharing, the CPU time is what an idle core
would show.

Where the time goes (2 cores x86_64, jax 0.10.2, diffrax 0.7.2; wall seconds, both
cores), with the default Rodas5P and the closed-form model: simulate cold 3.3 = trace
0.8 + XLA 2.4, warm 1.0 = trace 0.8 + cache read 0.13; gradient (forward mode, 12 gains)
cold 9.1 = trace 2.1 + XLA 6.7, warm 2.8 = trace 2.1 + cache read 0.4 (most of the
gradient's tracing is `vmap`'s batching rule for the forward-mode while loop, which
re-batches the loop body until its batched carries settle). With autodiff of the
kinematics in the model (one core): simulate cold 5.0, gradient cold 15.1, warm 3.0.
Before Rodas5P, with Kvaerno3: simulate cold 8.0, warm 3.8;
gradient cold 14.9, warm 6.6 (wall, both cores), most of the warm time JAX and equinox
re-transforming the right-hand side's jaxpr inside diffrax and lineax (Kvaerno3's
Jacobian: jax.linearize per implicit stage, in each while-loop body, under
filter_eval_shape and closure conversion). What cut it:
- a nested `eqx.filter_jit` around `ClosedLoop.__call__` (JAX traces the right-hand side
  once and reuses its jaxpr): Kvaerno3's tracing 7.6 -> 3.1 s (simulate), 11.2 -> 5.5 s
  (gradient);
- the Rosenbrock solver, with no Newton loop and its stages in a `lax.scan` (the right-hand
  side compiled once, not once per stage): simulate cold 7.6 -> 4.9 s, gradient 24 ->
  14.5 s against the same solver unrolled.
What cut the warm first call: `gdsmc.programs` (`--programs` in a worker, the
`compile_kept` records), which keeps the traced programs of `simulate` and of the
objective's gradient as `jax.export` artifacts; a later process deserialises them
instead of tracing. (An earlier attempt exported `_solve` alone: the forward-mode
gradient, a `jax.jacfwd` around it, was then still traced, as an exported function
carries only reverse-mode derivatives. Exporting the whole gradient program avoids
that.) XLA
flags: `--xla_backend_optimization_level=0` saves 1.8 s of compile and doubles the run;
`--xla_llvm_disable_expensive_passes` saves nothing. `jax_persistent_cache_enable_xla_
caches` only names XLA:GPU autotuning caches.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

from problem import T1, step_test, tune_gradient
from records import record

WHATS = ("simulate", "gradient", "sweep")
SWEEP_T1 = 10.0  # the noisy runs cost ~2 s each here; n = 4 in one chunk
TARGET_COLD_S, TARGET_WARM_S = 10.0, 2.0  # simulate + gradient, first calls

EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "backend",
    "/jax/compilation_cache/cache_retrieval_time_sec": "retrieval",
}


class CompileClock:
    """The seconds JAX spends lowering and XLA-compiling programs inside a `with` block,
    from its own monitoring events. Tracing is not counted: a nested jit's trace is
    recorded inside its caller's, so summing them would count it twice."""

    _listening: bool = False
    _open: list = []

    def __enter__(self):
        if not CompileClock._listening:
            import jax.monitoring

            jax.monitoring.register_event_duration_secs_listener(CompileClock._duration)
            CompileClock._listening = True
        self.seconds = 0.0
        CompileClock._open.append(self)
        return self

    def __exit__(self, *exc):
        CompileClock._open.remove(self)

    @staticmethod
    def _duration(event, secs, **kw):
        if EVENTS.get(event) in ("lower", "backend"):
            for clock in CompileClock._open:
                clock.seconds += secs


# --- worker: one fresh process, one WHAT --------------------------------------------------


class _Events:
    """Sums of JAX's compile-phase durations (and cache hits/misses), per phase label."""

    def __init__(self):
        self.phase = "setup"
        self.sums: dict = {}
        self.programs: dict = {}  # backend seconds per program name, in the phase
        self.cpu_start: dict = {}  # process CPU time at each open span, per event

    def start(self, event, value, **kw):
        # JAX records a span's start as a scalar event, then its duration on exit
        if event in EVENTS:
            self.cpu_start.setdefault(event, []).append(time.process_time())

    def duration(self, event, secs, **kw):
        key = EVENTS.get(event)
        if key is None:
            return
        d = self.sums.setdefault(self.phase, {})
        d[key] = d.get(key, 0.0) + secs
        d["n_" + key] = d.get("n_" + key, 0) + 1
        starts = self.cpu_start.get(event)
        if starts:
            d[key + "_cpu"] = d.get(key + "_cpu", 0.0) + time.process_time() - starts.pop()
        if key == "backend":
            progs = self.programs.setdefault(self.phase, {})
            name = str(kw.get("fun_name", "?"))
            progs[name] = progs.get(name, 0.0) + secs

    def event(self, event, **kw):
        if event.endswith("/cache_hits") or event.endswith("/cache_misses"):
            d = self.sums.setdefault(self.phase, {})
            k = event.rsplit("/", 1)[1]
            d[k] = d.get(k, 0) + 1


def _cache_files(cache):
    return sum(1 for p in pathlib.Path(cache).rglob("*") if p.is_file())


def worker(what: str, cache: str, sweep_t1: float = SWEEP_T1, programs_kept: bool = False) -> dict:
    t_start = time.perf_counter()
    # as experiments/common.py::enable_compilation_cache: before equinox is imported
    os.environ.setdefault("EQX_ON_ERROR", "nan")
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    import jax.monitoring

    import gdsmc

    if programs_kept:
        gdsmc.programs.enable_program_cache(os.path.join(cache, "programs"))
    import_s = time.perf_counter() - t_start
    ev = _Events()
    jax.monitoring.register_event_duration_secs_listener(ev.duration)
    jax.monitoring.register_event_listener(ev.event)
    jax.monitoring.register_scalar_listener(ev.start)
    files_before = _cache_files(cache)

    t = time.perf_counter()
    arm, ref, ctrl = step_test()
    if what == "simulate":

        def call():
            return gdsmc.simulate(arm, ctrl, ref, T1).q

    elif what == "gradient":
        call = tune_gradient(arm, ref, ctrl, T1)

    elif what == "sweep":

        def call():
            res = gdsmc.sweep(
                arm,
                ctrl,
                ref,
                sweep_t1,
                n=4,
                key=jax.random.key(2),
                uncertainty=0.2,
                noise_level=0.4,
                chunk=4,
            )
            return res.metrics

    else:
        raise ValueError(f"unknown WHAT {what!r}; choose from {WHATS}")
    jax.block_until_ready(ctrl.K)
    build_s = time.perf_counter() - t

    out = {"what": what, "import_s": import_s, "build_s": build_s}
    for phase in ("first", "second"):
        ev.phase = phase
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(call())
        out[phase + "_s"] = time.perf_counter() - t
        out[phase + "_cpu_s"] = time.process_time() - c
    for phase in ("setup", "first", "second"):
        out[phase] = ev.sums.get(phase, {})
    progs = sorted(ev.programs.get("first", {}).items(), key=lambda kv: -kv[1])
    out["top_programs"] = [[name, secs] for name, secs in progs[:3]]
    f = out["first"]
    out["other_s"] = (
        out["first_s"] - out["second_s"] - sum(f.get(k, 0.0) for k in ("trace", "lower", "backend"))
    )
    out["other_cpu_s"] = (
        out["first_cpu_s"]
        - out["second_cpu_s"]
        - sum(f.get(k + "_cpu", 0.0) for k in ("trace", "lower", "backend"))
    )
    out["cache_files_before"] = files_before
    out["cache_files_after"] = _cache_files(cache)
    out["eqx_on_error"] = os.environ.get("EQX_ON_ERROR")
    out["sweep_t1"] = sweep_t1 if what == "sweep" else None
    out["jax"] = jax.__version__
    out["total_s"] = time.perf_counter() - t_start
    return out


# --- driver: cold then warm, per WHAT -------------------------------------------------------


def run_worker(
    what: str, cache: str, sweep_t1: float = SWEEP_T1, timeout=1800, env=None, programs_kept=False
) -> dict:
    """One worker in a fresh process (it inherits the caller's CPU affinity, and its
    environment unless `env` is given); `programs_kept`: with `gdsmc.programs` on too."""
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", what, "--cache", cache]
    cmd += ["--sweep-t1", str(sweep_t1)] + (["--programs"] if programs_kept else [])
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"worker {what} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _breakdown(w: dict) -> str:
    """Wall seconds, CPU seconds in brackets (the process is single-core pinned by its
    caller, so CPU time is what the wall would be on an idle core)."""
    f = w["first"]
    hits, misses = f.get("cache_hits", 0), f.get("cache_misses", 0)

    def part(k):
        return f"{f.get(k, 0.0):.2f} [{f.get(k + '_cpu', 0.0):.2f}]"

    return (
        f"first {w['first_s']:.2f} [{w['first_cpu_s']:.2f}] s = trace {part('trace')} "
        f"({f.get('n_trace', 0)} jaxprs) + lower {part('lower')} + backend "
        f"{part('backend')} ({f.get('n_backend', 0)} programs, {hits} cache hits, "
        f"{misses} misses, read {f.get('retrieval', 0):.2f}) + run {w['second_s']:.2f} "
        f"[{w['second_cpu_s']:.2f}] + other {w['other_s']:.2f} "
        f"[{w['other_cpu_s']:.2f}]"
    )


def compile_records(quick: bool = False) -> list[dict]:
    """The `compile` records: per WHAT (simulate, gradient, sweep) one fresh temporary cache
    directory, a cold worker then a warm one; baseline_s = cold first call, gdsmc_s = warm
    first call (ratio = cold / warm), the breakdown in the notes; a last record sums
    simulate + gradient against the targets (< 10 s cold, < 2 s warm). Twice, in turn per
    WHAT: `compile` with JAX's persistent cache alone, `compile_kept` with gdsmc's program
    cache on too (`gdsmc.programs`, as the shipped experiments run).

    `quick`: simulate and the gradient only (the targets' pair).
    """
    records, runs = [], {}
    for what in WHATS[:2] if quick else WHATS:
        for kept in (False, True):
            with tempfile.TemporaryDirectory(prefix=f"gdsmc-compile-{what}-") as cache:
                cold = run_worker(what, cache, SWEEP_T1, programs_kept=kept)
                warm = run_worker(what, cache, SWEEP_T1, programs_kept=kept)
            runs[what, kept] = (cold, warm)
    for kept in (False, True):
        name = "compile_kept" if kept else "compile"
        setting = "JAX's cache and gdsmc.programs" if kept else "JAX's persistent cache alone"
        for what in WHATS[:2] if quick else WHATS:
            cold, warm = runs[what, kept]
            extra = ""
            if what == "sweep":
                extra = (
                    f"; sweep n=4, chunk=4, t1={SWEEP_T1:g} s, its first call includes the "
                    "noise-free simulate of relative_noise"
                )
            records.append(
                record(
                    name,
                    warm["first_s"],
                    "cold-cache",
                    cold["first_s"],
                    1,
                    f"{what}: first call, warm cache (gdsmc_s) vs empty cache (baseline_s), "
                    f"{setting}. cold: {_breakdown(cold)}; warm: {_breakdown(warm)}; "
                    f"{cold['cache_files_after']} cache files; import {cold['import_s']:.1f} s "
                    f"(not counted){extra}",
                )
            )
        records.append(_targets_record(name, setting, [runs[w, kept] for w in WHATS[:2]]))
    return records


def _targets_record(name, setting, pairs) -> dict:
    """simulate + gradient first calls, cold and warm, against the targets."""
    cold_sg, warm_sg = (sum(p[i]["first_s"] for p in pairs) for i in (0, 1))
    cold_cpu, warm_cpu = (sum(p[i]["first_cpu_s"] for p in pairs) for i in (0, 1))
    trace_cpu = sum(p[1]["first"].get("trace_cpu", 0.0) for p in pairs)

    def verdict(s, target):
        return "met" if s < target else "NOT met"

    return record(
        name,
        warm_sg,
        "cold-cache",
        cold_sg,
        2,
        f"simulate + gradient first calls (separate processes), {setting}, wall [CPU]: cold "
        f"{cold_sg:.1f} [{cold_cpu:.1f}] s (target < {TARGET_COLD_S:g} s: "
        f"{verdict(cold_sg, TARGET_COLD_S)} [{verdict(cold_cpu, TARGET_COLD_S)}]), warm "
        f"{warm_sg:.1f} [{warm_cpu:.1f}] s (target < {TARGET_WARM_S:g} s: "
        f"{verdict(warm_sg, TARGET_WARM_S)} [{verdict(warm_cpu, TARGET_WARM_S)}]); of "
        f"the warm CPU time {trace_cpu:.1f} s is JAX tracing",
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worker", choices=WHATS, help="run one measurement in this process")
    parser.add_argument("--cache", help="the persistent cache directory (worker)")
    parser.add_argument("--sweep-t1", type=float, default=SWEEP_T1, help="sweep horizon [s]")
    parser.add_argument("--quick", action="store_true", help="simulate and gradient only")
    parser.add_argument(
        "--programs", action="store_true", help="worker: with gdsmc.programs' cache on too"
    )
    parser.add_argument("--json", type=pathlib.Path, help="write the records here")
    args = parser.parse_args(argv)
    if args.worker:
        if not args.cache:
            parser.error("--worker needs --cache DIR")
        print(json.dumps(worker(args.worker, args.cache, args.sweep_t1, args.programs)), flush=True)
        return
    records = compile_records(quick=args.quick)
    print(f"\n{'record':<10} {'gdsmc s':>9} {'baseline s':>11} {'ratio':>7}  what")
    for r in records:
        print(
            f"{r['name']:<10} {r['gdsmc_s']:9.2f} {r['baseline_s']:11.2f} {r['ratio']:7.2f}  "
            f"{r['notes'].split(':')[0]}"
        )
    if args.json:
        args.json.write_text(json.dumps({"records": records}, indent=2))


if __name__ == "__main__":
    main()
