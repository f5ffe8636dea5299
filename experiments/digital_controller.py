"""The paper's controllers as they would run on the robot: a digital loop.

The trial-and-error SMC and the GD-SMC tuned in the continuous loop (as
`reproduce_paper.py` tunes it) are deployed, untouched, on digital loops (`gdsmc.simulate`
with `sample_time`): 1 kHz and 250 Hz, a one-sample computation delay, quantizing
encoders, the velocity estimated from the measured positions (`LevantDifferentiator` or
`DirtyDerivative`), actuators that saturate; nominal, with 40% input noise, and over
±20% arms. Then the same controllers tuned *in* the digital loop by exact gradients, and
the implicit discrete-time SMC (`ImplicitRate`).

Settings, in full: `hardware.saturation` is a multiple of the largest force that holds
the arm at rest at the step's target (gravity and springs); every actuator gets the same
limit. `hardware.levant_margin` sizes Levant's L = margin × the largest |q̈| per coordinate
over the continuous trial-and-error loop's run (Levant's condition L ≥ sup |f̈|: exact
differentiation of that loop's positions; the discrete differentiator then switches by
T λ0 L per sample, and the digital loop's own oscillations can exceed the bound).

    python experiments/digital_controller.py [--quick] [--out DIR] [--rates 1000 250] ...

Writes config.json, metrics.json, results.md and figures: tracking.png, control.png (with
a zoom where the command chatters), velocity.png (the estimate against the true q̇),
sweep_rms_error.png (box plots over the sweep).
"""

from __future__ import annotations

import dataclasses
import math

import common
from common import (
    ArmConfig,
    ControllerConfig,
    NoiseConfig,
    OutputConfig,
    ReferenceConfig,
    SolverConfig,
    TuningConfig,
    check,
    finite_positive,
)

ESTIMATORS = ("levant", "dirty")
ESTIMATOR_LABELS = {
    "levant": "Levant differentiator",
    "dirty": "dirty derivative",
    "true": "true q̇",
}


@dataclasses.dataclass(frozen=True)
class HardwareConfig:
    """The digital loop's hardware (the same for every controller)."""

    rates: tuple[float, ...] = (1000.0, 250.0)
    """controller sample rates [Hz]"""
    delay: float = 1.0
    """computation delay, in samples (0 to 1; 1: the command computed at t_k acts at t_k+1)"""
    length_resolution: float = 1e-5
    """encoder resolution on the module lengths [m]: a 10 µm linear encoder"""
    angle_resolution: float = 2 * math.pi / 2**14
    """encoder resolution on the bend angles [rad]: a 14-bit absolute encoder"""
    saturation: float = 2.0
    """actuator limit, a multiple of the largest force holding the arm at the target"""
    levant_margin: float = 1.0
    """Levant's L = margin × sup |q̈| of the continuous loop, per coordinate"""
    dirty_tau: float = 2.0
    """the dirty derivative's τ, in samples"""


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """The ±20% arms (gdsmc.sweep), on the first rate's loop with each estimator."""

    n: int = 50
    uncertainty: float = 0.2
    seed: int = 0
    chunk: int = 10


@dataclasses.dataclass(frozen=True)
class Config:
    """The paper's SMCs on a digital loop: deployed as tuned, and tuned in the loop."""

    arm: ArmConfig = ArmConfig()
    reference: ReferenceConfig = ReferenceConfig(t1=3.0)
    controller: ControllerConfig = ControllerConfig()
    noise: NoiseConfig = NoiseConfig()
    tuning: TuningConfig = TuningConfig(steps=30, optimizer="lm")
    hardware: HardwareConfig = HardwareConfig()
    sweep: SweepConfig = SweepConfig()
    solver: SolverConfig = SolverConfig()
    output: OutputConfig = OutputConfig()
    refine_steps: int = 20
    """loop tuning's steps on every sample, after tuning.steps on the default grid"""
    quick: bool = False
    """the same protocol, smaller: the slowest rate, 1 s, 2 tuning steps, 4 samples"""


