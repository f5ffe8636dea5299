"""Gradient descent on the controller's parameters (PAPER.md §3), as a short loop.

The paper iterates x_{n+1} = x_n - γ ∇F(x_n) (eq 51-53) with an estimated gradient. Here
∇F is exact: `gdsmc.Objective` differentiates the diffrax solve of the closed loop
(forward or reverse mode), and for a cost that is a sum of squares (`TrackingCost`) gives
the residuals' Jacobian at the same cost, what Gauss–Newton needs. `tune` is a loop over
public pieces a user can call alone: `Objective` (the cost and its derivatives, over
`gdsmc.Conditions`), a step rule (`gdsmc.descent`: `gdsmc.LevenbergMarquardt`, the
default, `gdsmc.LBFGS`, `gdsmc.ArmijoDescent`, `gdsmc.ScheduledAdam` or any optax
optimizer), and checkpoints (`gdsmc.checkpoint`).

Parametrisation: the tuned parameters are optimised unbounded (log of a positive gain,
logit inside a declared interval: `gdsmc.objective`), and the step rule sees J / J(x_0), so
step sizes are dimensionless and do not depend on the cost's units.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import os
import time
import warnings
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import numpy as np
import optax
from jaxtyping import PRNGKeyArray

from . import checkpoint as ckpt
from .conditions import Conditions, as_conditions
from .descent import Local, step_rule
from .dynamics import Plant
from .objective import (
    _TRACES,
    DEFAULT_COST,
    DEFAULT_FD_STEP,
    Objective,
    _unflatten,
    as_sampled,
    check_tunable,
    get_param,
    loop_parts,
    param_interval,
    to_unbounded,
)
from .references import AbstractReference
from .simulate import check_closed_loop, simulate


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """What `tune` returns.

    - `controller`: the controller at the last accepted iterate.
    - `best`: the controller with the lowest cost seen; `best_cost` that cost.
    - `stages`, `best_stages`: the tuned stages of the loop (`{"estimator": ...}` when a
      tunable path is `"estimator.tau"`, say) at those two iterates; empty when no
      stage is tuned.
    - `initial_cost`: the cost at the start.
    - `history`: per accepted iterate (0 = start): `cost`, `grad_norm` (of the gradient of
      J/J0 in the unbounded parameters), `step_scale` (1, or less after rejected trials),
      `time` (s since the start), `evaluations` (the objective's evaluations so far,
      rejected trials included: a cost, or a cost with its exact derivatives, counts one;
      with `gradient="fd"` a cost with its derivatives counts its 2P + 1 central-difference
      points; each evaluation runs `batch` solves) and one (iterations, n) array per tuned
      parameter.
    - `message`: why tuning stopped.
    - `traces`: how many times the objective was traced (compiled) in this call.
    """

    controller: eqx.Module
    best: eqx.Module
    best_cost: float
    initial_cost: float
    history: dict[str, np.ndarray]
    message: str
    traces: int
    stages: dict[str, eqx.Module] = dataclasses.field(default_factory=dict)
    best_stages: dict[str, eqx.Module] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class _State:
    """The loop's state: what a checkpoint holds."""

    theta: dict
    rule_state: object
    c: float
    g: dict
    iteration: int
    j0: float
    best_c: float
    best_theta: dict
    history: dict
    r: np.ndarray | None = None  # the residuals and their Jacobian, for a rule that needs them
    jac: np.ndarray | None = None
    evaluations: int = 0  # the objective's evaluations so far (`TuneResult.history`)


