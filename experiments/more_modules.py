"""More modules: the same continuum cut into N = 3..24 modules (gdsmc.ArmParams.uniform).

For each N, on the same body:

1. the step test of that body: every length +6 cm / N and every bend +0.6 rad / N from the
   hanging equilibrium (the default 3-module step's totals, so the tip target is the same
   arc whatever N), under the trial-and-error SMC with gains per coordinate (λ on every
   coordinate, K on the lengths, K on the angles);
2. GD-SMC: `gdsmc.tune` of all 4N gains from there;
3. the tip's tracking (the last mass, p_N) and how the tuned gains move with N;
4. convergence of the model itself: the tip under a fixed tip load and the lowest natural
   frequencies of the hanging arm, for N up to `convergence_max`.

A run directory with config.json, metrics.json, results.md and four figures: the arm's
shape at a few instants for two N side by side, the tip error against time, the tuned
gains against N, and the convergence plot.

`--quick`: N = 3, 6 (convergence to 24), 1 s, 2 tuning steps with the finite-difference
gradient (one vmapped forward solve to compile, where the exact gradients' compilation
alone is minutes at N = 6 on 2 cores).

    python experiments/more_modules.py [--quick] [--out DIR] [--modules 3 6 12 24] ...
"""

from __future__ import annotations

import dataclasses
import math
import time

import common
from common import OutputConfig, TuningConfig, check, finite_positive

# The convergence load (tests/test_n_modules.py uses the same): a moment and a pull on
# the last module's actuators, the same load on every discretization.
MOMENT, PULL = 0.3, 2.0  # N m, N


@dataclasses.dataclass(frozen=True)
class BodyConfig:
    """The continuum (gdsmc.ArmParams.uniform; gdsmc's own values, sized like the default arm)."""

    mass: float = 1.2
    """total mass [kg]"""
    length: float = 0.6
    """total rest length [m]"""
    stiffness: float = 200.0
    """stiffness of each actuator line of the whole continuum [N/m] (k_i = N x this)"""
    damping: float = 5.0 / 3.0
    """damping of each actuator line [N s/m] (c_i = N x this)"""
    l: float = 0.1
    """rod length (actuator spacing) [m]"""


@dataclasses.dataclass(frozen=True)
class GainConfig:
    """The trial-and-error SMC per coordinate, as for the default arm (ControllerConfig)."""

    lam: float = 5.0
    """λ on every coordinate [1/s]"""
    K_length: float = 50.0
    """K on each module length [N]"""
    K_angle: float = 1.0
    """K on each bend angle [N m]"""
    phi: float = 0.2
    """boundary layer width φ"""


@dataclasses.dataclass(frozen=True)
class Config:
    """The same body with more and more modules: step response, GD-tuned gains, convergence."""

    modules: tuple[int, ...] = (3, 6, 12, 24)
    """the N to simulate and tune"""
    shapes: tuple[int, int] | None = None
    """the two N drawn side by side (None: the smallest and the largest of modules)"""
    convergence_max: int = 48
    """the largest N of the convergence study (N = 3, 6, 12, ... up to this)"""
    t1: float = 3.0
    """horizon of the step test [s]"""
    body: BodyConfig = BodyConfig()
    gains: GainConfig = GainConfig()
    tuning: TuningConfig = TuningConfig(steps=15, gradient="reverse")
    output: OutputConfig = OutputConfig()
    quick: bool = False
    """the same protocol, smaller: N = 3, 6, 1 s, 2 finite-difference tuning steps"""