def resolve(cfg: Config) -> Config:
    """Apply --quick, then refuse bad values (naming the field) before anything compiles."""
    if cfg.quick:
        cfg = dataclasses.replace(
            cfg,
            reference=dataclasses.replace(cfg.reference, t1=min(cfg.reference.t1, 1.0)),
            tuning=dataclasses.replace(cfg.tuning, steps=min(cfg.tuning.steps, 2)),
            refine_steps=min(cfg.refine_steps, 1),
            hardware=dataclasses.replace(cfg.hardware, rates=cfg.hardware.rates[-1:]),
            sweep=dataclasses.replace(cfg.sweep, n=min(cfg.sweep.n, 4), chunk=2),
        )
    cfg = common.for_modules(cfg)
    hw = cfg.hardware
    check(len(hw.rates) >= 1, "hardware.rates", hw.rates, "needs at least one")
    finite_positive("hardware.rates", hw.rates)
    check(0 <= hw.delay <= 1, "hardware.delay", hw.delay, "must be in [0, 1] samples")
    for name in ("length_resolution", "angle_resolution", "saturation", "levant_margin"):
        finite_positive(f"hardware.{name}", getattr(hw, name))
    finite_positive("hardware.dirty_tau", hw.dirty_tau)
    finite_positive("reference.t1", cfg.reference.t1)
    for rate in hw.rates:
        samples = cfg.reference.t1 * rate
        check(abs(samples - round(samples)) < 1e-9 * samples, "hardware.rates", rate,
              f"must give a whole number of samples in t1={cfg.reference.t1}")  # fmt: skip
    check(cfg.noise.level >= 0, "noise.level", cfg.noise.level, "must be >= 0")
    check(cfg.sweep.n >= 1, "sweep.n", cfg.sweep.n, "must be >= 1")
    check(0 <= cfg.sweep.uncertainty < 1, "sweep.uncertainty", cfg.sweep.uncertainty,
          "must be in [0, 1)")  # fmt: skip
    check(cfg.tuning.steps >= 0, "tuning.steps", cfg.tuning.steps, "must be >= 0")
    check(cfg.refine_steps >= 0, "refine_steps", cfg.refine_steps, "must be >= 0")
    return cfg


# --- the hardware ------------------------------------------------------------------------------


def hardware(cfg: Config, arm, ref, smc, sim) -> dict:
    """The loop's hardware, sized from the arm: the saturation limit from the force that
    holds the step's target, Levant's L from the continuous loop's largest acceleration."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import gdsmc

    hw, n = cfg.hardware, arm.n_modules
    q_target = ref(cfg.reference.t1)[0]
    hold = np.asarray(gdsmc.dynamics.solve_input(arm, q_target, arm.bias(q_target, 0 * q_target)))
    limit = hw.saturation * float(np.max(np.abs(hold)))
    # q̈ from the dynamics at the states of a 0.1 ms grid (the reaching transient's peak
    # lasts a few ms: a difference quotient of the saved q̇ on the default grid misses it)
    ts = np.linspace(0.0, cfg.reference.t1, int(round(cfg.reference.t1 / 1e-4)) + 1)
    traj = gdsmc.simulate(arm, smc, ref, cfg.reference.t1, ts=ts, **sim)
    accel = jax.vmap(lambda q, qd, F: gdsmc.forward_dynamics(arm, q, qd, arm.input_matrix(q) @ F))
    qdd = np.asarray(accel(traj.q, traj.qd, traj.F))
    L = hw.levant_margin * np.max(np.abs(qdd), axis=0)
    res = jnp.asarray([hw.length_resolution] * n + [hw.angle_resolution] * n)
    return {"limit": limit, "hold": hold, "L": L, "resolution": res}


def loop(cfg: Config, hw: dict, rate: float, estimator: str) -> dict:
    """simulate's keywords for the digital loop at `rate` with `estimator`."""
    import jax.numpy as jnp

    import gdsmc

    T = 1.0 / rate
    est = (
        gdsmc.estimators.LevantDifferentiator(jnp.asarray(hw["L"]))
        if estimator == "levant"
        else gdsmc.estimators.DirtyDerivative(cfg.hardware.dirty_tau * T)
    )
    return {
        "sample_time": T,
        "delay": cfg.hardware.delay * T,
        "actuator": gdsmc.actuators.Saturation(hw["limit"]),
        "sensor": gdsmc.sensors.Quantizer(hw["resolution"]),
        "estimator": est,
    }