def tune(
    plant: Plant,
    controller: eqx.Module,
    reference: AbstractReference,
    t1: float,
    *,
    cost: Callable = DEFAULT_COST,
    optimizer: optax.GradientTransformation | None = None,
    steps: int = 100,
    tunable: Sequence[str] = ("lam", "K"),
    model: Plant | None = None,
    disturbance: eqx.Module | None = None,
    gradient: str = "autodiff",
    bounds: dict[str, tuple[float, float]] | None = None,
    batch: int | None = None,
    conditions: Conditions | None = None,
    uncertainty: float = 0.0,
    noise_level: float | None = None,
    noise_sample_time: float | None = None,
    resample: bool = True,
    key: PRNGKeyArray | None = None,
    max_retries: int = 6,
    fd_step: float = DEFAULT_FD_STEP,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_every: int = 10,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[int, float, eqx.Module], None] | None = None,
    workers: int | None = None,
    **simulate_kwargs,
) -> TuneResult:
    """Tune the controller's parameters by gradient descent on `Objective`'s J.

    **Arguments:**

    - `plant`, `controller`, `reference`, `t1`, `model`, `disturbance`, `cost`,
      `tunable`, `gradient`, `batch`, `fd_step`, `workers` and extra keywords (for
      `simulate`): the objective, as for `gdsmc.Objective` (a tunable path may name a
      stage given as a keyword: `"estimator.tau"`). The paper's protocol: the
      certain arm (`model=None`), no disturbance, `tunable=("lam", "K")`.
    - `optimizer`: the step rule (`gdsmc.descent`). None (default): for a cost that shows
      its residuals (`TrackingCost`), `gdsmc.LevenbergMarquardt()` on the residuals'
      Jacobian; for other costs `gdsmc.LBFGS()` (a Levenberg–Marquardt rule given for
      one is a `ValueError`). Or `gdsmc.ArmijoDescent()` (gradient descent with a
      backtracking line search, the paper's iteration), `gdsmc.ScheduledAdam()`, any
      optax optimizer (its update halved after a rejected trial), or another
      `gdsmc.AbstractStepRule`. With resampled conditions a rule that compares costs
      compares them on iteration k's batch and takes the accepted step's derivatives on
      batch k + 1 (each rule's docstring says how).
    - `steps`: iterations (accepted steps).
    - `bounds`: optional `{path: (low, high)}` box bounds on the parameters' values.
    - Robust tuning: `conditions` (a `gdsmc.Conditions`), or its shorthands `uncertainty`,
      `noise_level`, `noise_sample_time` (default 0.005 s). Iteration k's batch is sample
      0..batch-1 of `conditions.draw(plant, fold_in(key, k), i)`: exactly the samples of
      `sweep(..., n=batch, key=fold_in(key, k))`. `resample=False` uses k = 0 every
      iteration (sample-average approximation). `key` default `jax.random.key(0)`.
    - `max_retries`: a trial whose solve fails, whose cost or gradient is non-finite, or
      that the step rule rejects is retried at half the step, at most this many times;
      then tuning stops and returns the best controller so far.
    - `checkpoint`, `checkpoint_every`, `resume`: write the tuning state to `checkpoint`
      every `checkpoint_every` iterations and at the end (atomically; `gdsmc.checkpoint`);
      with `resume=True` continue from it (a missing file starts afresh). A checkpoint
      records its problem: the plant, model, controller and stages (all but the tuned
      values), reference, t1, cost, disturbance, conditions, key, batch, resample,
      gradient mode, solver, save grid and other `simulate` keywords; resuming a
      checkpoint of another problem is a `ValueError` naming the file and the first of
      these that differs. The step rule's settings and `bounds` are not part of the
      problem.
    - `progress`: show a progress bar; `callback(iteration, cost, controller)` after each
      accepted step.

    **Returns:** a `TuneResult`.
    """
    _check_loop(steps, max_retries, checkpoint_every)
    conditions = as_conditions("tune", conditions, uncertainty, noise_level, noise_sample_time)
    check_closed_loop(
        "tune", plant, controller, reference, t1, model=model, disturbance=disturbance,
        **simulate_kwargs,
    )  # fmt: skip
    rule = step_rule(optimizer, cost)
    tunable = check_tunable("tune", controller, tunable, simulate_kwargs)
    domains = loop_parts(as_sampled(controller, simulate_kwargs), simulate_kwargs)
    log_bounds = _log_bounds(bounds, domains, tunable)
    traces_before = _TRACES[0]
    obj = Objective(
        plant, controller, reference, t1, cost=cost, tunable=tunable, conditions=conditions,
        batch=batch, gradient=gradient, model=model, disturbance=disturbance, fd_step=fd_step,
        workers=workers, **simulate_kwargs,
    )  # fmt: skip
    key = jax.random.key(0) if key is None else key
    same_batch = not (resample and obj.conditions.random)  # every iteration one batch

    def key_at(it):
        return jax.random.fold_in(key, it if resample else 0)

    problem = None if checkpoint is None else _problem(obj, conditions, key, resample)
    state = _load(checkpoint, obj, rule, problem) if (resume and checkpoint is not None) else None
    bar = _progress(steps, 0 if state is None else state.iteration, progress)
    state = _start(obj, rule, key_at(0)) if state is None else state
    t_start, t_offset = time.perf_counter(), state.history["time"][-1]
    message = f"completed {steps} iterations"
    for it in range(state.iteration, steps):
        # A step rule that compares costs needs the trial on the iteration's own batch: with
        # resampled conditions the trials are costs alone (forward solves) on batch k, or
        # with their derivatives for a rule that asks for them, and the accepted step's
        # derivatives are taken on batch k + 1.
        split = rule.compares_costs and not same_batch
        value_only = split and not rule.trial_derivatives
        step = _step(
            obj, rule, state, key_at(it if split else it + 1), log_bounds, max_retries, value_only
        )
        if split:
            step = _reevaluate(obj, rule, state, step, key_at(it + 1))
        if isinstance(step, str):
            message = f"stopped at iteration {it}: {step}; returning the best controller so far"
            if "failed" in step:
                warnings.warn("tune: " + message, stacklevel=2)
            break
        _record(obj, state, step, t_offset + time.perf_counter() - t_start)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(cost=f"{state.c:.4g}")
        if callback is not None:
            callback(state.iteration, state.c, obj.controller(state.theta))
        if checkpoint is not None and (state.iteration % checkpoint_every == 0 or it + 1 == steps):
            _save(checkpoint, obj, rule, state, problem)
    if bar is not None:
        bar.close()
    return TuneResult(
        controller=obj.controller(state.theta),
        best=obj.controller(state.best_theta),
        best_cost=state.best_c,
        initial_cost=state.j0,
        history={k: np.asarray(v) for k, v in state.history.items()},
        message=message,
        traces=_TRACES[0] - traces_before,
        stages=obj.stages(state.theta),
        best_stages=obj.stages(state.best_theta),
    )


