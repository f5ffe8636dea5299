"""The tuner showdown: gdsmc's exact-gradient step rules against estimated gradients
(finite differences, SPSA) and derivative-free search (CMA-ES, PSO, TPE, GP-BO) on the same
problems, starts, parameters, budgets and seeds (experiments/tuners_harness.py says what
is counted and how).

Problems: (a) the paper's arm, 12 gains, 3 s step, nominal; (b) the same on 4 perturbed
noisy arms per evaluation; (c) fast-terminal + exponential, 30 parameters; (d) the N = 12
arm, 48 gains; each from the poor start and the trial-and-error start.

`--quick`: problem (a) from the poor start, 1 seed, 1 s horizon, 21 saves, 5,000 solver
steps, 40 evaluations or 120 s per tuner, programs shared (and populations of 25, the
finite-difference gradient's points, so the three share one batch program), 8 sweep
samples. `budget.evaluations` counts a value with its exact gradient as one, a
finite-difference gradient as 2P + 1, a population as its size. `max_steps` (10x on the
noisy robust problem) keeps a runaway trial from eating a budget. `fresh_compile` clears
JAX's in-memory caches before each run, so each pays its compilation (with output.cache
off, every run compiles from scratch); off, later runs reuse programs.

    python experiments/compare_tuners.py [--quick] [--out DIR] [--seeds 5]
        [--budget.seconds 300] [--problems arm robust] [--tuners default adam cma-es] ...

Writes config.json, traces.npz (every evaluation of every run: time, count, cost),
metrics.json, results.md (the time each tuner needs to reach 0.5x, 0.1x, CMA-ES's best and
the best cost, and the tuned controllers over a ±20% sweep) and two figures, the best cost
so far against wall time and against evaluations (median and range over seeds, a panel
per problem and start). Needs the `tuners` extra (`pip install -e ".[tuners]"`); a tuner
whose library is missing is skipped and named. The full run takes hours; --quick (one
problem, one seed, tiny budgets, 1 s horizon) a few minutes.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import common
import tuners_harness as H
from common import OutputConfig, check, finite_positive

Problems = tuple[Literal["arm", "robust", "fast-terminal", "n12"], ...]
Starts = tuple[Literal["poor", "trial"], ...]


@dataclasses.dataclass(frozen=True)
class BudgetConfig:
    """Each tuner run's budget (harness `Budget`): it stops at the first evaluation asked
    for past either."""

    seconds: float = 300.0
    """wall time [s], the run's compilation included"""
    evaluations: int = 20_000
    """evaluations of J (a finite-difference gradient counts 2P + 1, a population its size)"""


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """The tuned controllers over perturbed arms (`gdsmc.sweep`): a low cost must not be a
    fragile controller."""

    n: int = 100
    """samples per controller"""
    uncertainty: float = 0.2
    """relative half-width of the arm perturbation (±20%)"""
    noise_level: float = 0.0
    """relative input noise of the samples (0: none)"""
    seed: int = 0
    chunk: int = 32
    """samples per compiled batch"""


@dataclasses.dataclass(frozen=True)
class Config:
    """Every tuner on the same problems, starts, parameters, budget and seeds."""

    problems: Problems = H.PROBLEMS
    starts: Starts = H.STARTS
    tuners: tuple[str, ...] = tuple(H.TUNERS)
    """the harness's tuner names (those that cannot run here are skipped and named)"""
    seeds: int = 5
    """runs per tuner, seeds 0..seeds-1 (a deterministic tuner's differ in timing alone)"""
    t1: float = 3.0
    """horizon of the step test [s]"""
    saves: int = 101
    """saved points on [0, t1]: the cost's time average is over them"""
    max_steps: int = 20_000
    """a solve past this many steps fails (10x on the noisy robust problem)"""
    budget: BudgetConfig = BudgetConfig()
    settings: H.Settings = H.Settings()
    fresh_compile: bool = True
    """clear JAX's in-memory caches before each run, so each pays its compilation"""
    sweep: SweepConfig = SweepConfig()
    output: OutputConfig = OutputConfig(cache=False)
    quick: bool = False
    """the same protocol, tiny (problem (a), poor start, 1 seed, 1 s; see docs/tuners.md)"""


