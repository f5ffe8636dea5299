"""Controllers: the sliding mode controller family and two baselines (PAPER.md §2).

Every controller is an `eqx.Module` called as

    ctrl(model, q, qd, q_d, qd_d, qdd_d, z=None, state=()) -> F

on any `Plant`-like `model` (`mass_matrix`, `bias`, `input_matrix`) with n coordinates:
`q`, `qd` the (measured) state, `q_d`, `qd_d`, `qdd_d` the reference and its derivatives,
`z = ∫ (q - q_d) dt` the integrated error (the closed loop carries it for every
controller), `state` the controller's own state (`init_state(n)` at t = 0, rate
`state_derivative`; the closed loop integrates it with the plant; the sampled loop,
`simulate(..., sample_time=T)`, updates it once per sample by `discrete_update`, forward
Euler unless the law defines its own). It returns the
actuator inputs F = B(q)⁻¹ u for the generalized force u of `generalized_force`. Gains
are pytree leaves, so `jax.grad` reaches them.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PyTree

from .dynamics import mass_matrix_and_bias, solve_input
from .linalg import matvec
from .params import as_float_array, check_values
from .reaching import (
    SWITCHINGS,
    AbstractReaching,
    AbstractSampledReaching,
    ConstantRate,
    check_choice,
)
from .surfaces import AbstractSurface, LinearSurface, PIDSurface, check_coordinates

# The paper's surfaces by their old names (`SlidingModeController(surface="pd" | "pid")`).
SURFACES = {"pd": LinearSurface, "pid": PIDSurface}


class AbstractController(eqx.Module):
    """A control law u(q, q̇, reference, z, state) in generalized forces, mapped to actuators.

    A stateless law implements `generalized_force` and `sliding_surface`; one with memory
    also `init_state` and `state_derivative`, and may define its own `discrete_update`
    (the sampled loop's once-per-sample update; forward Euler by default).
    """

    @abc.abstractmethod
    def generalized_force(
        self, model, q, qd, q_d, qd_d, qdd_d, z=None, state=()
    ) -> Float[Array, " n"]:
        """u, the generalized force the law asks for."""

    @abc.abstractmethod
    def sliding_surface(self, q, qd, q_d, qd_d, z=None) -> Float[Array, " n"]:
        """The error combination the law drives to zero (for SMC, the paper's S)."""

    def init_state(self, n: int) -> PyTree[Float[Array, " n"]]:
        """The controller's state at t = 0 for n coordinates (none by default). Raises
        `ValueError` if a gain is neither scalar nor one per coordinate."""
        return ()

    def state_derivative(self, q, qd, q_d, qd_d, z, state) -> PyTree[Float[Array, " n"]]:
        """d state/dt at the measured state and reference."""
        return ()

    def discrete_update(
        self, q, qd, q_d, qd_d, z, state, sample_time: float
    ) -> PyTree[Float[Array, " n"]]:
        """The state at the next sample, t_k + T, from the state at t_k and the values the
        controller measured then (the sampled loop calls it once per sample, after the
        law). By default forward Euler, x_{k+1} = x_k + T ẋ(t_k), what a digital
        controller does; override it for a law with its own discrete update (an exact
        one over the held sample, say)."""
        rate = self.state_derivative(q, qd, q_d, qd_d, z, state)
        return jax.tree.map(lambda x, dx: x + sample_time * dx, state, rate)

    def __call__(self, model, q, qd, q_d, qd_d, qdd_d, z=None, state=()) -> Float[Array, " m"]:
        """Actuator inputs F = B(q)⁻¹ u (B = `model.input_matrix`, square and invertible:
        `simulate` refuses an under-actuated plant before it traces anything)."""
        u = self.generalized_force(model, q, qd, q_d, qd_d, qdd_d, z, state)
        return solve_input(model, q, u)


def _z(z, e):
    return jnp.zeros_like(e) if z is None else z


def _check_state(owner: str, state, n: int):
    for path, leaf in jax.tree_util.tree_leaves_with_path(state):
        if np.shape(leaf) != (n,):
            raise ValueError(
                f"{owner}.init_state({n}): every state leaf must have shape ({n},), got "
                f"shape {np.shape(leaf)} at {jax.tree_util.keystr(path) or 'the root'}"
            )


class SlidingModeController(AbstractController):
    """A sliding mode controller: a sliding surface and a reaching law.

    Per coordinate, e = q - q_d. The `surface` gives S(e, ė, z) and the acceleration a that
    keeps Ṡ = 0, the `reaching` law a generalized force r(S, state); with the controller's
    model D̂, biaŝ:

        u = D̂(q) a + biaŝ(q, q̇) + r,       F = B(q)⁻¹ u

    so that, on a perfect model, Ṡ = (∂S/∂ė) D⁻¹ r. With `equivalent_control=False`,
    u = r alone (the model-free SMC many papers and toolboxes use; a discrete-time law such
    as `ImplicitRate` still reads D̂(q)). A discrete-time law (`AbstractSampledReaching`)
    gives r = `sampled_force(S, state, D̂(q))` in the sampled loop.

    Two ways to build one:

    - `SlidingModeController(surface=gdsmc.FastTerminalSurface(...),
      reaching=gdsmc.SuperTwisting(...))`: any `AbstractSurface` with any
      `AbstractReaching` (yours too);
    - the paper's law (eq 28, 35-40), `SlidingModeController(lam, K, phi, surface="pd",
      switching="tanh")`: `LinearSurface(lam)` (`"pd"`: S = ė + λe, eq 28) or
      `PIDSurface(lam)` (`"pid"`: S = ė + λe + (λ/2)² z, eq 35) with
      `ConstantRate(K, phi, switching)` (r = -K sw(S/φ)).

    **Arguments (the paper's form):**

    - `lam`: λ > 0, the surface slope (1/s); scalar or one per coordinate.
    - `K`: K ≥ 0, the switching gain (N or N m); scalar or one per coordinate.
    - `phi`: φ > 0, the boundary-layer width of the switching function; scalar or per
      coordinate; not needed (None) with `switching="sign"`.
    - `surface`: `"pd"` or `"pid"`.
    - `switching`: `"tanh"` (tanh(S/φ), smooth: what gradients need), `"sat"`
      (clip(S/φ, -1, 1)) or `"sign"` (sgn(S), the discontinuous law; use it with
      `FixedStep` to see chattering).

    **Arguments (both forms):** `equivalent_control`: True (default) for
    u = D̂ a + biaŝ + r, False for u = r.

    `lam`, `K`, `phi` and `switching` read through to `surface.lam`, `reaching.K`,
    `reaching.phi` and `reaching.switching` (the very leaves, so `eqx.tree_at` and `tune`
    find them); tune any other parameter by its dotted path (`"reaching.k1"`).
    """

    surface: AbstractSurface
    reaching: AbstractReaching
    equivalent_control: bool = eqx.field(static=True)

    def __init__(
        self,
        lam=None,
        K=None,
        phi=None,
        surface="pd",
        switching=None,
        *,
        reaching=None,
        equivalent_control: bool = True,
    ):
        if not isinstance(equivalent_control, bool):
            raise ValueError(
                "SlidingModeController.equivalent_control must be True or False, got "
                f"{equivalent_control!r}"
            )
        self.equivalent_control = equivalent_control
        if isinstance(surface, AbstractSurface) or reaching is not None:
            given = {"lam": lam, "K": K, "phi": phi, "switching": switching}
            mixed = [k for k, v in given.items() if v is not None]
            if mixed:
                raise ValueError(
                    f"SlidingModeController: with surface and reaching modules, {mixed} "
                    "belong to those modules, not to the controller"
                )
            if not isinstance(surface, AbstractSurface):
                raise ValueError(
                    f"SlidingModeController.surface must be an AbstractSurface, got {surface!r}"
                )
            if not isinstance(reaching, AbstractReaching):
                raise ValueError(
                    f"SlidingModeController.reaching must be an AbstractReaching, got {reaching!r}"
                )
            self.surface, self.reaching = surface, reaching
            return
        # The paper's form, checked under the controller's own name.
        switching = "tanh" if switching is None else switching
        check_choice("SlidingModeController", "surface", surface, tuple(SURFACES))
        check_choice("SlidingModeController", "switching", switching, SWITCHINGS)
        for name, value, sign in (
            ("lam", lam, "positive"),
            ("K", K, "nonneg"),
            ("phi", phi, "positive"),
        ):
            if value is None and name == "phi" and switching == "sign":
                continue  # sgn(S) has no boundary layer
            if value is None:
                why = "; only switching='sign' needs no phi" if name == "phi" else ""
                raise ValueError(f"SlidingModeController.{name} is required (got None{why})")
            check_values("SlidingModeController", name, as_float_array(value), **{sign: True})
        self.surface = SURFACES[surface](lam)
        self.reaching = ConstantRate(K, phi, switching)

    @property
    def lam(self):
        return self.surface.lam

    @property
    def K(self):
        return self.reaching.K

    @property
    def phi(self):
        return self.reaching.phi

    @property
    def switching(self) -> str:
        return self.reaching.switching

    def sliding_surface(self, q, qd, q_d, qd_d, z=None):
        """S."""
        e = q - q_d
        return self.surface.value(e, qd - qd_d, _z(z, e))

    def generalized_force(self, model, q, qd, q_d, qd_d, qdd_d, z=None, state=()):
        """u = D̂(q) a + biaŝ(q, q̇) + r (u = r without the equivalent control)."""
        S = self.sliding_surface(q, qd, q_d, qd_d, z)
        D, bias = mass_matrix_and_bias(model, q, qd)  # unused parts are compiled away
        if isinstance(self.reaching, AbstractSampledReaching):
            r = self.reaching.sampled_force(S, state, D)
        else:
            r = self.reaching.force(S, state)
        if not self.equivalent_control:
            return r
        e, ed = q - q_d, qd - qd_d
        a = self.surface.acceleration(e, ed, _z(z, e), qdd_d)
        return matvec(D, a) + bias + r

    def init_state(self, n):
        check_coordinates(self.surface, n)
        check_coordinates(self.reaching, n)
        state = self.reaching.init_state(n)
        _check_state(type(self.reaching).__name__, state, n)
        return state

    def state_derivative(self, q, qd, q_d, qd_d, z, state):
        return self.reaching.state_derivative(self.sliding_surface(q, qd, q_d, qd_d, z), state)

    def discrete_update(self, q, qd, q_d, qd_d, z, state, sample_time):
        """The reaching law's `discrete_update` at the surface value S_k."""
        S = self.sliding_surface(q, qd, q_d, qd_d, z)
        return self.reaching.discrete_update(S, state, sample_time)


class ComputedTorqueController(AbstractController):
    """Model-based PD (computed torque): u = D̂(q)(q̈_d - k_d ė - k_p e) + biaŝ(q, q̇).

    The "trial-and-error linear" family the paper argues against: exact on a perfect
    model, with no robustness term for an uncertain one.

    **Arguments:** `kp` (1/s²) and `kd` (1/s), ≥ 0, scalars or per coordinate.
    """

    kp: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    kd: Float[Array, "*n"] = eqx.field(converter=as_float_array)

    def __check_init__(self):
        check_values("ComputedTorqueController", "kp", self.kp, nonneg=True)
        check_values("ComputedTorqueController", "kd", self.kd, positive=True)

    def init_state(self, n):
        check_coordinates(self, n)
        return ()

    def sliding_surface(self, q, qd, q_d, qd_d, z=None):
        """ė + (k_p/k_d) e: the first-order filter of the error the PD law contracts."""
        e = q - q_d
        return qd - qd_d + jnp.broadcast_to(self.kp / self.kd, e.shape) * e

    def generalized_force(self, model, q, qd, q_d, qd_d, qdd_d, z=None, state=()):
        e, ed = q - q_d, qd - qd_d
        a = qdd_d - jnp.broadcast_to(self.kd, e.shape) * ed - jnp.broadcast_to(self.kp, e.shape) * e
        D, bias = mass_matrix_and_bias(model, q, qd)
        return matvec(D, a) + bias


class LinearPID(AbstractController):
    """Model-free PID in generalized forces: u = -(k_p e + k_i z + k_d ė).

    Uses no dynamics model; only the input map B(q) (kinematics) turns u into actuator
    forces.

    **Arguments:** `kp` (N/m or N m/rad), `ki`, `kd`, ≥ 0, scalars or per coordinate
    (`kd` > 0).
    """

    kp: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    ki: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    kd: Float[Array, "*n"] = eqx.field(converter=as_float_array)

    def __check_init__(self):
        check_values("LinearPID", "kp", self.kp, nonneg=True)
        check_values("LinearPID", "ki", self.ki, nonneg=True)
        check_values("LinearPID", "kd", self.kd, positive=True)

    def init_state(self, n):
        check_coordinates(self, n)
        return ()

    def sliding_surface(self, q, qd, q_d, qd_d, z=None):
        """ė + (k_p e + k_i z)/k_d: the error combination the PID law drives to zero."""
        e = q - q_d
        kd = jnp.broadcast_to(self.kd, e.shape)
        return qd - qd_d + (self.kp * e + self.ki * _z(z, e)) / kd

    def generalized_force(self, model, q, qd, q_d, qd_d, qdd_d, z=None, state=()):
        e = q - q_d
        return -(self.kp * e + self.ki * _z(z, e) + self.kd * (qd - qd_d))
