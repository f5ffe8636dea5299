"""`gdsmc.tune`'s step rules from the poor start of tests/test_tune.py: J/J0 after `steps`
iterations, the evaluations they took and the wall time, compile included and compiled.

    python benchmarks/step_rules.py [--steps 25] [--rules lm lbfgs ...] [--json PATH]

The problem (tests/test_tune.py's `test_default_tuner_converges_from_a_poor_start`): the
paper's arm (`gdsmc.ContinuumArm()`), `gdsmc.default_step`, the 2 s step test saved at 101
points, `TrackingCost()`, λ and K tuned (12 log-gains), from λ = 0.8, K = 0.05 on every
coordinate, φ = 0.5; `workers=2`. Rules (`RULES`): `lm` (`gdsmc.LevenbergMarquardt()`,
tune's default), `lbfgs` (`gdsmc.LBFGS()`), `armijo` (`gdsmc.ArmijoDescent()`, the old
default), `adam` (`optax.adam(0.1)`) and `adam-schedule` (`gdsmc.ScheduledAdam()`).

Each rule runs in a fresh Python process (nothing compiled before it, no persistent cache:
what a new user's first call costs), twice: `first_s` is the first call's wall time
(tracing and XLA compilation included), `compiled_s` the same call again, and `_to_0.1`
the wall time until the first iterate at or below 0.1 J0 (None: not reached). Evaluations
are counted by method (`evaluate`: cost and gradient; `evaluate_residuals`: cost,
residuals and their Jacobian; `evaluate_value`: cost alone), the start's included.
Writes benchmarks/latest-step_rules.json (or `--json`), with the command that made it.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import subprocess
import sys
import time

RULES = ("lm", "lbfgs", "armijo", "adam", "adam-schedule")
HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_JSON = os.path.join(HERE, "latest-step_rules.json")
sys.path.insert(0, HERE)
from records import save  # noqa: E402


def _rule(name):
    import optax

    import gdsmc

    return {
        "lm": gdsmc.LevenbergMarquardt,
        "lbfgs": gdsmc.LBFGS,
        "armijo": gdsmc.ArmijoDescent,
        "adam": lambda: optax.adam(0.1),
        "adam-schedule": gdsmc.ScheduledAdam,
    }[name]()


def _counting(counts):
    """tune's `Objective`, counting its evaluations by method."""
    module = importlib.import_module("gdsmc.tune")  # gdsmc.tune is the function

    class Counting(module.Objective):
        def evaluate(self, params, key=None):
            counts["evaluate"] += 1
            return super().evaluate(params, key)

        def evaluate_value(self, params, key=None):
            counts["evaluate_value"] += 1
            return super().evaluate_value(params, key)

        def evaluate_residuals(self, params, key=None):
            counts["evaluate_residuals"] += 1
            return super().evaluate_residuals(params, key)

    module.Objective = Counting


def child(name: str, steps: int) -> dict:
    """One rule, twice, in this (fresh) process."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import gdsmc

    counts = dict.fromkeys(("evaluate", "evaluate_residuals", "evaluate_value"), 0)
    _counting(counts)
    arm = gdsmc.ContinuumArm()
    poor = gdsmc.SlidingModeController(lam=0.8, K=jnp.full(6, 0.05), phi=0.5)
    ts = np.linspace(0.0, 2.0, 101)
    walls, results, clocks = [], [], []
    for _ in range(2):
        rule = _rule(name)
        start = time.perf_counter()
        clock = [0.0]  # the wall time at each accepted iterate, from the call's start

        def tick(it, cost, ctrl, clock=clock, start=start):
            clock.append(time.perf_counter() - start)

        r = gdsmc.tune(
            arm, poor, gdsmc.default_step(arm), 2.0, optimizer=rule, steps=steps, ts=ts,
            progress=False, workers=2, callback=tick,
        )  # fmt: skip
        walls.append(time.perf_counter() - start)
        results.append(r)
        clocks.append(clock)
    evaluations = {k: v // 2 for k, v in counts.items() if v}
    r = results[-1]
    cost = r.history["cost"]
    reached = np.flatnonzero(cost <= 0.1 * cost[0])
    return {
        "rule": name,
        "settings": "optax.adam(0.1)" if name == "adam" else repr(rule),
        "J_over_J0": float(cost[-1] / cost[0]),
        "J0": float(cost[0]),
        "J": float(cost[-1]),
        "iterations": len(cost) - 1,
        "first_iteration_at_0.1": int(reached[0]) if reached.size else None,
        "first_s": walls[0],
        "compiled_s": walls[1],
        "first_s_to_0.1": clocks[0][reached[0]] if reached.size else None,
        "compiled_s_to_0.1": clocks[1][reached[0]] if reached.size else None,
        "evaluations": evaluations,
        "same_both_calls": bool(np.array_equal(results[0].history["cost"], cost)),
        "message": r.message,
        "cost_over_J0": (cost / cost[0]).tolist(),
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=25)
    p.add_argument("--rules", nargs="+", choices=RULES, default=list(RULES))
    p.add_argument("--json", default=DEFAULT_JSON)
    p.add_argument("--child", choices=RULES, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child, args.steps)))
        return {}
    command = "python benchmarks/step_rules.py " + " ".join(argv if argv else sys.argv[1:])
    out = {
        "command": command.strip(),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}",
        "problem": "tests/test_tune.py poor start: arm, 2 s step, 101 saves, TrackingCost(), "
        "12 log-gains from lam 0.8, K 0.05, phi 0.5; workers 2",
        "steps": args.steps,
        "results": [],
    }
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    for name in args.rules:
        done = subprocess.run(
            [sys.executable, __file__, "--child", name, "--steps", str(args.steps)],
            capture_output=True, text=True, check=True, env=env,
        )  # fmt: skip
        rec = json.loads(done.stdout.strip().splitlines()[-1])
        out["results"].append(rec)
        print(
            f"{name:14s} J/J0 {rec['J_over_J0']:.4f}  first {rec['first_s']:6.1f} s  "
            f"compiled {rec['compiled_s']:6.1f} s  {rec['evaluations']}  {rec['message']}",
            flush=True,
        )
    save(args.json, out)
    return out


if __name__ == "__main__":
    main()