def resolve(cfg: Config) -> Config:
    """Apply --quick, then refuse bad values (naming the field) before anything compiles."""
    if cfg.quick:
        b, sw = cfg.budget, cfg.sweep
        cfg = dataclasses.replace(
            cfg,
            problems=("arm",),
            starts=("poor",),
            seeds=1,
            t1=min(cfg.t1, 1.0),
            saves=min(cfg.saves, 21),
            max_steps=min(cfg.max_steps, 5_000),
            budget=BudgetConfig(min(b.seconds, 120.0), min(b.evaluations, 40)),
            settings=dataclasses.replace(cfg.settings, population=25),
            fresh_compile=False,
            sweep=dataclasses.replace(sw, n=min(sw.n, 8), chunk=min(sw.chunk, 4)),
        )
    check(len(cfg.problems) >= 1, "problems", cfg.problems, "needs at least one")
    check(len(cfg.starts) >= 1, "starts", cfg.starts, "needs at least one")
    check(len(cfg.tuners) >= 1, "tuners", cfg.tuners, "needs at least one")
    H.available(cfg.tuners)  # unknown names refused
    check(cfg.seeds >= 1, "seeds", cfg.seeds, "must be >= 1")
    finite_positive("t1", cfg.t1)
    check(cfg.saves >= 2, "saves", cfg.saves, "must be >= 2")
    check(cfg.max_steps >= 1, "max_steps", cfg.max_steps, "must be >= 1")
    finite_positive("budget.seconds", cfg.budget.seconds)
    check(cfg.budget.evaluations >= 1, "budget.evaluations", cfg.budget.evaluations, "must be >= 1")
    s = cfg.settings
    for name in ("sigma0", "box", "spsa_c", "spsa_step"):
        finite_positive(f"settings.{name}", getattr(s, name))
    pop = s.population
    check(pop is None or pop >= 2, "settings.population", pop, "must be None or >= 2")
    check(s.steps >= 1, "settings.steps", s.steps, "must be >= 1")
    check(cfg.sweep.n >= 1, "sweep.n", cfg.sweep.n, "must be >= 1")
    check(cfg.sweep.chunk >= 1, "sweep.chunk", cfg.sweep.chunk, "must be >= 1")
    u = cfg.sweep.uncertainty
    check(0 <= u < 1, "sweep.uncertainty", u, "must be in [0, 1)")
    check(cfg.sweep.noise_level >= 0, "sweep.noise_level", cfg.sweep.noise_level, "must be >= 0")
    return cfg


def run(cfg: Config) -> dict:
    """Every problem and start: the showdown, then the sweep of its tuned controllers."""
    names, skipped = H.available(cfg.tuners)
    for name, why in skipped.items():
        print(f"skipping {name}: {why}")
    budget = H.Budget(cfg.budget.seconds, cfg.budget.evaluations)
    cases, failed = {}, {}
    for pname in cfg.problems:
        for start in cfg.starts:
            print(f"{H.PROBLEM_LABELS[pname]}, {start} start:", flush=True)
            prob = H.problem(pname, start, cfg.t1, cfg.saves, cfg.max_steps)
            try:
                out = H.showdown(
                    prob, names, range(cfg.seeds), budget, cfg.settings, cfg.fresh_compile
                )
            except H.StartFails as err:
                print(f"  not run: {err}")
                failed[f"{pname}/{start}"] = str(err)
                continue
            out["sweep"] = sweep_tuned(cfg, prob, out)
            cases[(pname, start)] = out
    return {"cases": cases, "tuners": names, "skipped": skipped, "not_run": failed}


def best_run(results):
    """The run of `results` (one per seed) with the lowest cost: the controller a user
    would keep."""
    return min(results, key=lambda r: r.best_cost)


def sweep_tuned(cfg: Config, prob, out) -> dict:
    """`gdsmc.sweep` of the start and of each tuner's best controller (all seeds), on the
    problem's step test and save grid: {name: SweepResult.summary()}."""
    import jax

    import gdsmc

    obj, sw = out["objective"], cfg.sweep
    ctrls = {"start": prob.controller}
    for name, results in out["results"].items():
        best = best_run(results)
        if best.best_x is not None:
            ctrls[name] = obj.controller(H.unflatten(obj, best.best_x))
    summaries = {}
    for name, ctrl in ctrls.items():
        res = gdsmc.sweep(
            prob.plant, ctrl, prob.reference, prob.t1, n=sw.n, key=jax.random.key(sw.seed),
            uncertainty=sw.uncertainty, noise_level=sw.noise_level or None, chunk=sw.chunk,
            cost=prob.cost, **prob.simulate,
        )  # fmt: skip
        summaries[name] = res.summary()
    return summaries


# --- tables -------------------------------------------------------------------------------------


def thresholds(out) -> dict:
    """The costs a tuner is timed to (J/J0 ≤ 0.5, ≤ 0.1; CMA-ES's best, its median over
    seeds, within `H.REACH_RTOL`, where it ran; within 1% of the best cost any run
    found)."""

    j0, res = out["j0"], out["results"]
    best = min(r.best_cost for rs in res.values() for r in rs)
    marks = {"0.5x": 0.5 * j0, "0.1x": 0.1 * j0}
    if "cma-es" in res:
        marks["CMA-ES best"] = H.target(res)
    marks["best +1%"] = 1.01 * best
    return marks


