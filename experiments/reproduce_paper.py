"""Reproduce Piltan & Tayebi Haghighi (2012): trial-and-error SMC vs gradient-descent SMC.

The paper's protocol (docs/paper.md §4) on gdsmc's default arm and step test:

1. trial-and-error SMC with hand-picked λ, K, φ (`ControllerConfig` says how);
2. GD-SMC: `gdsmc.tune` from those gains on the certain arm, no disturbance;
3. both evaluated, untouched, `nominal`, `disturbed` (40% band-limited noise) and
   `uncertain` (perturbed arm, nominal model);
4. a run directory with config.json, metrics.json, results.md and figures 3-8.

    python experiments/reproduce_paper.py [--quick] [--out DIR] [--tuning.steps 200] ...
"""

from __future__ import annotations

import dataclasses
import math
import time

import common
from common import (
    ArmConfig,
    ControllerConfig,
    NoiseConfig,
    OutputConfig,
    ReferenceConfig,
    SolverConfig,
    TuningConfig,
    UncertaintyConfig,
    check,
    finite_positive,
)

CONDITIONS = ("nominal", "disturbed", "uncertain")
CONTROLLERS = ("smc", "gdsmc")

# The paper's reported numbers (PAPER.md §4). Its "percent increase" arithmetic on them is
# wrong and is not reproduced.
PAPER = {
    "overshoot_pct": {"disturbed": {"smc": 1.2, "gdsmc": 0.5}},
    "rms_error": {
        "nominal": {"smc": 1e-7, "gdsmc": 1.2e-6},
        "disturbed": {"smc": 0.22e-4, "gdsmc": 11e-4},
    },
}


@dataclasses.dataclass(frozen=True)
class Config:
    """Reproduce the paper's GD-SMC vs SMC experiments (figures 3-8, results table)."""

    arm: ArmConfig = ArmConfig()
    reference: ReferenceConfig = ReferenceConfig()
    controller: ControllerConfig = ControllerConfig()
    noise: NoiseConfig = NoiseConfig()
    uncertainty: UncertaintyConfig = UncertaintyConfig()
    tuning: TuningConfig = TuningConfig()
    solver: SolverConfig = SolverConfig()
    output: OutputConfig = OutputConfig()
    quick: bool = False
    """the same protocol, smaller: 3 s horizon, 15 tuning steps"""
    snapshots: int = 4
    """tuning iterates drawn in figures 3-4"""


def resolve(cfg: Config) -> Config:
    """Apply --quick, then refuse bad values (naming the field) before anything compiles."""
    if cfg.quick:
        cfg = dataclasses.replace(
            cfg,
            reference=dataclasses.replace(cfg.reference, t1=min(cfg.reference.t1, 3.0)),
            tuning=dataclasses.replace(cfg.tuning, steps=min(cfg.tuning.steps, 15)),
        )
    cfg = common.for_modules(cfg)  # the arm's checks; λ, K, amplitude for its 2N coordinates
    c = cfg.controller
    finite_positive("controller.lam", c.lam)
    finite_positive("controller.K", c.K)
    finite_positive("controller.phi", c.phi)
    finite_positive("reference.t1", cfg.reference.t1)
    check(cfg.noise.level >= 0, "noise.level", cfg.noise.level, "must be >= 0")
    finite_positive("noise.sample_time", cfg.noise.sample_time)
    check(0 <= cfg.uncertainty.rel < 1, "uncertainty.rel", cfg.uncertainty.rel, "must be in [0, 1)")
    check(cfg.tuning.steps >= 0, "tuning.steps", cfg.tuning.steps, "must be >= 0")
    finite_positive("tuning.learning_rate", cfg.tuning.learning_rate)
    finite_positive("solver.rtol", cfg.solver.rtol)
    finite_positive("solver.atol", cfg.solver.atol)
    check(cfg.snapshots >= 2, "snapshots", cfg.snapshots, "must be >= 2")
    return cfg


