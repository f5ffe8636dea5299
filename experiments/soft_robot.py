"""SMC and GD-SMC on a SoRoMoX soft robot: a bending step in strain space, gradient tuning,
and robustness over perturbed materials with and without input noise.

    python experiments/soft_robot.py [--quick] [--robot.segments 3] [--out DIR] ...

The robot is a SoRoMoX planar piecewise-constant-strain (PCS) rod (`gdsmc.plants.SoRoMoX`,
`pip install -e ".[soromox]"`), mounted upright at its base, under gravity, fully actuated
(SoRoMoX's default identity actuation: one generalized force per strain).
Its coordinates are the strains of each segment (bending κ, stretch σx - 1, shear σy); the
test bends the straight rod to a constant curvature per segment, a step at t = 0.

1. trial-and-error SMC: λ, K, φ picked by hand (`ControllerConfig`);
2. GD-SMC: `gdsmc.tune` from those gains on the certain robot, no disturbance;
3. both swept over robots whose density, stiffness and damping of every link are scaled
   by independent U[1 - rel, 1 + rel] (`SoRoMoX.perturbed`), nominal model in the
   controller, without and with band-limited input noise.

Writes config.json, metrics.json, summary.json, results.md and the figures
backbone.png, strains.png, tip.png, box_rms_error.png into a run directory.
"""

from __future__ import annotations

import dataclasses
import time

import common
import numpy as np
from common import OutputConfig, TuningConfig, check, finite_positive
from robustness_sweep import SweepConfig

CONTROLLERS = ("smc", "gdsmc")
LABELS = {"smc": "trial-and-error SMC", "gdsmc": "GD-SMC"}
STRAINS = ("κ", "σx - 1", "σy")


# By default bending only (SoRoMoX's `strain_selector`: the piecewise-constant-curvature
# model, inextensible and shear-rigid, as is usual for slender soft arms). The stretch and
# shear strains are far stiffer than bending relative to their inertia (K/M ≈ 2e5/s² and
# ~7e5/s² against 3e3/s² for bending): with them, ±20% stiffness makes the nominal-model
# SMC's error feedback lose to the elastic model error on the samples whose links are
# softer (measured: 5 of 8 diverged with stretch kept at rate 50/s), unless the gains are raised
# until the loop needs a ~10x finer RK4 step or the adaptive Rodas5P.
#
# Values for a cast silicone elastomer (Dragon Skin 30-like): density 1070 kg/m³, Young's
# modulus 0.6 MPa, Poisson's ratio 0.45 (SoRoMoX needs < 0.5 for its shear modulus);
# the material damping 500 Pa s gives the first bending mode a damping ratio of ~0.07.
@dataclasses.dataclass(frozen=True)
class RobotConfig:
    """The rod: identical silicone-like segments (SoRoMoX `LinkSpec.circular`)."""

    segments: int = 2
    """constant-strain segments"""
    length: float = 0.1
    """segment length [m]"""
    radius: float = 0.01
    """solid circular cross-section radius [m]"""
    density: float = 1070.0
    """[kg/m³]"""
    young_modulus: float = 6e5
    """[Pa]"""
    poisson_ratio: float = 0.45
    damping: float = 500.0
    """SoRoMoX's material_damping_coefficient [Pa s]"""
    gravity: float = 9.81
    """[m/s²], along -y (the rod stands along +y)"""
    gauss_points: int = 5
    """SoRoMoX's quadrature points per segment"""
    stretch: bool = False
    """keep the axial stretch σx (off: an inextensible rod)"""
    shear: bool = False
    """keep the transverse shear σy (off: a shear-rigid rod)"""

    def selector(self) -> tuple[bool, ...]:
        return (True, self.stretch, self.shear) * self.segments

    def strains(self) -> tuple[str, ...]:
        return tuple(name for name, on in zip(STRAINS, self.selector()[:3], strict=True) if on)


@dataclasses.dataclass(frozen=True)
class ReferenceConfig:
    """The bending step: from the straight rod to a constant curvature per segment."""

    curvature: tuple[float, ...] = (6.0, -4.0)
    """target κ per segment [1/m] (κ L is each segment's bend angle, 0.6 and -0.4 rad)"""
    t1: float = 2.0
    """horizon [s]"""