def _median_time(results, threshold) -> str:
    """Median seconds (and evaluations) to reach `threshold` over the runs, a run that
    never did counting as infinite; "(k/n)" when only k of n did."""
    import numpy as np

    hits = [H.reach(r.trace, threshold) for r in results]
    reached = sum(np.isfinite(t) for t, _ in hits)
    if reached * 2 <= len(hits) and reached < len(hits):
        return f"— ({reached}/{len(hits)})"
    t = np.median([h[0] for h in hits])
    e = np.median([h[1] for h in hits])
    note = "" if reached == len(hits) else f" ({reached}/{len(hits)})"
    return f"{t:.3g} s ({e:.0f}){note}"


def case_table(out, labels) -> list[str]:
    """One problem and start: a row per tuner."""
    import numpy as np

    marks = thresholds(out)
    head = "| tuner | J/J0 median [min, max] | " + " | ".join(f"to {m}" for m in marks)
    head += " | evaluations | wall s | sweep RMS error p50 [p95] | sweep failed |"
    lines = [head, "|" + "---|" * (6 + len(marks))]
    sweep = out["sweep"]
    for name, results in out["results"].items():
        rel = np.array([r.best_cost for r in results]) / out["j0"]
        evals = np.median([r.trace["evals"][-1] if r.trace["t"].size else 0 for r in results])
        wall = np.median([r.wall for r in results])
        cells = [f"{np.median(rel):.4g} [{rel.min():.4g}, {rel.max():.4g}]"]
        cells += [_median_time(results, v) for v in marks.values()]
        cells += [f"{evals:.0f}", f"{wall:.1f}", *_sweep_cells(sweep.get(name))]
        lines.append(f"| {labels[name]} | " + " | ".join(cells) + " |")
    s = _sweep_cells(sweep["start"])
    lines.append(
        "| (start) | 1 | " + " | ".join(["—"] * (len(marks) + 2)) + f" | {s[0]} | {s[1]} |"
    )
    return lines


def _sweep_cells(summary) -> list[str]:
    if summary is None:
        return ["—", "—"]
    r, ok, failed = summary["rms_error"], summary["n_ok"], summary["n_failed"]
    rms = f"{r['p50']:.3g} [{r['p95']:.3g}]" if ok else "— (none ok)"
    return [rms, f"{failed} / {failed + ok}"]


def results_markdown(cfg: Config, result: dict) -> str:
    labels = {n: H.TUNERS[n].label for n in result["tuners"]}
    b = cfg.budget
    lines = [
        "# Tuner showdown",
        "",
        "Budget per run: "
        f"{b.seconds:g} s or {b.evaluations} evaluations; {cfg.seeds} seed(s); "
        f"t1 = {cfg.t1:g} s, {cfg.saves} saves; "
        f"fresh compile per run: {cfg.fresh_compile}; persistent caches: {cfg.output.cache}.",
        "",
        "Times: median over seeds of the wall time (and evaluations) at which the best cost "
        "so far first reached the mark, compilation included; (k/n): only k of n runs did. "
        f"Sweep: the best run's controller on {cfg.sweep.n} arms perturbed by "
        f"±{cfg.sweep.uncertainty:.0%}"
        + (f" with {cfg.sweep.noise_level:.0%} noise" if cfg.sweep.noise_level else "")
        + ".",
        "",
        "| tuner | family | settings |",
        "|---|---|---|",
    ]
    lines += [f"| {labels[n]} | {H.TUNERS[n].family} | {H.TUNERS[n].describe()} |" for n in labels]
    if result["skipped"]:
        lines += ["", "Skipped: " + "; ".join(f"{n}: {w}" for n, w in result["skipped"].items())]
    if result["not_run"]:
        lines += ["", "Not run: " + "; ".join(f"{c}: {w}" for c, w in result["not_run"].items())]
    for (pname, start), out in result["cases"].items():
        lines += ["", f"## {H.PROBLEM_LABELS[pname]}, {start} start (J0 = {out['j0']:.5g})", ""]
        lines += case_table(out, labels)
    return "\n".join(lines) + "\n"


# --- figures ------------------------------------------------------------------------------------