def resolve(cfg: Config) -> Config:
    """Apply --quick, then refuse bad values (naming the field) before anything compiles."""
    if cfg.quick:
        cfg = dataclasses.replace(
            cfg,
            modules=tuple(n for n in cfg.modules if n <= 6) or (3,),
            convergence_max=min(cfg.convergence_max, 24),
            t1=min(cfg.t1, 1.0),
            tuning=dataclasses.replace(cfg.tuning, steps=min(cfg.tuning.steps, 2), gradient="fd"),
        )
    check(len(cfg.modules) >= 1, "modules", cfg.modules, "needs at least one N")
    check(all(n >= 1 for n in cfg.modules), "modules", cfg.modules, "every N must be >= 1")
    if cfg.shapes is not None:
        check(all(n >= 1 for n in cfg.shapes), "shapes", cfg.shapes, "every N must be >= 1")
    check(cfg.convergence_max >= 6, "convergence_max", cfg.convergence_max, "must be >= 6")
    finite_positive("t1", cfg.t1)
    b = cfg.body
    for name in ("mass", "length", "stiffness", "l"):
        finite_positive(f"body.{name}", getattr(b, name))
    check(math.isfinite(b.damping) and b.damping >= 0, "body.damping", b.damping, "must be >= 0")
    g = cfg.gains
    for name in ("lam", "K_length", "K_angle", "phi"):
        finite_positive(f"gains.{name}", getattr(g, name))
    check(cfg.tuning.steps >= 0, "tuning.steps", cfg.tuning.steps, "must be >= 0")
    finite_positive("tuning.learning_rate", cfg.tuning.learning_rate)
    return cfg


def body_arm(cfg: Config, n: int):
    import gdsmc

    b = cfg.body
    params = gdsmc.ArmParams.uniform(
        n, mass=b.mass, length=b.length, stiffness=b.stiffness, damping=b.damping, l=b.l
    )
    return gdsmc.ContinuumArm(params)


def body_step(arm):
    """The same-body step: +6 cm / N on every length, +0.6 rad / N on every bend."""
    import numpy as np

    import gdsmc

    n = arm.n_modules
    return gdsmc.default_step(arm, np.repeat([0.06 / n, 0.6 / n], n))


def trial_smc(cfg: Config, n: int):
    import jax.numpy as jnp

    import gdsmc

    g = cfg.gains
    K = jnp.concatenate([jnp.full(n, g.K_length), jnp.full(n, g.K_angle)])
    return gdsmc.SlidingModeController(jnp.full(2 * n, g.lam), K, g.phi)


def tip_path(arm, traj):
    """(tip positions (T, 2), backbones (T, N + 1, 2) from the base) along a trajectory."""
    import jax
    import jax.numpy as jnp

    p = jax.vmap(arm.positions)(traj.q)
    base = jnp.zeros((p.shape[0], 1, 2), p.dtype)
    return p[:, -1], jnp.concatenate([base, p], axis=1)


def tip_metrics(arm, ref, traj) -> dict:
    """The tip's tracking: RMS and final distance to the target tip p_N(q_f) [m]."""
    import numpy as np

    import gdsmc

    if not bool(traj.ok):
        return {"ok": False, "tip_rms": None, "tip_final": None, "rms_error": None, "cost": None}
    tip, _ = tip_path(arm, traj)
    target = np.asarray(arm.positions(ref.qf)[-1])
    dist = np.linalg.norm(np.asarray(tip) - target, axis=1)
    summary = gdsmc.metrics.summary(traj, ref)
    return {
        "ok": True,
        "tip_rms": float(np.sqrt(np.mean(dist**2))),
        "tip_final": float(dist[-1]),
        "rms_error": float(summary["rms_error"]),
        "cost": float(gdsmc.TrackingCost()(traj, ref)),
    }


def gain_summary(ctrl, n) -> dict:
    """Mean and range of the gains on the lengths and on the angles."""
    import numpy as np

    out = {}
    for name in ("lam", "K"):
        x = np.asarray(getattr(ctrl, name))
        for part, sl in (("length", slice(0, n)), ("angle", slice(n, 2 * n))):
            v = x[sl]
            out[f"{name}_{part}"] = {"mean": v.mean(), "min": v.min(), "max": v.max()}
    return out


