"""What the experiment scripts share: config sections, validation, run directories."""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import pathlib
import shutil
import sys
import tempfile
import time
from typing import Annotated, Literal

import tyro

Floats = tuple[float, ...]
PairsN = tuple[tuple[float, float], ...]


# N modules either from the arrays (N = their length, three by default) or, with
# `modules`, the same continuum cut into N equal modules (gdsmc.ArmParams.uniform: total
# mass 1.2 kg, length 0.6 m, stiffness 200 N/m and damping 5/3 N s/m per actuator line;
# l and g from below; the arrays are then ignored).
@dataclasses.dataclass(frozen=True)
class ArmConfig:
    """The arm (gdsmc.ArmParams; the paper gives no values, these are gdsmc's defaults)."""

    m: Floats = (0.5, 0.4, 0.3)
    """module masses [kg]"""
    I: Floats | None = None
    """rod inertias [kg m²] (None: m l²/12)"""
    k: PairsN = ((800.0, 800.0), (600.0, 600.0), (400.0, 400.0))
    """springs k[i, a] [N/m]"""
    c: PairsN = ((6.0, 6.0), (5.0, 5.0), (4.0, 4.0))
    """dampers c[i, a] [N s/m]"""
    l: float = 0.1
    """rod length (actuator spacing) [m]"""
    s0: Floats = (0.2, 0.2, 0.2)
    """unloaded module lengths [m]"""
    g: float = 9.81
    """gravity [m/s²]"""
    rotation: Literal["as_printed", "absolute"] = "as_printed"
    """rotational kinetic energy: eq 4 as printed, or with absolute rod angles"""
    modules: int | None = None
    """N: the uniform N-module arm instead of the arrays (None: the arrays)"""

    @property
    def n_modules(self) -> int:
        return len(self.m) if self.modules is None else self.modules

    def check(self):
        """Refuse bad values and inconsistent lengths, naming the field, before anything
        compiles."""
        if self.modules is not None:
            check(self.modules >= 1, "arm.modules", self.modules, "must be >= 1")
        else:
            check(len(self.m) >= 1, "arm.m", self.m, "needs at least one module")
            n = len(self.m)
            for name in ("I", "k", "c", "s0"):
                value = getattr(self, name)
                if value is not None:
                    check(len(value) == n, f"arm.{name}", value, f"needs {n} entries, as arm.m")
            for name in ("m", "k", "s0"):
                finite_positive(f"arm.{name}", getattr(self, name))
            if self.I is not None:
                finite_positive("arm.I", self.I)
            flat_c = [x for row in self.c for x in row]
            check(all(math.isfinite(x) and x >= 0 for x in flat_c), "arm.c", self.c, "must be >= 0")
        finite_positive("arm.l", self.l)
        check(math.isfinite(self.g), "arm.g", self.g, "must be finite")

    def build(self):
        """The `gdsmc.ContinuumArm` (imports lazily, so a script can configure JAX first)."""
        import gdsmc

        self.check()
        if self.modules is None:
            params = gdsmc.ArmParams(
                m=self.m, I=self.I, k=self.k, c=self.c, l=self.l, s0=self.s0, g=self.g
            )
        else:
            params = gdsmc.ArmParams.uniform(self.modules, l=self.l, g=self.g)
        return gdsmc.ContinuumArm(params, rotation=self.rotation)


@dataclasses.dataclass(frozen=True)
class ReferenceConfig:
    """The step test: from the hanging equilibrium to equilibrium + amplitude at t = 0."""

    amplitude: Floats = (0.02, 0.02, 0.02, 0.2, 0.2, 0.2)
    """step per coordinate (s1..sN [m], θ1..θN [rad]; see per_coordinate for other N)"""
    t1: float = 10.0
    """horizon [s]"""


