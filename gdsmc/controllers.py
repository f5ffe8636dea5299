"""Controllers: the paper's sliding mode controller and two baselines (PAPER.md §2).

Every controller is an `eqx.Module` called as

    ctrl(model, q, qd, q_d, qd_d, qdd_d, z=None) -> F

on any `Plant`-like `model` (`mass_matrix`, `bias`, `input_matrix`) with n coordinates:
`q`, `qd` the (measured) state, `q_d`, `qd_d`, `qdd_d` the reference and its derivatives,
`z = ∫ (q - q_d) dt` the integrated error (the closed loop carries it for every
controller). It returns the actuator inputs F = B(q)⁻¹ u for the generalized force u of
`generalized_force`. Gains are pytree leaves, so `jax.grad` reaches them.
"""

from __future__ import annotations

import abc
from typing import Literal

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .dynamics import solve_input
from .linalg import matvec
from .params import as_float_array, check_values

SURFACES = ("pd", "pid")
SWITCHINGS = ("tanh", "sat", "sign")


def _check_choice(owner: str, name: str, value: str, allowed: tuple[str, ...]):
    if value not in allowed:
        raise ValueError(f"{owner}.{name} must be one of {allowed}, got {value!r}")


class AbstractController(eqx.Module):
    """A control law u(q, q̇, reference, z) in generalized forces, mapped to actuators."""

    @abc.abstractmethod
    def generalized_force(self, model, q, qd, q_d, qd_d, qdd_d, z=None) -> Float[Array, " n"]:
        """u, the generalized force the law asks for."""

    @abc.abstractmethod
    def sliding_surface(self, q, qd, q_d, qd_d, z=None) -> Float[Array, " n"]:
        """The error combination the law drives to zero (for SMC, the paper's S)."""

    def __call__(self, model, q, qd, q_d, qd_d, qdd_d, z=None) -> Float[Array, " m"]:
        """Actuator inputs F = B(q)⁻¹ u (B = `model.input_matrix`, square and invertible)."""
        u = self.generalized_force(model, q, qd, q_d, qd_d, qdd_d, z)
        return solve_input(model, q, u)


def _z(z, e):
    return jnp.zeros_like(e) if z is None else z


class SlidingModeController(AbstractController):
    """The paper's sliding mode controller (eq 28, 35-40).

    Surface, with e = q - q_d:
    - `"pd"`:  S = ė + λe (eq 28);
    - `"pid"`: S = ė + λe + (λ/2)² z, ż = e (eq 35).

    Law (eq 37-40), in generalized forces, with the controller's model D̂, biaŝ:

        u = D̂(q) (q̈_d - λė [- (λ/2)² e for "pid"]) + biaŝ(q, q̇) - K switch(S/φ)

    so that, on a perfect model, Ṡ = -D⁻¹ K switch(S/φ).

    **Arguments:**
    - `lam`: λ > 0, the surface slope (1/s); scalar or one per coordinate.
    - `K`: K ≥ 0, the switching gain (N or N m); scalar or one per coordinate.
    - `phi`: φ > 0, the boundary-layer width of the switching function; scalar or per
      coordinate.
    - `surface`: `"pd"` or `"pid"`.
    - `switching`: `"tanh"` (tanh(S/φ), smooth: what gradients need), `"sat"`
      (clip(S/φ, -1, 1)) or `"sign"` (sgn(S), the discontinuous law; use it with
      `FixedStep` to see chattering).
    """

    lam: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    K: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    phi: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    surface: Literal["pd", "pid"] = eqx.field(static=True, default="pd")
    switching: Literal["tanh", "sat", "sign"] = eqx.field(static=True, default="tanh")

    def __check_init__(self):
        _check_choice("SlidingModeController", "surface", self.surface, SURFACES)
        _check_choice("SlidingModeController", "switching", self.switching, SWITCHINGS)
        check_values("SlidingModeController", "lam", self.lam, positive=True)
        check_values("SlidingModeController", "K", self.K, nonneg=True)
        check_values("SlidingModeController", "phi", self.phi, positive=True)

    def switch(self, S: Float[Array, " n"]) -> Float[Array, " n"]:
        """The switching function of S/φ."""
        x = S / jnp.broadcast_to(self.phi, S.shape)
        if self.switching == "tanh":
            return jnp.tanh(x)
        if self.switching == "sat":
            return jnp.clip(x, -1.0, 1.0)
        return jnp.sign(x)

    def sliding_surface(self, q, qd, q_d, qd_d, z=None):
        """S (eq 28 or 35)."""
        e, ed = q - q_d, qd - qd_d
        lam = jnp.broadcast_to(self.lam, e.shape)
        S = ed + lam * e
        if self.surface == "pid":
            S = S + (lam / 2) ** 2 * _z(z, e)
        return S

    def generalized_force(self, model, q, qd, q_d, qd_d, qdd_d, z=None):
        """u, eq 37-40."""
        e, ed = q - q_d, qd - qd_d
        lam = jnp.broadcast_to(self.lam, e.shape)
        a = qdd_d - lam * ed
        if self.surface == "pid":
            a = a - (lam / 2) ** 2 * e
        S = self.sliding_surface(q, qd, q_d, qd_d, z)
        K = jnp.broadcast_to(self.K, e.shape)
        return matvec(model.mass_matrix(q), a) + model.bias(q, qd) - K * self.switch(S)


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

    def sliding_surface(self, q, qd, q_d, qd_d, z=None):
        """ė + (k_p/k_d) e: the first-order filter of the error the PD law contracts."""
        e = q - q_d
        return qd - qd_d + jnp.broadcast_to(self.kp / self.kd, e.shape) * e

    def generalized_force(self, model, q, qd, q_d, qd_d, qdd_d, z=None):
        e, ed = q - q_d, qd - qd_d
        a = qdd_d - jnp.broadcast_to(self.kd, e.shape) * ed - jnp.broadcast_to(self.kp, e.shape) * e
        return matvec(model.mass_matrix(q), a) + model.bias(q, qd)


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

    def sliding_surface(self, q, qd, q_d, qd_d, z=None):
        """ė + (k_p e + k_i z)/k_d: the error combination the PID law drives to zero."""
        e = q - q_d
        kd = jnp.broadcast_to(self.kd, e.shape)
        return qd - qd_d + (self.kp * e + self.ki * _z(z, e)) / kd

    def generalized_force(self, model, q, qd, q_d, qd_d, qdd_d, z=None):
        e = q - q_d
        return -(self.kp * e + self.ki * _z(z, e) + self.kd * (qd - qd_d))
