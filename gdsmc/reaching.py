"""Reaching laws: the generalized force r(S, state) that drives the sliding surface to zero.

`SlidingModeController` applies u = D̂(q) a + biaŝ(q, q̇) + r (see `gdsmc.surfaces`), so on
a perfect model Ṡ = (∂S/∂ė) D⁻¹ r. sw(S/φ) is the law's switching function:

- `"tanh"`: tanh(S/φ), smooth: what gradients need;
- `"sat"`: clip(S/φ, -1, 1), linear inside the boundary layer |S| < φ;
- `"sign"`: sign(S), the discontinuous law (use it with `FixedStep` to see chattering).

A law with memory (super-twisting's v, the adaptive gain K̂) declares it: `init_state(n)`
gives its value at t = 0, `state_derivative(S, state)` its rate; the closed loop integrates
it with the plant (`Trajectory.controller_state`). Under `FixedStep` the rate, like the
control, is sampled at each step's start and held (a digital controller's forward-Euler
update).
"""

from __future__ import annotations

import abc
from typing import ClassVar, Literal

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, PyTree

from .params import as_float_array
from .surfaces import AbstractParametrised

SWITCHINGS = ("tanh", "sat", "sign")


def check_choice(owner: str, name: str, value: str, allowed: tuple[str, ...]):
    """Raise `ValueError` naming `owner.name` if `value` is not one of `allowed`."""
    if value not in allowed:
        raise ValueError(f"{owner}.{name} must be one of {allowed}, got {value!r}")


def switch(S, phi, switching: str):
    """sw(S/φ): the switching function `switching` of S/φ (φ broadcast to S)."""
    x = S / jnp.broadcast_to(phi, S.shape)
    if switching == "tanh":
        return jnp.tanh(x)
    if switching == "sat":
        return jnp.clip(x, -1.0, 1.0)
    return jnp.sign(x)


def smooth_abs_power(S, power, eps):
    """(S² + ε²)^power: |S|^(2 power) smoothed at S = 0."""
    return (S**2 + eps**2) ** power


class AbstractReaching(AbstractParametrised):
    """A reaching law r(S, state), per coordinate.

    Implement `force`; a law with memory also overrides `init_state` and
    `state_derivative` (a pytree of (n,) arrays). `sw` needs the fields `phi` and
    `switching`, which every built-in law has (a `switching` field is checked at
    construction).
    """

    # Every built-in law has the fields `phi` and `switching` (not declared here as
    # abstract variables: a dataclass keeps an inherited field's position, which would put
    # the defaulted `switching` before the gains).

    def __check_init__(self):
        switching = getattr(self, "switching", None)  # a law of your own may have none
        if switching is not None:
            check_choice(type(self).__name__, "switching", switching, SWITCHINGS)

    def sw(self, S) -> Float[Array, " n"]:
        """sw(S/φ)."""
        return switch(S, self.phi, self.switching)

    @abc.abstractmethod
    def force(self, S, state) -> Float[Array, " n"]:
        """r, the generalized force (N or N m) at the surface value S."""

    def init_state(self, n: int) -> PyTree[Float[Array, " n"]]:
        """The law's state at t = 0 for n coordinates (none by default)."""
        return ()

    def state_derivative(self, S, state) -> PyTree[Float[Array, " n"]]:
        """d state/dt at the surface value S."""
        return ()


class ConstantRate(AbstractReaching):
    """r = -K sw(S/φ): the paper's law (eq 37-40).

    **Arguments:** `K` ≥ 0 (N or N m), `phi` φ > 0, scalars or per coordinate; `switching`.
    """

    K: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    phi: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    switching: Literal["tanh", "sat", "sign"] = eqx.field(static=True, default="tanh")
    positive: ClassVar = ("phi",)
    nonneg: ClassVar = ("K",)

    def force(self, S, state):
        return -(jnp.broadcast_to(self.K, S.shape) * self.sw(S))


