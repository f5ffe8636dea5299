"""The step rules `tune` descends with: Levenberg–Marquardt on the cost's residuals (the
default, for a cost that shows them), L-BFGS, gradient descent with an Armijo line search,
adam with a decaying step, or any optax optimizer.

Every rule sees the objective normalised, f = J/J0 with its derivatives, in the unbounded
parameters of `gdsmc.Objective` (log-gains): dimensionless, so one rule serves every
cost's units. The protocol (`AbstractStepRule`): at each iterate `tune` evaluates what the
rule `needs` (`"gradient"`: f and ∇f; `"residuals"`: also the residuals r/√J0 and their
Jacobian) and hands it over as a `Local`; the rule proposes a trial point from it and a
step scale (`propose`; 1, halved after each rejected trial), says whether the evaluated
trial is acceptable (`accepts`) and updates its state after an accepted one (`accepted`).
`tune` retries a rejected trial at half the scale, at most `max_retries` times, and saves
the rule's state in its checkpoints (`state_to_json`, or with the arrays when that is None).

With resampled Monte-Carlo conditions a rule that `compares_costs` gets its trials
evaluated on the iteration's own batch (by their cost alone, or with their gradient when
it asks for `trial_derivatives`) and the accepted step's derivatives on the next batch;
each rule's docstring says what it does with the changing batch.
"""

from __future__ import annotations

import abc
import dataclasses
import functools
import math
from typing import ClassVar

import equinox as eqx
import jax
import numpy as np
import optax

from .objective import has_residuals


@dataclasses.dataclass(frozen=True)
class Local:
    """What `tune` knows at a point, normalised by the initial cost J0: the point `theta`
    (dict path -> unbounded array), f = J/J0, its gradient `g` (theta's structure; None
    for a trial evaluated by its cost alone) and, for a rule that needs residuals, `r` =
    r/√J0 (so f = r·r) and its Jacobian `jac` (R, P), columns in the order of
    `jax.tree.leaves(theta)` (so ∇f = 2 jacᵀr)."""

    theta: dict
    f: float
    g: dict | None = None
    r: np.ndarray | None = None
    jac: np.ndarray | None = None


def _dot(a, b) -> float:
    return float(sum(np.vdot(np.asarray(x), np.asarray(y)) for x, y in zip(a, b, strict=True)))


def _clip(theta, log_bounds):
    return {
        p: np.clip(v, *log_bounds[p]) if p in log_bounds else np.asarray(v)
        for p, v in theta.items()
    }


def _flat(tree) -> np.ndarray:
    """The leaves of `tree` as one vector, in `jax.tree.leaves` order."""
    return np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(tree)])


def _unflat(like, x):
    """The vector `x` as numpy arrays of `like`'s structure and shapes."""
    leaves, tree = jax.tree.flatten(like)
    parts = np.split(np.asarray(x), np.cumsum([np.size(leaf) for leaf in leaves])[:-1])
    return jax.tree.unflatten(
        tree, [p.reshape(np.shape(leaf)) for p, leaf in zip(parts, leaves, strict=True)]
    )


def _positive(owner, self, *names):
    for name in names:
        v = getattr(self, name)
        if isinstance(v, bool) or not (np.isfinite(v) and v > 0):
            raise ValueError(f"{owner}.{name} must be > 0, got {v!r}")


class AbstractStepRule(abc.ABC):
    """A step rule of `tune` (the protocol in this module's docstring).

    - `needs`: `"gradient"` or `"residuals"` (a cost that shows them, `TrackingCost`).
    - `compares_costs`: `accepts` compares the trial's cost with the iterate's, so with
      resampled conditions both must be on one batch.
    - `trial_derivatives`: on resampled conditions, evaluate trials with their derivatives
      on the iteration's batch (for `accepted`), not by their cost alone.
    - `init(theta)` -> state; `propose(state, here, scale, log_bounds)` -> (trial point,
      state); `accepts(here, trial)` -> bool; `accepted(state, scale, here, trial)` -> state,
      given the state `propose` returned; `here` and `trial` are `Local`s.
    - `state_to_json(state)`: the state as JSON-able values, or None to save it with the
      checkpoint's arrays; `state_from_json(data, theta)`: the state back (for None, a
      template of its arrays' structure).
    """

    needs: ClassVar[str] = "gradient"
    compares_costs: ClassVar[bool] = True
    trial_derivatives: ClassVar[bool] = False

    @abc.abstractmethod
    def init(self, theta):
        """The state before the first step."""

    @abc.abstractmethod
    def propose(self, state, here: Local, scale: float, log_bounds: dict):
        """(trial point, state) from the iterate `here`, at step scale `scale`."""

    @abc.abstractmethod
    def accepts(self, here: Local, trial: Local) -> bool:
        """Whether the evaluated trial (its solve succeeded, its values finite) is taken."""

    def accepted(self, state, scale: float, here: Local, trial: Local):
        """The state after the trial was taken."""
        return state

    def state_to_json(self, state):
        return state

    def state_from_json(self, data, theta):
        return data


