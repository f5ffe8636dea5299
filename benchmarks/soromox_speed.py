"""One closed-loop solve on a SoRoMoX robot: gdsmc.simulate against SoRoMoX's own rollout.

    python benchmarks/soromox_speed.py [--runs 5] [--sweep-n 16] [--json PATH]
    python benchmarks/soromox_speed.py --worker {gdsmc,soromox,sweep} [--cache DIR]

The problem: a 2-segment SoRoMoX `PlanarPCS` with every strain active (bending, stretch,
shear; 6 coordinates, SoRoMoX's default 5 Gauss points, identity actuation), silicone-like
segments as in experiments/soft_robot.py, a bending step to κ = (6, -4) 1/m at t = 0 over
2 s, gdsmc's SMC with mass-scaled gains (`soft_robot.trial_and_error_smc`, rate 100/s).

- `gdsmc`: `gdsmc.simulate(gdsmc.plants.SoRoMoX(robot), smc, step, 2.0)` with its
  defaults (Rodas5P, rtol 1e-6, atol 1e-8, 1001 saved points).
- `soromox`: SoRoMoX's `robot.rollout_closed_loop_to` with the same SMC wrapped as a
  SoRoMoX controller (`SystemState -> (u, None)`), the same solver, step-size controller
  (diffrax PID, Hairer's 0.4/0.3) and tolerances, saved at the same 1001 times: the same
  numbers (the final states are compared), through SoRoMoX's loop instead of gdsmc's.
- `sweep`: `gdsmc.sweep` of the same closed loop, n samples in chunks of 8, each robot's
  link densities, stiffnesses and dampings perturbed by ±20% (`SoRoMoX.perturbed`; until
  the any-plant conditions land, input noise only): time per sample of a second sweep.

Each worker is a fresh process (nothing in JAX's in-memory caches), with no persistent
cache unless `--cache` is given; it times the first call (wall and process CPU) and splits
it with JAX's monitoring events (`compile_times._Events`: trace, lower, XLA backend), then
the median of `--runs` further calls.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "experiments"))

from records import record  # noqa: E402

T1 = 2.0
WHATS = ("gdsmc", "soromox", "sweep")


def problem():
    """The plant, the SMC and the step (see the module docstring)."""
    import jax.numpy as jnp
    import soft_robot

    import gdsmc

    cfg = soft_robot.RobotConfig(stretch=True, shear=True)
    plant = soft_robot.build_robot(cfg)
    ctrl = soft_robot.trial_and_error_smc(plant, soft_robot.ControllerConfig(rate=100.0))
    ref = gdsmc.Step(jnp.zeros(plant.num_coordinates), plant.bent([6.0, -4.0]))
    return plant, ctrl, ref


def soromox_rollout(plant, ctrl, ref, ts, rtol=1e-6, atol=1e-8):
    """A function running SoRoMoX's own closed-loop rollout of `ctrl` (jitted)."""
    import diffrax
    import equinox as eqx
    import jax.numpy as jnp
    import soromox

    import gdsmc

    robot, n = plant.robot, plant.num_coordinates

    def controller(state):
        q, qd = state.y[:n], state.y[n:]
        q_d, qd_d, qdd_d = ref(state.t)
        return ctrl(plant, q, qd, q_d, qd_d, qdd_d), None

    @eqx.filter_jit
    def run(robot):
        out = robot.rollout_closed_loop_to(
            soromox.SystemState(t=jnp.asarray(0.0), y=jnp.zeros(2 * n)),
            controller,
            t1=T1,
            solver_dt=1e-4,
            save_ts=ts,
            solver=gdsmc.Rodas5P(),
            stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol, pcoeff=0.4, icoeff=0.3),
            max_steps=500_000,
        )
        return out.y

    return lambda: run(robot)


def worker(what: str, runs: int, sweep_n: int, cache: str | None) -> dict:
    t_start = time.perf_counter()
    os.environ.setdefault("EQX_ON_ERROR", "nan")  # as experiments/common.py (cacheable)
    import jax

    jax.config.update("jax_enable_x64", True)
    if cache:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    import jax.monitoring
    import jax.numpy as jnp
    from compile_times import _Events

    import gdsmc

    ev = _Events()
    jax.monitoring.register_event_duration_secs_listener(ev.duration)
    jax.monitoring.register_event_listener(ev.event)
    jax.monitoring.register_scalar_listener(ev.start)
    t = time.perf_counter()
    plant, ctrl, ref = problem()
    build_s = time.perf_counter() - t
    ts = jnp.linspace(0.0, T1, 1001)
    if what == "gdsmc":

        def call():
            return gdsmc.simulate(plant, ctrl, ref, T1, ts=ts)

    elif what == "soromox":
        call = soromox_rollout(plant, ctrl, ref, ts)
    else:
        rel = 0.2 if _any_plant_conditions() else 0.0

        def call():
            return gdsmc.sweep(
                plant,
                ctrl,
                ref,
                T1,
                n=sweep_n,
                key=jax.random.key(0),
                uncertainty=rel,
                noise_level=None if rel else 0.4,
                chunk=8,
                progress=False,
            )

    out = {"what": what, "build_s": build_s}
    ev.phase = "first"
    t, c = time.perf_counter(), time.process_time()
    result = jax.block_until_ready(call())
    out["first_s"], out["first_cpu_s"] = time.perf_counter() - t, time.process_time() - c
    walls, cpus = [], []
    ev.phase = "run"
    for _ in range(runs):
        t, c = time.perf_counter(), time.process_time()
        result = jax.block_until_ready(call())
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    out["run_s"], out["run_cpu_s"] = statistics.median(walls), statistics.median(cpus)
    out["first"] = ev.sums.get("first", {})
    progs = sorted(ev.programs.get("first", {}).items(), key=lambda kv: -kv[1])
    out["top_programs"] = [[name, secs] for name, secs in progs[:4]]
    if what == "gdsmc":
        out["final"] = [float(x) for x in result.q[-1]]
        out["steps"] = int(result.stats["num_steps"])
    elif what == "soromox":
        out["final"] = [float(x) for x in result[-1, : plant.num_coordinates]]
    else:
        out["n"], out["n_ok"] = sweep_n, int(result.ok.sum())
        out["uncertainty"] = rel
    out["total_s"] = time.perf_counter() - t_start
    return out