def convergence(cfg: Config) -> dict:
    """The tip under the fixed tip load and the three lowest natural frequencies of the
    linearised hanging arm, for N = 3, 6, 12, ... up to `convergence_max`, with the
    successive differences and the observed orders log2(d_N / d_2N)."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    @eqx.filter_jit
    def solve(arm, F):
        q = arm.equilibrium(F, iters=30)
        q_hang = arm.equilibrium()
        residual = arm.potential_gradient(q) - arm.input_matrix(q) @ F
        D = arm.mass_matrix(q_hang)
        K = jax.jacfwd(arm.potential_gradient)(q_hang)
        return arm.positions(q)[-1], jnp.abs(residual).max(), D, K

    ns, n = [], 3
    while n <= cfg.convergence_max:
        ns.append(n)
        n *= 2
    tips, freqs, residuals = [], [], []
    for n in ns:
        arm = body_arm(cfg, n)
        F = np.zeros(2 * n)
        l = cfg.body.l
        F[-2], F[-1] = PULL / 2 + MOMENT / l, PULL / 2 - MOMENT / l
        tip, res, D, K = solve(arm, jnp.asarray(F))
        w2 = np.sort(np.linalg.eigvals(np.linalg.solve(np.asarray(D), np.asarray(K))).real)
        tips.append(np.asarray(tip))
        freqs.append(np.sqrt(np.maximum(w2[:3], 0)) / (2 * np.pi))
        residuals.append(float(res))

    def orders(x):
        d = [float(np.abs(b - a).max()) for a, b in zip(x, x[1:], strict=False)]
        return d, [math.log2(a / b) for a, b in zip(d, d[1:], strict=False)]

    d_tip, o_tip = orders(tips)
    d_f, o_f = orders(freqs)
    return {
        "modules": ns,
        "tip": np.array(tips),
        "frequencies_hz": np.array(freqs),
        "residual": residuals,
        "tip_differences": d_tip,
        "tip_orders": o_tip,
        "frequency_differences": d_f,
        "frequency_orders": o_f,
    }


def run(cfg: Config) -> dict:
    import gdsmc

    timings, per_n = {}, {}
    tc = cfg.tuning
    for n in cfg.modules:
        t = time.perf_counter()
        arm = body_arm(cfg, n)
        ref = body_step(arm)
        smc = trial_smc(cfg, n)
        print(f"N = {n}: tuning {4 * n} gains ({tc.steps} steps, {tc.gradient} gradient)...")
        result = gdsmc.tune(
            arm,
            smc,
            ref,
            cfg.t1,
            optimizer=tc.build(),
            steps=tc.steps,
            gradient=tc.gradient,
            progress=False,
        )
        trajs = {
            name: gdsmc.simulate(arm, ctrl, ref, cfg.t1, throw=False)
            for name, ctrl in (("smc", smc), ("gdsmc", result.best))
        }
        per_n[n] = {
            "arm": arm,
            "ref": ref,
            "trajs": trajs,
            "tune": result,
            "metrics": {k: tip_metrics(arm, ref, tr) for k, tr in trajs.items()},
            "gains": {"smc": gain_summary(smc, n), "gdsmc": gain_summary(result.best, n)},
        }
        timings[f"N={n} (tuning + runs, incl. compilation)"] = time.perf_counter() - t
    t = time.perf_counter()
    conv = convergence(cfg)
    timings["convergence"] = time.perf_counter() - t
    return {"per_n": per_n, "convergence": conv, "timings": timings}


def results_markdown(cfg: Config, out: dict) -> str:
    per_n, conv = out["per_n"], out["convergence"]

    def fmt(x):
        return "failed" if x is None else f"{x:.3g}"

    lines = [
        "# The same body with more modules",
        "",
        f"Step test of the body ({cfg.t1:g} s; +6 cm/N on each length, +0.6 rad/N on each "
        "bend), trial-and-error SMC and GD-SMC (all 4N gains tuned):",
        "",
        "| N | controller | tip RMS error [m] | tip final error [m] | RMS error [m, rad] | "
        "cost J | mean λ (lengths / angles) | mean K (lengths / angles) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for n, r in per_n.items():
        for name in ("smc", "gdsmc"):
            m, g = r["metrics"][name], r["gains"][name]
            lines.append(
                f"| {n} | {name} | {fmt(m['tip_rms'])} | {fmt(m['tip_final'])} | "
                f"{fmt(m['rms_error'])} | {fmt(m['cost'])} | "
                f"{g['lam_length']['mean']:.3g} / {g['lam_angle']['mean']:.3g} | "
                f"{g['K_length']['mean']:.3g} / {g['K_angle']['mean']:.3g} |"
            )
    lines += [
        "",
        f"Convergence of the model (tip load: {MOMENT} N m and {PULL} N on the last module):",
        "",
        "| N | tip n1 [m] | tip n3 [m] | f1 [Hz] | f2 [Hz] | f3 [Hz] |",
        "|---|---|---|---|---|---|",
    ]
    for n, tip, f in zip(conv["modules"], conv["tip"], conv["frequencies_hz"], strict=True):
        lines.append(
            f"| {n} | {tip[0]:.5f} | {tip[1]:.5f} | {f[0]:.4g} | {f[1]:.4g} | {f[2]:.4g} |"
        )
    to = ", ".join(f"{o:.2f}" for o in conv["tip_orders"]) or "— (needs three N)"
    fo = ", ".join(f"{o:.2f}" for o in conv["frequency_orders"]) or "— (needs three N)"
    dt = ", ".join(f"{d:.2g}" for d in conv["tip_differences"])
    df = ", ".join(f"{d:.2g}" for d in conv["frequency_differences"])
    lines += [
        "",
        f"- Successive differences of the loaded tip {dt} m: observed order {to} (in 1/N, "
        "from each doubling).",
        f"- Of the three lowest frequencies {df} Hz: observed order {fo}.",
        "",
    ]
    return "\n".join(lines)


def figures(cfg: Config, out: dict, save):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    per_n, conv = out["per_n"], out["convergence"]
    ns = sorted(per_n)
    pair = cfg.shapes or (ns[0], ns[-1])
    pair = [n for n in pair if n in per_n] or ns[:1]

    # the arm's shape at a few instants, two N side by side
    fig, axes = plt.subplots(1, len(pair), figsize=(3.6 * len(pair), 5.5), squeeze=False)
    for ax, n in zip(axes[0], pair, strict=False):
        r = per_n[n]
        tr = r["trajs"]["gdsmc"]
        ts = np.asarray(tr.ts)
        _, backbone = tip_path(r["arm"], tr)
        backbone = np.asarray(backbone)
        for frac, shade in ((0.0, 0.85), (0.05, 0.6), (0.15, 0.4), (1.0, 0.0)):
            i = int(np.argmin(np.abs(ts - frac * ts[-1])))
            ax.plot(*backbone[i].T, "-o", color=str(shade), ms=3, label=f"t = {ts[i]:.2f} s")
        target = np.concatenate([[[0.0, 0.0]], np.asarray(r["arm"].positions(r["ref"].qf))])
        ax.plot(*target.T, "--", color="tab:red", lw=1, label="target")
        ax.set_title(f"N = {n} modules (GD-SMC)")
        ax.set_xlabel("n1 [m]")
        ax.set_ylabel("n3 [m] (gravity down)")
        ax.invert_yaxis()
        ax.set_aspect("equal")
        ax.legend(fontsize=8)
    fig.tight_layout()
    save(fig, "shapes.png")

    # tip distance to its target against time
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True, constrained_layout=True)
    for ax, name in zip(axes, ("smc", "gdsmc"), strict=True):
        for n in ns:
            r = per_n[n]
            tr = r["trajs"][name]
            if not bool(tr.ok):
                continue
            tip, _ = tip_path(r["arm"], tr)
            target = np.asarray(r["arm"].positions(r["ref"].qf)[-1])
            ax.semilogy(tr.ts, np.linalg.norm(np.asarray(tip) - target, axis=1), label=f"N={n}")
        ax.set_title("trial-and-error SMC" if name == "smc" else "GD-SMC")
        ax.set_xlabel("time [s]")
        ax.legend()
    axes[0].set_ylabel("|tip - target tip| [m]")
    save(fig, "tip_error.png")

    # tuned gains against N (one unit per panel: K on the lengths and on the angles apart)
    fig, axes = plt.subplots(1, 3, figsize=(14, 4), constrained_layout=True)
    panels = (
        (axes[0], "lam", ("length", "angle"), "λ [1/s]"),
        (axes[1], "K", ("length",), "K on the lengths [N]"),
        (axes[2], "K", ("angle",), "K on the angles [N m]"),
    )
    colors = {"length": "tab:blue", "angle": "tab:orange"}
    for ax, gain, parts, title in panels:
        for part in parts:
            g = [per_n[n]["gains"]["gdsmc"][f"{gain}_{part}"] for n in ns]
            mean = np.array([x["mean"] for x in g])
            lo, hi = np.array([x["min"] for x in g]), np.array([x["max"] for x in g])
            ax.errorbar(ns, mean, [mean - lo, hi - mean], fmt="-o", color=colors[part],
                        capsize=3, label=f"on the {part}s (mean, min-max)")  # fmt: skip
            start = per_n[ns[0]]["gains"]["smc"][f"{gain}_{part}"]["mean"]
            ax.axhline(start, color=colors[part], ls=":", lw=1)
        ax.set_xscale("log", base=2)
        ax.set_xticks(ns, [str(n) for n in ns])
        ax.minorticks_off()
        ax.set_yscale("log")
        common.log_ticks(ax)
        ax.set_xlabel("modules N")
        ax.set_title(title)
        ax.legend(fontsize=8)
    fig.suptitle("GD-tuned gains against N (dotted: the trial-and-error start)")
    save(fig, "gains.png")

    # convergence of the model (one unit per panel)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharex=True, constrained_layout=True)
    mids = np.array(conv["modules"][1:])
    for ax, key, label, marker in (
        (axes[0], "tip_differences", "loaded tip position [m]", "-o"),
        (axes[1], "frequency_differences", "3 lowest natural frequencies [Hz]", "-s"),
    ):
        diffs = np.asarray(conv[key])
        ax.loglog(mids, diffs, marker, label="from N/2 to N modules")
        ax.loglog(mids, diffs[0] * (mids[0] / mids), "k:", lw=1, label="order 1 (∝ 1/N)")
        ax.set_xticks(mids, [str(n) for n in mids])
        ax.minorticks_off()
        ax.set_xlabel("N (difference from N/2)")
        ax.set_ylabel(f"change of the {label}")
        common.log_ticks(ax)
        ax.legend()
    fig.suptitle("Convergence of the discretised body")
    save(fig, "convergence.png")


def metrics_json(out: dict) -> dict:
    per_n = out["per_n"]
    return {
        "per_n": {
            str(n): {
                "metrics": r["metrics"],
                "gains": r["gains"],
                "tuned": {"lam": r["tune"].best.lam, "K": r["tune"].best.K},
                "tuning": {
                    "message": r["tune"].message,
                    "initial_cost": r["tune"].initial_cost,
                    "best_cost": r["tune"].best_cost,
                },
                "steps": {k: int(tr.stats["num_steps"]) for k, tr in r["trajs"].items()},
            }
            for n, r in per_n.items()
        },
        "convergence": out["convergence"],
        "timings": out["timings"],
    }


def write(cfg: Config, out: dict, run_dir):
    """The four figures, metrics.json and results.md."""
    t = time.perf_counter()
    figures(cfg, out, run_dir.figure)
    out["timings"]["figures"] = time.perf_counter() - t
    run_dir.write_json("metrics.json", metrics_json(out))
    run_dir.write_results(results_markdown(cfg, out), cfg.quick)


def main(argv: list[str] | None = None) -> dict:
    exp = common.experiment(Config, argv, "more_modules", resolve=resolve, run=run, write=write)
    out = exp.out
    print(results_markdown(exp.cfg, out))
    exp.report(out["timings"], " (config.json, metrics.json, results.md, figures)")
    out["out_dir"] = exp.out_dir
    return out


if __name__ == "__main__":
    common.cli(main)
