"""Compare the sliding mode family on the paper's arm and step test.

Six controllers (surface + reaching law), each from hand-picked gains (`FAMILIES` says
why), then tuned by the same gradient-descent budget with exact gradients on the certain,
noise-free arm (the paper's protocol), then evaluated untouched: `nominal`, `noise` (40%
band-limited input noise), `uncertain` (a ±20% perturbed arm, nominal model) and a
Monte-Carlo sweep (perturbed arms with fresh noise).

    python experiments/compare_controllers.py [--quick] [--out DIR] [--tuning.steps 30]
        [--families 'paper SMC' PID-SMC] [--workers 2] ...

Writes config.json, metrics.json, results.md and figures (tracking, control signals with a
zoom, box plots over the sweep, tuning convergence) to a run directory.
"""

from __future__ import annotations

import dataclasses
import time

import common
from common import (
    ArmConfig,
    NoiseLevelConfig,
    OutputConfig,
    ReferenceConfig,
    TuningConfig,
    check,
    finite_positive,
)

FAMILIES = (
    "paper SMC",
    "PID-SMC",
    "fast-terminal + exponential",
    "nonsingular-terminal + constant",
    "linear + super-twisting",
    "linear + adaptive",
)
CONDITIONS = ("nominal", "noise", "uncertain")


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """The uncertain condition and the Monte-Carlo sweep."""

    n: int = 30
    """Monte-Carlo samples per controller (a perturbed arm and fresh noise each)"""
    uncertainty: float = 0.2
    """relative half-width of the arm perturbation (the uncertain condition and the sweep)"""


@dataclasses.dataclass(frozen=True)
class Config:
    """Compare the SMC family: hand-picked gains, the same exact-gradient tuning budget,
    nominal / 40% noise / ±20% arm and a Monte-Carlo sweep."""

    arm: ArmConfig = ArmConfig()
    reference: ReferenceConfig = ReferenceConfig()
    families: tuple[str, ...] = FAMILIES
    """the families to run (names as in the results table)"""
    tuning: TuningConfig = TuningConfig(steps=30)
    noise: NoiseLevelConfig = NoiseLevelConfig()
    sweep: SweepConfig = SweepConfig()
    save_dt: float = 0.001
    """save grid of the evaluation runs [s] (1 ms resolves the noise's 5 ms samples)"""
    seed: int = 0
    """PRNG seed of the noise, the perturbed arm and the sweep"""
    workers: int = 0
    """families run side by side on host threads (0: the cores)"""
    output: OutputConfig = OutputConfig()
    quick: bool = False
    """the same protocol, smaller: 2 s horizon, 4 tuning steps, 6 sweep samples"""


def resolve(cfg: Config) -> Config:
    """Apply --quick, then refuse bad values (naming the field) before anything compiles."""
    if cfg.quick:
        cfg = dataclasses.replace(
            cfg,
            reference=dataclasses.replace(cfg.reference, t1=min(cfg.reference.t1, 2.0)),
            tuning=dataclasses.replace(cfg.tuning, steps=min(cfg.tuning.steps, 4)),
            sweep=dataclasses.replace(cfg.sweep, n=min(cfg.sweep.n, 6)),
        )
    unknown = [f for f in cfg.families if f not in FAMILIES]
    check(not unknown, "families", unknown, f"unknown; choose from {list(FAMILIES)}")
    check(len(cfg.families) >= 1, "families", cfg.families, "needs at least one family")
    finite_positive("reference.t1", cfg.reference.t1)
    check(cfg.tuning.steps >= 0, "tuning.steps", cfg.tuning.steps, "must be >= 0")
    check(cfg.noise.level >= 0, "noise.level", cfg.noise.level, "must be >= 0")
    finite_positive("noise.sample_time", cfg.noise.sample_time)
    u = cfg.sweep.uncertainty
    check(0 <= u < 1, "sweep.uncertainty", u, "must be in [0, 1)")
    check(cfg.sweep.n >= 1, "sweep.n", cfg.sweep.n, "must be >= 1")
    finite_positive("save_dt", cfg.save_dt)
    check(cfg.workers >= 0, "workers", cfg.workers, "must be >= 0")
    return cfg