# Picked by hand: the coordinates' inertias differ widely (the base segment's bending
# carries the whole rod: 3.8e-6 against 1.7e-7 for the tip's, in SoRoMoX's units;
# stretch and shear ~1e-4), so one K for all would be too soft on some and unstable on
# others. Instead K_i = rate · φ · M_ii(0), the coordinate's own inertia at the straight
# rod: inside the boundary layer Ṡ ≈ -rate M⁻¹ diag(M) S, whose rates are of the order
# of `rate` (0.53 and 7.8 × rate on the default rod: the couplings of M). rate = 200/s
# keeps λ · 0.53 · rate ≈ 1000/s² above what ±20% stiffness takes away (0.2 × K/M ≈
# 560/s² for bending); λ = 10/s gives a 0.1 s error time constant on the surface, and
# φ = 30, about the initial |S| = λ |Δκ|, keeps the law off saturation.
@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """The trial-and-error SMC, the starting point of gradient descent."""

    lam: float = 10.0
    """sliding surface slope λ [1/s]"""
    rate: float = 200.0
    """the boundary layer's closing rate K/(φ M_ii) [1/s], every coordinate alike"""
    phi: float = 30.0
    """boundary layer width φ"""


# Default: fixed-step RK4 at 2 kHz with the control held over each step (a digital
# controller). With the mass-scaled gains above the bending-only loop is not stiff (its
# fastest mode, rate × 7.8 ≈ 1600/s, is inside RK4's stability at 0.5 ms), and the
# adaptive `Rodas5P` would spend most of the first call compiling the Jacobian of
# SoRoMoX's dynamics (benchmarks/README.md). With stretch or shear on, use Rodas5P.
@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """The ODE solver of every run."""

    name: str = "rk4"
    """rk4 (gdsmc.FixedStep), Rodas5P or Tsit5 (adaptive, at rtol/atol)"""
    dt: float = 5e-4
    """rk4 step [s]; must divide the noise sample time"""
    rtol: float = 1e-6
    atol: float = 1e-8

    def build(self):
        import diffrax

        import gdsmc

        if self.name == "rk4":
            return gdsmc.FixedStep(self.dt)
        return gdsmc.Rodas5P() if self.name == "Rodas5P" else diffrax.Tsit5()


@dataclasses.dataclass(frozen=True)
class Config:
    """SMC and GD-SMC on a SoRoMoX planar PCS soft robot."""

    robot: RobotConfig = RobotConfig()
    reference: ReferenceConfig = ReferenceConfig()
    controller: ControllerConfig = ControllerConfig()
    tuning: TuningConfig = TuningConfig(steps=20)
    sweep: SweepConfig = SweepConfig(n=200, levels=(0.0, 0.4), chunk=32)
    """the sweep: density, stiffness and damping of each link ±uncertainty"""
    solver: SolverConfig = SolverConfig()
    output: OutputConfig = OutputConfig()
    noise_sample_time: float = 0.005
    """band-limited noise sample time [s]"""
    snapshots: int = 6
    """instants of the backbone figure"""
    quick: bool = False
    """the same protocol, smaller: 1 s horizon, 3 tuning steps, 8 samples per cell"""


def resolve(cfg: Config) -> Config:
    """Apply --quick, then refuse bad values (naming the field) before anything compiles."""
    if cfg.quick:
        cfg = dataclasses.replace(
            cfg,
            reference=dataclasses.replace(cfg.reference, t1=min(cfg.reference.t1, 1.0)),
            tuning=dataclasses.replace(cfg.tuning, steps=min(cfg.tuning.steps, 3)),
            sweep=dataclasses.replace(cfg.sweep, n=min(cfg.sweep.n, 8), chunk=8),
        )
    r = cfg.robot
    check(r.segments >= 1, "robot.segments", r.segments, "must be >= 1")
    for name in ("length", "radius", "density", "young_modulus"):
        finite_positive(f"robot.{name}", getattr(r, name))
    check(-1 < r.poisson_ratio < 0.5, "robot.poisson_ratio", r.poisson_ratio, "in (-1, 0.5)")
    check(r.damping >= 0, "robot.damping", r.damping, "must be >= 0")
    check(r.gauss_points >= 1, "robot.gauss_points", r.gauss_points, "must be >= 1")
    check(
        len(cfg.reference.curvature) == r.segments,
        "reference.curvature",
        cfg.reference.curvature,
        f"needs one curvature per segment ({r.segments})",
    )
    finite_positive("reference.t1", cfg.reference.t1)
    finite_positive("controller.lam", cfg.controller.lam)
    finite_positive("controller.rate", cfg.controller.rate)
    finite_positive("controller.phi", cfg.controller.phi)
    check(cfg.tuning.steps >= 0, "tuning.steps", cfg.tuning.steps, "must be >= 0")
    check(cfg.sweep.n >= 1, "sweep.n", cfg.sweep.n, "must be >= 1")
    check(cfg.sweep.chunk >= 1, "sweep.chunk", cfg.sweep.chunk, "must be >= 1")
    u = cfg.sweep.uncertainty
    check(0 <= u < 1, "sweep.uncertainty", u, "must be in [0, 1)")
    check(all(x >= 0 for x in cfg.sweep.levels), "sweep.levels", cfg.sweep.levels, ">= 0")
    s = cfg.solver
    check(s.name in ("rk4", "Rodas5P", "Tsit5"), "solver.name", s.name, "rk4, Rodas5P or Tsit5")
    finite_positive("solver.dt", s.dt)
    ratio = cfg.noise_sample_time / s.dt
    check(
        s.name != "rk4" or abs(ratio - round(ratio)) < 1e-9 * ratio,
        "solver.dt",
        s.dt,
        f"must divide noise_sample_time = {cfg.noise_sample_time}",
    )
    check(cfg.snapshots >= 2, "snapshots", cfg.snapshots, "must be >= 2")
    return cfg