def _check_loop(steps, max_retries, checkpoint_every):
    for name, v, low in (("steps", steps, 0), ("max_retries", max_retries, 0)):
        if isinstance(v, bool) or int(v) != v or int(v) < low:
            raise ValueError(f"tune: {name} must be >= {low}, got {v}")
    if isinstance(checkpoint_every, bool) or int(checkpoint_every) < 1:
        raise ValueError(f"tune: checkpoint_every must be >= 1, got {checkpoint_every}")


def _log_bounds(bounds, parts, tunable):
    """The box bounds in the unbounded parametrisation, checked before any compilation:
    inside the parameter's open domain ((0, inf) for a positive one, else its module's
    declared interval, found in the loop's `parts`), low < high."""
    out = {}
    for path, (lo, hi) in (bounds or {}).items():
        if path not in tunable:
            raise ValueError(f"tune: bounds names {path!r}, which is not tunable {tunable}")
        b = param_interval(parts, path)
        d_lo, d_hi = (0.0, np.inf) if b is None else b
        if not (d_lo < lo < hi < d_hi):
            raise ValueError(
                f"tune: bounds[{path!r}] must be {d_lo:g} < low < high < {d_hi:g}, inside "
                f"the open interval ({d_lo:g}, {d_hi:g}) of {path!r}, got {(lo, hi)}"
            )
        out[path] = tuple(float(to_unbounded(np.float64(v), b)) for v in (lo, hi))
    return out


def _values(obj, theta):
    """The tuned parameters' values at `theta`, as numpy arrays."""
    parts = obj._problem.parts_at(theta)
    return {p: np.asarray(get_param(parts, p)) for p in obj.tunable}


def _norm(g, j0):
    return float(np.linalg.norm(np.concatenate([np.ravel(x) for x in jax.tree.leaves(g)])) / j0)


@dataclasses.dataclass(frozen=True)
class _Point:
    """An evaluation: the cost, its gradient (None by cost alone), the residuals and their
    Jacobian (for a rule that needs them), ok."""

    c: float
    g: dict | None
    r: np.ndarray | None
    jac: np.ndarray | None
    ok: bool


def _evaluations(obj, theta, value_only=False) -> int:
    """How many evaluations `_evaluate` counts (`TuneResult.history["evaluations"]`)."""
    if value_only or obj.mode != "fd":
        return 1
    return 2 * sum(int(np.size(v)) for v in theta.values()) + 1


def _evaluate(obj, rule, theta, key, value_only=False) -> _Point:
    """What `rule` needs at `theta` on `key`'s batch (the cost alone if `value_only`)."""
    if value_only:
        c, ok = obj.evaluate_value(theta, key)
        return _Point(c, None, None, None, ok)
    if rule.needs == "residuals":
        c, r, jac, ok = obj.evaluate_residuals(theta, key)
        return _Point(c, _unflatten(theta, 2 * (jac.T @ r)), r, jac, ok)
    c, g, ok = obj.evaluate(theta, key)
    return _Point(c, g, None, None, ok)


