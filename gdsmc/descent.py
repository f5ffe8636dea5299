"""The step rules `tune` descends with: gdsmc's default gradient descent with an Armijo
line search, or any optax optimizer.

Both see the objective normalised, J/J0 with its gradient, in the unbounded parameters of
`gdsmc.Objective` (log-gains): dimensionless, so one step rule serves every cost's units.
A step rule proposes a candidate from (params, gradient, scale), says whether the trial
is acceptable given the costs, and updates its state after an accepted step; `tune`
retries a rejected trial at half the scale.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import numpy as np
import optax


def _dot(a, b) -> float:
    return float(sum(np.vdot(np.asarray(x), np.asarray(y)) for x, y in zip(a, b, strict=True)))


def _clip(theta, log_bounds):
    return {
        p: np.clip(v, *log_bounds[p]) if p in log_bounds else np.asarray(v)
        for p, v in theta.items()
    }


@dataclasses.dataclass(frozen=True)
class ArmijoDescent:
    """Plain gradient descent (the paper's eq 51-52), x ← x - t ∇(J/J0), with the step t
    chosen by backtracking: a trial is accepted when its solve succeeds and it decreases
    J/J0 by at least `c` times the first-order prediction (Armijo's condition,
    J(x') ≤ J(x) + c ∇Jᵀ(x' - x), on the projected step when `bounds` clip it); otherwise
    `tune` halves the step. After an accepted step the next one starts at `grow` times the
    accepted t (at most `max_step`), so the step adapts to the problem.

    The comparison needs both costs on the same conditions: with resampled Monte-Carlo
    conditions `tune` evaluates the trials on the iteration's batch and the gradient for
    the next step on the next batch.

    Defaults: `step` = 0.5 (the first trial moves a log-gain by at most about half of
    ‖∇(J/J0)‖), `grow` = 2, `max_step` = 64, `c` = 1e-4 (Nocedal & Wright's usual value).
    """

    step: float = 0.5
    grow: float = 2.0
    max_step: float = 64.0
    c: float = 1e-4
    compares_costs = True

    def __post_init__(self):
        for name in ("step", "grow", "max_step", "c"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"ArmijoDescent.{name} must be > 0, got {v!r}")

    def init(self, theta):
        return {"t": float(self.step)}

    def propose(self, theta, state, g, scale, log_bounds):
        t = state["t"] * scale
        cand = {p: np.asarray(theta[p]) - t * np.asarray(g[p]) for p in theta}
        return _clip(cand, log_bounds), state

    def accepts(self, c_old, c_new, theta, cand, g) -> bool:
        step = [np.asarray(cand[p]) - np.asarray(theta[p]) for p in theta]
        return c_new <= c_old + self.c * _dot([g[p] for p in theta], step)

    def accepted(self, state, scale):
        return {"t": min(state["t"] * scale * self.grow, self.max_step)}

    def state_to_json(self, state):
        return state

    def state_from_json(self, data, theta):
        return {"t": float(data["t"])}


@dataclasses.dataclass(frozen=True)
class OptaxDescent:
    """An optax optimizer's update, scaled down after a rejected trial. A trial is
    accepted whenever its solve succeeds and its cost and gradient are finite."""

    optimizer: optax.GradientTransformation
    compares_costs = False

    def init(self, theta):
        return self.optimizer.init(theta)

    def propose(self, theta, state, g, scale, log_bounds):
        theta = {p: jax.numpy.asarray(v) for p, v in theta.items()}
        g = {p: jax.numpy.asarray(v) for p, v in g.items()}
        cand, new_state = _optax_step(self.optimizer, theta, state, g, jax.numpy.asarray(scale))
        return _clip({p: np.asarray(v) for p, v in cand.items()}, log_bounds), new_state

    def accepts(self, c_old, c_new, theta, cand, g) -> bool:
        return True

    def accepted(self, state, scale):
        return state

    def state_to_json(self, state):
        return None  # the optax state goes with the arrays

    def state_from_json(self, data, theta):
        return self.optimizer.init(theta)  # the template its arrays are read into


@eqx.filter_jit
def _optax_step(optimizer, theta, opt_state, g, scale):
    # scale is an array, not a float: a new step scale is no recompile
    updates, new_state = optimizer.update(g, opt_state, theta)
    return jax.tree.map(lambda x, u: x + scale * u, theta, updates), new_state


def step_rule(optimizer):
    """The step rule for `tune(optimizer=...)`: `ArmijoDescent()` for None, an optax
    optimizer wrapped in `OptaxDescent`, a step rule as it is."""
    if optimizer is None:
        return ArmijoDescent()
    if isinstance(optimizer, ArmijoDescent | OptaxDescent):
        return optimizer
    if isinstance(optimizer, optax.GradientTransformation):
        return OptaxDescent(optimizer)
    raise ValueError(
        f"tune: optimizer must be None, an optax GradientTransformation or "
        f"gdsmc.ArmijoDescent, got {optimizer!r}"
    )