def build_robot(r: RobotConfig):
    """The SoRoMoX PlanarPCS of `r`, wrapped as a gdsmc plant."""
    import jax.numpy as jnp
    import soromox

    from gdsmc.plants import SoRoMoX

    link = soromox.LinkSpec.circular(
        length=r.length,
        radius=r.radius,
        density=r.density,
        reference_strain=[0.0, 1.0, 0.0],
        young_modulus=r.young_modulus,
        poisson_ratio=r.poisson_ratio,
        material_damping_coefficient=r.damping,
    )
    selector = jnp.array(r.selector())
    robot = soromox.PlanarPCS.from_links(
        [link] * r.segments,
        gravity=jnp.array([0.0, -r.gravity]),
        structure=soromox.PlanarPCSStructure(
            num_gauss_points=r.gauss_points, strain_selector=selector
        ),
    )
    return SoRoMoX(robot)


def trial_and_error_smc(plant, c: ControllerConfig):
    """The hand-picked SMC of `ControllerConfig`: K_i = rate · φ · M_ii(0)."""
    import jax.numpy as jnp

    import gdsmc

    n = plant.num_coordinates
    inertia = jnp.diag(plant.mass_matrix(jnp.zeros(n)))
    return gdsmc.SlidingModeController(
        lam=jnp.full(n, c.lam), K=c.rate * c.phi * inertia, phi=c.phi
    )


def run(cfg: Config) -> dict:
    """Tuning, the step runs of both controllers and their sweeps."""
    import jax.numpy as jnp

    import gdsmc

    plant = build_robot(cfg.robot)
    n, t1 = plant.num_coordinates, cfg.reference.t1
    ref = gdsmc.Step(jnp.zeros(n), plant.bent(cfg.reference.curvature))
    smc = trial_and_error_smc(plant, cfg.controller)
    sim = {"solver": cfg.solver.build(), "rtol": cfg.solver.rtol, "atol": cfg.solver.atol}
    timings = {}

    t = time.perf_counter()
    print(f"tuning GD-SMC on the certain robot ({cfg.tuning.steps} steps) ...")
    tuned = gdsmc.tune(
        plant,
        smc,
        ref,
        t1,
        optimizer=cfg.tuning.build(),
        steps=cfg.tuning.steps,
        gradient=cfg.tuning.gradient,
        progress=False,
        **sim,
    )
    ctrls = {"smc": smc, "gdsmc": tuned.best}
    timings["tuning"] = time.perf_counter() - t

    t = time.perf_counter()
    runs, metrics = step_runs(plant, ctrls, ref, t1, sim)
    timings["runs"] = time.perf_counter() - t

    t = time.perf_counter()
    sweeps, arrays = common.sweep_levels(
        plant, ctrls, ref, t1, cfg.sweep, LABELS, "perturbed robots",
        noise_sample_time=cfg.noise_sample_time, progress=False, **sim,
    )  # fmt: skip
    timings["sweeps"] = time.perf_counter() - t

    gains = {k: {"lam": np.asarray(v.lam), "K": np.asarray(v.K)} for k, v in ctrls.items()}
    return {
        "plant": plant, "ref": ref, "tuned": tuned, "runs": runs, "metrics": metrics,
        "gains": gains, "sweeps": sweeps, "arrays": arrays, "timings": timings,
    }  # fmt: skip


