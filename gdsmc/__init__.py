"""gdsmc: differentiable sliding-mode control of continuum robots, in JAX."""

from .dynamics import ContinuumArm as ContinuumArm
from .dynamics import Plant as Plant
from .dynamics import forward_dynamics as forward_dynamics
from .params import ArmParams as ArmParams

__version__ = "0.1.0"
