"""Actuators: what turns the controller's commanded inputs F into the applied ones.

An actuator is an `eqx.Module` stage, or a `Chain` of stages, between the controller's
command (held between samples in a sampled loop) and the plant's inputs:

    state at t = 0:        init_state(F0)           (F0: the first command)
    at each sample t_k:    state = sample(state, u, T)   (a discrete update; the identity
                                                         by default)
    between samples:       d state/dt = derivative(state, u)   (integrated with the plant)
    applied:               F = output(state, u)

with u the stage's input (the held command for the first stage). A stage that needs the
sample time (`RateLimit`) sets `needs_sample_time`; `simulate` refuses it in a continuous
loop. Every parameter is a pytree leaf (tunable by dotted path, e.g. "actuator.limit").

A stage with a state starts from its first input: at t = 0 the actuator is already
delivering the first command F0 (`RateLimit` and `Lag` start at F0, not at zero), so a run
does not open with an artificial step from rest. Parameters are scalars or one per input
(`check(m)`), and positive and finite (checked at construction, `ValueError` naming the
class, the field and the value).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, PyTree

from .params import as_float_array, check_values


class AbstractActuator(eqx.Module):
    """One actuator stage: `output` (and optionally a state with `init_state`, `sample`,
    `derivative`). Subclass it for an actuator of your own."""

    needs_sample_time: ClassVar[bool] = False

    def init_state(self, F0: Float[Array, " m"]) -> PyTree:
        """The stage's state at t = 0, given its first input (none by default)."""
        return ()

    def sample(self, state: PyTree, u: Float[Array, " m"], T: float) -> PyTree:
        """The state after the sample at which the input becomes `u` (sample time T)."""
        return state

    def derivative(self, state: PyTree, u: Float[Array, " m"]) -> PyTree:
        """d state/dt between samples, with input `u`."""
        return ()

    def output(self, state: PyTree, u: Float[Array, " m"]) -> Float[Array, " m"]:
        """The stage's output, the next stage's input (the last stage's: the applied F)."""
        return u

    def check(self, m: int) -> None:
        """Refuse (ValueError naming class, field and value) parameters that are neither
        scalar nor one per input for m inputs."""


def check_per_input(stage: AbstractActuator, name: str, m: int) -> None:
    """Raise `ValueError` naming class, field and shape if `stage.name` is neither a
    scalar nor one value per input (shape (m,))."""
    shape = jnp.shape(getattr(stage, name))
    if shape not in ((), (m,)):
        raise ValueError(
            f"{type(stage).__name__}.{name} must be a scalar or have shape ({m},) "
            f"(one per input), got shape {shape}"
        )


class Saturation(AbstractActuator):
    """|F_j| ≤ limit_j: F = clip(u, -limit, limit) (memoryless).

    **Arguments:** `limit` > 0 (N), scalar or one per input.
    """

    limit: Float[Array, "*m"] = eqx.field(converter=as_float_array)

    def __check_init__(self):
        check_values("Saturation", "limit", self.limit, positive=True)

    def output(self, state, u):
        lim = jnp.broadcast_to(self.limit, u.shape)
        return jnp.clip(u, -lim, lim)

    def check(self, m):
        check_per_input(self, "limit", m)


class RateLimit(AbstractActuator):
    """|Ḟ_j| ≤ rate_j on the held command: at each sample the output moves towards the
    input by at most rate T, and holds between samples,

        F_k = F_{k-1} + clip(u_k - F_{k-1}, -rate T, rate T),   F_0 = the first command,

    a digital slew-rate limiter (it needs `sample_time`). Its state is its output.

    **Arguments:** `rate` > 0 (N/s), scalar or one per input.
    """

    rate: Float[Array, "*m"] = eqx.field(converter=as_float_array)
    needs_sample_time: ClassVar[bool] = True

    def __check_init__(self):
        check_values("RateLimit", "rate", self.rate, positive=True)

    def init_state(self, F0):
        return F0

    def sample(self, state, u, T):
        step = jnp.broadcast_to(self.rate, u.shape) * T
        return state + jnp.clip(u - state, -step, step)

    def derivative(self, state, u):
        return jnp.zeros_like(state)

    def output(self, state, u):
        return state

    def check(self, m):
        check_per_input(self, "rate", m)


class Lag(AbstractActuator):
    """First-order actuator dynamics, τ Ḟ = u - F (F/u = 1/(τs + 1)), F(0) = the first
    command; its state is its output, integrated with the plant.

    **Arguments:** `tau` τ > 0 (s), the time constant, scalar or one per input.
    """

    tau: Float[Array, "*m"] = eqx.field(converter=as_float_array)

    def __check_init__(self):
        check_values("Lag", "tau", self.tau, positive=True)

    def init_state(self, F0):
        return F0

    def derivative(self, state, u):
        return (u - state) / jnp.broadcast_to(self.tau, u.shape)

    def output(self, state, u):
        return state

    def check(self, m):
        check_per_input(self, "tau", m)


class Chain(AbstractActuator):
    """Stages in series: stage i's input is stage i-1's output (the first stage's, the
    held command), and the last stage's output is the applied F. Its state is the tuple
    of the stages' states; each of `init_state`, `sample`, `derivative` and `output`
    runs the stages in order. `Chain(Lag(tau), Saturation(limit))` saturates the
    lagged force; `Chain(Saturation(limit), Lag(tau))` lags the saturated command.

    **Arguments:** `*stages`: one or more `AbstractActuator`s (chains too).
    """

    stages: tuple[AbstractActuator, ...]

    def __init__(self, *stages: AbstractActuator):
        if not stages or not all(isinstance(s, AbstractActuator) for s in stages):
            raise ValueError(
                f"Chain.stages must be one or more AbstractActuator stages, got {stages!r}"
            )
        self.stages = tuple(stages)

    @property
    def needs_sample_time(self) -> bool:
        return any(s.needs_sample_time for s in self.stages)

    def init_state(self, F0):
        states, u = [], F0
        for stage in self.stages:
            state = stage.init_state(u)
            states.append(state)
            u = stage.output(state, u)
        return tuple(states)

    def sample(self, state, u, T):
        states = []
        for stage, s in zip(self.stages, state, strict=True):
            s = stage.sample(s, u, T)
            states.append(s)
            u = stage.output(s, u)
        return tuple(states)

    def derivative(self, state, u):
        rates = []
        for stage, s in zip(self.stages, state, strict=True):
            rates.append(stage.derivative(s, u))
            u = stage.output(s, u)
        return tuple(rates)

    def output(self, state, u):
        for stage, s in zip(self.stages, state, strict=True):
            u = stage.output(s, u)
        return u

    def check(self, m):
        for stage in self.stages:
            stage.check(m)