def step_runs(plant, ctrls, ref, t1, sim):
    """Each controller's step run on the nominal robot, and its metrics (tip error too)."""
    import jax.numpy as jnp

    import gdsmc

    ts = jnp.linspace(0.0, t1, 501)
    runs, metrics = {}, {}
    for name, ctrl in ctrls.items():
        traj = gdsmc.simulate(plant, ctrl, ref, t1, ts=ts, **sim)
        runs[name] = traj
        m = {k: float(v) for k, v in gdsmc.metrics.summary(traj, ref).items() if np.ndim(v) == 0}
        m["cost"] = float(gdsmc.TrackingCost()(traj, ref))
        tip, goal = plant.tip_poses(traj)[-1], plant.tip_poses(ref.qf[None])[0]
        m["final_tip_error_mm"] = 1e3 * float(jnp.linalg.norm(tip[1:] - goal[1:]))
        metrics[name] = m
    return runs, metrics


def write(cfg: Config, out: dict, run_dir):
    run_dir.write_json("metrics.json", {"runs": out["metrics"], "gains": out["gains"]})
    run_dir.write_json("summary.json", out["sweeps"])
    with open(run_dir.path("sweep.npz"), "wb") as f:
        np.savez(f, **out["arrays"])
    run_dir.write_results(results_markdown(cfg, out), cfg.quick)
    figures(cfg, out["plant"], out["ref"], out["runs"], out["arrays"], run_dir.figure)


def main(argv: list[str] | None = None) -> dict:
    exp = common.experiment(
        Config, argv, "soft_robot", resolve=resolve, run=run, write=write, versions=versions
    )
    out = exp.out
    print()
    print(results_markdown(exp.cfg, out))
    exp.report(out["timings"])
    return {"out_dir": exp.out_dir, "metrics": out["metrics"], "summary": out["sweeps"]}


def results_markdown(cfg: Config, out: dict) -> str:
    return table(cfg, out["metrics"], out["gains"], out["sweeps"], out["tuned"])


def versions() -> dict:
    import soromox

    return {**common.versions(), "soromox": soromox.__version__}


