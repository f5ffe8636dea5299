"""Each SMC family's noise-free 10 s forward solve and exact gradient, side by side with the
paper's SMC in one run (the families and parameters of experiments/compare_controllers.py,
at their hand-picked gains).

    python benchmarks/smc_family.py [--t1 10] [--repeats 5] [--gradient forward [reverse]]
                                    [--out benchmarks/smc_family.json]

Forward: `gdsmc.simulate` with the default solver (Rodas5P), rtol 1e-6. Gradient:
`gdsmc.Objective(..., tunable=<the experiment's paths>).value_and_grad`, what `gdsmc.tune`
calls each step: forward mode, one tangent per tuned parameter per coordinate (the paper
SMC: λ, K, 12 tangents), in `workers` groups side by side; `--gradient reverse`: every
family's, the paper SMC's included, in reverse mode (`tune(..., gradient="reverse")`: one
program, its cost independent of the parameter count); `--gradient forward reverse`: both,
in the same run. Everything is compiled first,
then the calls are timed interleaved. Medians over
`repeats` calls; ratio = paper SMC time / family time (> 1: the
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


def measure(t1: float, repeats: int, gradients=("forward",)) -> dict:
    """Compile every family's forward solve and gradients (one per mode in `gradients`)
    first, then time them interleaved (each repeat runs every family once), so that a
    load change on a shared machine falls on all of them alike."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import compare_controllers as cc

    import gdsmc

    arm = gdsmc.ContinuumArm()
    ref = gdsmc.default_step(arm)
    calls, out = {}, {}
    for name, (ctrl, paths) in cc.families().items():
        calls[name] = {"forward": lambda c=ctrl: gdsmc.simulate(arm, c, ref, t1).q}
        for mode in gradients:
            objective = gdsmc.Objective(arm, ctrl, ref, t1, tunable=paths, gradient=mode)
            params = objective.params
            calls[name][_kind(mode)] = lambda o=objective, p=params: o.value_and_grad(p)[1]
        compile_s = {}
        for kind, fn in calls[name].items():
            t = time.perf_counter()
            jax.block_until_ready(fn())
            compile_s[kind] = time.perf_counter() - t
        out[name] = {
            "steps": int(gdsmc.simulate(arm, ctrl, ref, t1).stats["num_steps"]),
            "tangents": sum(int(v.size) for v in params.values()),
            "first_call_s": compile_s,
            **{f"{kind}_all_s": [] for kind in calls[name]},
        }
        print(f"{name}: compiled, first calls {compile_s}", flush=True)
    for _ in range(repeats):
        for name, fns in calls.items():
            for kind, fn in fns.items():
                t = time.perf_counter()
                jax.block_until_ready(fn())
                out[name][f"{kind}_all_s"].append(time.perf_counter() - t)
    for name, m in out.items():
        for kind in calls[name]:
            m[f"{kind}_s"] = statistics.median(m[f"{kind}_all_s"])
        print(
            f"{name:34s} forward {1e3 * m['forward_s']:7.1f} ms ({m['steps']} steps)  "
            + "  ".join(
                f"{_kind(mode)} {1e3 * m[_kind(mode) + '_s']:7.1f} ms" for mode in gradients
            )
            + f" ({m['tangents']} tangents)",
            flush=True,
        )
    return out


def _kind(mode: str) -> str:
    """The record kind of a gradient mode: "gradient" (forward mode, tune's default) or
    "gradient-reverse"."""
    return "gradient" if mode == "forward" else f"gradient-{mode}"


def records(measured: dict) -> list[dict]:
    base = measured["paper SMC"]
    kinds = list(base["first_call_s"])  # "forward", then one per gradient mode measured
    rows = []
    for name, m in measured.items():
        if name == "paper SMC":
            continue
        for kind in kinds:
            notes = (
                f"{m['steps']} steps (paper SMC {base['steps']}); "
                f"{m['tangents']} tangents (paper SMC {base['tangents']})"
            )
            if kind != "forward" and "gradient_s" in base:
                vs_tune = base["gradient_s"] / m[kind + "_s"]
                notes += f"; ratio against the paper SMC's forward-mode gradient {vs_tune:.2f}"
            rows.append(
                record(
                    f"smc_family/{name}/{kind}",
                    m[f"{kind}_s"],
                    f"paper SMC {kind}",
                    base[f"{kind}_s"],
                    notes=notes,
                )
            )
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t1", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--gradient", choices=("forward", "reverse"), nargs="+", default=["forward"])
    ap.add_argument("--out", default=str(HERE / "smc_family.json"))
    args = ap.parse_args()
    measured = measure(args.t1, args.repeats, tuple(args.gradient))
    recs = records(measured)
    for r in recs:
        print(f"{r['name']:52s} ratio {r['ratio']:.2f}")
    out = pathlib.Path(args.out)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    payload = {"t1": args.t1, "repeats": args.repeats, "gradient": args.gradient}
    payload.update(measured=measured, records=recs)
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    os.replace(tmp, out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
