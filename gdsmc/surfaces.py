"""Sliding surfaces: the error combination S(e, ė, z) a sliding mode controller drives to zero.

Per coordinate, with e = q - q_d, ė = q̇ - q̇_d and z = ∫ e dt (the closed loop integrates z
for every controller: it is the PID surface's state). A surface gives S and the
acceleration `a` that keeps Ṡ = 0; `SlidingModeController` applies

    u = D̂(q) a + biaŝ(q, q̇) + r(S),

so that on a perfect model Ṡ = (∂S/∂ė) D⁻¹ r (PAPER.md §2, eq 37-40, for the linear and PID
surfaces).

sig(x; γ, ε) = x (x² + ε²)^((γ-1)/2) is the smooth signed power of the terminal surfaces:
ε = 0 gives |x|^γ sign x; ε > 0 keeps it and every derivative finite at x = 0, so the
closed loop stays smooth and its gradients never go NaN.

Every parameter is a pytree leaf, scalar or one per coordinate. A class declares which
of its array fields must be positive, non-negative or inside an open interval (class
variables `positive`, `nonneg`, `intervals`); the checks run at construction, naming the
class, the field and the value. `intervals` is also what tuning reads to keep a bounded
parameter inside its interval.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .params import as_float_array, check_values, is_traced

# The default smoothing ε of the signed powers (in the units of their argument: m or rad
# for e, m/s or rad/s for ė): a thousandth of the default step test's 2 cm / 0.2 rad, so
# the surface is the ideal power law except within a millimetre (milliradian) of zero.
DEFAULT_EPS = 1e-3


def sig(x, gamma, eps):
    """The smooth signed power sig(x; γ, ε) = x (x² + ε²)^((γ-1)/2) (0 at x = ε = 0)."""
    r2 = x**2 + eps**2
    safe = jnp.where(r2 > 0, r2, 1.0)  # ε = 0, x = 0: 0, with a NaN-free gradient
    return jnp.where(r2 > 0, x * safe ** ((gamma - 1) / 2), 0.0)


def sig_prime(x, gamma, eps):
    """d sig(x; γ, ε)/dx = (x² + ε²)^((γ-3)/2) (γ x² + ε²)."""
    r2 = x**2 + eps**2
    safe = jnp.where(r2 > 0, r2, 1.0)
    return safe ** ((gamma - 3) / 2) * (gamma * x**2 + eps**2)


def array_fields(module) -> dict[str, Array]:
    """The module's floating array fields (its parameters), by name."""
    out = {}
    for f in dataclasses.fields(module):
        v = getattr(module, f.name)
        if isinstance(v, jax.Array | np.ndarray) and jnp.issubdtype(v.dtype, jnp.floating):
            out[f.name] = v
    return out


def check_parameters(module) -> None:
    """Raise `ValueError` naming class, field and value for a parameter that is non-finite,
    of the wrong sign or outside its declared open interval (skipped for tracers)."""
    owner = type(module).__name__
    for name, v in array_fields(module).items():
        check_values(owner, name, v, positive=name in module.positive, nonneg=name in module.nonneg)
        if name in module.intervals and not is_traced(v):
            lo, hi = module.intervals[name]
            if not np.all((np.asarray(v) > lo) & (np.asarray(v) < hi)):
                raise ValueError(
                    f"{owner}.{name} must be in the open interval ({lo:g}, {hi:g}), "
                    f"got {np.asarray(v).tolist()}"
                )


def check_coordinates(module, n: int) -> None:
    """Raise `ValueError` if a parameter of `module` is neither scalar nor one per coordinate
    (shape () or (n,)): the law would otherwise fail inside compilation."""
    for name, v in array_fields(module).items():
        if np.shape(v) not in ((), (n,)):
            value = "" if is_traced(v) else f": {np.asarray(v).tolist()}"
            raise ValueError(
                f"{type(module).__name__}.{name} must be a scalar or one value per coordinate "
                f"(shape ({n},)), got shape {np.shape(v)}{value}"
            )


class AbstractParametrised(eqx.Module):
    """What surfaces and reaching laws share: declared parameter constraints, checked at
    construction (`positive`, `nonneg`: field names; `intervals`: field -> open (lo, hi))."""

    positive: ClassVar[tuple[str, ...]] = ()
    nonneg: ClassVar[tuple[str, ...]] = ()
    intervals: ClassVar[dict[str, tuple[float, float]]] = {}

    def __check_init__(self):
        check_parameters(self)


class AbstractSurface(AbstractParametrised):
    """A sliding surface S(e, ė, z), per coordinate (S_i depends on coordinate i only).

    Implement `value`; `acceleration` defaults to the a that keeps Ṡ = 0, by automatic
    differentiation of `value`: a = q̈_d - (∂S/∂e ė + ∂S/∂z e) / (∂S/∂ė). Override it with
    the closed form where you have one (the built-in surfaces do).
    """

    @abc.abstractmethod
    def value(self, e, ed, z) -> Float[Array, " n"]:
        """S at the error e, its rate ė and its integral z."""

    def acceleration(self, e, ed, z, qdd_d) -> Float[Array, " n"]:
        """The acceleration q̈ that keeps Ṡ = 0 (the law's model-based part)."""
        zero = jnp.zeros_like(e)
        _, drift = jax.jvp(self.value, (e, ed, z), (ed, zero, e))
        _, gain = jax.jvp(self.value, (e, ed, z), (zero, jnp.ones_like(e), zero))
        return qdd_d - drift / gain