def table(cfg, metrics, gains, sweeps, tuned) -> str:
    r, ref = cfg.robot, cfg.reference
    kappa = ", ".join(f"{k:g}" for k in ref.curvature)
    lines = [
        f"# SMC and GD-SMC on a {r.segments}-segment SoRoMoX planar PCS rod",
        "",
        f"Bending step from the straight rod to κ = ({kappa}) 1/m per segment at t = 0, "
        f"{ref.t1:g} s; segments {r.length:g} m × r {r.radius:g} m, ρ {r.density:g} kg/m³, "
        f"E {r.young_modulus:g} Pa, ν {r.poisson_ratio:g}, damping {r.damping:g} Pa s; "
        f"solver {cfg.solver.name}. GD-SMC: {len(tuned.history['cost']) - 1} tuning steps "
        f"({cfg.tuning.optimizer}), cost {tuned.initial_cost:.4g} -> {tuned.best_cost:.4g}.",
        "",
        "| controller | λ (mean) | K bending, segment 1 | cost | RMS error | overshoot % "
        "| final tip error [mm] |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in CONTROLLERS:
        m, g = metrics[name], gains[name]
        lines.append(
            f"| {LABELS[name]} | {float(np.mean(g['lam'])):.4g} | {float(g['K'][0]):.3g} | "
            f"{m['cost']:.4g} | {m['rms_error']:.3g} | {m['overshoot_pct']:.3g} | "
            f"{m['final_tip_error_mm']:.3g} |"
        )
    sw = cfg.sweep
    lines += [
        "",
        f"Robustness: {sw.n} robots per cell, each link's density, stiffness and damping "
        f"scaled by U[{1 - sw.uncertainty:g}, {1 + sw.uncertainty:g}], nominal model in the "
        "controller; input noise relative to the undisturbed generalized forces.",
        "",
        *common.sweep_table(sweeps, LABELS),
        "",
    ]
    return "\n".join(lines)


def figures(cfg, plant, ref, runs, arrays, save):
    """backbone.png, strains.png, tip.png, box_rms_error.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"smc": "tab:orange", "gdsmc": "tab:blue"}
    t1 = cfg.reference.t1
    goal = np.asarray(plant.backbone(ref.qf))
    segs = cfg.robot.segments

    # the backbone at several instants, both controllers side by side
    fig, axes = plt.subplots(1, 2, figsize=(7, 5), sharey=True, constrained_layout=True)
    instants = np.linspace(0.0, t1, cfg.snapshots)
    for ax, name in zip(axes, CONTROLLERS, strict=True):
        traj = runs[name]
        ts = np.asarray(traj.ts)
        idx = [int(np.argmin(np.abs(ts - t))) for t in instants]
        shapes = np.asarray(plant.backbone(traj.q[np.asarray(idx)]))
        cmap = plt.get_cmap("viridis")
        for j, (i, shape) in enumerate(zip(idx, shapes, strict=True)):
            ax.plot(
                1e3 * shape[:, 1],
                1e3 * shape[:, 2],
                color=cmap(j / (len(idx) - 1)),
                label=f"t = {ts[i]:.2g} s",
            )
        ax.plot(1e3 * goal[:, 1], 1e3 * goal[:, 2], "k--", lw=1.5, label="target")
        ax.plot([0], [0], "ks", ms=6)
        ax.set_aspect("equal")
        ax.set_xlabel("x [mm]")
        ax.set_title(LABELS[name])
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("y [mm]")
    axes[1].legend(fontsize=8, loc="lower left")
    fig.suptitle("Backbone (SoRoMoX forward kinematics) during the bending step")
    save(fig, "backbone.png")

    # strain tracking: one row per strain type, one column per segment
    names = cfg.robot.strains()
    per = len(names)
    fig, axes = plt.subplots(
        per,
        segs,
        figsize=(4.2 * segs, 2.4 * per + 0.6),
        sharex=True,
        constrained_layout=True,
        squeeze=False,
    )
    qf = np.asarray(ref.qf)
    for name in CONTROLLERS:
        traj = runs[name]
        ts, q = np.asarray(traj.ts), np.asarray(traj.q)
        for seg in range(segs):
            for k in range(per):
                axes[k][seg].plot(ts, q[:, per * seg + k], color=colors[name], label=LABELS[name])
    for seg in range(segs):
        for k in range(per):
            ax = axes[k][seg]
            ax.axhline(qf[per * seg + k], color="k", ls="--", lw=1, label="target")
            ax.set_title(f"segment {seg + 1}: {names[k]}", fontsize=9)
            ax.grid(alpha=0.3)
        axes[-1][seg].set_xlabel("t [s]")
    for k in range(per):
        axes[k][0].set_ylabel(names[k] + (" [1/m]" if k == 0 else ""))
    axes[0][0].legend(fontsize=8)
    fig.suptitle("Strain tracking")
    save(fig, "strains.png")

    # the tip: its path in the plane, and its distance to the target tip over time
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 4.2), constrained_layout=True)
    tip_goal = goal[-1]
    for name in CONTROLLERS:
        tip = np.asarray(plant.tip_poses(runs[name]))
        ts = np.asarray(runs[name].ts)
        ax.plot(1e3 * tip[:, 1], 1e3 * tip[:, 2], color=colors[name], label=LABELS[name])
        dist = np.linalg.norm(tip[:, 1:] - tip_goal[1:], axis=1)
        ax2.semilogy(ts, 1e3 * np.maximum(dist, 1e-9), color=colors[name], label=LABELS[name])
    ax.plot(1e3 * tip_goal[1], 1e3 * tip_goal[2], "k*", ms=12, label="target tip")
    ax.plot(0, 1e3 * cfg.robot.segments * cfg.robot.length, "ko", ms=5, label="start (straight)")
    ax.set_aspect("equal")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_title("tip path")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("distance to the target tip [mm]")
    ax2.set_title("tip position error")
    ax2.grid(alpha=0.3, which="both")
    save(fig, "tip.png")

    # box plots over the sweep
    sw = cfg.sweep
    title = f"{sw.n} robots, density, stiffness and damping ±{100 * sw.uncertainty:g}%"
    common.sweep_boxes(
        save, "box_rms_error.png", arrays, LABELS, sw.levels, "rms_error",
        ylabel="RMS strain tracking error", title=title, scale={"value": "log"},
    )  # fmt: skip


if __name__ == "__main__":
    common.cli(main)