# Picked by hand: λ = 5/s gives a 0.2 s error time constant on the surface, well inside
# the 10 s test; φ = 0.2 keeps the boundary layer smooth; K was raised on each coordinate
# until the closed loop survived a 20%-perturbed arm (the uncertainty condition, seed 2):
# K = (20, 20, 20, 0.5, 0.2, 0.1) already beats the spring-model error on paper (Kλ/φ of
# 500 N/m against 320 N/m on s), but diverges on θ3, which the asymmetric springs of
# module 3 drive through s3; K = 1 N m on the angles and 50 N on the lengths holds.
@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """The trial-and-error SMC, the starting point of gradient descent."""

    lam: Floats = (5.0, 5.0, 5.0, 5.0, 5.0, 5.0)
    """sliding surface slope λ per coordinate [1/s] (see per_coordinate for other N)"""
    K: Floats = (50.0, 50.0, 50.0, 1.0, 1.0, 1.0)
    """switching gain K per coordinate [N or N m] (see per_coordinate for other N)"""
    phi: float = 0.2
    """boundary layer width φ"""
    surface: Literal["pd", "pid"] = "pd"
    switching: Literal["tanh", "sat", "sign"] = "tanh"


@dataclasses.dataclass(frozen=True)
class NoiseLevelConfig:
    """The paper's disturbance: band-limited white noise at a level relative to the input
    (gdsmc.relative_noise: std per channel = level × RMS of the undisturbed u)."""

    level: float = 0.4
    """relative level (the paper's 40%)"""
    sample_time: float = 0.005
    """noise sample time Ts [s]"""


@dataclasses.dataclass(frozen=True)
class NoiseConfig(NoiseLevelConfig):
    """The paper's disturbance (as NoiseLevelConfig) from its own PRNG seed."""

    seed: int = 1
    """PRNG seed of the noise"""


@dataclasses.dataclass(frozen=True)
class UncertaintyConfig:
    """The "partly uncertain" arm: m, I, k, c of the plant scaled by U[1-rel, 1+rel]."""

    rel: float = 0.2
    """relative half-width of the parameter perturbation"""
    seed: int = 2
    """PRNG seed of the perturbed arm"""


# Step rules: armijo, plain gradient descent (the paper's eq 51-52) with a backtracking
# line search (gdsmc.ArmijoDescent; the experiments' documented runs); sgd, fixed-step
# gradient descent; lm, Levenberg-Marquardt on the cost's residuals
# (gdsmc.LevenbergMarquardt, tune's default); lbfgs, gdsmc.LBFGS; adam-schedule, adam
# with a decaying step (gdsmc.ScheduledAdam). learning_rate is the first trial step for
# armijo and lbfgs and the initial rate for adam-schedule; lm does not use it.
@dataclasses.dataclass(frozen=True)
class TuningConfig:
    """Gradient descent on λ and K (gdsmc.tune)."""

    steps: int = 60
    """iterations"""
    optimizer: Literal["armijo", "sgd", "adam", "lm", "lbfgs", "adam-schedule"] = "armijo"
    """step rule (armijo: the paper's descent with a line search; lm: tune's default)"""
    learning_rate: float = 0.5
    """step size on J/J0 in log-gains (lm: unused)"""
    damping: float = 1e-3
    """lm: the initial damping μ (gdsmc.LevenbergMarquardt.damping)"""
    memory: int = 10
    """lbfgs: curvature pairs kept (gdsmc.LBFGS.memory)"""
    gradient: Literal["autodiff", "forward", "reverse", "fd"] = "autodiff"
    """exact (autodiff, forward, reverse) or central finite differences (fd)"""

    def build(self):
        """The `optimizer=` for gdsmc.tune (imports lazily, like SolverConfig.build)."""
        if self.optimizer in ("armijo", "lm", "lbfgs", "adam-schedule"):
            import gdsmc

            return {
                "armijo": lambda: gdsmc.ArmijoDescent(step=self.learning_rate),
                "lm": lambda: gdsmc.LevenbergMarquardt(damping=self.damping),
                "lbfgs": lambda: gdsmc.LBFGS(memory=self.memory, step=self.learning_rate),
                "adam-schedule": lambda: gdsmc.ScheduledAdam(learning_rate=self.learning_rate),
            }[self.optimizer]()
        import optax

        return getattr(optax, self.optimizer)(self.learning_rate)


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """The ODE solver of every closed-loop run."""

    name: Literal["default", "Rodas5P", "Rodas4", "Kvaerno3", "Kvaerno5", "Tsit5"] = "default"
    """ODE solver; default: gdsmc.default_solver (Rodas5P, Tsit5 with noise)"""
    rtol: float = 1e-6
    atol: float = 1e-8

    def build(self):
        """The solver object, or None for gdsmc's default (imports lazily, so that a
        script can configure JAX before gdsmc is loaded)."""
        if self.name == "default":
            return None
        import diffrax

        import gdsmc

        return getattr(gdsmc if self.name.startswith("Rodas") else diffrax, self.name)()


