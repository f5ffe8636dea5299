"""The trajectory cost that gradient descent minimises (PAPER.md §3's F, made explicit)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .metrics import applied_force
from .references import AbstractReference
from .simulate import Trajectory


def time_average(ts: Float[Array, " T"], x: Float[Array, " T"]) -> Float[Array, ""]:
    """(1 / (t_end - t_0)) ∫ x dt by the trapezoid rule on the grid `ts`."""
    return jnp.trapezoid(x, ts) / (ts[-1] - ts[0])


class TrackingCost(eqx.Module):
    """J = ⟨Σ_j (e_j / a_j)²⟩ + w_effort ⟨Σ_i F_i²⟩ + w_chatter ⟨Σ_i Ḟ_i²⟩.

    ⟨·⟩ is the time average over the run; a_j is joint j's step amplitude
    |q_d(t1) - q0| (1 where a joint does not move), so metres and radians weigh alike;
    F is the force the plant received (`gdsmc.metrics.applied_force`: an actuator's
    output, which a saturation clips, not the command) and Ḟ its rate of change by
    finite differences on the saved grid, the chattering the paper's boundary layer is
    there to prevent.

    Defaults: `w_effort` = 5e-6 N⁻² and `w_chatter` = 5e-6 N⁻² s² make each penalty
    about 2% of the tracking term on the default 10 s step test with the trial-and-error
    gains of `experiments/` (there: tracking 0.084, ⟨ΣF²⟩ ≈ 280 N², ⟨ΣḞ²⟩ ≈ 300 N²/s²):
    small enough that tracking dominates, large enough that gradient descent cannot buy
    accuracy with unbounded force or a chattering law.

    **Arguments:** `w_error`, `w_effort`, `w_chatter` (weights), `scale` (optional per-joint
    error scales overriding the step amplitudes).
    """

    w_error: float = 1.0
    w_effort: float = 5e-6
    w_chatter: float = 5e-6
    scale: Float[Array, " n"] | None = None

    def error_scale(self, reference: AbstractReference, t_end) -> Float[Array, " n"]:
        if self.scale is not None:
            return jnp.asarray(self.scale)
        amplitude = jnp.abs(reference(t_end)[0] - reference.q0)
        return jnp.where(amplitude > 0, amplitude, 1.0)

    def terms(self, traj: Trajectory, reference: AbstractReference) -> dict[str, Array]:
        """The three terms, unweighted."""
        ts, F = traj.ts, applied_force(traj)
        e = traj.e / self.error_scale(reference, ts[-1])[None, :]
        dt = jnp.diff(ts)
        F_rate = jnp.diff(F, axis=0) / dt[:, None]
        # Ḟ is constant on each grid interval: its time average weighs intervals by length.
        chatter = jnp.sum(jnp.sum(F_rate**2, axis=1) * dt) / (ts[-1] - ts[0])
        return {
            "error": time_average(ts, jnp.sum(e**2, axis=1)),
            "effort": time_average(ts, jnp.sum(F**2, axis=1)),
            "chatter": chatter,
        }

    def __call__(self, traj: Trajectory, reference: AbstractReference) -> Float[Array, ""]:
        t = self.terms(traj, reference)
        return (
            self.w_error * t["error"] + self.w_effort * t["effort"] + self.w_chatter * t["chatter"]
        )

    def residuals(self, traj: Trajectory, reference: AbstractReference) -> Float[Array, " R"]:
        """The residuals r of J, flat, with J = r·r (to rounding): J is a weighted sum of
        squares, each term's weight the cost's (`w_error`, `w_effort`, `w_chatter`, all
        ≥ 0) times its quadrature weight in the time average (trapezoid weights on the grid
        for e/a and F, the interval's share of the run for Ḟ), so r holds each scaled
        error, force and force rate times the square root of its weight: first the T × n
        errors, then the T × m forces, then the (T - 1) × m rates, time-major. What
        Gauss–Newton and Levenberg–Marquardt (`gdsmc.LevenbergMarquardt`) descend on."""
        ts, F = traj.ts, applied_force(traj)
        dt = jnp.diff(ts)
        span = ts[-1] - ts[0]
        # trapezoid: (x_0 dt_0 + x_T dt_{T-1} + Σ_k x_k (dt_{k-1} + dt_k)) / 2
        w = jnp.concatenate([dt[:1], dt[1:] + dt[:-1], dt[-1:]]) / (2 * span)
        e = traj.e / self.error_scale(reference, ts[-1])[None, :]
        F_rate = jnp.diff(F, axis=0) / dt[:, None]
        parts = (
            jnp.sqrt(self.w_error * w)[:, None] * e,
            jnp.sqrt(self.w_effort * w)[:, None] * F,
            jnp.sqrt(self.w_chatter * dt / span)[:, None] * F_rate,
        )
        return jnp.concatenate([part.ravel() for part in parts])
