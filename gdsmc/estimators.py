"""State estimators: what the controller uses for q, q̇ (and a disturbance) when it does
not see the true state.

An estimator is an `eqx.Module` that declares its state and its update, as controllers do:

    state at t = 0:   init_state(y0)                       (y0: the first measurement)
    continuous (`discrete = False`): d state/dt = derivative(state, y, accel)
                      integrated with the plant (in a sampled loop, between samples too:
                      an analog estimator read by the digital controller)
    discrete (`discrete = True`):    state = update(state, y, accel, T) once per sample
                      t_k (needs `sample_time`; `simulate` refuses it without)
    the estimate:     estimate(state, y, qd) -> Estimate(q, qd, d)

with y the measured configuration (the sensor's output, noise included), `accel(q, qd)`
the controller model's acceleration under the command it sent (what a model-based
observer predicts; others ignore it), and `qd` the true velocity, which only `TrueState`
reads. `Estimate.d` is a generalized-force disturbance estimate (None for none); the loop
subtracts it from the controller's generalized force. The loop builds `accel` as a
`ModelAcceleration` (the controller model under the held command; it also gives the
model's mass matrix, which `ExtendedStateObserver` needs).

Every estimator here reports the measurement itself as q̂ = y and estimates q̂̇ (and d̂);
their states start from the first measurement with zero velocity (and zero disturbance).
Gains are pytree leaves (tunable by dotted path, e.g. "estimator.L"), scalars or one per
coordinate (`check(n)`), positive and finite (checked at construction, `ValueError` naming
the class, the field and the value).
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, PyTree

from .dynamics import Plant, forward_dynamics
from .linalg import matvec, spd_solve
from .params import as_float_array, check_values
from .surfaces import check_coordinates


class Estimate(NamedTuple):
    """What an estimator gives the controller: q̂, q̂̇ (n,) and a disturbance d̂ (n,) in
    generalized forces, or None."""

    q: Float[Array, " n"]
    qd: Float[Array, " n"]
    d: Float[Array, " n"] | None = None


class AbstractEstimator(eqx.Module):
    """A state estimator (see the module docstring). Subclass it for your own."""

    discrete: ClassVar[bool] = False

    def init_state(self, y0: Float[Array, " n"]) -> PyTree:
        """The estimator's state at t = 0 given the first measurement (none by default)."""
        return ()

    def derivative(self, state: PyTree, y, accel) -> PyTree:
        """d state/dt (continuous estimators)."""
        return ()

    def update(self, state: PyTree, y, accel, T: float) -> PyTree:
        """The state after the sample with measurement y (discrete estimators)."""
        return state

    def estimate(self, state: PyTree, y, qd) -> Estimate:
        raise NotImplementedError

    def check(self, n: int) -> None:
        """Refuse (ValueError naming class, field and value) parameters that are neither
        scalar nor one per coordinate for n coordinates."""


class TrueState(AbstractEstimator):
    """The controller sees the measured q and the true q̇ (gdsmc's default loop)."""

    def estimate(self, state, y, qd):
        return Estimate(y, qd)


class ModelAcceleration(eqx.Module):
    """The model's acceleration under a held command F, q̈ = D(q)⁻¹(B(q) F - bias(q, q̇)),
    as model-based observers predict it (`accel` of `AbstractEstimator`).

    **Arguments:** `model`: a `Plant` (the controller's model); `F`: (m,) the command.
    """

    model: Plant
    F: Float[Array, " m"]

    def __call__(self, q, qd) -> Float[Array, " n"]:
        return forward_dynamics(self.model, q, qd, matvec(self.model.input_matrix(q), self.F))

    def mass_matrix(self, q) -> Float[Array, "n n"]:
        """D(q), the model's mass matrix."""
        return self.model.mass_matrix(q)


def _per(x, y):
    return jnp.broadcast_to(x, y.shape)


class DirtyDerivative(AbstractEstimator):
    """q̂̇ = s/(τs + 1) y, the filtered ("dirty") derivative of the measurement: a
    first-order low-pass of bandwidth 1/τ on the derivative, gain ω/√(1 + (ωτ)²) at ω.
    Realised with one state x (the low-passed y): ẋ = (y - x)/τ, q̂̇ = (y - x)/τ, x(0) = y0
    (zero initial velocity). Continuous (an analog filter in a sampled loop).

    **Arguments:** `tau` τ > 0 (s), scalar or one per coordinate.
    """

    tau: Float[Array, "*n"] = eqx.field(converter=as_float_array)

    def __check_init__(self):
        check_values("DirtyDerivative", "tau", self.tau, positive=True)

    def init_state(self, y0):
        return y0

    def derivative(self, state, y, accel):
        return (y - state) / _per(self.tau, y)

    def estimate(self, state, y, qd):
        return Estimate(y, (y - state) / _per(self.tau, y))

    def check(self, n):
        check_coordinates(self, n)


def _signed_sqrt(e):
    """|e|^(1/2) sgn(e), with derivative 0 at e = 0 (where the true one is infinite, and
    the differentiator's first sample sits: z0 = y0)."""
    a = jnp.abs(e)
    safe = jnp.where(a > 0, a, 1.0)
    return jnp.where(a > 0, jnp.sign(e) * jnp.sqrt(safe), 0.0)