def families():
    """The hand-picked controllers and the parameters tuned for each (dotted paths).

    Common ground: the paper SMC's trial-and-error gains (experiments/common.py:
    λ = 5/s, K = 50 N on the lengths and 1 N m on the angles, φ = 0.2, tanh), so each
    family differs from it only in its own terms:

    - PID-SMC: the same λ, K, φ with the integral surface (eq 35).
    - fast-terminal + exponential: λ = 5 plus β = 2, γ = 0.6 (the power term doubles the
      surface slope at |e| = 0.02 m and takes over near zero; ε = 1 mm/mrad), the
      exponential term k = K/φ/5 (a fifth of the boundary layer's own slope, so the loop
      is no stiffer than the paper's by more than 20%).
    - nonsingular-terminal + constant: β = 5, ρ = 1.5 (on S = 0, ė = -(β|e|)^(1/ρ):
      the paper's 0.2 s time constant at the step size), ε = 1 mm/s.
    - linear + super-twisting: k1 = 2K (at |S| = φ the proportional term equals the paper's
      K tanh(1)·1.2), k2 = 10 K/s (v absorbs a constant model error within ~0.1 s),
      ε = 1e-2 (units of S): at ε = 0 the |S|^(1/2) term's second derivative is unbounded
      at S = 0, where the run spends its time, and the solver takes 7.9x the paper SMC's
      steps; at 1e-2 the same tracking to 1.3e-5 relative in 1.6x
      (`benchmarks/super_twisting_steps.py`).
    - linear + adaptive: K̂(0) = K0 = K/2, rate = 5 K per unit |S| per s (K̂ reaches K
      after |S| ≈ 0.1 for 1 s), leak 0.1/s (bounded under noise).
    """
    import jax.numpy as jnp

    import gdsmc

    K = jnp.array([50.0, 50, 50, 1, 1, 1])
    lam, phi = 5.0, 0.2
    return {
        "paper SMC": (
            gdsmc.SlidingModeController(lam, K, phi),
            ("lam", "K"),
        ),
        "PID-SMC": (
            gdsmc.SlidingModeController(lam, K, phi, surface="pid"),
            ("lam", "K"),
        ),
        "fast-terminal + exponential": (
            gdsmc.SlidingModeController(
                surface=gdsmc.FastTerminalSurface(lam, 2.0, 0.6),
                reaching=gdsmc.ExponentialRate(K, K / phi / 5, phi),
            ),
            ("surface.lam", "surface.beta", "surface.gamma", "reaching.K", "reaching.k"),
        ),
        "nonsingular-terminal + constant": (
            gdsmc.SlidingModeController(
                surface=gdsmc.NonsingularTerminalSurface(5.0, 1.5),
                reaching=gdsmc.ConstantRate(K, phi),
            ),
            ("surface.beta", "surface.rho", "reaching.K"),
        ),
        "linear + super-twisting": (
            gdsmc.SlidingModeController(
                surface=gdsmc.LinearSurface(lam),
                reaching=gdsmc.SuperTwisting(2 * K, 10 * K, phi, eps=1e-2),
            ),
            ("surface.lam", "reaching.k1", "reaching.k2"),
        ),
        "linear + adaptive": (
            gdsmc.SlidingModeController(
                surface=gdsmc.LinearSurface(lam),
                reaching=gdsmc.AdaptiveRate(K / 2, 5 * K, 0.1, phi),
            ),
            ("surface.lam", "reaching.K0", "reaching.rate"),
        ),
    }


# --- evaluation ------------------------------------------------------------------------------

METRICS = (
    "rms_error",
    "overshoot_pct",
    "settling_time",
    "chattering_index",
    "control_effort",
    "reaching_time",
    "steady_state_error",
)


def evaluate(arm, ctrl, ref, t1, plant, disturbance, ts):
    """One run (the controller's model is always the nominal arm, so the certain, the
    uncertain and the sweep runs share one compiled program per solver)."""
    import gdsmc

    traj = gdsmc.simulate(
        plant, ctrl, ref, t1, model=arm, disturbance=disturbance, ts=ts, throw=False
    )
    m = gdsmc.metrics.summary(traj, ref)
    row = {k: float(m[k]) if bool(traj.ok) else float("nan") for k in METRICS}
    row["ok"] = bool(traj.ok)
    return traj, row