# --- the runs ----------------------------------------------------------------------------------


def deployed_metrics(traj, ref, limit) -> dict:
    """The headline metrics of one run, on the true state, and the time in saturation."""
    import numpy as np

    import gdsmc

    m = gdsmc.metrics.summary(traj, ref)
    out = {k: float(m[k]) for k in ("rms_error", "overshoot_pct", "chattering_index")}
    F = np.asarray(traj.F)
    out["saturated_pct"] = float(100 * np.mean(np.any(np.abs(F) >= limit, axis=1)))
    out["ok"] = bool(traj.ok)
    return out


def run(cfg: Config) -> dict:
    import jax
    import jax.numpy as jnp

    import gdsmc

    arm = cfg.arm.build()
    ref = gdsmc.default_step(arm, cfg.reference.amplitude)
    t1, c = cfg.reference.t1, cfg.controller
    smc = gdsmc.SlidingModeController(jnp.asarray(c.lam), jnp.asarray(c.K), c.phi)
    sim = {"solver": cfg.solver.build(), "rtol": cfg.solver.rtol, "atol": cfg.solver.atol}
    tune_kw = dict(optimizer=cfg.tuning.build(), steps=cfg.tuning.steps, progress=False, **sim)
    print(f"tuning in the continuous loop ({cfg.tuning.steps} steps)...")
    gd = gdsmc.tune(arm, smc, ref, t1, **tune_kw).best
    hw = hardware(cfg, arm, ref, smc, sim)
    print(f"saturation at {hw['limit']:.3g} N; Levant L = {hw['L'].round(3).tolist()}")
    ctrls, tuned = {"smc": smc, "gdsmc": gd}, {}
    for rate in cfg.hardware.rates:
        kw = {k: v for k, v in loop(cfg, hw, rate, "levant").items() if k != "sensor"}
        print(f"tuning in the {rate:g} Hz loop ({cfg.tuning.steps} + {cfg.refine_steps} steps)...")
        ctrls[f"digital@{rate:g}"], tuned[rate] = tune_in_loop(
            arm, smc, ref, t1, tune_kw, cfg.refine_steps, sim, kw
        )
        ctrls[f"implicit@{rate:g}"] = implicit_smc(gd)
    noise = gdsmc.relative_noise(
        arm, smc, ref, t1, level=cfg.noise.level, sample_time=cfg.noise.sample_time,
        key=jax.random.key(cfg.noise.seed), **sim,
    )  # fmt: skip
    rows, trajs = deploy(cfg, arm, ref, ctrls, hw, noise, sim)
    sweeps = sweep_all(cfg, arm, ref, ctrls, hw, sim)
    return {"hw": hw, "rows": rows, "trajs": trajs, "sweeps": sweeps, "ref": ref, "ctrls": ctrls,
            "tuned": tuned}  # fmt: skip


