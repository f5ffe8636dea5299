"""The tuning target, measured: gdsmc's default tuner against every other tuner of the
showdown (experiments/tuners_harness.py: the same problem, start, parameters and seeds,
every evaluation timed, compilation included).

    python benchmarks/tuners.py [--quick] [--seconds 30] [--factor 100] [--seeds 5]
                                [--problems arm robust fast-terminal] [--starts poor trial]
                                [--json benchmarks/latest-tuners.json]

The default tuner (`gdsmc.tune`'s default step rule, tuner "default") gets `--seconds` of
wall time per run; every other tuner `factor` times that (the issue's protocol: CMA-ES gets
100x the default's time). Each record times one tuner against the default on one problem
and start: the target is the best cost CMA-ES found in its budget (median over seeds;
reached within `REACH_RTOL` of it, experiments/tuners_harness.py),
gdsmc_s the default's median time to reach it, baseline_s the other tuner's, ratio =
baseline_s / gdsmc_s (> 1: the default is faster; the target is ≥ 10 against CMA-ES); None
where one never reached it. The notes give each one's final J/J0 and whether the default
ends within 1% of the best cost any run found. Every run clears JAX's in-memory caches
first (its compilation counts); the persistent caches stay off. Needs the `tuners` extra.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys

import numpy as np
from records import save

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "experiments"))


def records_for(case: str, out: dict) -> list[dict]:
    """The records of one problem and start (`showdown`'s output)."""
    import tuners_harness as H

    res, j0 = out["results"], out["j0"]
    target = H.target(res)
    best = min(r.best_cost for rs in res.values() for r in rs)

    def median_time(name):
        t = np.median([H.reach(r.trace, target)[0] for r in res[name]])
        return float(t) if math.isfinite(t) else None

    def final(name):
        return float(np.median([r.best_cost for r in res[name]])) / j0

    default_s = median_time("default")
    within = final("default") * j0 <= 1.01 * best
    rows = []
    for name in res:
        if name == "default":
            continue
        other_s = median_time(name)
        # records.record's fields; None (strict JSON) where a tuner never reached the target
        rows.append(
            {
                "name": f"tuners/{case}",
                "gdsmc_s": default_s,
                "baseline": name,
                "baseline_s": other_s,
                "ratio": other_s / default_s if other_s is not None and default_s else None,
                "n": len(res[name]),
                "notes": f"target J/J0 {target / j0:.5g} (CMA-ES's best, +{H.REACH_RTOL:g}); "
                f"final J/J0 "
                f"default {final('default'):.4g}, {name} {final(name):.4g}; default within "
                f"1% of the best any run found ({best / j0:.4g}): {within}",
            }
        )
    return rows


def traces_of(out: dict) -> dict:
    """Every run's evaluations (time, evaluations, cost) and best cost, JSON-ready: the
    records can be recomputed from them at another target."""
    return {
        "j0": out["j0"],
        "runs": {
            name: [
                {"seed": r.seed, "best_cost": r.best_cost, "wall_s": r.wall,
                 **{k: np.asarray(r.trace[k], float).tolist() for k in ("t", "evals", "cost")}}
                for r in rs
            ]
            for name, rs in out["results"].items()
        },
    }  # fmt: skip


def save_traces(path, traces: dict):
    """The traces beside the records (`<json>-traces.json`), rewritten after each case."""
    if path:
        save(str(pathlib.Path(path).with_suffix("")) + "-traces.json", traces)


def main(argv=None):
    import jax

    jax.config.update("jax_enable_x64", True)
    import tuners_harness as H

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--problems", nargs="+", default=["arm", "robust", "fast-terminal"])
    p.add_argument("--starts", nargs="+", default=list(H.STARTS))
    p.add_argument("--tuners", nargs="+", default=list(H.TUNERS))
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--seconds", type=float, default=30.0, help="the default tuner's budget")
    p.add_argument("--factor", type=float, default=100.0, help="the others' budget / --seconds")
    p.add_argument("--t1", type=float, default=3.0)
    p.add_argument("--quick", action="store_true", help="(a) poor start, 1 seed, 1 s, 10 s x 3")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    if a.quick:
        a.problems, a.starts, a.seeds, a.t1 = ["arm"], ["poor"], 1, min(a.t1, 1.0)
        a.seconds, a.factor = min(a.seconds, 60.0), min(a.factor, 3.0)
    names, skipped = H.available(["default", "cma-es", *(n for n in a.tuners if n != "default")])
    for name, why in skipped.items():
        print(f"skipping {name}: {why}")
    if "cma-es" in skipped:
        raise SystemExit(f"error: the target is CMA-ES's best cost: {skipped['cma-es']}")
    names = list(dict.fromkeys(names))
    budget = {n: H.Budget(a.seconds * (1 if n == "default" else a.factor), 10**9) for n in names}
    records, traces = [], {}
    for pname in a.problems:
        for start in a.starts:
            print(f"{H.PROBLEM_LABELS[pname]}, {start} start:", flush=True)
            prob = H.problem(pname, start, a.t1)
            try:
                out = H.showdown(prob, names, range(a.seeds), budget)
            except H.StartFails as err:
                print(f"  not run: {err}")
                continue
            records += records_for(f"{pname}/{start}", out)
            traces[f"{pname}/{start}"] = traces_of(out)
            save_traces(a.json, traces)
    for r in records:
        print(f"{r['name']:24s} {r['baseline']:14s} default {r['gdsmc_s']} s, "
              f"other {r['baseline_s']} s, ratio {r['ratio']}; {r['notes']}")  # fmt: skip
    save(a.json, records)
    return records


if __name__ == "__main__":
    main()