@dataclasses.dataclass(frozen=True)
class _Setup:
    """What every family's runs share: the arm, the step, the noise, the perturbed arm,
    the sweep's keys and the save grid."""

    arm: object
    ref: object
    t1: float
    std: object
    noise: object
    uncertain: object
    sweep_keys: object
    ts: object


def setup(cfg: Config) -> _Setup:
    import jax
    import numpy as np

    import gdsmc

    a = cfg.arm
    arm = gdsmc.ContinuumArm(
        gdsmc.ArmParams(m=a.m, I=a.I, k=a.k, c=a.c, l=a.l, s0=a.s0, g=a.g), rotation=a.rotation
    )
    ref = gdsmc.default_step(arm, cfg.reference.amplitude)
    t1 = cfg.reference.t1
    k_noise, k_arm, k_sweep = jax.random.split(jax.random.key(cfg.seed), 3)
    # One disturbance for every controller: 40% of the paper SMC's nominal u RMS (the
    # time RMS over [0, t1], gdsmc.relative_noise's rule).
    noise = gdsmc.relative_noise(
        arm, families()["paper SMC"][0], ref, t1, cfg.noise.level, cfg.noise.sample_time, k_noise
    )
    return _Setup(
        arm=arm,
        ref=ref,
        t1=t1,
        std=noise.std,
        noise=noise,
        uncertain=arm.perturbed(k_arm, cfg.sweep.uncertainty),
        sweep_keys=jax.random.split(k_sweep, cfg.sweep.n),
        ts=np.linspace(0.0, t1, int(round(t1 / cfg.save_dt)) + 1),
    )


def run_family(cfg: Config, s: _Setup, name: str) -> dict:
    """One family: tuned from its hand-picked gains, then evaluated in every condition and
    over the sweep (its own programs: families are independent)."""
    import jax
    import numpy as np

    import gdsmc

    t = time.perf_counter()
    start, paths = families()[name]
    print(f"{name}: tuning {', '.join(paths)} ({cfg.tuning.steps} steps)...", flush=True)
    # tuning.optimizer's default, armijo, is the step rule the documented comparison was
    # made with (tune's default before Levenberg-Marquardt): docs/compare_results.md.
    result = gdsmc.tune(
        s.arm, start, s.ref, s.t1, tunable=paths, steps=cfg.tuning.steps, progress=False,
        optimizer=cfg.tuning.build(), gradient=cfg.tuning.gradient,
    )  # fmt: skip
    tuned, history = result.best, np.asarray(result.history["cost"])
    res, trajs = {}, {}
    for cond, plant, dist in (
        ("nominal", s.arm, None),
        ("noise", s.arm, s.noise),
        ("uncertain", s.uncertain, None),
    ):
        trajs[cond], res[cond] = evaluate(s.arm, tuned, s.ref, s.t1, plant, dist, s.ts)
    rows = []
    for k in s.sweep_keys:
        k_p, k_n = jax.random.split(k)
        sample_noise = gdsmc.noise_for_std(s.std, cfg.noise.sample_time, k_n)
        plant = s.arm.perturbed(k_p, cfg.sweep.uncertainty)
        rows.append(evaluate(s.arm, tuned, s.ref, s.t1, plant, sample_noise, s.ts)[1])
    elapsed = time.perf_counter() - t
    print(f"{name}: done in {elapsed:.1f} s; J/J0 {history.min() / history[0]:.3f}", flush=True)
    return dict(
        tuned=tuned,
        history=history,
        results=res,
        trajs=trajs,
        sweep={m: np.array([r[m] for r in rows]) for m in (*METRICS, "ok")},
        timings=elapsed,
    )


def run(cfg: Config) -> dict:
    """Every family of `cfg.families`, `cfg.workers` side by side (host threads: one
    family's programs compile and run while another's do; each family's `timings` entry is
    its own wall time, so with workers > 1 they overlap)."""
    import gdsmc

    s = setup(cfg)
    workers = cfg.workers or gdsmc.parallel.default_workers()
    names = cfg.families
    runs = gdsmc.parallel.thread_map(lambda name: run_family(cfg, s, name), names, workers)
    done = dict(zip(names, runs, strict=True))
    out = {"ref": s.ref, "t1": s.t1, "workers": workers, "families": names}
    for part in ("tuned", "history", "results", "trajs", "sweep", "timings"):
        out[part] = {name: done[name][part] for name in names}
    return out


