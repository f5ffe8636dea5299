"""Reference trajectories q_d(t), each called as `ref(t) -> (q_d, qd_d, qdd_d)`."""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .dynamics import ContinuumArm
from .params import as_float_array, check_values


class AbstractReference(eqx.Module):
    """A desired trajectory. `q0` is where a run starts (at rest)."""

    @abc.abstractmethod
    def __call__(self, t) -> tuple[Array, Array, Array]:
        """(q_d, q̇_d, q̈_d) at time t."""

    @property
    @abc.abstractmethod
    def q0(self) -> Float[Array, " n"]: ...

    def jump_ts(self) -> tuple[float, ...]:
        """Times where q_d jumps (for the step-size controller to land on)."""
        return ()


class Step(AbstractReference):
    """q_d = q0 before `t0`, `qf` from `t0` on; zero derivatives (the paper's step test).

    **Arguments:** `q0` (n,) start, `qf` (n,) target, `t0` the step time (default 0).
    """

    start: Float[Array, " n"] = eqx.field(converter=as_float_array)
    qf: Float[Array, " n"] = eqx.field(converter=as_float_array)
    t0: float = eqx.field(static=True, default=0.0)

    def __init__(self, q0, qf, t0: float = 0.0):
        self.start, self.qf, self.t0 = q0, qf, float(t0)

    def __check_init__(self):
        _check_pair("Step", self.start, self.qf)

    @property
    def q0(self):
        return self.start

    def __call__(self, t):
        q_d = jnp.where(t >= self.t0, self.qf, self.start)
        zero = jnp.zeros_like(q_d)
        return q_d, zero, zero

    def jump_ts(self):
        return (self.t0,) if self.t0 > 0 else ()


class SmoothStep(AbstractReference):
    """A quintic rest-to-rest move from `q0` to `qf` over `duration` seconds from `t0`:
    q_d = q0 + (qf - q0)(10τ³ - 15τ⁴ + 6τ⁵), τ = (t - t0)/duration, continuous to q̈_d."""

    start: Float[Array, " n"] = eqx.field(converter=as_float_array)
    qf: Float[Array, " n"] = eqx.field(converter=as_float_array)
    duration: float = eqx.field(static=True, default=1.0)
    t0: float = eqx.field(static=True, default=0.0)

    def __init__(self, q0, qf, duration: float = 1.0, t0: float = 0.0):
        self.start, self.qf, self.duration, self.t0 = q0, qf, float(duration), float(t0)

    def __check_init__(self):
        _check_pair("SmoothStep", self.start, self.qf)
        if not self.duration > 0:
            raise ValueError(f"SmoothStep.duration must be > 0, got {self.duration}")

    @property
    def q0(self):
        return self.start

    def __call__(self, t):
        T = self.duration
        tau = jnp.clip((t - self.t0) / T, 0.0, 1.0)
        s = tau**3 * (10 - 15 * tau + 6 * tau**2)
        sd = 30 * tau**2 * (1 - tau) ** 2 / T
        sdd = 60 * tau * (1 - tau) * (1 - 2 * tau) / T**2
        dq = self.qf - self.start
        return self.start + dq * s, dq * sd, dq * sdd


class Sinusoid(AbstractReference):
    """q_d = center + amplitude sin(2π f t + phase), per coordinate.

    **Arguments:** `center`, `amplitude` (n,), `frequency` f in Hz, `phase` in rad.
    """

    center: Float[Array, " n"] = eqx.field(converter=as_float_array)
    amplitude: Float[Array, " n"] = eqx.field(converter=as_float_array)
    frequency: Float[Array, ""] = eqx.field(converter=as_float_array, default=0.5)
    phase: Float[Array, ""] = eqx.field(converter=as_float_array, default=0.0)

    def __check_init__(self):
        _check_pair("Sinusoid", self.center, self.amplitude)
        check_values("Sinusoid", "frequency", self.frequency, positive=True)

    @property
    def q0(self):
        return self(0.0)[0]

    def __call__(self, t):
        w = 2 * jnp.pi * self.frequency
        arg = w * t + self.phase
        a = self.amplitude
        return (self.center + a * jnp.sin(arg), a * w * jnp.cos(arg), -a * w**2 * jnp.sin(arg))


def _check_pair(owner, a, b):
    if a.ndim != 1 or a.shape != b.shape:
        raise ValueError(
            f"{owner}: start and target must be 1-D of equal shape, got {a.shape} and {b.shape}"
        )
    check_values(owner, "q0", a)
    check_values(owner, "qf", b)


# The step test gdsmc uses throughout (the paper gives no targets): from the arm hanging
# at rest under gravity, lengthen every module by 2 cm (10% of s0) and bend every module by
# 0.2 rad; large enough to excite the coupling, small enough to stay in the springs'
# linear range. Per coordinate, for any number of modules N.
DEFAULT_LENGTH_STEP, DEFAULT_BEND_STEP = 0.02, 0.2  # m, rad
DEFAULT_STEP = np.repeat([DEFAULT_LENGTH_STEP, DEFAULT_BEND_STEP], 3)  # the 3-module arm's


def default_step(arm: ContinuumArm | None = None, amplitude=None) -> Step:
    """gdsmc's step test: from the static equilibrium of `arm` (default `ContinuumArm()`)
    to equilibrium + `amplitude` (default 2 cm on each s, 0.2 rad on each θ, for the arm's
    N modules), at t = 0."""
    arm = ContinuumArm() if arm is None else arm
    if amplitude is None:
        amplitude = np.repeat([DEFAULT_LENGTH_STEP, DEFAULT_BEND_STEP], arm.n_modules)
    q0 = arm.equilibrium()
    return Step(q0, q0 + jnp.asarray(amplitude, q0.dtype))
