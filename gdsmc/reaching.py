"""Reaching laws: the generalized force r(S, state) that drives the sliding surface to zero.

`SlidingModeController` applies u = D̂(q) a + biaŝ(q, q̇) + r (see `gdsmc.surfaces`), so on
a perfect model Ṡ = (∂S/∂ė) D⁻¹ r. sw(S/φ) is the law's switching function:

- `"tanh"`: tanh(S/φ), smooth: what gradients need;
- `"sat"`: clip(S/φ, -1, 1), linear inside the boundary layer |S| < φ;
- `"sign"`: sign(S), the discontinuous law (use it with `FixedStep` to see chattering);
  it needs no φ (`phi=None`).

A law with memory (super-twisting's v, the adaptive gain K̂) declares it: `init_state(n)`
gives its value at t = 0, `state_derivative(S, state)` its rate; the closed loop integrates
it with the plant (`Trajectory.controller_state`). Under `FixedStep` the rate, like the
control, is sampled at each step's start and held (a digital controller's forward-Euler
update). The sampled loop (`simulate(..., sample_time=T)`) updates it once per sample by
`discrete_update(S, state, T)`: forward Euler, state + T state_derivative(S, state), unless
the law defines its own.

A discrete-time law (`AbstractSampledReaching`: `ImplicitRate`, `GaoRate`) is designed for
the sampled loop (`simulate(..., sample_time=T)`): it gives r_k from S_k, the sample time T
and the controller model's mass matrix D̂(q_k), and is held until the next sample.
`bind_sample_time(controller, T)` gives it T; without it the law refuses to run.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PyTree

from .linalg import matvec
from .params import as_float_array, is_traced
from .surfaces import AbstractParametrised

SWITCHINGS = ("tanh", "sat", "sign")


def check_choice(owner: str, name: str, value: str, allowed: tuple[str, ...]):
    """Raise `ValueError` naming `owner.name` if `value` is not one of `allowed`."""
    if value not in allowed:
        raise ValueError(f"{owner}.{name} must be one of {allowed}, got {value!r}")


def optional_float_array(x) -> Array | None:
    """None, or `x` as a floating JAX array (`as_float_array`): a φ that `"sign"` needs not."""
    return None if x is None else as_float_array(x)


def switch(S, phi, switching: str):
    """sw(S/φ): the switching function `switching` of S/φ (φ broadcast to S; `"sign"`
    ignores φ, which may then be None)."""
    if switching == "sign":
        return jnp.sign(S)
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
    `state_derivative` (a pytree of (n,) arrays), and may override `discrete_update`.
    `sw` needs the fields `phi` and `switching`, which every built-in law has (a
    `switching` field is checked at construction; φ may be None only with `"sign"`,
    which does not read it).
    """

    # Every built-in law has the fields `phi` and `switching` (not declared here as
    # abstract variables: a dataclass keeps an inherited field's position, which would put
    # the defaulted `switching` before the gains).

    def __check_init__(self):
        switching = getattr(self, "switching", None)  # a law of your own may have none
        if switching is not None:
            check_choice(type(self).__name__, "switching", switching, SWITCHINGS)
            if switching != "sign" and getattr(self, "phi", 0.0) is None:
                raise ValueError(
                    f"{type(self).__name__}.phi is required with switching={switching!r} "
                    "(got None; only 'sign' needs no phi)"
                )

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

    def discrete_update(self, S, state, sample_time: float) -> PyTree[Float[Array, " n"]]:
        """The state at the next sample of the sampled loop, from the state and the surface
        value S_k at this one, T = `sample_time` later. By default forward Euler, state +
        T state_derivative(S_k, state) (what a digital controller does); override it for a
        law with its own discrete update (an exact one over the held sample, say)."""
        rate = self.state_derivative(S, state)
        return jax.tree.map(lambda x, dx: x + sample_time * dx, state, rate)


class ConstantRate(AbstractReaching):
    """r = -K sw(S/φ): the paper's law (eq 37-40).

    **Arguments:** `K` ≥ 0 (N or N m), `phi` φ > 0, scalars or per coordinate (None with
    `"sign"`); `switching`.
    """

    K: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    phi: Float[Array, "*n"] | None = eqx.field(converter=optional_float_array, default=None)
    switching: Literal["tanh", "sat", "sign"] = eqx.field(static=True, default="tanh")
    positive: ClassVar = ("phi",)
    nonneg: ClassVar = ("K",)

    def force(self, S, state):
        return -(jnp.broadcast_to(self.K, S.shape) * self.sw(S))