class LevantDifferentiator(AbstractEstimator):
    """Levant's robust exact differentiator, first order (Levant 1998), discrete.

    For a signal f with |f̈| ≤ L, the continuous differentiator

        ż0 = -λ1 L^(1/2) |z0 - f|^(1/2) sgn(z0 - f) + z1,   ż1 = -λ0 L sgn(z0 - f)

    reaches z0 = f, z1 = ḟ in finite time. The gains are Levant's standard first-order
    ones, λ1 = 1.5, λ0 = 1.1 (Levant 1998; Levant 2003), valid for every L ≥ sup |f̈|. Here
    it runs at the sample time T in its explicit-Euler form, the one Levant's analysis of
    sampled differentiation uses: at each sample t_k, with y_k the measurement,

        z0 ← z0 + T (-λ1 L^(1/2) |z0 - y_k|^(1/2) sgn(z0 - y_k) + z1),
        z1 ← z1 - T λ0 L sgn(z0 - y_k)      (both with the z0 before the update),

    from z0 = y0, z1 = 0. After convergence |z1 - ḟ| = O(L T) without noise and
    O(√(L ε)) with measurement noise bounded by ε (Levant 1998, 2003). The estimate at t_k
    is q̂ = y_k (not z0: the controller uses the measurement itself, as with the other
    estimators) and q̂̇ = z1 after the update with y_k (an Euler step ahead: it differs
    from the z1 before the update by at most λ0 L T, within the O(L T) accuracy). At
    z0 = y (the first sample) the derivative of |z0 - y|^(1/2) is taken as 0.

    **Arguments:** `L` > 0, the bound on |f̈| (m/s² or rad/s²), scalar or one per
    coordinate.
    """

    L: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    discrete: ClassVar[bool] = True
    lambda0: ClassVar[float] = 1.1
    lambda1: ClassVar[float] = 1.5

    def __check_init__(self):
        check_values("LevantDifferentiator", "L", self.L, positive=True)

    def init_state(self, y0):
        return (y0, jnp.zeros_like(y0))

    def update(self, state, y, accel, T):
        z0, z1 = state
        L = _per(self.L, y)
        e = z0 - y
        z0_next = z0 + T * (-self.lambda1 * jnp.sqrt(L) * _signed_sqrt(e) + z1)
        z1_next = z1 - T * self.lambda0 * L * jnp.sign(e)
        return (z0_next, z1_next)

    def estimate(self, state, y, qd):
        return Estimate(y, state[1])

    def check(self, n):
        check_coordinates(self, n)


class HighGainObserver(AbstractEstimator):
    """A high-gain observer on the model (Esfandiari and Khalil 1992; Khalil and Praly
    2014), continuous:

        x̂1' = x̂2 + (α1/ε)(y - x̂1),   x̂2' = accel(x̂1, x̂2) + (α2/ε²)(y - x̂1),

    with α1 = 2, α2 = 1: s² + α1 s + α2 = (s + 1)², so the estimation error's poles are
    both at -1/ε (critically damped, Khalil's usual choice). With a model error δ in
    the acceleration the velocity error settles at O(ε δ) (2 ε δ for a constant δ), while
    measurement noise is amplified as 1/ε: ε trades one against the other. Starting from
    x̂1 = y0 (x̂2 = 0) avoids the peaking an initial position error would cause.
    Estimate: q̂ = y, q̂̇ = x̂2.

    **Arguments:** `eps` ε > 0 (s), scalar or one per coordinate.
    """

    eps: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    alpha1: ClassVar[float] = 2.0
    alpha2: ClassVar[float] = 1.0

    def __check_init__(self):
        check_values("HighGainObserver", "eps", self.eps, positive=True)

    def init_state(self, y0):
        return (y0, jnp.zeros_like(y0))

    def derivative(self, state, y, accel):
        x1, x2 = state
        eps = _per(self.eps, y)
        e = y - x1
        return (x2 + self.alpha1 / eps * e, accel(x1, x2) + self.alpha2 / eps**2 * e)

    def estimate(self, state, y, qd):
        return Estimate(y, state[1])

    def check(self, n):
        check_coordinates(self, n)


class ExtendedStateObserver(AbstractEstimator):
    """An extended-state observer (Han 2009) in Gao's bandwidth parametrisation (Gao
    2003), continuous: the disturbance is a third state, estimated with the velocity.

    On the model D(q) q̈ + bias = B F + d, with d̂ in generalized forces:

        x̂1' = x̂2 + 3ω e,   x̂2' = accel(x̂1, x̂2) + D(x̂1)⁻¹ d̂ + 3ω² e,   d̂' = ω³ D(x̂1) e,

    e = y - x̂1, D = `accel.mass_matrix`. For a constant D this is Gao's observer on the
    acceleration disturbance x̂3 = D⁻¹ d̂ with gains 3ω, 3ω², ω³, all three error poles
    at -ω ((s + ω)³); keeping d̂ in generalized forces (d̂ = D x̂3) makes a constant
    generalized-force disturbance (an unknown load) an exact equilibrium of the observer
    however D(q) varies along the motion. Starts from x̂1 = y0, x̂2 = 0, d̂ = 0.
    Estimate: q̂ = y, q̂̇ = x̂2, d̂ (the loop subtracts it from the controller's force).

    **Arguments:** `omega` ω > 0 (rad/s), the observer bandwidth, scalar or one per
    coordinate.
    """

    omega: Float[Array, "*n"] = eqx.field(converter=as_float_array)

    def __check_init__(self):
        check_values("ExtendedStateObserver", "omega", self.omega, positive=True)

    def init_state(self, y0):
        return (y0, jnp.zeros_like(y0), jnp.zeros_like(y0))

    def derivative(self, state, y, accel):
        x1, x2, d = state
        w = _per(self.omega, y)
        e = y - x1
        D = accel.mass_matrix(x1)
        x2_rate = accel(x1, x2) + spd_solve(D, d) + 3 * w**2 * e
        return (x2 + 3 * w * e, x2_rate, matvec(D, w**3 * e))

    def estimate(self, state, y, qd):
        return Estimate(y, state[1], state[2])

    def check(self, n):
        check_coordinates(self, n)