@dataclasses.dataclass(frozen=True)
class OutputConfig:
    """Where results go."""

    dir: Annotated[str | None, tyro.conf.arg(aliases=("--out",))] = None
    """run directory (None: runs/<script>-<timestamp>)"""
    overwrite: Annotated[bool, tyro.conf.arg(aliases=("--overwrite",))] = False
    """replace an existing run directory"""
    cache: bool = True
    """use JAX's persistent compilation cache (under the user's cache dir)"""
    format: tuple[Literal["png", "pdf", "svg"], ...] = ("png",)
    """figure file formats (each figure is written once per format)"""
    dpi: int = 200
    """raster resolution of PNG figures [dots per inch]"""

    def check(self):
        check(len(self.format) >= 1, "output.format", self.format, "needs at least one format")
        check(self.dpi >= 150, "output.dpi", self.dpi, "must be >= 150")


def for_modules(cfg):
    """`cfg` (with `arm`, `reference`, `controller` sections) with the per-coordinate
    settings expanded to the arm's 2N coordinates (`per_coordinate`), after the arm's own
    checks."""
    cfg.arm.check()
    n = cfg.arm.n_modules
    ref = dataclasses.replace(
        cfg.reference, amplitude=per_coordinate("reference.amplitude", cfg.reference.amplitude, n)
    )
    c = cfg.controller
    ctrl = dataclasses.replace(
        c, lam=per_coordinate("controller.lam", c.lam, n), K=per_coordinate("controller.K", c.K, n)
    )
    return dataclasses.replace(cfg, reference=ref, controller=ctrl)


def check(condition: bool, field: str, value, rule: str):
    """Refuse a config value, naming the field, before anything compiles."""
    if not condition:
        raise ValueError(f"invalid config: {field} = {value!r}: {rule}")


