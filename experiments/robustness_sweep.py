"""Monte-Carlo robustness: trial-and-error SMC, GD-SMC and robustly tuned GD-SMC over many
perturbed arms and noise seeds (beyond the paper's single noise realisation).

    python experiments/robustness_sweep.py [--quick] [--sweep.n 1000] [--workers 2] [--out DIR]

Writes metrics.npz (per-sample metrics, per controller and noise level), summary.json
(mean, std, p5, p50, p95 over the ok samples, and the failure counts), results.md and
box plots of RMS error and overshoot.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

import common
from common import (
    ArmConfig,
    ControllerConfig,
    OutputConfig,
    ReferenceConfig,
    SolverConfig,
    TuningConfig,
    check,
    finite_positive,
)

CONTROLLERS = ("smc", "gdsmc", "robust")
LABELS = {"smc": "trial-and-error SMC", "gdsmc": "GD-SMC", "robust": "robust GD-SMC"}


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """The Monte-Carlo samples."""

    n: int = 1000
    """samples per controller and noise level"""
    levels: tuple[float, ...] = (0.0, 0.2, 0.4)
    """relative noise levels (0.4: the paper's 40%)"""
    uncertainty: float = 0.2
    """relative half-width of the arm perturbation of every sample"""
    seed: int = 0
    """PRNG seed of the samples"""
    chunk: int = 128
    """samples per compiled batch"""


@dataclasses.dataclass(frozen=True)
class RobustConfig:
    """Robust tuning: the mean cost over perturbed arms and noise keys (SGD)."""

    batch: int = 4
    """samples per iteration"""
    noise_level: float = 0.4
    """relative noise level of the tuning samples"""
    seed: int = 5
    """PRNG seed of the tuning samples"""


@dataclasses.dataclass(frozen=True)
class Config:
    """Robustness sweep of SMC, GD-SMC and robust GD-SMC."""

    arm: ArmConfig = ArmConfig()
    reference: ReferenceConfig = ReferenceConfig(t1=3.0)
    controller: ControllerConfig = ControllerConfig()
    tuning: TuningConfig = TuningConfig(steps=30)
    robust: RobustConfig = RobustConfig()
    sweep: SweepConfig = SweepConfig()
    solver: SolverConfig = SolverConfig()
    output: OutputConfig = OutputConfig()
    devices: int = 0
    """CPU host devices to shard over (0: leave XLA's default, 1 device; on a CPU one
    device with the default workers is faster, see benchmarks/README.md)"""
    workers: int = 0
    """programs side by side from host threads, for the sweeps' chunks and the tuning
    gradients' tangents (0: gdsmc's default, the cores per device; gdsmc.parallel)"""
    quick: bool = False
    """the same protocol, smaller: 24 samples, 1.5 s, 5 tuning steps"""


def resolve(cfg: Config) -> Config:
    if cfg.quick:
        cfg = dataclasses.replace(
            cfg,
            reference=dataclasses.replace(cfg.reference, t1=min(cfg.reference.t1, 1.5)),
            tuning=dataclasses.replace(cfg.tuning, steps=min(cfg.tuning.steps, 5)),
            sweep=dataclasses.replace(cfg.sweep, n=min(cfg.sweep.n, 24), chunk=8),
            robust=dataclasses.replace(cfg.robust, batch=min(cfg.robust.batch, 2)),
        )
    finite_positive("controller.lam", cfg.controller.lam)
    finite_positive("controller.K", cfg.controller.K)
    finite_positive("controller.phi", cfg.controller.phi)
    finite_positive("reference.t1", cfg.reference.t1)
    check(cfg.sweep.n >= 1, "sweep.n", cfg.sweep.n, "must be >= 1")
    check(cfg.sweep.chunk >= 1, "sweep.chunk", cfg.sweep.chunk, "must be >= 1")
    check(all(x >= 0 for x in cfg.sweep.levels), "sweep.levels", cfg.sweep.levels, "must be >= 0")
    check(
        0 <= cfg.sweep.uncertainty < 1,
        "sweep.uncertainty",
        cfg.sweep.uncertainty,
        "must be in [0, 1)",
    )
    check(cfg.tuning.steps >= 0, "tuning.steps", cfg.tuning.steps, "must be >= 0")
    check(cfg.robust.batch >= 1, "robust.batch", cfg.robust.batch, "must be >= 1")
    check(cfg.devices >= 0, "devices", cfg.devices, "must be >= 0")
    check(cfg.workers >= 0, "workers", cfg.workers, "must be >= 0")
    return cfg


def main(argv: list[str] | None = None) -> dict:
    t_start = time.perf_counter()
    cfg = resolve(common.load_config(Config, sys.argv[1:] if argv is None else argv))
    out_dir = common.resolve_out(cfg.output, "sweep")
    if cfg.devices:
        # must precede JAX's backend start-up: one XLA host device per core
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={cfg.devices}"
    import jax

    jax.config.update("jax_enable_x64", True)
    if cfg.output.cache:
        common.enable_compilation_cache()
    import jax.numpy as jnp
    import numpy as np

    import gdsmc

    a, c, t1 = cfg.arm, cfg.controller, cfg.reference.t1
    arm = gdsmc.ContinuumArm(
        gdsmc.ArmParams(m=a.m, I=a.I, k=a.k, c=a.c, l=a.l, s0=a.s0, g=a.g), rotation=a.rotation
    )
    ref = gdsmc.default_step(arm, cfg.reference.amplitude)
    smc = gdsmc.SlidingModeController(
        jnp.asarray(c.lam), jnp.asarray(c.K), c.phi, surface=c.surface, switching=c.switching
    )
    solver = cfg.solver.build()
    sim = {"solver": solver, "rtol": cfg.solver.rtol, "atol": cfg.solver.atol}
    par = {"workers": cfg.workers or None}
    opt = cfg.tuning.build()
    timings = {}

    t = time.perf_counter()
    print(f"devices: {jax.devices()}")
    print("tuning GD-SMC on the certain arm ...")
    gd = gdsmc.tune(arm, smc, ref, t1, optimizer=opt, steps=cfg.tuning.steps, **par, **sim).best
    print("robust tuning on perturbed arms with noise ...")
    rb = cfg.robust
    # Under noise the chattering term of the default cost measures the noise passed through
    # to the forces (~100x the tracking term at 40%) and would dominate: robust tuning keeps
    # the tracking and effort terms only.
    robust = gdsmc.tune(
        arm,
        smc,
        ref,
        t1,
        cost=gdsmc.TrackingCost(w_chatter=0.0),
        optimizer=opt,
        steps=cfg.tuning.steps,
        batch=rb.batch,
        uncertainty=cfg.sweep.uncertainty,
        noise_level=rb.noise_level,
        key=jax.random.key(rb.seed),
        **par,
        **sim,
    ).best
    timings["tuning"] = time.perf_counter() - t

    t = time.perf_counter()
    ctrls = {"smc": smc, "gdsmc": gd, "robust": robust}
    arrays, summary = {}, {"controllers": {}, "results": {}}
    sw = cfg.sweep
    for name, ctrl in ctrls.items():
        summary["controllers"][name] = {"lam": np.asarray(ctrl.lam), "K": np.asarray(ctrl.K)}
        summary["results"][name] = {}
        for level in sw.levels:
            print(f"sweep {LABELS[name]}, noise level {level:g}: {sw.n} samples")
            res = gdsmc.sweep(
                arm,
                ctrl,
                ref,
                t1,
                n=sw.n,
                key=jax.random.key(sw.seed),
                uncertainty=sw.uncertainty,
                noise_level=level if level > 0 else None,
                chunk=sw.chunk,
                progress=True,
                **par,
                **sim,
            )
            for k, v in res.metrics.items():
                arrays[f"{name}/{level:g}/{k}"] = v
            arrays[f"{name}/{level:g}/ok"] = res.ok
            summary["results"][name][f"{level:g}"] = res.summary()
    timings["sweeps"] = time.perf_counter() - t

    run_dir = common.RunDir(out_dir)
    try:
        with open(run_dir.path("metrics.npz"), "wb") as f:
            np.savez(f, **arrays)
        run_dir.write_json("summary.json", summary)
        run_dir.write_json("config.json", {"config": cfg, "versions": common.versions()})
        run_dir.path("results.md").write_text(table(cfg, summary))
        box_plots(cfg, arrays, run_dir.path)
        run_dir.commit()
    except BaseException:
        run_dir.abort()
        raise
    timings["total"] = time.perf_counter() - t_start
    print()
    print(table(cfg, summary))
    print("time: " + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()))
    print(f"wrote {out_dir}/")
    return {"out_dir": out_dir, "summary": summary, "arrays": arrays}