# --- artifacts ---------------------------------------------------------------------------------


def _fmt(x, digits=3):
    if x is None or x != x:
        return "—"
    return "0" if abs(x) < 1e-6 else f"{x:.{digits}g}"


def results_markdown(cfg: Config, out: dict) -> str:
    n = cfg.sweep.n
    lines = [
        "# The SMC family on the step test",
        "",
        f"{out['t1']:g} s step test; every controller tuned by {cfg.tuning.steps} steps of "
        f"`gdsmc.tune` (step rule `{cfg.tuning.optimizer}`, {cfg.tuning.gradient} exact "
        f"gradients) on the certain arm, then: nominal, {100 * cfg.noise.level:g}% input "
        f"noise, a ±{100 * cfg.sweep.uncertainty:g}% arm; Monte-Carlo: {n} perturbed arms "
        "with fresh noise.",
        "",
        "| controller | condition | RMS error | overshoot % | settling [s] | chattering "
        "[N/s] | effort [N² s] | J/J0 tuned |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in out["families"]:
        for cond in CONDITIONS:
            r = out["results"][name][cond]
            if not r["ok"]:
                lines.append(f"| {name} | {cond} | failed | | | | | |")
                continue
            lines.append(
                f"| {name} | {cond} | {_fmt(r['rms_error'])} | {_fmt(r['overshoot_pct'])} | "
                f"{_fmt(r['settling_time'])} | {_fmt(r['chattering_index'])} | "
                f"{_fmt(r['control_effort'])} | "
                f"{_fmt(_ratio(out['history'][name])) if cond == 'nominal' else ''} |"
            )
    lines += [
        "",
        f"Monte-Carlo sweep ({n} samples): median [5th, 95th percentile] over the ok samples.",
        "",
        "| controller | failures | RMS error | chattering [N/s] | overshoot % |",
        "|---|---|---|---|---|",
    ]
    for name in out["families"]:
        s = out["sweep"][name]
        ok = s["ok"].astype(bool)

        def pct(m, s=s, ok=ok):
            x = s[m][ok]
            if x.size == 0:
                return "—"
            import numpy as np

            lo, mid, hi = np.percentile(x, [5, 50, 95])
            return f"{_fmt(mid)} [{_fmt(lo)}, {_fmt(hi)}]"

        lines.append(
            f"| {name} | {int((~ok).sum())} / {ok.size} | {pct('rms_error')} | "
            f"{pct('chattering_index')} | {pct('overshoot_pct')} |"
        )
    lines += ["", "Tuned parameters (per coordinate s1 s2 s3 θ1 θ2 θ3):", ""]
    for name in out["families"]:
        lines.append(f"- {name}: " + "; ".join(f"{k} {v}" for k, v in _gains(out, name).items()))
    lines.append("")
    return "\n".join(lines)


def _ratio(history):
    return history.min() / history[0]


def _gains(out, name):
    import numpy as np

    import gdsmc

    ctrl = out["tuned"][name]
    g = {}
    for part in ("surface", "reaching"):
        for field, v in gdsmc.surfaces.array_fields(getattr(ctrl, part)).items():
            g[f"{part}.{field}"] = np.array2string(np.asarray(v), precision=3, separator=" ")
    return g


def figures(out, save):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.ticker import MaxNLocator

    colors = dict(zip(FAMILIES, plt.get_cmap("tab10").colors, strict=False))
    labels = ("e s1 [mm]", "e s2 [mm]", "e s3 [mm]", "e θ1 [rad]", "e θ2 [rad]", "e θ3 [rad]")
    scale = np.array([1e3, 1e3, 1e3, 1.0, 1.0, 1.0])  # lengths in mm

    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True, constrained_layout=True)
    fig.suptitle("Tracking error after tuning, nominal arm (the 2 cm / 0.2 rad step at t = 0)")
    for name in out["families"]:
        tr = out["trajs"][name]["nominal"]
        ts, e = np.asarray(tr.ts), np.asarray(tr.e)
        for j, ax in enumerate(axes.ravel()):
            ax.plot(ts, scale[j] * e[:, j], lw=1.1, color=colors[name], label=name)
    for j, ax in enumerate(axes.ravel()):
        ax.set_ylabel(labels[j])
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlim(0, min(out["t1"], 2.0))
    for ax in axes[1]:
        ax.set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=8)
    save(fig, "tracking.png")

    # Control signals: actuator F13 (module 3, whose θ3 is the most sensitive) without
    # noise over the first second, under noise, and a 0.1 s zoom on the saved samples.
    fig, (clean, full, zoom) = plt.subplots(
        1, 3, figsize=(15, 4.2), constrained_layout=True, gridspec_kw={"width_ratios": [1, 1.3, 1]}
    )
    fig.suptitle(f"Actuator F13: nominal, and under {100 * out['noise_level']:g}% input noise")
    t_zoom = (0.5 * out["t1"], 0.5 * out["t1"] + 0.1)
    for name in out["families"]:
        tr = out["trajs"][name]["nominal"]
        ts, F = np.asarray(tr.ts), np.asarray(tr.F)[:, 4]
        sel = ts <= 1.0
        clean.plot(ts[sel], F[sel], lw=1.0, color=colors[name], label=name)
        tr = out["trajs"][name]["noise"]
        ts, F = np.asarray(tr.ts), np.asarray(tr.F)[:, 4]
        full.plot(ts, F, lw=0.5, color=colors[name], label=name)
        sel = (ts >= t_zoom[0]) & (ts <= t_zoom[1])
        zoom.plot(ts[sel], F[sel], ".-", ms=2, lw=0.8, color=colors[name])
    clean.set_title("nominal, first second", fontsize=9)
    full.set_title("40% input noise", fontsize=9)
    zoom.set_title("noise, zoom (saved samples)", fontsize=9)
    full.axvspan(*t_zoom, color="0.8")
    clean.set_ylabel("F13 [N]")
    for ax in (clean, full, zoom):
        ax.set_xlabel("time [s]")
    clean.legend(fontsize=7)
    save(fig, "control.png")

    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5), constrained_layout=True)
    fig.suptitle(f"Monte-Carlo sweep: {out['n_sweep']} perturbed arms with fresh noise")
    for ax, metric, label in (
        (axes[0], "rms_error", "RMS error, s [m] and θ [rad] pooled"),
        (axes[1], "chattering_index", "chattering index [N/s]"),
    ):
        names = out["families"]
        data = [out["sweep"][n][metric][out["sweep"][n]["ok"].astype(bool)] for n in names]
        ax.boxplot(data, whis=(5, 95))
        ax.set_xticks(range(1, len(names) + 1), [n.replace(" + ", "\n+ ") for n in names])
        ax.tick_params(axis="x", labelsize=7)
        ax.set_ylabel(label)
        ax.set_yscale("log")
        common.log_ticks(ax)
    save(fig, "sweep_boxplots.png")

    fig, ax = plt.subplots(figsize=(6.5, 4.2), constrained_layout=True)
    for name in out["families"]:
        h = out["history"][name]
        style = "--" if name == "PID-SMC" else "-"
        ax.plot(np.arange(h.size), h, ".", ls=style, color=colors[name], label=name)
    ax.set_xlabel("accepted iteration")
    ax.set_ylabel("cost J (TrackingCost)")
    ax.set_yscale("log")
    common.log_ticks(ax)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title("Tuning convergence (exact gradients, same budget)")
    ax.legend(fontsize=7)
    save(fig, "convergence.png")


def write(cfg: Config, out: dict, run_dir):
    """The figures, metrics.json and results.md."""
    out["noise_level"], out["n_sweep"] = cfg.noise.level, cfg.sweep.n
    figures(out, run_dir.figure)
    metrics = {
        "results": out["results"],
        "sweep": out["sweep"],
        "tuning": {n: out["history"][n] for n in out["families"]},
        "tuned": {n: _gains(out, n) for n in out["families"]},
        "timings": out["timings"],
    }
    run_dir.write_json("metrics.json", metrics)
    run_dir.write_results(results_markdown(cfg, out), cfg.quick)


def main(argv: list[str] | None = None) -> dict:
    exp = common.experiment(Config, argv, "compare", resolve=resolve, run=run, write=write)
    out = exp.out
    print(results_markdown(exp.cfg, out))
    print(f"total {exp.elapsed():.1f} s; wrote {exp.out_dir}/")
    out["out_dir"] = exp.out_dir
    return out


if __name__ == "__main__":
    common.cli(main)
