"""gdsmc: differentiable sliding-mode control of continuum robots, in JAX.

The flow follows the paper: parameters -> arm model -> controller -> closed-loop
simulation -> metrics and cost -> tuning -> sweeps. "PAPER.md" in the docstrings is the
specification of the paper as implemented, docs/paper.md.

`import gdsmc` loads no JAX: each public name (and each submodule) is imported from its
module on first use (PEP 562), so a script or `--help` that touches none of them starts
at once. Every name of `__all__` is still `gdsmc.<name>` and `from gdsmc import <name>`.
"""

import importlib
import sys
import types

__version__ = "0.1.0"

# The submodules reached as gdsmc.<name>, and each top-level name's module.
_SUBMODULES = (
    "actuators",
    "checkpoint",
    "digital",
    "estimators",
    "metrics",
    "parallel",
    "plants",
    "programs",
    "reaching",
    "sensors",
    "surfaces",
)
_EXPORTS = {
    "AbstractActuator": "actuators",
    "AbstractController": "controllers",
    "AbstractEstimator": "estimators",
    "AbstractReaching": "reaching",
    "AbstractReference": "references",
    "AbstractSampledReaching": "reaching",
    "AbstractSensor": "sensors",
    "AbstractStepRule": "descent",
    "AbstractSurface": "surfaces",
    "AdaptiveRate": "reaching",
    "ArmijoDescent": "descent",
    "ArmParams": "params",
    "BandLimitedWhiteNoise": "disturbances",
    "Chain": "actuators",
    "ClosedLoop": "simulate",
    "ComputedTorqueController": "controllers",
    "Conditions": "conditions",
    "ConstantRate": "reaching",
    "ContinuumArm": "dynamics",
    "default_solver": "simulate",
    "default_step": "references",
    "DirtyDerivative": "estimators",
    "ExponentialRate": "reaching",
    "ExtendedStateObserver": "estimators",
    "FastTerminalSurface": "surfaces",
    "FixedStep": "simulate",
    "forward_dynamics": "dynamics",
    "GaoRate": "reaching",
    "HighGainObserver": "estimators",
    "ImplicitRate": "reaching",
    "Lag": "actuators",
    "LBFGS": "descent",
    "LevantDifferentiator": "estimators",
    "LevenbergMarquardt": "descent",
    "LinearPID": "controllers",
    "LinearSurface": "surfaces",
    "load": "serialize",
    "noise_for_std": "disturbances",
    "NonsingularTerminalSurface": "surfaces",
    "Objective": "objective",
    "PIDSurface": "surfaces",
    "Plant": "dynamics",
    "PowerRate": "reaching",
    "Quantizer": "sensors",
    "RateLimit": "actuators",
    "relative_noise": "simulate",
    "RK4": "simulate",
    "RKC": "rkc",
    "AdaptiveRKC": "rkc",
    "Rodas4": "rosenbrock",
    "Rodas5P": "rosenbrock",
    "Saturation": "actuators",
    "save": "serialize",
    "ScheduledAdam": "descent",
    "simulate": "simulate",
    "Sinusoid": "references",
    "SlidingModeController": "controllers",
    "SmoothStep": "references",
    "Step": "references",
    "SuperTwisting": "reaching",
    "sweep": "sweep",
    "SweepResult": "sweep",
    "TerminalSurface": "surfaces",
    "TrackingCost": "cost",
    "Trajectory": "simulate",
    "TrueState": "estimators",
    "tune": "tune",
    "TuneResult": "tune",
}

__all__ = [*_SUBMODULES, *_EXPORTS]


def __getattr__(name):
    """Import a public name's module on first use and keep the name. Any submodule is an
    attribute too (`gdsmc.objective`, `gdsmc.descent`), as when the package imported them
    all eagerly; `__all__` lists the documented ones."""
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    elif name in _SUBMODULES or _is_submodule(name):
        value = importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def _is_submodule(name):
    import importlib.util

    return not name.startswith("_") and importlib.util.find_spec(f"{__name__}.{name}") is not None


def __dir__():
    return sorted({*globals(), *__all__})


class _Package(types.ModuleType):
    """The package's module type: `gdsmc.simulate`, `gdsmc.sweep` and `gdsmc.tune` stay
    the functions when their modules (of the same names) are imported, as Python binds
    an imported submodule on its package."""

    def __setattr__(self, name, value):
        if isinstance(value, types.ModuleType) and _EXPORTS.get(name) == name:
            value = getattr(value, name)
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