def per_coordinate(field: str, values, n_modules: int) -> tuple[float, ...]:
    """A per-coordinate setting for the N-module arm's 2N coordinates (s1..sN, θ1..θN):
    2N values as given; 2 values (one for the lengths, one for the angles) or 6 values
    whose length half and angle half are each uniform (the 3-module defaults) repeated
    for N modules. Anything else is refused, naming the field."""
    values, n = tuple(float(v) for v in values), int(n_modules)
    if len(values) == 2 * n:
        return values
    halves = (values[: len(values) // 2], values[len(values) // 2 :])
    if len(values) in (2, 6) and all(len(set(h)) == 1 for h in halves):
        return (halves[0][0],) * n + (halves[1][0],) * n
    raise ValueError(
        f"invalid config: {field} = {list(values)}: needs {2 * n} values for the {n}-module "
        "arm (s1..sN, θ1..θN), or 2 (lengths, angles)"
    )


def finite_positive(field, values):
    vals = values if isinstance(values, tuple) else (values,)
    flat = [x for v in vals for x in (v if isinstance(v, tuple) else (v,))]
    check(all(math.isfinite(x) and x > 0 for x in flat), field, values, "must be finite and > 0")


def load_config(cls, argv: list[str]):
    """tyro CLI over `cls`, with `--config FILE.json` (a saved config.json) as the base; a
    config's `output` section is checked here (its fields are the same in every script)."""
    argv = list(argv)
    default = None
    if "--config" in argv:
        i = argv.index("--config")
        if i + 1 >= len(argv):
            raise SystemExit("--config needs a path to a config.json")
        path = argv[i + 1]
        del argv[i : i + 2]
        data = json.loads(pathlib.Path(path).read_text())
        default = from_dict(cls, data.get("config", data))
    cfg = tyro.cli(cls, args=argv, default=default, description=cls.__doc__)
    if isinstance(getattr(cfg, "output", None), OutputConfig):
        cfg.output.check()
    return cfg


def from_dict(cls, data: dict):
    """Rebuild a (nested) frozen dataclass from its `dataclasses.asdict` form."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ValueError(f"invalid config: unknown field(s) {sorted(unknown)} in {cls.__name__}")
    kwargs = {}
    for name, value in data.items():
        default = getattr(cls(), name) if _has_defaults(cls) else None
        if dataclasses.is_dataclass(default):
            kwargs[name] = from_dict(type(default), value)
        else:
            kwargs[name] = _tuplify(value)
    return cls(**kwargs)


def _has_defaults(cls):
    return all(
        f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        for f in dataclasses.fields(cls)
    )


def _tuplify(x):
    return tuple(_tuplify(v) for v in x) if isinstance(x, list) else x


def enable_compilation_cache():
    """JAX's persistent compilation cache and gdsmc's program cache under the user's cache
    dir: reruns skip XLA's compilation (JAX's cache) and JAX's tracing of the programs
    `simulate` and the objective run (`gdsmc.programs`, exported StableHLO).

    JAX refuses to cache programs with host callbacks, which equinox's runtime errors use;
    the scripts therefore run equinox with EQX_ON_ERROR=nan (a failed internal check gives
    NaN, which every run here reports as a failed solve, `ok == False`), unless it is set.
    """
    if "equinox" not in sys.modules:
        os.environ.setdefault("EQX_ON_ERROR", "nan")
    import jax

    base = os.environ.get("XDG_CACHE_HOME", os.path.join(os.path.expanduser("~"), ".cache"))
    jax.config.update("jax_compilation_cache_dir", os.path.join(base, "gdsmc", "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    from gdsmc import programs

    programs.enable_program_cache(os.path.join(base, "gdsmc", "programs"))


def resolve_out(output: OutputConfig, script: str) -> pathlib.Path:
    """The run directory; refuses an existing one unless `overwrite`."""
    if output.dir is None:
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = pathlib.Path("runs") / f"{script}-{stamp}"
        i = 1
        while out.exists():
            out = pathlib.Path("runs") / f"{script}-{stamp}-{i}"
            i += 1
        return out
    out = pathlib.Path(output.dir)
    if out.exists() and not output.overwrite:
        raise FileExistsError(
            f"output directory {out} exists; pass --overwrite to replace it or --out elsewhere"
        )
    return out


class RunDir:
    """Build a run directory in a temporary sibling and rename it into place at the end,
    so an interrupted run leaves nothing half-written. Figures go through `figure`, in the
    formats and resolution of `output` (an `OutputConfig`)."""

    def __init__(self, out: pathlib.Path, output: OutputConfig | None = None, command=""):
        self.out = out
        self.output = OutputConfig() if output is None else output
        self.command = command
        out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))

    def path(self, name: str) -> pathlib.Path:
        return self.tmp / name

    def figure(self, fig, name: str):
        """Write `fig` as `name` (a stem, or a file name whose suffix is dropped) in every
        format of `output.format`, then close it."""
        import matplotlib.pyplot as plt

        stem = pathlib.Path(name).stem
        for fmt in self.output.format:
            fig.savefig(self.path(f"{stem}.{fmt}"), dpi=self.output.dpi)
        plt.close(fig)

    def write_results(self, markdown: str, quick: bool = False) -> str:
        """results.md: `markdown` with the command that made it under its title (and
        whether it was `--quick`); returns the text written."""
        made = (
            f"Made by `{self.command}`" + (" (`--quick`)" if quick else "")
            + " (the full config in config.json; `--config config.json` reruns it)."
        )  # fmt: skip
        if markdown.startswith("# "):  # under the title
            head, _, rest = markdown.partition("\n")
            text = f"{head}\n\n{made}\n{rest}"
        else:
            text = f"{made}\n\n{markdown}"
        text = text.rstrip() + "\n"
        self.path("results.md").write_text(text)
        return text

    def write_json(self, name: str, obj):
        self.path(name).write_text(json.dumps(jsonable(obj), indent=2, allow_nan=False) + "\n")

    def commit(self):
        old = None
        if self.out.exists():
            old = self.out.with_name(f".{self.out.name}.old-{os.getpid()}")
            os.rename(self.out, old)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(self.tmp, 0o777 & ~umask)  # mkdtemp makes it private; a run dir is not
        os.rename(self.tmp, self.out)
        if old is not None:
            shutil.rmtree(old)

    def abort(self):
        shutil.rmtree(self.tmp, ignore_errors=True)


def jsonable(x):
    """Arrays to lists, NaN/inf to None (strict JSON has no NaN)."""
    import numpy as np

    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return jsonable(dataclasses.asdict(x))
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if hasattr(x, "tolist") and not isinstance(x, str):
        return jsonable(np.asarray(x).tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def versions() -> dict:
    import diffrax
    import equinox
    import jax
    import numpy
    import optax

    import gdsmc

    return {
        "gdsmc": gdsmc.__version__,
        "jax": jax.__version__,
        "diffrax": diffrax.__version__,
        "equinox": equinox.__version__,
        "optax": optax.__version__,
        "numpy": numpy.__version__,
        "python": sys.version.split()[0],
        "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
    }


@dataclasses.dataclass
class Experiment:
    """A finished run of an experiment script: its resolved config, its run directory, what
    its `run` returned, and when it started (`time.perf_counter`)."""

    cfg: object
    out_dir: pathlib.Path
    out: object
    t_start: float

    def elapsed(self) -> float:
        """Seconds since the start, the config's loading included."""
        return time.perf_counter() - self.t_start

    def report(self, timings: dict, files: str = "") -> None:
        """The run's last console lines: `timings` with the total since the start added
        (to the dict too), and where the run went (then `files`)."""
        timings["total"] = self.elapsed()
        print("time: " + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()))
        print(f"wrote {self.out_dir}/{files}")