def _local(theta, point, inv_j0) -> Local:
    """The point as the step rule sees it: normalised by J0."""
    g = None if point.g is None else {p: np.asarray(v) * inv_j0 for p, v in point.g.items()}
    root = math.sqrt(inv_j0)
    r = None if point.r is None else point.r * root
    jac = None if point.jac is None else point.jac * root
    return Local(theta, point.c * inv_j0, g, r, jac)


def _start(obj, rule, key) -> _State:
    theta = obj.params
    point = _evaluate(obj, rule, theta, key)
    if not point.ok:
        raise RuntimeError(
            "tune: the closed loop at the initial gains failed or gave a "
            "non-finite cost/gradient; start from gains that simulate"
        )
    c, g = point.c, point.g
    n = _evaluations(obj, theta)
    history = {"cost": [c], "grad_norm": [_norm(g, c)], "step_scale": [1.0], "time": [0.0]}
    history["evaluations"] = [n]
    history.update({p: [v] for p, v in _values(obj, theta).items()})
    theta = {p: np.asarray(v) for p, v in theta.items()}
    state = _State(theta, rule.init(theta), c, g, 0, c, c, theta, history, point.r, point.jac)
    state.evaluations = n
    return state


@dataclasses.dataclass(frozen=True)
class _Step:
    theta: dict
    rule_state: object
    point: _Point
    scale: float


def _step(obj, rule, state, key, log_bounds, max_retries, value_only=False):
    """The accepted trial (by its cost alone if `value_only`), or a string saying why
    none was."""
    inv_j0 = 1.0 / state.j0
    here = _local(state.theta, _Point(state.c, state.g, state.r, state.jac, True), inv_j0)
    scale, failed = 1.0, 0
    for _ in range(max_retries + 1):
        cand, rule_state = rule.propose(state.rule_state, here, scale, log_bounds)
        point = _evaluate(obj, rule, cand, key, value_only)
        state.evaluations += _evaluations(obj, cand, value_only)
        trial = _local(cand, point, inv_j0)
        if point.ok and rule.accepts(here, trial):
            return _Step(cand, rule.accepted(rule_state, scale, here, trial), point, scale)
        failed += not point.ok
        scale *= 0.5
    tries = f"{max_retries + 1} tries, down to step scale {2 * scale:g}"
    if failed == max_retries + 1:
        return f"{tries}, all gave a failed solve or a non-finite cost/gradient"
    return f"{tries}, none lowered the cost enough (a minimum to the step rule's resolution)"


def _reevaluate(obj, rule, state, step, key):
    """The accepted trial's cost and derivatives on the next iteration's batch."""
    if isinstance(step, str):
        return step
    point = _evaluate(obj, rule, step.theta, key)
    state.evaluations += _evaluations(obj, step.theta)
    if not point.ok:
        return "the next batch failed at the accepted step: its solve failed or was non-finite"
    return dataclasses.replace(step, point=point)


def _record(obj, state, step, elapsed):
    p = step.point
    state.theta, state.rule_state, state.c, state.g = step.theta, step.rule_state, p.c, p.g
    state.r, state.jac = p.r, p.jac
    state.iteration += 1
    if p.c < state.best_c:
        state.best_c, state.best_theta = p.c, step.theta
    h = state.history
    h["cost"].append(p.c)
    h["grad_norm"].append(_norm(p.g, state.j0))
    h["step_scale"].append(step.scale)
    h["time"].append(elapsed)
    h["evaluations"].append(state.evaluations)
    for path, v in _values(obj, step.theta).items():
        h[path].append(v)


def _progress(steps, done, enabled):
    """The progress bar (None when disabled). Until the first iteration ends it says what
    the wait is: on a first call, compiling the closed loop and its derivatives, which
    takes longer than many iterations."""
    if not enabled:
        return None
    from tqdm.auto import tqdm

    bar = tqdm(total=steps, initial=done, desc="tune", unit="it")
    bar.set_postfix_str(_COMPILING, refresh=True)
    return bar


_COMPILING = "compiling the closed loop and its derivatives (first call)..."


# simulate's keyword defaults: a keyword passed at its default is the same problem as one
# left out.
_SIMULATE_DEFAULTS = {
    name: p.default
    for name, p in inspect.signature(simulate).parameters.items()
    if p.kind is p.KEYWORD_ONLY and name not in ("model", "disturbance")
}
# The problem's fields recorded as values (so a mismatch can show both); the others as
# hashes (`gdsmc.checkpoint.fingerprint`).
_PLAIN = ("t1", "batch", "resample", "gradient")