def run(cfg: Config) -> dict:
    """Run the protocol; returns everything the artifacts are made of."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import gdsmc

    timings = {}
    t = time.perf_counter()
    arm = cfg.arm.build()
    ref = gdsmc.default_step(arm, cfg.reference.amplitude)
    t1 = cfg.reference.t1
    c = cfg.controller
    smc = gdsmc.SlidingModeController(
        jnp.asarray(c.lam), jnp.asarray(c.K), c.phi, surface=c.surface, switching=c.switching
    )
    solver = cfg.solver.build()
    sim = {"solver": solver, "rtol": cfg.solver.rtol, "atol": cfg.solver.atol}
    cost = gdsmc.TrackingCost()
    tc = cfg.tuning
    opt = tc.build()
    timings["setup"] = time.perf_counter() - t

    t = time.perf_counter()
    print(f"tuning λ, K by gradient descent ({tc.steps} steps, {tc.gradient} gradient)...")
    result = gdsmc.tune(
        arm, smc, ref, t1, cost=cost, optimizer=opt, steps=tc.steps, gradient=tc.gradient, **sim
    )
    gd = result.best
    timings["tuning (incl. compilation)"] = time.perf_counter() - t

    t = time.perf_counter()
    noise = gdsmc.relative_noise(
        arm,
        smc,
        ref,
        t1,
        level=cfg.noise.level,
        sample_time=cfg.noise.sample_time,
        key=jax.random.key(cfg.noise.seed),
        model=arm,
        **sim,
    )
    perturbed = arm.perturbed(jax.random.key(cfg.uncertainty.seed), cfg.uncertainty.rel)
    setups = {
        "nominal": (arm, arm, None),
        "disturbed": (arm, arm, noise),
        "uncertain": (perturbed, arm, None),
    }
    # model=arm passed explicitly everywhere (rather than None for the certain arm): the
    # same numbers, and one compiled solve serves the nominal and the uncertain runs.
    trajs, results = {}, {}
    for name, ctrl in (("smc", smc), ("gdsmc", gd)):
        trajs[name], results[name] = {}, {}
        for cond, (plant, model, dist) in setups.items():
            tr = gdsmc.simulate(
                plant, ctrl, ref, t1, model=model, disturbance=dist, throw=False, **sim
            )
            trajs[name][cond] = tr
            m = gdsmc.metrics.summary(tr, ref)
            row = {k: float(m[k]) for k in gdsmc.metrics.HEADLINE_KEYS}
            row["rms_error_joint"] = np.asarray(m["rms_error_joint"])
            row["cost"] = float(cost(tr, ref))
            row["ok"] = bool(tr.ok)
            row["solver_steps"] = int(tr.stats["num_steps"])
            if not row["ok"]:
                row.update({k: float("nan") for k in (*gdsmc.metrics.HEADLINE_KEYS, "cost")})
            results[name][cond] = row
    hist = result.history
    picks = np.unique(np.linspace(0, len(hist["cost"]) - 1, cfg.snapshots).round().astype(int))
    snapshots = []
    for i in picks:
        ctrl = eqx_set(smc, lam=hist["lam"][i], K=hist["K"][i])
        snapshots.append(
            (int(i), gdsmc.simulate(arm, ctrl, ref, t1, model=arm, throw=False, **sim))
        )
    timings["evaluation"] = time.perf_counter() - t
    return {
        "arm": arm,
        "ref": ref,
        "smc": smc,
        "gd": gd,
        "tune": result,
        "noise": noise,
        "trajs": trajs,
        "results": results,
        "snapshots": snapshots,
        "timings": timings,
    }


def eqx_set(ctrl, **fields):
    import equinox as eqx
    import jax.numpy as jnp

    names = list(fields)
    return eqx.tree_at(
        lambda c: [getattr(c, n) for n in names], ctrl, [jnp.asarray(fields[n]) for n in names]
    )


def gains(ctrl) -> dict:
    import numpy as np

    return {
        "lam": np.asarray(ctrl.lam),
        "K": np.asarray(ctrl.K),
        "phi": np.asarray(ctrl.phi),
        "surface": type(ctrl.surface).__name__,
        "switching": ctrl.switching,
    }


def results_markdown(out: dict) -> str:
    """One table, ours beside the paper's, and what agrees and what cannot."""
    r = out["results"]

    def fmt(x, kind, ok=True):
        if x is None or x != x:
            if not ok:
                return "failed"
            return "not settled" if kind == "settling_time" else "—"
        if kind == "overshoot_pct":
            return "0 %" if abs(x) < 1e-6 else f"{x:.3g} %"
        return f"{x:.3g}"

    lines = [
        "# Reproduction of Piltan & Tayebi Haghighi (2012), figures 3-8",
        "",
        "| metric | condition | SMC (gdsmc) | GD-SMC (gdsmc) | SMC (paper) | GD-SMC (paper) |",
        "|---|---|---|---|---|---|",
    ]
    for key, label in (
        ("rms_error", "RMS error [m, rad]"),
        ("overshoot_pct", "overshoot"),
        ("settling_time", "settling time [s]"),
        ("control_rms", "RMS force [N]"),
        ("chattering", "chattering [N/s]"),
        ("cost", "cost J"),
    ):
        for cond in CONDITIONS:
            paper = PAPER.get(key, {}).get(cond, {})
            p_smc = fmt(paper["smc"], key) if "smc" in paper else "—"
            p_gd = fmt(paper["gdsmc"], key) if "gdsmc" in paper else "—"
            lines.append(
                f"| {label} | {cond} | {fmt(r['smc'][cond][key], key, r['smc'][cond]['ok'])} | "
                f"{fmt(r['gdsmc'][cond][key], key, r['gdsmc'][cond]['ok'])} | {p_smc} | {p_gd} |"
            )
    tr = out["tune"]
    j0, j1 = tr.initial_cost, tr.best_cost
    lines += ["", "## What agrees and what cannot", ""]
    lines.append(
        f"- Gradient descent with the exact gradient lowered the nominal cost from {j0:.4g} "
        f"to {j1:.4g} ({100 * (1 - j1 / j0):.1f}% lower) in {len(tr.history['cost']) - 1} "
        "iterations; the paper reports the same direction (GD-SMC tracks better) without a "
        "cost or iteration count."
    )
    smc_d, gd_d = r["smc"]["disturbed"], r["gdsmc"]["disturbed"]
    lines.append(
        f"- Under 40% disturbance the overshoot is {fmt(smc_d['overshoot_pct'], 'overshoot_pct')}"
        f" (SMC) and {fmt(gd_d['overshoot_pct'], 'overshoot_pct')} (GD-SMC); the paper "
        "reports 1.2% and 0.5%. Overshoot here is python-control's sample-based definition, "
        "maximised over the six joints."
    )
    lines.append(
        "- The absolute RMS errors cannot be compared: the paper gives no arm parameters, "
        "step targets, gains, noise power or horizon, and its RMS numbers are internally "
        "inconsistent (GD-SMC's is reported 12× worse than SMC's without disturbance, "
        "contradicting its own figures, and its percent-increase arithmetic on them is "
        "wrong). gdsmc's arm and step test are its own documented choices."
    )
    smc_u, gd_u = r["smc"]["uncertain"], r["gdsmc"]["uncertain"]
    verdict = []
    for name, row in (("SMC", smc_u), ("GD-SMC", gd_u)):
        verdict.append(
            f"{name} {'stays stable' if row['ok'] else 'FAILS'}"
            + (f" (RMS error {row['rms_error']:.3g})" if row["ok"] else "")
        )
    lines.append(
        "- On the partly uncertain arm (plant m, I, k, c perturbed, controller on the nominal "
        f"model): {'; '.join(verdict)}. Tuning on the certain arm alone carries no robustness "
        "guarantee: the boundary-layer stiffness Kλ/φ must stay above the model error."
    )
    lines.append("")
    return "\n".join(lines)