def experiment(
    config_cls, argv, script: str, *, resolve, run, write, versions=versions, before_jax=None
) -> Experiment:
    """What every experiment script's main() does around its own work, in this order:

    1. the config from the command line (`argv`, default sys.argv[1:]; `load_config`),
       then `resolve(cfg)` (--quick and the checks, before anything compiles);
    2. the run directory (`resolve_out`: runs/<script>-<timestamp>, or --out, an existing
       one refused unless --overwrite);
    3. `before_jax(cfg)` if given (what must precede JAX's backend start-up), then JAX in
       float64 and, with output.cache, the persistent compilation cache;
    4. `out = run(cfg)`;
    5. the files, in a `RunDir` renamed into place at the end or removed on any exception
       (an interrupted run leaves nothing): config.json (the config and `versions()`),
       then whatever `write(cfg, out, run_dir)` writes.
    """
    t_start = time.perf_counter()
    argv = sys.argv[1:] if argv is None else list(argv)
    cfg = resolve(load_config(config_cls, argv))
    out_dir = resolve_out(cfg.output, script)
    if before_jax is not None:
        before_jax(cfg)
    import jax

    jax.config.update("jax_enable_x64", True)
    if cfg.output.cache:
        enable_compilation_cache()
    out = run(cfg)
    run_dir = RunDir(out_dir, cfg.output, command_line(config_cls, argv))
    try:
        run_dir.write_json("config.json", {"config": cfg, "versions": versions()})
        write(cfg, out, run_dir)
        run_dir.commit()
    except BaseException:
        run_dir.abort()
        raise
    return Experiment(cfg, out_dir, out, t_start)


def command_line(config_cls, argv) -> str:
    """The shell command of a run: `python experiments/<the config's script> <argv>`."""
    import shlex

    script = pathlib.Path(sys.modules[config_cls.__module__].__file__).name
    return shlex.join(["python", f"experiments/{script}", *argv])


def cli(main):
    """Run `main()` as a command: a refused config value or an existing run directory
    exits with its message, without a traceback."""
    try:
        main()
    except (ValueError, FileExistsError) as err:
        raise SystemExit(f"error: {err}") from None


# --- Monte-Carlo sweeps over noise levels (robustness_sweep.py, soft_robot.py) ---------------