def tune_in_loop(arm, smc, ref, t1, tune_kw, refine_steps, sim, kw):
    """Tune in the sampled loop: `tune_kw["steps"]` on the loop's default save grid (every
    j-th sample beyond 1,000 samples: the cost's chattering term sees one command in j),
    then `refine_steps` from there on every sample, where it sees every held command.
    (the tuned controller, its `TrackingCost()` (`tune`'s default) at each stage)."""
    import numpy as np

    import gdsmc

    T = kw["sample_time"]
    every = np.arange(int(round(t1 / T)) + 1) * T
    cost = gdsmc.TrackingCost()

    def on_every(c):
        return float(cost(gdsmc.simulate(arm, c, ref, t1, ts=every, **sim, **kw), ref))

    coarse = gdsmc.tune(arm, smc, ref, t1, **tune_kw, **kw)
    fine = gdsmc.tune(arm, coarse.best, ref, t1, **{**tune_kw, "steps": refine_steps},
                      ts=every, **kw)  # fmt: skip
    return fine.best, {
        "tuning_grid_points": len(gdsmc.digital.default_ts(t1, T)),
        "start": coarse.initial_cost,
        "coarse": coarse.best_cost,
        "start_every_sample": on_every(smc),
        "coarse_every_sample": fine.initial_cost,
        "refined_every_sample": fine.best_cost,
    }


def implicit_smc(gd):
    """The GD-SMC's surface with the implicit discrete-time reaching law at its K."""
    import gdsmc

    return gdsmc.SlidingModeController(
        surface=gd.surface, reaching=gdsmc.reaching.ImplicitRate(gd.K)
    )


def _applies(name: str, rate: float) -> bool:
    """A controller tuned for one rate runs on that rate's loop only."""
    return "@" not in name or name.endswith(f"@{rate:g}")


def deploy(cfg, arm, ref, ctrls, hw, noise, sim):
    """Every controller on the continuous loop and on each digital loop, each estimator,
    with and without the noise: (rows of metrics, the trajectories the figures draw)."""
    import equinox as eqx
    import numpy as np

    import gdsmc

    # the noise-free digital runs get the noise at zero power: the same compiled program
    # as the noisy ones (the held noise adds exactly 0)
    silent = eqx.tree_at(lambda d: d.power, noise, 0.0 * noise.power)
    cases = [(name, "continuous", "true", {}, math.inf) for name in ("smc", "gdsmc")]
    for rate in cfg.hardware.rates:
        for est in ESTIMATORS:
            kw = loop(cfg, hw, rate, est)
            cases += [(name, f"{rate:g} Hz", est, kw, hw["limit"]) for name in ctrls
                      if _applies(name, rate)]  # fmt: skip
    # saves one sample time of the fastest loop apart: every held command of every loop is
    # on the grid, so the chattering index is the command's whole total variation
    ts = np.linspace(
        0.0, cfg.reference.t1, int(round(cfg.reference.t1 * max(cfg.hardware.rates))) + 1
    )
    rows, trajs = [], {}
    for name, lp, est, kw, limit in cases:
        quiet = None if lp == "continuous" else silent
        for level, d in (("0", quiet), (f"{cfg.noise.level:g}", noise)):
            print(f"{label(name)}, {lp}, {est}, noise {level}")
            traj = gdsmc.simulate(
                arm, ctrls[name], ref, cfg.reference.t1, ts=ts, disturbance=d, throw=False,
                **sim, **kw,
            )  # fmt: skip
            metrics = deployed_metrics(traj, ref, limit)
            rows.append(dict(controller=name, loop=lp, estimator=est, noise=level, **metrics))
            trajs[(name, lp, est, level)] = traj
    return rows, trajs


def sweep_all(cfg, arm, ref, ctrls, hw, sim) -> dict:
    """Each controller on the ±20% arms, on the first rate's loop with each estimator
    (noise-free): {(name, estimator): SweepResult}."""
    import jax

    import gdsmc

    rate, sw, out = cfg.hardware.rates[0], cfg.sweep, {}
    for est in ESTIMATORS:
        kw = loop(cfg, hw, rate, est)
        for name, ctrl in ctrls.items():
            if not _applies(name, rate):
                continue
            print(f"sweep {name} at {rate:g} Hz, {est}: {sw.n} arms")
            out[(name, est)] = gdsmc.sweep(
                arm, ctrl, ref, cfg.reference.t1, n=sw.n, key=jax.random.key(sw.seed),
                uncertainty=sw.uncertainty, chunk=sw.chunk, **sim, **kw,
            )  # fmt: skip
    return out