def table(cfg, summary) -> str:
    lines = [
        f"# Robustness sweep: {cfg.sweep.n} samples per cell, arm perturbed by "
        f"±{100 * cfg.sweep.uncertainty:g}%",
        "",
        "| controller | noise | failed | RMS error p50 [p5, p95] | overshoot % p50 [p5, p95] "
        "| cost mean |",
        "|---|---|---|---|---|---|",
    ]
    for name in CONTROLLERS:
        for level, s in summary["results"][name].items():
            r, o = s["rms_error"], s["overshoot_pct"]
            lines.append(
                f"| {LABELS[name]} | {level} | {s['n_failed']} / {s['n_ok'] + s['n_failed']} | "
                f"{r['p50']:.3g} [{r['p5']:.3g}, {r['p95']:.3g}] | "
                f"{o['p50']:.3g} [{o['p5']:.3g}, {o['p95']:.3g}] | {s['cost']['mean']:.4g} |"
            )
    lines.append("")
    return "\n".join(lines)


def box_plots(cfg, arrays, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    # Log scales: a controller's outliers can sit orders of magnitude above the others'
    # boxes (overshoot includes 0, hence symlog, linear below 1%).
    for metric, label, fname, scale in (
        ("rms_error", "RMS tracking error [m, rad]", "box_rms_error.png", {"value": "log"}),
        (
            "overshoot_pct",
            "overshoot [%]",
            "box_overshoot.png",
            {"value": "symlog", "linthresh": 1.0},
        ),
    ):
        fig, axes = plt.subplots(
            1,
            len(cfg.sweep.levels),
            figsize=(4 * len(cfg.sweep.levels), 4.5),
            sharey=True,
            constrained_layout=True,
            squeeze=False,
        )
        for ax, level in zip(axes[0], cfg.sweep.levels, strict=True):
            data, ticks = [], []
            for name in CONTROLLERS:
                ok = arrays[f"{name}/{level:g}/ok"]
                v = arrays[f"{name}/{level:g}/{metric}"][ok]
                data.append(v[np.isfinite(v)])
                ticks.append(f"{LABELS[name]}\n{int((~ok).sum())} failed")
            ax.boxplot(data, showfliers=True)
            ax.set_yscale(**scale)
            ax.grid(True, which="major", axis="y", alpha=0.3)
            ax.set_xticks(range(1, len(CONTROLLERS) + 1), ticks, rotation=15)
            ax.set_title(f"noise level {level:g}")
        axes[0][0].set_ylabel(label)
        fig.suptitle(f"{label}: {cfg.sweep.n} perturbed arms (±{100 * cfg.sweep.uncertainty:g}%)")
        fig.savefig(path(fname), dpi=110)
        plt.close(fig)


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileExistsError) as err:
        raise SystemExit(f"error: {err}") from None