def figures(cfg: Config, result: dict, save):
    """cost_vs_time.png and cost_vs_evaluations.png: best J/J0 so far, median (line) and
    range (band) over seeds, each run's end a dot, a panel per problem (columns) and start
    (rows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    palette = [*plt.get_cmap("tab10").colors, "black", "goldenrod"]
    colors = {n: palette[i % len(palette)] for i, n in enumerate(H.TUNERS)}  # fixed per tuner
    for axis, fname, xlabel in (
        ("t", "cost_vs_time.png", "wall time [s], compilation included"),
        ("evals", "cost_vs_evaluations.png", "evaluations of J"),
    ):
        rows, cols = len(cfg.starts), len(cfg.problems)
        fig, axes = plt.subplots(
            rows, cols, figsize=(4.2 * cols + 1.5, 3.4 * rows), squeeze=False,
            constrained_layout=True,
        )  # fmt: skip
        for case in [*result["cases"], *(tuple(c.split("/")) for c in result["not_run"])]:
            ax = axes[cfg.starts.index(case[1]), cfg.problems.index(case[0])]
            ax.set_title(f"{H.PROBLEM_LABELS[case[0]]}\n{case[1]} start", fontsize=9)
            if case in result["cases"]:
                _panel(ax, result["cases"][case], axis, result["tuners"], colors)
                ax.set(xlabel=xlabel, ylabel="best J / J0 so far")
            else:
                ax.text(0.5, 0.5, "not run:\nthe start fails", ha="center", va="center")
                ax.set_axis_off()
        handles, labels = max(
            (ax.get_legend_handles_labels() for ax in axes.flat), key=lambda h: len(h[0])
        )
        fig.legend(handles, labels, loc="outside right center", fontsize=8)
        save(fig, fname)


def _panel(ax, out, axis, names, colors):
    """One problem and start: each tuner's median and range of best J/J0 so far along
    `axis` ("t" or "evals"), log-log."""
    import numpy as np

    styles = {H.EXACT: "-", H.ESTIMATED: "--", H.FREE: ":"}
    runs = [r for rs in out["results"].values() for r in rs if r.trace["t"].size]
    lo = min(max(float(r.trace[axis][0]), 1e-3) for r in runs)
    hi = max(float(r.trace[axis][-1]) for r in runs)
    grid = np.geomspace(lo, max(hi, lo * 1.01), 300)
    for name in names:
        med, low, high = H.band(out["results"][name], axis, grid, out["j0"])
        ls = styles[H.TUNERS[name].family]
        ax.plot(grid, med, ls=ls, color=colors[name], label=H.TUNERS[name].label)
        ax.fill_between(grid, low, high, color=colors[name], alpha=0.15, lw=0)
        for r in out["results"][name]:  # each run's end: its last evaluation
            if r.trace["t"].size:
                end = H.best_so_far(r.trace["cost"])[-1] / out["j0"]
                ax.plot(r.trace[axis][-1], end, "o", ms=3, color=colors[name])
    ax.set(xscale="log", yscale="log")
    ax.grid(True, which="both", alpha=0.3)


# --- files --------------------------------------------------------------------------------------


def traces(result: dict) -> dict:
    """Every run's trace as flat arrays: "problem/start/tuner/seed/{t,evals,cost}"."""
    arrays = {}
    for (pname, start), out in result["cases"].items():
        for name, results in out["results"].items():
            for r in results:
                for k, v in r.trace.items():
                    arrays[f"{pname}/{start}/{name}/{r.seed}/{k}"] = v
    return arrays


def metrics(result: dict) -> dict:
    cases = {}
    for (pname, start), out in result["cases"].items():
        runs = {
            name: [
                {"seed": r.seed, "best_cost": r.best_cost, "relative": r.best_cost / out["j0"],
                 "message": r.message, "wall_s": r.wall, "best_x": r.best_x,
                 "evaluations": int(r.trace["evals"][-1]) if r.trace["t"].size else 0}
                for r in results
            ]
            for name, results in out["results"].items()
        }  # fmt: skip
        cases[f"{pname}/{start}"] = {
            "j0": out["j0"],
            "thresholds": thresholds(out),
            "runs": runs,
            "sweep": out["sweep"],
        }
    keys = ("tuners", "skipped", "not_run")
    return {"cases": cases, **{k: result[k] for k in keys}}


def write(cfg: Config, result: dict, run_dir):
    import numpy as np

    with open(run_dir.path("traces.npz"), "wb") as f:
        np.savez(f, **traces(result))
    run_dir.write_json("metrics.json", metrics(result))
    result["markdown"] = run_dir.write_results(results_markdown(cfg, result), cfg.quick)
    figures(cfg, result, run_dir.figure)


def main(argv: list[str] | None = None) -> dict:
    exp = common.experiment(Config, argv, "tuners", resolve=resolve, run=run, write=write)
    print()
    print(exp.out["markdown"])
    exp.report({}, " (config.json, traces.npz, metrics.json, results.md, figures)")
    exp.out["out_dir"] = exp.out_dir
    return exp.out


if __name__ == "__main__":
    common.cli(main)