class ExponentialRate(AbstractReaching):
    """r = -K sw(S/φ) - k S: the linear term speeds the approach far from the surface.

    With `"sat"` inside the boundary layer on a unit mass S decays as exp(-(K/φ + k) t).

    **Arguments:** `K` ≥ 0, `k` ≥ 0 (N s/m or N m s/rad), `phi` > 0 (None with `"sign"`);
    `switching`.
    """

    K: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    k: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    phi: Float[Array, "*n"] | None = eqx.field(converter=optional_float_array, default=None)
    switching: Literal["tanh", "sat", "sign"] = eqx.field(static=True, default="tanh")
    positive: ClassVar = ("phi",)
    nonneg: ClassVar = ("K", "k")

    def force(self, S, state):
        return -self.K * self.sw(S) - self.k * S


class PowerRate(AbstractReaching):
    """r = -K (S² + ε²)^(α/2) sw(S/φ), 0 < α < 1: a gain that falls with |S|^α, fast far
    from the surface and gentle on it (less chattering than a constant rate).

    **Arguments:** `K` ≥ 0, `alpha` α in (0, 1), `phi` > 0 (None with `"sign"`), `eps`
    ε ≥ 0 (units of S); `switching`.
    """

    K: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    alpha: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    phi: Float[Array, "*n"] | None = eqx.field(converter=optional_float_array, default=None)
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

    **Arguments:** `k1`, `k2` ≥ 0, `phi` > 0 (None with `"sign"`), `eps` ε ≥ 0 (units of
    S); `switching`.
    State: v, (n,).
    """

    k1: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    k2: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    phi: Float[Array, "*n"] | None = eqx.field(converter=optional_float_array, default=None)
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
    `phi` > 0 (None with `"sign"`); `switching`. State: K̂, (n,).
    """

    K0: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    rate: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    leak: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    phi: Float[Array, "*n"] | None = eqx.field(converter=optional_float_array, default=None)
    switching: Literal["tanh", "sat", "sign"] = eqx.field(static=True, default="tanh")
    positive: ClassVar = ("phi",)
    nonneg: ClassVar = ("K0", "rate", "leak")

    def force(self, S, state):
        return -state * self.sw(S)

    def init_state(self, n):
        return jnp.broadcast_to(self.K0, (n,))

    def state_derivative(self, S, state):
        return self.rate * jnp.abs(S) - self.leak * (state - self.K0)


class AbstractSampledReaching(AbstractReaching):
    """A discrete-time reaching law: r_k = `sampled_force(S_k, state, D)` at each sample
    t_k = kT of the sampled loop (`simulate(..., sample_time=T)`), held until t_{k+1}.

    D is the controller model's mass matrix D̂(q_k) at the measured q, T the field
    `sample_time`, which `bind_sample_time` sets (the loop calls it); left None, the law
    refuses to run. `force`, the continuous law, does not exist: it raises.
    """

    sample_time: float | None = eqx.field(static=True, default=None, kw_only=True)

    def __check_init__(self):
        if self.sample_time is not None and not _is_positive_time(self.sample_time):
            raise ValueError(
                f"{type(self).__name__}.sample_time must be None or > 0, got {self.sample_time!r}"
            )

    @abc.abstractmethod
    def sampled_force(self, S, state, D) -> Float[Array, " n"]:
        """r_k, the generalized force held over [t_k, t_k + T), at the surface value S_k
        with the model's mass matrix D."""

    def force(self, S, state):
        raise ValueError(
            f"{type(self).__name__} is a discrete-time law: it runs only in the sampled "
            "loop, simulate(..., sample_time=T), which calls sampled_force(S, state, D)"
        )

    def bound_sample_time(self) -> float:
        """T, or a `ValueError` if the law was never given one."""
        if self.sample_time is None:
            raise ValueError(
                f"{type(self).__name__}.sample_time is None: the law needs the sampled loop, "
                "simulate(..., sample_time=T) (or bind_sample_time(controller, T))"
            )
        return self.sample_time