def summary_table(out: dict) -> str:
    r = out["results"]
    head = (
        f"{'':>10} {'condition':>10} {'RMS err':>10} {'overshoot%':>10} {'settle s':>9} "
        f"{'F rms N':>9} {'cost':>10}"
    )
    rows = [head, "-" * len(head)]
    for name in CONTROLLERS:
        for cond in CONDITIONS:
            x = r[name][cond]
            if not x["ok"]:
                rows.append(f"{name:>10} {cond:>10}   FAILED (solve did not complete)")
                continue
            settle = x["settling_time"]  # NaN: not settled by t1 (results.md says so too)
            settle = f"{'never':>9}" if math.isnan(settle) else f"{settle:9.3g}"
            rows.append(
                f"{name:>10} {cond:>10} {x['rms_error']:10.3g} {x['overshoot_pct']:10.3g} "
                f"{settle} {x['control_rms']:9.3g} {x['cost']:10.4g}"
            )
    return "\n".join(rows)


def write(cfg: Config, out: dict, run_dir):
    """Figures 3-8 and the convergence plot, metrics.json (also out["metrics"]), results.md."""
    import figures

    t = time.perf_counter()
    figures.paper_figures(out, run_dir.figure)
    out["timings"]["figures"] = time.perf_counter() - t
    tune = out["tune"]
    out["metrics"] = {
        "controllers": {"smc": gains(out["smc"]), "gdsmc": gains(out["gd"])},
        "results": out["results"],
        "paper": PAPER,
        "tuning": {
            "history": tune.history,
            "message": tune.message,
            "initial_cost": tune.initial_cost,
            "best_cost": tune.best_cost,
        },
    }
    run_dir.write_json("metrics.json", out["metrics"])
    run_dir.write_results(results_markdown(out), cfg.quick)


def main(argv: list[str] | None = None) -> dict:
    exp = common.experiment(Config, argv, "reproduce", resolve=resolve, run=run, write=write)
    out, tune = exp.out, exp.out["tune"]
    print()
    print(summary_table(out))
    print(f"\ntuning: {tune.message}; cost {tune.initial_cost:.4g} -> {tune.best_cost:.4g}")
    exp.report(out["timings"], " (config.json, metrics.json, results.md, figures)")
    out["out_dir"] = exp.out_dir
    return out


if __name__ == "__main__":
    common.cli(main)