@dataclasses.dataclass(frozen=True)
class ArmijoDescent(AbstractStepRule):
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

    def __post_init__(self):
        _positive("ArmijoDescent", self, "step", "grow", "max_step", "c")

    def init(self, theta):
        return {"t": float(self.step)}

    def propose(self, state, here, scale, log_bounds):
        t = state["t"] * scale
        cand = {p: np.asarray(v) - t * np.asarray(here.g[p]) for p, v in here.theta.items()}
        return _clip(cand, log_bounds), state

    def accepts(self, here, trial) -> bool:
        theta = here.theta
        step = [np.asarray(trial.theta[p]) - np.asarray(theta[p]) for p in theta]
        return trial.f <= here.f + self.c * _dot([here.g[p] for p in theta], step)

    def accepted(self, state, scale, here, trial):
        return {"t": min(state["t"] * scale * self.grow, self.max_step)}

    def state_from_json(self, data, theta):
        return {"t": float(data["t"])}


def _predicted(here: Local, trial: Local) -> float:
    """The reduction of f the Gauss–Newton model ‖r + J s‖² predicts for the step s."""
    js = here.jac @ (_flat(trial.theta) - _flat(here.theta))
    return -float(2 * np.dot(here.r, js) + np.dot(js, js))


@dataclasses.dataclass(frozen=True)
class LevenbergMarquardt(AbstractStepRule):
    """Levenberg–Marquardt on the cost's residuals: f = J/J0 = ‖r‖², with r/√J0 and its
    Jacobian J from `Objective.evaluate_residuals` (forward mode, at the gradient's cost).
    The step δ solves (JᵀJ + μI) δ = -Jᵀr, as the least-squares problem [J; √μ I] δ ≈
    [-r; 0] (QR-accurate, not the normal equations). The damping is Levenberg's, μI: the
    parameters are log-gains (logits), so it weighs a relative change of every gain alike.

    A trial is accepted when its solve succeeds and the ratio ρ of the actual reduction
    f(x) - f(x + δ) to the predicted ‖r‖² - ‖r + Jδ‖² (on the projected step when `bounds`
    clip it) is at least `accept`. Then μ ← μ max(1/3, 1 - (2ρ - 1)³) (Nielsen 1999; no
    less than 1e-12, so that rejections can raise it again); tune's k-th retry after
    rejected trials (step scale 2^-k) solves with μ 2^(k(k+1)/2) (Nielsen's factors ν = 2,
    4, 8, ...), so the step shortens and turns towards -∇f. With small residuals at the
    minimum and μ → 0 the steps become Gauss–Newton's: superlinear convergence in a
    valley where plain descent crawls.

    Resampled conditions: as `ArmijoDescent`, the costs compared are on iteration k's
    batch (trials by their cost alone) and r and J at the accepted step are taken on batch
    k + 1.

    Defaults: `damping` (μ at the start, in units of f per squared log-gain) = 1e-3 (a
    step of tens of log-gains is damped no more than the cost itself; the ratio test
    raises μ within a few trials where the model is poor), `accept` = 1e-4 (Moré's
    acceptance threshold). A cost without residuals is refused by `tune` (a
    `ValueError`).
    """

    damping: float = 1e-3
    accept: float = 1e-4
    needs: ClassVar[str] = "residuals"

    def __post_init__(self):
        _positive("LevenbergMarquardt", self, "damping", "accept")
        if not self.accept < 1:
            raise ValueError(f"LevenbergMarquardt.accept must be < 1, got {self.accept!r}")

    def init(self, theta):
        return {"mu": float(self.damping)}

    @staticmethod
    def _mu(state, scale) -> float:
        k = round(-math.log2(scale))
        return state["mu"] * 2.0 ** (k * (k + 1) // 2)

    def propose(self, state, here, scale, log_bounds):
        P = here.jac.shape[1]
        A = np.concatenate([here.jac, math.sqrt(self._mu(state, scale)) * np.eye(P)])
        delta = np.linalg.lstsq(A, np.concatenate([-here.r, np.zeros(P)]), rcond=None)[0]
        cand = _unflat(here.theta, _flat(here.theta) + delta)
        return _clip(cand, log_bounds), state

    def accepts(self, here, trial) -> bool:
        predicted = _predicted(here, trial)
        return predicted > 0 and here.f - trial.f >= self.accept * predicted

    def accepted(self, state, scale, here, trial):
        rho = (here.f - trial.f) / _predicted(here, trial)
        mu = self._mu(state, scale) * max(1 / 3, 1 - (2 * rho - 1) ** 3)
        return {"mu": max(mu, 1e-12)}

    def state_from_json(self, data, theta):
        return {"mu": float(data["mu"])}


_EPS = float(np.finfo(np.float64).eps)
_QUASI_NEWTON_TRIES = 3  # L-BFGS's trials along its direction before it turns to -∇f


def _two_loop(g, S, Y):
    """H g by L-BFGS's two-loop recursion over the pairs (oldest first), H0 = γI with
    γ = sᵀy / yᵀy of the newest pair (Nocedal & Wright, Algorithm 7.4)."""
    q, alphas = g.copy(), []
    for s, y in zip(reversed(S), reversed(Y), strict=True):
        alpha = np.dot(s, q) / np.dot(s, y)
        q -= alpha * y
        alphas.append(alpha)
    q *= np.dot(S[-1], Y[-1]) / np.dot(Y[-1], Y[-1])
    for s, y, alpha in zip(S, Y, reversed(alphas), strict=True):
        q += (alpha - np.dot(y, q) / np.dot(s, y)) * s
    return q


@dataclasses.dataclass(frozen=True)
class LBFGS(AbstractStepRule):
    """L-BFGS with exact gradients of f = J/J0 (Nocedal 1980): the direction d = -H∇f by
    the two-loop recursion over the last `memory` curvature pairs (s, y) = (x' - x,
    ∇f(x') - ∇f(x)) of accepted steps, H0 = (sᵀy / yᵀy) I from the newest pair; the trial
    x + t d (t = 1, halved by tune after each rejected trial) is accepted on Armijo's
    condition with constant `c`, as in `ArmijoDescent` (on the projected step when
    `bounds` clip it). Armijo's condition does not ensure curvature, so a pair with
    sᵀy ≤ ε ‖s‖ ‖y‖ (ε the float's resolution: not positive to rounding) is skipped and H
    stays positive definite. With no pair yet (or every pair skipped, as where f is not
    convex), the trial is x - t ∇f, t as in `ArmijoDescent` with its defaults: `step` at
    first, after each accepted such step 2 × the accepted t (at most 64). When the first
    3 trials along d are rejected, the pairs are taken to mislead: the further retries go
    along -∇f (from that t, halving), and an accepted one restarts the memory from its own
    pair (as L-BFGS-B restarts after a failed line search).

    Resampled conditions: the pair is one batch's, as in online L-BFGS (Schraudolph, Yu &
    Günter 2007): the trials are evaluated on iteration k's batch with their gradient, so
    y = ∇f_k(x') - ∇f_k(x), and the accepted step's gradient is taken again on batch k + 1
    for the next direction (two gradients per iteration); a pair never mixes two batches.

    Defaults: `memory` = 10 (pairs kept; Nocedal & Wright's range is 3-20, scipy's
    L-BFGS-B keeps 10), `step` = 0.5, `c` = 1e-4 (ArmijoDescent's).
    """

    memory: int = 10
    step: float = 0.5
    c: float = 1e-4
    trial_derivatives: ClassVar[bool] = True

    def __post_init__(self):
        m = self.memory
        if isinstance(m, bool) or not isinstance(m, int | np.integer) or m < 1:
            raise ValueError(f"LBFGS.memory must be an integer >= 1, got {m!r}")
        _positive("LBFGS", self, "step", "c")

    def init(self, theta):
        return {"t": float(self.step), "s": [], "y": []}

    @staticmethod
    def _steepest(state, scale) -> float | None:
        """The length of the steepest-descent trial at step scale `scale`, or None for a
        trial along the quasi-Newton direction."""
        if not state["s"]:
            return state["t"] * scale
        k = round(-math.log2(scale))
        return None if k < _QUASI_NEWTON_TRIES else state["t"] * 2.0 ** (_QUASI_NEWTON_TRIES - k)

    def propose(self, state, here, scale, log_bounds):
        g = _flat(here.g)
        t = self._steepest(state, scale)
        d = -scale * _two_loop(g, state["s"], state["y"]) if t is None else -t * g
        cand = _unflat(here.theta, _flat(here.theta) + d)
        return _clip(cand, log_bounds), state

    def accepts(self, here, trial) -> bool:
        s = _flat(trial.theta) - _flat(here.theta)
        return trial.f <= here.f + self.c * float(np.dot(_flat(here.g), s))

    def accepted(self, state, scale, here, trial):
        t = self._steepest(state, scale)
        new = {"t": state["t"], "s": state["s"], "y": state["y"]}
        if t is not None:  # a steepest-descent step: its length grows, the memory restarts
            new = {"t": min(2.0 * t, 64.0), "s": [], "y": []}
        s = _flat(trial.theta) - _flat(here.theta)
        y = None if trial.g is None else _flat(trial.g) - _flat(here.g)
        if y is None or not np.dot(s, y) > _EPS * np.linalg.norm(s) * np.linalg.norm(y):
            return new
        m = self.memory
        return {"t": new["t"], "s": [*new["s"], s][-m:], "y": [*new["y"], y][-m:]}

    def state_to_json(self, state):
        return {"t": state["t"], **{k: [v.tolist() for v in state[k]] for k in ("s", "y")}}

    def state_from_json(self, data, theta):
        pairs = {k: [np.asarray(v, float) for v in data[k]] for k in ("s", "y")}
        return {"t": float(data["t"]), **pairs}


class _OptaxRule(AbstractStepRule):
    """An optax optimizer's update, scaled down after a rejected trial. A trial is
    accepted whenever its solve succeeds and its cost and gradient are finite."""

    compares_costs: ClassVar[bool] = False
    optimizer: optax.GradientTransformation  # one object per rule: its update compiles once

    def init(self, theta):
        return self.optimizer.init(theta)

    def propose(self, state, here, scale, log_bounds):
        theta = {p: jax.numpy.asarray(v) for p, v in here.theta.items()}
        g = {p: jax.numpy.asarray(v) for p, v in here.g.items()}
        # optax's updates are not written for strict dtype promotion (adam's bias
        # correction mixes a Python float with its int32 step count): standard, here only.
        with jax.numpy_dtype_promotion("standard"):
            cand, new_state = _optax_step(self.optimizer, theta, state, g, jax.numpy.asarray(scale))
        return _clip({p: np.asarray(v) for p, v in cand.items()}, log_bounds), new_state

    def accepts(self, here, trial) -> bool:
        return True

    def state_to_json(self, state):
        return None  # the optax state goes with the arrays

    def state_from_json(self, data, theta):
        return self.optimizer.init(theta)  # the template its arrays are read into


@dataclasses.dataclass(frozen=True)
class OptaxDescent(_OptaxRule):
    """Any optax optimizer as a step rule (what `tune(optimizer=...)` makes of one): its
    update, scaled down after a rejected trial."""

    optimizer: optax.GradientTransformation


@dataclasses.dataclass(frozen=True)
class ScheduledAdam(_OptaxRule):
    """Adam (`optax.adam`) with an exponentially decaying step: `learning_rate` ×
    2^(-k / `half_life`) at iteration k, so the late iterates settle instead of
    oscillating at adam's fixed step size. An optax optimizer's rule (`OptaxDescent`): it
    compares no costs, and with resampled conditions each step is one batch's gradient
    (a stochastic-gradient method: the decay averages the batches out).

    Defaults: `learning_rate` = 0.2, `half_life` = 100 iterations: of the pairs tried
    (rates 0.1-0.3, half-lives 30-150) the best at 25, 50 and 150 iterations from the
    poor start of benchmarks/step_rules.py, and better there than `optax.adam(0.1)` at
    each.
    """

    learning_rate: float = 0.2
    half_life: float = 100.0

    def __post_init__(self):
        _positive("ScheduledAdam", self, "learning_rate", "half_life")

    @functools.cached_property
    def optimizer(self) -> optax.GradientTransformation:
        schedule = optax.exponential_decay(self.learning_rate, self.half_life, 0.5)
        return optax.adam(schedule)


@eqx.filter_jit
def _optax_step(optimizer, theta, opt_state, g, scale):
    # scale is an array, not a float: a new step scale is no recompile
    updates, new_state = optimizer.update(g, opt_state, theta)
    return jax.tree.map(lambda x, u: x + scale * u, theta, updates), new_state


_RULES = "gdsmc.LevenbergMarquardt, gdsmc.LBFGS, gdsmc.ArmijoDescent, gdsmc.ScheduledAdam"


def step_rule(optimizer, cost=None) -> AbstractStepRule:
    """The step rule for `tune(optimizer=..., cost=...)`: for None, `LevenbergMarquardt()`
    when the cost shows its residuals (`TrackingCost`, the default: `cost` None) and
    `LBFGS()` otherwise; an optax optimizer wrapped in `OptaxDescent`; a step rule as it
    is. A `ValueError` for anything else, or for a rule that needs residuals given a cost
    without them."""
    shows = cost is None or has_residuals(cost)
    if optimizer is None:
        return LevenbergMarquardt() if shows else LBFGS()
    if isinstance(optimizer, optax.GradientTransformation):
        return OptaxDescent(optimizer)
    if not isinstance(optimizer, AbstractStepRule):
        raise ValueError(
            f"tune: optimizer must be None, an optax GradientTransformation or a step rule "
            f"({_RULES}), got {optimizer!r}"
        )
    if optimizer.needs == "residuals" and not shows:
        raise ValueError(
            f"tune: {type(optimizer).__name__} needs a cost that shows its residuals (a "
            f"method cost.residuals(traj, reference), as gdsmc.TrackingCost has); cost is a "
            f"{type(cost).__name__}"
        )
    return optimizer