def _problem(obj, conditions, key, resample) -> dict:
    """The problem a checkpoint belongs to, field by field in the order a mismatch is
    reported: everything J and its gradient depend on except the tuned values (the
    checkpoint holds those). `conditions` as the user gave them (calibration follows)."""
    p = obj._problem
    untuned = eqx.tree_at(
        lambda ps: [get_param(ps, q) for q in p.tunable], p.parts(), ["tuned"] * len(p.tunable)
    )
    kwargs = {**_SIMULATE_DEFAULTS, **p.simulate_kwargs, **untuned}
    untuned = kwargs.pop("controller")
    gradient = f"fd (step {obj.fd_step!r})" if p.mode == "fd" else p.mode
    fields = {
        "plant": p.plant,
        "model": p.model,
        "controller": untuned,
        "reference": p.reference,
        "t1": p.t1,
        "cost": p.cost,
        "disturbance": p.disturbance,
        "conditions": conditions,
        "key": key,
        "batch": p.batch,
        "resample": bool(resample),
        "gradient": gradient,
        "solver": kwargs.pop("solver"),
        "ts": kwargs.pop("ts"),
        "simulate": kwargs,
    }
    return {k: v if k in _PLAIN else ckpt.fingerprint(v) for k, v in fields.items()}


def _mismatch(saved, problem) -> str | None:
    """Why the checkpoint's problem `saved` is not this run's `problem` (the first field
    that differs), or None."""
    if not isinstance(saved, dict):
        return "it records no problem (written by an older gdsmc); start it afresh"
    for name, value in problem.items():
        if saved.get(name) != value:
            if name in _PLAIN:
                return f"its {name!r} is {saved.get(name)!r}, this run's {value!r}"
            return f"its {name!r} differs from this run's"
    return None


def _save(path, obj, rule, state, problem):
    header = {
        "problem": problem,
        "tunable": list(obj.tunable),
        "shapes": {p: list(np.shape(v)) for p, v in state.theta.items()},
        "iteration": state.iteration,
        "c": state.c,
        "j0": state.j0,
        "best_c": state.best_c,
        "rule": type(rule).__name__,
        "rule_state": rule.state_to_json(state.rule_state),
        "residuals": None if state.r is None else int(state.r.size),
        "history": state.history,
    }
    arrays = {"theta": state.theta, "g": state.g, "best": state.best_theta}
    if header["rule_state"] is None:
        arrays["rule_state"] = state.rule_state
    if state.r is not None:
        arrays.update(r=state.r, jac=state.jac)
    ckpt.save(path, header, arrays)


def _load(path, obj, rule, problem):
    """The state in `path` (None if there is none); a `ValueError` naming the file when it
    belongs to another problem."""
    if not os.path.exists(path):
        return None
    theta = {p: np.asarray(v) for p, v in obj.params.items()}
    header = ckpt.read_header(path)
    problems = []
    if header.get("tunable") != list(obj.tunable):
        problems.append(f"it tunes {header.get('tunable')}, this run {list(obj.tunable)}")
    if header.get("shapes") != {p: list(np.shape(v)) for p, v in theta.items()}:
        problems.append(f"its parameter shapes {header.get('shapes')} differ")
    if (why := _mismatch(header.get("problem"), problem)) is not None:
        problems.append(why)
    if header.get("rule") != type(rule).__name__:
        problems.append(f"it was written by {header.get('rule')}, this run uses {type(rule)}")
    if problems:
        raise ValueError(f"tune: checkpoint {path} is for another problem: {'; '.join(problems)}")
    like = {"theta": theta, "g": theta, "best": theta}
    rule_state = rule.state_from_json(header["rule_state"], theta)
    if header["rule_state"] is None:
        like["rule_state"] = rule_state
    if (R := header.get("residuals")) is not None:
        size = sum(np.size(v) for v in theta.values())
        like.update(r=np.zeros(R), jac=np.zeros((R, size)))
    header, arrays = ckpt.load(path, like)
    h = header["history"]
    for p in obj.tunable:
        h[p] = [np.asarray(v) for v in h[p]]
    return _State(
        arrays["theta"],
        arrays.get("rule_state", rule_state),
        float(header["c"]),
        arrays["g"],
        int(header["iteration"]),
        float(header["j0"]),
        float(header["best_c"]),
        arrays["best"],
        h,
        arrays.get("r"),
        arrays.get("jac"),
        int(h["evaluations"][-1]),
    )
