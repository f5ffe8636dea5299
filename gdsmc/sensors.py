"""Sensors: what the controller measures of the true configuration q.

A sensor is an `eqx.Module` with `measure(q) -> q_measured`, applied to q + n(t) (n the
`measurement` noise, if any): the controller and the estimator see only its output.
Parameters are scalars or one per coordinate (`check(n)`) and are pytree leaves.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .params import as_float_array, check_values
from .surfaces import check_coordinates


class AbstractSensor(eqx.Module):
    """A memoryless sensor q ↦ q_measured. Subclass it for a sensor of your own."""

    def measure(self, q: Float[Array, " n"]) -> Float[Array, " n"]:
        return q

    def check(self, n: int) -> None:
        """Refuse (ValueError naming class, field and value) parameters that are neither
        scalar nor one per coordinate for n coordinates."""


class Quantizer(AbstractSensor):
    """An encoder of resolution `step`: q_measured = step round(q / step) per coordinate
    (to the nearest multiple of the step; halves to even, as `jnp.round`).

    Its output is piecewise constant in q, so its derivative in q is zero almost
    everywhere: no gradient flows from the measured value back to the true q. The loop
    stays differentiable in the controller's and the estimator's parameters (what they
    do with the measurement), but the sensitivity of the measurement to the plant's
    motion is lost between quantization levels.

    **Arguments:** `step` > 0 (m or rad), scalar or one per coordinate.
    """

    step: Float[Array, "*n"] = eqx.field(converter=as_float_array)

    def __check_init__(self):
        check_values("Quantizer", "step", self.step, positive=True)

    def measure(self, q):
        step = jnp.broadcast_to(self.step, q.shape)
        return step * jnp.round(q / step)

    def check(self, n):
        check_coordinates(self, n)