class ExponentialRate(AbstractReaching):
    """r = -K sw(S/φ) - k S: the linear term speeds the approach far from the surface.

    With `"sat"` inside the boundary layer on a unit mass S decays as exp(-(K/φ + k) t).

    **Arguments:** `K` ≥ 0, `k` ≥ 0 (N s/m or N m s/rad), `phi` > 0; `switching`.
    """

    K: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    k: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    phi: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    switching: Literal["tanh", "sat", "sign"] = eqx.field(static=True, default="tanh")
    positive: ClassVar = ("phi",)
    nonneg: ClassVar = ("K", "k")

    def force(self, S, state):
        return -self.K * self.sw(S) - self.k * S


class PowerRate(AbstractReaching):
    """r = -K (S² + ε²)^(α/2) sw(S/φ), 0 < α < 1: a gain that falls with |S|^α, fast far
    from the surface and gentle on it (less chattering than a constant rate).

    **Arguments:** `K` ≥ 0, `alpha` α in (0, 1), `phi` > 0, `eps` ε ≥ 0 (units of S);
    `switching`.
    """

    K: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    alpha: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    phi: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    switching: Literal["tanh", "sat", "sign"] = eqx.field(static=True, default="tanh")
    eps: Float[Array, "*n"] = eqx.field(converter=as_float_array, default=1e-3)
    positive: ClassVar = ("phi",)
    nonneg: ClassVar = ("K", "eps")
    intervals: ClassVar = {"alpha": (0.0, 1.0)}

    def force(self, S, state):
        return -self.K * smooth_abs_power(S, self.alpha / 2, self.eps) * self.sw(S)


class SuperTwisting(AbstractReaching):
    """Super-twisting (Levant's second-order sliding mode):

        r = -k1 (S² + ε²)^(1/4) sw(S/φ) + v,   v̇ = -k2 sw(S/φ),   v(0) = 0.

    The integral term v takes over the matched disturbance, so the discontinuity sits
    behind an integrator: with `"sign"`, sampled at dt, S reaches and stays in a band of
    O(dt) (a continuous control, far less chattering than a constant rate).

    **Arguments:** `k1`, `k2` ≥ 0, `phi` > 0, `eps` ε ≥ 0 (units of S); `switching`.
    State: v, (n,).
    """

    k1: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    k2: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    phi: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    switching: Literal["tanh", "sat", "sign"] = eqx.field(static=True, default="tanh")
    eps: Float[Array, "*n"] = eqx.field(converter=as_float_array, default=0.0)
    positive: ClassVar = ("phi",)
    nonneg: ClassVar = ("k1", "k2", "eps")

    def force(self, S, state):
        return -self.k1 * smooth_abs_power(S, 0.25, self.eps) * self.sw(S) + state

    def init_state(self, n):
        return jnp.zeros(n, jnp.result_type(self.k1))

    def state_derivative(self, S, state):
        return -jnp.broadcast_to(self.k2, S.shape) * self.sw(S)


class AdaptiveRate(AbstractReaching):
    """r = -K̂ sw(S/φ), K̂̇ = rate |S| - leak (K̂ - K0), K̂(0) = K0.

    The gain grows while the surface is away from zero and, with `leak` > 0, relaxes
    back towards K0 (σ-modification: K̂ stays bounded under noise that never lets S
    settle).

    **Arguments:** `K0` ≥ 0 (N or N m), `rate` ≥ 0 (N per unit of S per s), `leak` ≥ 0 (1/s),
    `phi` > 0; `switching`. State: K̂, (n,).
    """

    K0: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    rate: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    leak: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    phi: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    switching: Literal["tanh", "sat", "sign"] = eqx.field(static=True, default="tanh")
    positive: ClassVar = ("phi",)
    nonneg: ClassVar = ("K0", "rate", "leak")

    def force(self, S, state):
        return -state * self.sw(S)

    def init_state(self, n):
        return jnp.broadcast_to(self.K0, (n,))

    def state_derivative(self, S, state):
        return self.rate * jnp.abs(S) - self.leak * (state - self.K0)