def _per(x, e):
    return jnp.broadcast_to(x, e.shape)


class LinearSurface(AbstractSurface):
    """S = ė + λe (PAPER.md eq 28); a = q̈_d - λė.

    **Arguments:** `lam`: λ > 0 (1/s), scalar or per coordinate.
    """

    lam: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    positive: ClassVar = ("lam",)

    def value(self, e, ed, z):
        return ed + _per(self.lam, e) * e

    def acceleration(self, e, ed, z, qdd_d):
        return qdd_d - _per(self.lam, e) * ed


class PIDSurface(AbstractSurface):
    """S = ė + λe + (λ/2)² z, ż = e (PAPER.md eq 35); a = q̈_d - λė - (λ/2)² e.

    Its state z = ∫ e dt, z(0) = 0, is the one the closed loop integrates for every
    controller (under `FixedStep`, held, as a digital PID does: z_{k+1} = z_k + dt e_k).

    **Arguments:** `lam`: λ > 0 (1/s), scalar or per coordinate.
    """

    lam: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    positive: ClassVar = ("lam",)

    def value(self, e, ed, z):
        lam = _per(self.lam, e)
        return ed + lam * e + (lam / 2) ** 2 * z

    def acceleration(self, e, ed, z, qdd_d):
        lam = _per(self.lam, e)
        return qdd_d - lam * ed - (lam / 2) ** 2 * e


class AbstractTerminalSurface(AbstractSurface):
    """What the terminal surfaces share, their parameter checks: the gain β > 0 and the
    smoothing ε ≥ 0 of their signed power sig(·; p, ε), whose exponent lies in an open
    interval (γ in (0, 1); `NonsingularTerminalSurface` declares its ρ in (1, 2))."""

    positive: ClassVar = ("beta",)
    nonneg: ClassVar = ("eps",)
    intervals: ClassVar = {"gamma": (0.0, 1.0)}


class TerminalSurface(AbstractTerminalSurface):
    """S = ė + β sig(e; γ, ε), 0 < γ < 1; a = q̈_d - β sig'(e) ė.

    On S = 0 (ε = 0) the error reaches zero in the finite time t* = |e0|^(1-γ) / (β(1-γ)).
    The surface is singular at e = 0 for ε = 0 (sig' = ∞): keep ε > 0, or use
    `NonsingularTerminalSurface`.

    **Arguments:** `beta`: β > 0; `gamma`: γ in (0, 1); `eps`: ε ≥ 0 (units of e).
    """

    beta: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    gamma: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    eps: Float[Array, "*n"] = eqx.field(converter=as_float_array, default=DEFAULT_EPS)

    def value(self, e, ed, z):
        return ed + self.beta * sig(e, self.gamma, self.eps)

    def acceleration(self, e, ed, z, qdd_d):
        return qdd_d - self.beta * sig_prime(e, self.gamma, self.eps) * ed


class FastTerminalSurface(AbstractTerminalSurface):
    """S = ė + λe + β sig(e; γ, ε), 0 < γ < 1; a = q̈_d - (λ + β sig'(e)) ė.

    The linear term dominates far from the target (fast approach), the power term near it
    (finite-time convergence).

    **Arguments:** `lam`: λ > 0 (1/s); `beta`: β > 0; `gamma`: γ in (0, 1); `eps`: ε ≥ 0.
    """

    lam: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    beta: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    gamma: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    eps: Float[Array, "*n"] = eqx.field(converter=as_float_array, default=DEFAULT_EPS)
    positive: ClassVar = ("lam", "beta")

    def value(self, e, ed, z):
        return ed + self.lam * e + self.beta * sig(e, self.gamma, self.eps)

    def acceleration(self, e, ed, z, qdd_d):
        return qdd_d - (self.lam + self.beta * sig_prime(e, self.gamma, self.eps)) * ed


class NonsingularTerminalSurface(AbstractTerminalSurface):
    """S = e + sig(ė; ρ, ε)/β, 1 < ρ < 2; a = q̈_d - β ė / sig'(ė; ρ, ε).

    Finite-time like `TerminalSurface`, but its a stays bounded at e = 0 (ė / sig'(ė) ~
    |ė|^(2-ρ) → 0), whatever ε.

    **Arguments:** `beta`: β > 0; `rho`: ρ in (1, 2); `eps`: ε ≥ 0 (units of ė).
    """

    beta: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    rho: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    eps: Float[Array, "*n"] = eqx.field(converter=as_float_array, default=DEFAULT_EPS)
    intervals: ClassVar = {"rho": (1.0, 2.0)}

    def value(self, e, ed, z):
        return e + sig(ed, self.rho, self.eps) / self.beta

    def acceleration(self, e, ed, z, qdd_d):
        # ė / sig'(ė) = ė (ė² + ε²)^((3-ρ)/2) / (ρ ė² + ε²), written so it is 0 (not 0/0)
        # at ė = ε = 0.
        r2 = ed**2 + self.eps**2
        den = self.rho * ed**2 + self.eps**2
        ok = den > 0
        ratio = ed * jnp.where(ok, r2, 1.0) ** ((3 - self.rho) / 2) / jnp.where(ok, den, 1.0)
        return qdd_d - self.beta * jnp.where(ok, ratio, 0.0)
