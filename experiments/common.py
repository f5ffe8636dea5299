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
from typing import Annotated, Literal

import tyro

Six = tuple[float, float, float, float, float, float]
Three = tuple[float, float, float]
Pairs = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]


@dataclasses.dataclass(frozen=True)
class ArmConfig:
    """The arm (gdsmc.ArmParams; the paper gives no values, these are gdsmc's defaults)."""

    m: Three = (0.5, 0.4, 0.3)
    """module masses [kg]"""
    I: Three | None = None
    """rod inertias [kg m²]; default m l²/12"""
    k: Pairs = ((800.0, 800.0), (600.0, 600.0), (400.0, 400.0))
    """springs k[i, a] [N/m]"""
    c: Pairs = ((6.0, 6.0), (5.0, 5.0), (4.0, 4.0))
    """dampers c[i, a] [N s/m]"""
    l: float = 0.1
    """rod length (actuator spacing) [m]"""
    s0: Three = (0.2, 0.2, 0.2)
    """unloaded module lengths [m]"""
    g: float = 9.81
    """gravity [m/s²]"""
    rotation: Literal["as_printed", "absolute"] = "as_printed"
    """rotational kinetic energy: eq 4 as printed, or with absolute rod angles"""


@dataclasses.dataclass(frozen=True)
class ReferenceConfig:
    """The step test: from the hanging equilibrium to equilibrium + amplitude at t = 0."""

    amplitude: Six = (0.02, 0.02, 0.02, 0.2, 0.2, 0.2)
    """step per coordinate (s1, s2, s3 [m], θ1, θ2, θ3 [rad])"""
    t1: float = 10.0
    """horizon [s]"""


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """The trial-and-error SMC, the starting point of gradient descent.

    Picked by hand: λ = 5/s gives a 0.2 s error time constant on the surface, well inside
    the 10 s test; φ = 0.2 keeps the boundary layer smooth; K was raised on each coordinate
    until the closed loop survived a 20%-perturbed arm (the uncertainty condition, seed 2):
    K = (20, 20, 20, 0.5, 0.2, 0.1) already beats the spring-model error on paper (Kλ/φ of
    500 N/m against 320 N/m on s), but diverges on θ3, which the asymmetric springs of
    module 3 drive through s3; K = 1 N m on the angles and 50 N on the lengths holds.
    """

    lam: Six = (5.0, 5.0, 5.0, 5.0, 5.0, 5.0)
    """sliding surface slope λ per coordinate [1/s]"""
    K: Six = (50.0, 50.0, 50.0, 1.0, 1.0, 1.0)
    """switching gain K per coordinate [N or N m]"""
    phi: float = 0.2
    """boundary layer width φ"""
    surface: Literal["pd", "pid"] = "pd"
    switching: Literal["tanh", "sat", "sign"] = "tanh"


@dataclasses.dataclass(frozen=True)
class NoiseConfig:
    """The paper's disturbance: band-limited white noise at a level relative to the input
    (gdsmc.relative_noise: std per channel = level × RMS of the undisturbed u)."""

    level: float = 0.4
    """relative level (the paper's 40%)"""
    sample_time: float = 0.005
    """noise sample time Ts [s]"""
    seed: int = 1
    """PRNG seed of the noise"""


@dataclasses.dataclass(frozen=True)
class UncertaintyConfig:
    """The "partly uncertain" arm: m, I, k, c of the plant scaled by U[1-rel, 1+rel]."""

    rel: float = 0.2
    """relative half-width of the parameter perturbation"""
    seed: int = 2
    """PRNG seed of the perturbed arm"""


@dataclasses.dataclass(frozen=True)
class TuningConfig:
    """Gradient descent on λ and K (gdsmc.tune)."""

    steps: int = 60
    """iterations"""
    optimizer: Literal["armijo", "sgd", "adam"] = "armijo"
    """armijo: plain gradient descent (the paper's eq 51-52) with a backtracking line
    search (gdsmc.ArmijoDescent, tune's default); sgd: fixed-step gradient descent"""
    learning_rate: float = 0.5
    """step size on J/J0 in log-gains (armijo: the first trial step)"""
    gradient: Literal["autodiff", "forward", "reverse", "fd"] = "autodiff"
    """exact (autodiff, forward, reverse) or central finite differences (fd)"""

    def build(self):
        """The `optimizer=` for gdsmc.tune (imports lazily, like SolverConfig.build)."""
        if self.optimizer == "armijo":
            import gdsmc

            return gdsmc.ArmijoDescent(step=self.learning_rate)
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
    """run directory (default runs/<script>-<timestamp>)"""
    overwrite: Annotated[bool, tyro.conf.arg(aliases=("--overwrite",))] = False
    """replace an existing run directory"""
    cache: bool = True
    """use JAX's persistent compilation cache (under the user's cache dir)"""


def check(condition: bool, field: str, value, rule: str):
    """Refuse a config value, naming the field, before anything compiles."""
    if not condition:
        raise ValueError(f"invalid config: {field} = {value!r}: {rule}")


def finite_positive(field, values):
    vals = values if isinstance(values, tuple) else (values,)
    flat = [x for v in vals for x in (v if isinstance(v, tuple) else (v,))]
    check(all(math.isfinite(x) and x > 0 for x in flat), field, values, "must be finite and > 0")


def load_config(cls, argv: list[str]):
    """tyro CLI over `cls`, with `--config FILE.json` (a saved config.json) as the base."""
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
    return tyro.cli(cls, args=argv, default=default, description=cls.__doc__)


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
    """JAX's persistent compilation cache under the user's cache dir: reruns skip XLA's
    compilation (not JAX's tracing, which the cache cannot hold).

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
    so an interrupted run leaves nothing half-written."""

    def __init__(self, out: pathlib.Path):
        self.out = out
        out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))

    def path(self, name: str) -> pathlib.Path:
        return self.tmp / name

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
    }