def sweep_levels(plant, ctrls: dict, ref, t1, sweep, labels: dict, what: str, **sweep_kwargs):
    """Each controller of `ctrls` swept (`gdsmc.sweep`) at each noise level of `sweep` (a
    robustness_sweep.SweepConfig: n samples from `seed`, `uncertainty`, `chunk`; level 0:
    no noise), `what` naming the samples in the progress line and `sweep_kwargs` going to
    gdsmc.sweep. Returns `({name: {"level": SweepResult.summary()}}, arrays)`, arrays
    holding the per-sample values as "name/level/metric" and "name/level/ok"."""
    import jax
    import numpy as np

    import gdsmc

    results, arrays = {}, {}
    for name, ctrl in ctrls.items():
        results[name] = {}
        for level in sweep.levels:
            print(f"sweep {labels[name]}, noise level {level:g}: {sweep.n} {what}")
            res = gdsmc.sweep(
                plant,
                ctrl,
                ref,
                t1,
                n=sweep.n,
                key=jax.random.key(sweep.seed),
                uncertainty=sweep.uncertainty,
                noise_level=level if level > 0 else None,
                chunk=sweep.chunk,
                **sweep_kwargs,
            )
            results[name][f"{level:g}"] = res.summary()
            for k, v in res.metrics.items():
                arrays[f"{name}/{level:g}/{k}"] = np.asarray(v)
            arrays[f"{name}/{level:g}/ok"] = np.asarray(res.ok)
    return results, arrays


def sweep_table(results: dict, labels: dict) -> list[str]:
    """The markdown table of `sweep_levels`' results, a row per controller (in `labels`'
    order) and noise level: failures, RMS error and overshoot (median [5th, 95th
    percentile] over the ok samples) and the mean cost."""
    lines = [
        "| controller | noise | failed | RMS error p50 [p5, p95] | overshoot % p50 [p5, p95] "
        "| cost mean |",
        "|---|---|---|---|---|---|",
    ]
    for name, label in labels.items():
        for level, s in results[name].items():
            r, o = s["rms_error"], s["overshoot_pct"]
            lines.append(
                f"| {label} | {level} | {s['n_failed']} / {s['n_ok'] + s['n_failed']} | "
                f"{r['p50']:.3g} [{r['p5']:.3g}, {r['p95']:.3g}] | "
                f"{o['p50']:.3g} [{o['p5']:.3g}, {o['p95']:.3g}] | {s['cost']['mean']:.4g} |"
            )
    return lines


def log_ticks(ax):
    """Enough labels on a log y axis that spans less than two decades: ticks at 1, 2 and 5
    times each power of ten, written as plain numbers."""
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, LogLocator

    if ax.get_yscale() != "log":
        return
    lo, hi = ax.get_ylim()
    if hi / lo < 100:
        ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0), numticks=30))
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_formatter(plt.NullFormatter())


def sweep_boxes(
    save, figure, arrays, labels: dict, levels, metric, *, ylabel, title, scale, rotation=0
):
    """The figure `figure`, written by `save(fig, figure)` (`RunDir.figure`): one panel per
    noise level, a box per controller (in `labels`' order) of `metric` over its ok samples
    (`sweep_levels`' arrays), its failures under its tick; `scale`: the value axis'
    `set_yscale` keywords."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(
        1,
        len(levels),
        figsize=(4 * len(levels), 4.5),
        sharey=True,
        constrained_layout=True,
        squeeze=False,
    )
    for ax, level in zip(axes[0], levels, strict=True):
        data, ticks = [], []
        for name, label in labels.items():
            ok = arrays[f"{name}/{level:g}/ok"]
            v = arrays[f"{name}/{level:g}/{metric}"][ok]
            data.append(v[np.isfinite(v)])
            ticks.append(f"{label}\n{int((~ok).sum())} failed")
        ax.boxplot(data, showfliers=True)
        ax.set_yscale(**scale)
        log_ticks(ax)
        ax.grid(True, which="major", axis="y", alpha=0.3)
        ax.set_xticks(range(1, len(labels) + 1), ticks, rotation=rotation)
        ax.set_title(f"noise level {level:g}")
    axes[0][0].set_ylabel(ylabel)
    fig.suptitle(title)
    save(fig, figure)