class ImplicitRate(AbstractSampledReaching):
    """The implicit (Acary–Brogliato) discretization of r = -K sgn(S), per coordinate:

        r_k = clip(-D̂ S_k / T, -K, K).

    The prediction used: S_{k+1} = S_k + T D̂⁻¹ r_k (Ṡ = (∂S/∂ė) D⁻¹ r with ∂S/∂ė = 1,
    as for `LinearSurface` and `PIDSurface`, on a perfect model, over one held sample).
    r_k makes it zero when that needs |r| ≤ K, else r_k = -K sgn S_k: the implicit rule
    r_k ∈ -K Sgn(S_{k+1}), solved exactly when D̂ is diagonal (a projection per coordinate
    otherwise). On a perfect model S reaches a band of O(T²) in about |S_0|/(T K/m)
    samples and stays there without switching: no chattering at any T.

    **Arguments:** `K` ≥ 0 (N or N m), scalar or per coordinate; `sample_time` (keyword,
    set by the sampled loop).
    """

    K: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    nonneg: ClassVar = ("K",)

    def sampled_force(self, S, state, D):
        K = jnp.broadcast_to(self.K, S.shape)
        return jnp.clip(-matvec(D, S) / self.bound_sample_time(), -K, K)


class GaoRate(AbstractSampledReaching):
    """Gao's discrete reaching law, s_{k+1} = (1 - qT) s_k - εT sgn(s_k), per coordinate:

        r_k = D̂ (-q S_k - ε sgn S_k),

    so that on a perfect model with ∂S/∂ė = 1 (the prediction S_{k+1} = S_k + T D̂⁻¹ r_k
    of `ImplicitRate`) (S_{k+1} - S_k)/T = -q S_k - ε sgn S_k to first order in T. After
    reaching, S stays in the quasi-sliding band |S| ≤ εT/(1 - qT) (Gao, Wang and Homaifa,
    "Discrete-time variable structure control systems"), which needs qT < 1: checked once
    T is bound (a `ValueError` naming q, T and qT), and, for tuning, q's domain is then the
    open interval (0, 1/T) (`intervals`), so that tuning's unbounded parametrisation keeps
    a tuned q inside it.

    **Arguments:** `q` > 0 (1/s), `eps` ε > 0 (units of S per s), scalars or per
    coordinate; `sample_time` (keyword, set by the sampled loop).
    """

    q: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    eps: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    positive: ClassVar = ("q", "eps")

    @property
    def intervals(self) -> dict[str, tuple[float, float]]:
        """q in (0, 1/T) once T is bound (Gao's contraction 0 < 1 - qT < 1); none before."""
        T = self.sample_time
        return {} if T is None else {"q": (0.0, 1.0 / T)}

    def __check_init__(self):
        T = self.sample_time
        if T is not None and not is_traced(self.q) and not np.all(np.asarray(self.q) * T < 1):
            q = np.asarray(self.q)
            raise ValueError(
                f"GaoRate.q must satisfy q * sample_time < 1 (Gao's contraction 1 - qT > 0), "
                f"got q={q.tolist()} with sample_time={T!r}: qT={(q * T).tolist()}"
            )

    def sampled_force(self, S, state, D):
        self.bound_sample_time()  # an unbound law refuses to run
        rate = -jnp.broadcast_to(self.q, S.shape) * S - self.eps * jnp.sign(S)
        return matvec(D, rate)


def _is_positive_time(T) -> bool:
    """Whether T is a finite real scalar > 0 (not a bool, not traced)."""
    if isinstance(T, bool | str) or is_traced(T) or np.ndim(T) != 0:
        return False
    try:
        return bool(np.isfinite(float(T)) and float(T) > 0)
    except (TypeError, ValueError):
        return False


def _is_sampled(x) -> bool:
    return isinstance(x, AbstractSampledReaching)


def needs_sample_time(controller) -> bool:
    """Whether `controller` holds a discrete-time law (`AbstractSampledReaching`): it runs
    only in the sampled loop."""
    leaves = jax.tree_util.tree_leaves(controller, is_leaf=_is_sampled)
    return any(_is_sampled(x) for x in leaves)


def bind_sample_time(controller, sample_time: float):
    """`controller` with every `AbstractSampledReaching` inside it given `sample_time` T
    (each law rebuilt by `dataclasses.replace`, so its checks run again with T); the
    controller itself when it holds none (`needs_sample_time`). Raises `ValueError`
    naming the law if its `sample_time` was set to another value."""
    if not _is_positive_time(sample_time):
        raise ValueError(f"bind_sample_time: sample_time must be > 0, got {sample_time!r}")
    T = float(sample_time)
    if not needs_sample_time(controller):
        return controller

    def bind(x):
        if not _is_sampled(x):
            return x
        if x.sample_time is not None and x.sample_time != T:
            raise ValueError(
                f"{type(x).__name__}.sample_time={x.sample_time!r} was set by hand, but the "
                f"loop samples at sample_time={T!r}: leave it None (the loop sets it)"
            )
        return dataclasses.replace(x, sample_time=T)

    return jax.tree_util.tree_map(bind, controller, is_leaf=_is_sampled)
