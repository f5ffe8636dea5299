"""Monte-Carlo robustness: trial-and-error SMC, GD-SMC and robustly tuned GD-SMC over many
perturbed arms and noise seeds (beyond the paper's single noise realisation).

    python experiments/robustness_sweep.py [--quick] [--sweep.n 1000] [--workers 2] [--out DIR]

Writes metrics.npz (per-sample metrics, per controller and noise level), summary.json
(mean, std, p5, p50, p95 over the ok samples, and the failure counts; a metric an ok
sample never reaches, such as the settling time of a run not settled by t1, counts as
later than every value, null (inf) in the JSON, with the fraction `reached` beside it),
results.md and box plots of RMS error and overshoot.
"""

from __future__ import annotations

import dataclasses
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
    """CPU host devices to shard over (0: XLA's default, one device)"""
    workers: int = 0
    """programs side by side on host threads (0: the cores per device)"""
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
    cfg = common.for_modules(cfg)  # the arm's checks; λ, K, amplitude for its 2N coordinates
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


def host_devices(cfg: Config):
    """One host device per core (`devices`, JAX's `jax_num_cpu_devices`): must precede
    JAX's backend start-up."""
    if cfg.devices:
        import jax

        jax.config.update("jax_num_cpu_devices", cfg.devices)


def run(cfg: Config) -> dict:
    """The three controllers, each swept at every noise level: summary, arrays, timings."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import gdsmc

    c, t1 = cfg.controller, cfg.reference.t1
    arm = cfg.arm.build()
    ref = gdsmc.default_step(arm, cfg.reference.amplitude)
    smc = gdsmc.SlidingModeController(
        jnp.asarray(c.lam), jnp.asarray(c.K), c.phi, surface=c.surface, switching=c.switching
    )
    solver = cfg.solver.build()
    sim = {"solver": solver, "rtol": cfg.solver.rtol, "atol": cfg.solver.atol}
    par = {"workers": cfg.workers or None}
    timings = {}

    t = time.perf_counter()
    print(f"devices: {jax.devices()}")
    ctrls = {"smc": smc, **tuned(cfg, arm, smc, ref, par, sim)}
    timings["tuning"] = time.perf_counter() - t

    t = time.perf_counter()
    results, arrays = common.sweep_levels(
        arm, ctrls, ref, t1, cfg.sweep, LABELS, "samples", progress=True, **par, **sim
    )
    gains = {k: {"lam": np.asarray(v.lam), "K": np.asarray(v.K)} for k, v in ctrls.items()}
    timings["sweeps"] = time.perf_counter() - t
    return {
        "summary": {"controllers": gains, "results": results},
        "arrays": arrays,
        "timings": timings,
    }


def tuned(cfg: Config, arm, smc, ref, par, sim) -> dict:
    """GD-SMC (tuned on the certain arm) and robust GD-SMC (on perturbed arms with noise)."""
    import jax

    import gdsmc

    t1, opt = cfg.reference.t1, cfg.tuning.build()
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
    return {"gdsmc": gd, "robust": robust}


def write(cfg: Config, out: dict, run_dir):
    import numpy as np

    with open(run_dir.path("metrics.npz"), "wb") as f:
        np.savez(f, **out["arrays"])
    run_dir.write_json("summary.json", out["summary"])
    run_dir.write_results(table(cfg, out["summary"]), cfg.quick)
    box_plots(cfg, out["arrays"], run_dir.figure)


def main(argv: list[str] | None = None) -> dict:
    exp = common.experiment(
        Config, argv, "sweep", resolve=resolve, run=run, write=write, before_jax=host_devices
    )
    out, summary = exp.out, exp.out["summary"]
    print()
    print(table(exp.cfg, summary))
    exp.report(out["timings"])
    return {"out_dir": exp.out_dir, "summary": summary, "arrays": out["arrays"]}


def table(cfg, summary) -> str:
    lines = [
        f"# Robustness sweep: {cfg.sweep.n} samples per cell, arm perturbed by "
        f"±{100 * cfg.sweep.uncertainty:g}%",
        "",
        *common.sweep_table(summary["results"], LABELS),
        "",
    ]
    return "\n".join(lines)


def box_plots(cfg, arrays, save):
    # Log scales: a controller's outliers can sit orders of magnitude above the others'
    # boxes (overshoot includes 0, hence symlog, linear below 1%).
    sw = cfg.sweep
    for metric, label, fname, scale in (
        (
            "rms_error",
            "RMS tracking error, s [m] and θ [rad] pooled",
            "box_rms_error.png",
            {"value": "log"},
        ),
        (
            "overshoot_pct",
            "overshoot [%]",
            "box_overshoot.png",
            {"value": "symlog", "linthresh": 1.0},
        ),
    ):
        title = f"{label}: {sw.n} perturbed arms (±{100 * sw.uncertainty:g}%)"
        common.sweep_boxes(
            save, fname, arrays, LABELS, sw.levels, metric, ylabel=label, title=title,
            scale=scale, rotation=15,
        )  # fmt: skip


if __name__ == "__main__":
    common.cli(main)