def _any_plant_conditions() -> bool:
    """Whether gdsmc.sweep takes `uncertainty` on any plant with `perturbed` (issue 15's
    `gdsmc.Conditions`)."""
    import gdsmc

    return hasattr(gdsmc, "Conditions")


def run_worker(what, runs, sweep_n, cache=None, timeout=3000) -> dict:
    cmd = [sys.executable, __file__, "--worker", what, "--runs", str(runs)]
    cmd += ["--sweep-n", str(sweep_n)] + (["--cache", cache] if cache else [])
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"worker {what} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def split(w) -> str:
    f = w["first"]

    def part(k):
        return f"{f.get(k, 0.0):.1f} [{f.get(k + '_cpu', 0.0):.1f}]"

    progs = ", ".join(f"{name} {secs:.1f}" for name, secs in w["top_programs"])
    return (
        f"first {w['first_s']:.1f} [{w['first_cpu_s']:.1f}] s = trace {part('trace')} + "
        f"lower {part('lower')} + XLA {part('backend')} ({f.get('n_backend', 0)} programs; "
        f"largest: {progs}) + run; run median {w['run_s']:.3f} [{w['run_cpu_s']:.3f}] s"
    )


def speed_records(runs: int = 5, sweep_n: int = 16) -> list[dict]:
    import tempfile

    import numpy as np

    ours = run_worker("gdsmc", runs, sweep_n)
    theirs = run_worker("soromox", runs, sweep_n)
    with tempfile.TemporaryDirectory(prefix="gdsmc-soromox-") as cache:
        run_worker("gdsmc", 1, sweep_n, cache)  # fills the persistent cache
        warm = run_worker("gdsmc", 1, sweep_n, cache)
    sweep = run_worker("sweep", 1, sweep_n)
    diff = float(np.max(np.abs(np.subtract(ours["final"], theirs["final"]))))
    same = f"final states differ by {diff:.2g} (max abs); gdsmc {ours['steps']} steps"
    per_sample = sweep["run_s"] / sweep["n"]
    cond = (
        f"±{100 * sweep['uncertainty']:g}% materials"
        if sweep["uncertainty"]
        else "40% input noise (materials not perturbed: the any-plant conditions of issue 15 "
        "had not landed)"
    )
    return [
        record(
            "soromox_first_call",
            ours["first_s"],
            "soromox-rollout",
            theirs["first_s"],
            1,
            f"2-segment PlanarPCS, 2 s, Rodas5P both. gdsmc: {split(ours)}. SoRoMoX "
            f"rollout_closed_loop_to: {split(theirs)}. gdsmc with a warm persistent cache: "
            f"{split(warm)}. Wall [process CPU] seconds.",
        ),
        record(
            "soromox_run",
            ours["run_s"],
            "soromox-rollout",
            theirs["run_s"],
            runs,
            f"median of {runs} solves after the first; {same}",
        ),
        record(
            "soromox_sweep",
            per_sample,
            "one-simulate",
            ours["run_s"],
            sweep["n"],
            f"gdsmc.sweep, {sweep['n']} samples in chunks of 8, {cond}, {sweep['n_ok']} ok: "
            f"{per_sample:.3f} s per sample (second sweep; first {sweep['first_s']:.1f} s) "
            "against one simulate",
        ),
    ]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worker", choices=WHATS)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--sweep-n", type=int, default=16)
    parser.add_argument("--cache", help="persistent compilation cache directory (worker)")
    parser.add_argument("--json", type=pathlib.Path, help="write the records here")
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.worker, args.runs, args.sweep_n, args.cache)), flush=True)
        return
    records = speed_records(args.runs, args.sweep_n)
    for r in records:
        print(f"{r['name']}: gdsmc {r['gdsmc_s']:.3f} s, {r['baseline']} {r['baseline_s']:.3f} s,")
        print(f"  ratio {r['ratio']:.2f}; {r['notes']}")
    if args.json:
        tmp = args.json.with_suffix(".tmp")
        tmp.write_text(json.dumps({"records": records}, indent=2) + "\n")
        os.replace(tmp, args.json)


if __name__ == "__main__":
    main()
