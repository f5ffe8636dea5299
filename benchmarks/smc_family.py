"""Each SMC family's noise-free 10 s forward solve and exact gradient, side by side with the
paper's SMC in one run (the families and parameters of experiments/compare_controllers.py,
at their hand-picked gains).

    python benchmarks/smc_family.py [--t1 10] [--repeats 5] [--out benchmarks/smc_family.json]

Forward: `gdsmc.simulate` with the default solver (Rodas5P), rtol 1e-6. Gradient:
`gdsmc.Objective(..., tunable=<the experiment's paths>).value_and_grad`, what `gdsmc.tune`
calls each step: forward mode, one tangent per tuned parameter per coordinate (the paper
SMC: λ, K, 12 tangents), in `workers` groups side by side. Medians over
`repeats` calls after a compiling call; ratio = paper SMC time / family time (> 1: the
family is faster; the target is ≥ 0.5, within 2x).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import sys
import time

from records import record

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "experiments"))


def _median_time(fn, repeats):
    import jax

    jax.block_until_ready(fn())  # compile
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return statistics.median(times), times


def measure(t1: float, repeats: int) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import compare_controllers as cc

    import gdsmc

    arm = gdsmc.ContinuumArm()
    ref = gdsmc.default_step(arm)
    out = {}
    for name, (ctrl, paths) in cc.families().items():
        steps = int(gdsmc.simulate(arm, ctrl, ref, t1).stats["num_steps"])
        forward, fwd_all = _median_time(lambda c=ctrl: gdsmc.simulate(arm, c, ref, t1).q, repeats)
        objective = gdsmc.Objective(arm, ctrl, ref, t1, tunable=paths)
        params = objective.params
        tangents = sum(int(v.size) for v in params.values())
        gradient, grad_all = _median_time(
            lambda o=objective, p=params: o.value_and_grad(p)[1], repeats
        )
        out[name] = {
            "forward_s": forward,
            "gradient_s": gradient,
            "forward_all_s": fwd_all,
            "gradient_all_s": grad_all,
            "tangents": tangents,
            "steps": steps,
        }
        print(
            f"{name:34s} forward {1e3 * forward:7.1f} ms ({steps} steps)  gradient "
            f"{1e3 * gradient:7.1f} ms ({tangents} tangents)",
            flush=True,
        )
    return out


def records(measured: dict) -> list[dict]:
    base = measured["paper SMC"]
    rows = []
    for name, m in measured.items():
        if name == "paper SMC":
            continue
        for kind in ("forward", "gradient"):
            rows.append(
                record(
                    f"smc_family/{name}/{kind}",
                    m[f"{kind}_s"],
                    f"paper SMC {kind}",
                    base[f"{kind}_s"],
                    notes=f"{m['steps']} steps (paper SMC {base['steps']}); "
                    f"{m['tangents']} tangents (paper SMC {base['tangents']})",
                )
            )
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t1", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(HERE / "smc_family.json"))
    args = ap.parse_args()
    measured = measure(args.t1, args.repeats)
    recs = records(measured)
    for r in recs:
        print(f"{r['name']:52s} ratio {r['ratio']:.2f}")
    out = pathlib.Path(args.out)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    payload = {"t1": args.t1, "repeats": args.repeats, "measured": measured, "records": recs}
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    os.replace(tmp, out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