# --- the outputs -------------------------------------------------------------------------------

LABELS = {"smc": "trial-and-error SMC", "gdsmc": "GD-SMC (tuned continuous)"}


def label(name: str) -> str:
    if name.startswith("digital@"):
        return f"GD-SMC tuned at {name.split('@')[1]} Hz"
    if name.startswith("implicit@"):
        return f"implicit SMC ({name.split('@')[1]} Hz)"
    return LABELS[name]


def results_markdown(cfg: Config, out: dict) -> str:
    hw, h = out["hw"], cfg.hardware
    n_ts = len(next(iter(out["trajs"].values())).ts)
    lines = [
        "# The paper's SMCs on a digital loop",
        "",
        f"Step test {cfg.reference.t1:g} s. Digital loops at {', '.join(f'{r:g}' for r in h.rates)}"
        f" Hz, delay {h.delay:g} sample; encoders {h.length_resolution:g} m and "
        f"{h.angle_resolution:.3g} rad; actuators saturating at {hw['limit']:.3g} N "
        f"({h.saturation:g}x the largest holding force, {max(abs(hw['hold'])):.3g} N); "
        f"Levant L = {', '.join(f'{v:.3g}' for v in hw['L'])}; dirty derivative τ = "
        f"{h.dirty_tau:g} samples. Noise: {cfg.noise.level:.0%} band-limited input noise. "
        f"GD-SMC tuned at a rate: {cfg.tuning.steps} `{cfg.tuning.optimizer}` steps of "
        "`gdsmc.tune` from the trial-and-error gains in that loop (nominal arm, Levant "
        "estimate, no quantizer: its derivative is zero), the cost read on the loop's "
        f"default save grid, then {cfg.refine_steps} on every sample (the tuning table "
        "below). "
        "Metrics on the true state; chattering index: total variation of the applied F "
        "(what the actuators deliver: with the delay, the previous sample's command, "
        f"clipped) per second on a grid one sample of the fastest loop apart ({n_ts} points, "
        "so every held command is on it); saturated: % of the grid's times with a command at "
        "or beyond the limit.",
        "",
        "| controller | loop | velocity | noise | RMS error | overshoot % | chattering index "
        "[N/s] | saturated % | ok |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in out["rows"]:
        est = ESTIMATOR_LABELS.get(r["estimator"], r["estimator"])
        lines.append(
            f"| {label(r['controller'])} | {r['loop']} | {est} | {r['noise']} | "
            f"{r['rms_error']:.3g} | {r['overshoot_pct']:.3g} | {r['chattering_index']:.4g} | "
            f"{r['saturated_pct']:.3g} | {'yes' if r['ok'] else 'FAILED'} |"
        )
    lines += ["", "## Tuning in the loop: the cost, `TrackingCost()`", "",
              f"{cfg.tuning.steps} steps on the loop's default save grid, then "
              f"{cfg.refine_steps} on every sample, where the chattering term sees every "
              "held command.", "",
              "| loop | default grid [points] | J start | J tuned | every sample: J start | "
              "J tuned on the default grid | J refined |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    for rate, t in out["tuned"].items():
        lines.append(
            f"| {rate:g} Hz | {t['tuning_grid_points']} | {t['start']:.4g} | "
            f"{t['coarse']:.4g} | {t['start_every_sample']:.4g} | "
            f"{t['coarse_every_sample']:.4g} | {t['refined_every_sample']:.4g} |"
        )
    lines += ["", f"## ±{cfg.sweep.uncertainty:.0%} arms at {h.rates[0]:g} Hz "
              f"({cfg.sweep.n} samples, noise-free)", "",
              "| controller | velocity | failed | RMS error p50 [p5, p95] | overshoot % p50 |",
              "|---|---|---|---|---|"]  # fmt: skip
    for (name, est), res in out["sweeps"].items():
        s = res.summary()
        r, o = s["rms_error"], s["overshoot_pct"]
        lines.append(
            f"| {label(name)} | {ESTIMATOR_LABELS[est]} | {s['n_failed']} / "
            f"{s['n_ok'] + s['n_failed']} | {r['p50']:.3g} [{r['p5']:.3g}, {r['p95']:.3g}] | "
            f"{o['p50']:.3g} |"
        )
    return "\n".join(lines) + "\n"


def metrics(out: dict) -> dict:
    sweeps = {f"{n}/{e}": res.summary() for (n, e), res in out["sweeps"].items()}
    hw = {k: common.jsonable(v) for k, v in out["hw"].items()}
    tuned = {f"{rate:g} Hz": t for rate, t in out["tuned"].items()}
    return {"hardware": hw, "runs": out["rows"], "tuning": tuned, "sweeps": sweeps}


# --- figures -----------------------------------------------------------------------------------


def _loops(cfg) -> list[str]:
    return ["continuous", *(f"{r:g} Hz" for r in cfg.hardware.rates)]


def _traj(out, name, loop_name, level="0", est="levant"):
    return out["trajs"].get((name, loop_name, "true" if loop_name == "continuous" else est, level))


def figures(cfg: Config, out: dict, save) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    _tracking(cfg, out, save, plt)
    _control(cfg, out, save, plt)
    _velocity(cfg, out, save, plt)
    _sweep_boxes(cfg, out, save, plt)


def _tracking(cfg, out, save, plt):
    """θ of the last module (the hardest coordinate) and s1, per loop, both controllers."""
    import numpy as np

    n = len(cfg.controller.lam) // 2
    coords = ((0, "s1 [mm]", 1e3), (2 * n - 1, f"θ{n} [mrad]", 1e3))
    fig, axes = plt.subplots(2, len(_loops(cfg)), figsize=(4 * len(_loops(cfg)), 6),
                             sharex=True, sharey="row", constrained_layout=True)  # fmt: skip
    for col, lp in enumerate(_loops(cfg)):
        for row, (j, name, scale) in enumerate(coords):
            ax = axes[row, col]
            for ctrl, color in (("smc", "tab:orange"), ("gdsmc", "tab:blue")):
                tr = _traj(out, ctrl, lp)
                if tr is not None:
                    ax.plot(tr.ts, scale * np.asarray(tr.e)[:, j], color=color, label=label(ctrl))
            ax.axhline(0, color="k", lw=0.6)
            ax.set(title=f"{lp}: error on {name.split()[0]}", ylabel=f"e {name}")
            ax.grid(True, alpha=0.3)
        axes[1, col].set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Tracking error, noise-free, Levant velocity estimate on the digital loops")
    save(fig, "tracking.png")


def _control(cfg, out, save, plt):
    """The commanded F of the last module's first actuator, per loop (GD-SMC), with a zoom
    on the first 50 ms after t = 0.2 s, where a chattering command shows its samples."""
    import numpy as np

    j = len(cfg.controller.lam) - 2
    loops = _loops(cfg)
    fig, axes = plt.subplots(2, len(loops), figsize=(4 * len(loops), 6), constrained_layout=True)
    for col, lp in enumerate(loops):
        for ctrl, color in (("gdsmc", "tab:blue"), ("smc", "tab:orange")):
            tr = _traj(out, ctrl, lp)
            if tr is None:
                continue
            ts, F = np.asarray(tr.ts), np.asarray(tr.F)[:, j]
            axes[0, col].plot(ts, F, color=color, lw=0.8, label=label(ctrl))
            zoom = (ts >= 0.2) & (ts <= 0.25)
            axes[1, col].step(ts[zoom] * 1e3, F[zoom], where="post", color=color, lw=0.8)
        if lp != "continuous":  # the actuators deliver the command clipped at ±limit
            for ax in axes[:, col]:
                for sign in (1, -1):
                    ax.axhline(sign * out["hw"]["limit"], color="k", ls="--", lw=0.7,
                               label="±limit" if sign > 0 else None)  # fmt: skip
            axes[0, col].legend(fontsize=8, loc="lower right")
        axes[0, col].set(title=f"{lp}: commanded F (actuator {j + 1})", xlabel="time [s]",
                         ylabel="F [N]")  # fmt: skip
        axes[1, col].set(title="zoom: 200-250 ms", xlabel="time [ms]", ylabel="F [N]")
        for ax in axes[:, col]:
            ax.grid(True, alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    save(fig, "control.png")


def _velocity(cfg, out, save, plt):
    """The velocity the controller used against the true one, last module's θ, at the
    slowest rate, each estimator, noise-free and noisy (GD-SMC)."""
    import numpy as np

    n = len(cfg.controller.lam) // 2
    j, lp = 2 * n - 1, f"{cfg.hardware.rates[-1]:g} Hz"
    levels = ("0", f"{cfg.noise.level:g}")
    fig, axes = plt.subplots(len(ESTIMATORS), 2, figsize=(10, 6), sharex=True,
                             constrained_layout=True, squeeze=False)  # fmt: skip
    for row, est in enumerate(ESTIMATORS):
        for col, level in enumerate(levels):
            tr, ax = _traj(out, "gdsmc", lp, level, est), axes[row, col]
            if tr is None:
                continue
            ax.plot(tr.ts, np.asarray(tr.qd)[:, j], color="k", lw=1.0, label="true")
            ax.plot(tr.ts, np.asarray(tr.qd_hat)[:, j], color="tab:red", lw=0.7, label="estimate")
            ax.set(title=f"{ESTIMATOR_LABELS[est]}, noise {level} ({lp})",
                   ylabel=f"dθ{n}/dt [rad/s]")  # fmt: skip
            ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=8)
    save(fig, "velocity.png")


def _sweep_boxes(cfg, out, save, plt):
    import numpy as np

    fig, axes = plt.subplots(1, len(ESTIMATORS), figsize=(6 * len(ESTIMATORS), 4.5),
                             sharey=True, constrained_layout=True, squeeze=False)  # fmt: skip
    for ax, est in zip(axes[0], ESTIMATORS, strict=True):
        data, ticks = [], []
        for (name, e), res in out["sweeps"].items():
            if e != est:
                continue
            ok = np.asarray(res.ok)
            v = np.asarray(res.metrics["rms_error"])[ok]
            data.append(v[np.isfinite(v)])
            ticks.append(f"{label(name)}\n{int((~ok).sum())} failed")
        ax.boxplot(data)
        ax.set_yscale("log")
        common.log_ticks(ax)
        ax.set_xticks(range(1, len(ticks) + 1), ticks, rotation=20, fontsize=8)
        ax.set_title(f"{ESTIMATOR_LABELS[est]}, {cfg.hardware.rates[0]:g} Hz")
        ax.grid(True, axis="y", which="both", alpha=0.3)
    axes[0, 0].set_ylabel("RMS error of the true state, s [m] and θ [rad] pooled")
    fig.suptitle(f"±{cfg.sweep.uncertainty:.0%} arms ({cfg.sweep.n} samples)")
    save(fig, "sweep_rms_error.png")


# --- files -------------------------------------------------------------------------------------


def write(cfg: Config, out: dict, run_dir):
    run_dir.write_json("metrics.json", metrics(out))
    out["markdown"] = run_dir.write_results(results_markdown(cfg, out), cfg.quick)
    figures(cfg, out, run_dir.figure)


def main(argv: list[str] | None = None) -> dict:
    exp = common.experiment(Config, argv, "digital", resolve=resolve, run=run, write=write)
    print()
    print(exp.out["markdown"])
    exp.report({}, " (config.json, metrics.json, results.md, figures)")
    exp.out["out_dir"] = exp.out_dir
    return exp.out


if __name__ == "__main__":
    common.cli(main)
