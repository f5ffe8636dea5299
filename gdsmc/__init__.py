"""gdsmc: differentiable sliding-mode control of continuum robots, in JAX.

The flow follows the paper: parameters -> arm model -> controller -> closed-loop
simulation -> metrics and cost -> tuning -> sweeps.
"""

from . import actuators as actuators
from . import checkpoint as checkpoint
from . import digital as digital
from . import estimators as estimators
from . import metrics as metrics
from . import parallel as parallel
from . import plants as plants
from . import programs as programs
from . import reaching as reaching
from . import sensors as sensors
from . import surfaces as surfaces
from .actuators import AbstractActuator as AbstractActuator
from .actuators import Chain as Chain
from .actuators import Lag as Lag
from .actuators import RateLimit as RateLimit
from .actuators import Saturation as Saturation
from .conditions import Conditions as Conditions
from .controllers import AbstractController as AbstractController
from .controllers import ComputedTorqueController as ComputedTorqueController
from .controllers import LinearPID as LinearPID
from .controllers import SlidingModeController as SlidingModeController
from .cost import TrackingCost as TrackingCost
from .descent import LBFGS as LBFGS
from .descent import AbstractStepRule as AbstractStepRule
from .descent import ArmijoDescent as ArmijoDescent
from .descent import LevenbergMarquardt as LevenbergMarquardt
from .descent import ScheduledAdam as ScheduledAdam
from .disturbances import BandLimitedWhiteNoise as BandLimitedWhiteNoise
from .disturbances import noise_for_std as noise_for_std
from .dynamics import ContinuumArm as ContinuumArm
from .dynamics import Plant as Plant
from .dynamics import forward_dynamics as forward_dynamics
from .estimators import AbstractEstimator as AbstractEstimator
from .estimators import DirtyDerivative as DirtyDerivative
from .estimators import ExtendedStateObserver as ExtendedStateObserver
from .estimators import HighGainObserver as HighGainObserver
from .estimators import LevantDifferentiator as LevantDifferentiator
from .estimators import TrueState as TrueState
from .objective import Objective as Objective
from .params import ArmParams as ArmParams
from .reaching import AbstractReaching as AbstractReaching
from .reaching import AbstractSampledReaching as AbstractSampledReaching
from .reaching import AdaptiveRate as AdaptiveRate
from .reaching import ConstantRate as ConstantRate
from .reaching import ExponentialRate as ExponentialRate
from .reaching import GaoRate as GaoRate
from .reaching import ImplicitRate as ImplicitRate
from .reaching import PowerRate as PowerRate
from .reaching import SuperTwisting as SuperTwisting
from .references import AbstractReference as AbstractReference
from .references import Sinusoid as Sinusoid
from .references import SmoothStep as SmoothStep
from .references import Step as Step
from .references import default_step as default_step
from .rkc import RKC as RKC
from .rosenbrock import Rodas4 as Rodas4
from .rosenbrock import Rodas5P as Rodas5P
from .sensors import AbstractSensor as AbstractSensor
from .sensors import Quantizer as Quantizer
from .serialize import load as load
from .serialize import save as save
from .simulate import RK4 as RK4
from .simulate import ClosedLoop as ClosedLoop
from .simulate import FixedStep as FixedStep
from .simulate import Trajectory as Trajectory
from .simulate import default_solver as default_solver
from .simulate import relative_noise as relative_noise
from .simulate import simulate as simulate
from .surfaces import AbstractSurface as AbstractSurface
from .surfaces import FastTerminalSurface as FastTerminalSurface
from .surfaces import LinearSurface as LinearSurface
from .surfaces import NonsingularTerminalSurface as NonsingularTerminalSurface
from .surfaces import PIDSurface as PIDSurface
from .surfaces import TerminalSurface as TerminalSurface
from .sweep import SweepResult as SweepResult
from .sweep import sweep as sweep
from .tune import TuneResult as TuneResult
from .tune import tune as tune

__all__ = [
    # submodules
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
    # classes and functions
    "AbstractActuator",
    "AbstractController",
    "AbstractEstimator",
    "AbstractReaching",
    "AbstractReference",
    "AbstractSampledReaching",
    "AbstractSensor",
    "AbstractStepRule",
    "AbstractSurface",
    "AdaptiveRate",
    "ArmParams",
    "ArmijoDescent",
    "BandLimitedWhiteNoise",
    "Chain",
    "ClosedLoop",
    "ComputedTorqueController",
    "Conditions",
    "ConstantRate",
    "ContinuumArm",
    "DirtyDerivative",
    "ExponentialRate",
    "ExtendedStateObserver",
    "FastTerminalSurface",
    "FixedStep",
    "GaoRate",
    "HighGainObserver",
    "ImplicitRate",
    "LBFGS",
    "Lag",
    "LevantDifferentiator",
    "LevenbergMarquardt",
    "LinearPID",
    "LinearSurface",
    "NonsingularTerminalSurface",
    "Objective",
    "PIDSurface",
    "Plant",
    "PowerRate",
    "Quantizer",
    "RK4",
    "RKC",
    "RateLimit",
    "Rodas4",
    "Rodas5P",
    "Saturation",
    "ScheduledAdam",
    "Sinusoid",
    "SlidingModeController",
    "SmoothStep",
    "Step",
    "SuperTwisting",
    "SweepResult",
    "TerminalSurface",
    "TrackingCost",
    "Trajectory",
    "TrueState",
    "TuneResult",
    "default_solver",
    "default_step",
    "forward_dynamics",
    "load",
    "noise_for_std",
    "relative_noise",
    "save",
    "simulate",
    "sweep",
    "tune",
]

__version__ = "0.1.0"
