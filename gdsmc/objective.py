"""The tuning objective and its exact gradient, as a public piece (PAPER.md §3's F).

`Objective(plant, controller, reference, t1, ...)` is J(params) = the mean cost of the
closed loop over a batch of Monte-Carlo conditions (`gdsmc.Conditions`; one nominal run
without them), as a function of the controller's tunable parameters in an unbounded
parametrisation:

- a positive parameter (gains, slopes, boundary layers) as x = log(value), so any step
  keeps it positive;
- a parameter its module declares bounded, in `intervals: ClassVar[dict[str, (lo, hi)]]`
  (an exponent γ in (0, 1), say), as x = logit((value - lo) / (hi - lo)), so any step keeps
  it inside the open interval.

Tunable names are attribute paths into the controller: `"lam"`, `"K"` (the paper's
controller), or dotted, `"surface.lam"`, `"reaching.k1"`; or into a stage of the loop that
`simulate` is given by keyword (`STAGES`): `"estimator.tau"`, `"estimator.L"`,
`"actuator.limit"`, `"actuator.stages.0.tau"` (a whole-number component indexes a tuple,
here a `Chain`'s stages; a stage's parameters stay fixed unless named). Scalars are broadcast to
one value per coordinate first.

`value(params, key)` and `value_and_grad(params, key)` compile once per problem structure
(across `Objective`s), and `key` picks the batch of conditions (`Conditions.draw(plant,
key, i)`, i < batch), so a user's own optax loop is a few lines (README, "Your own tuning
loop").
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jaxtyping import PRNGKeyArray

from . import programs
from .conditions import Conditions, check_noise_or_disturbance, check_noise_or_measurement
from .cost import TrackingCost
from .dynamics import Plant
from .parallel import check_workers, default_workers, thread_map
from .params import as_float_array
from .reaching import bind_sample_time
from .references import AbstractReference
from .simulate import check_closed_loop

GRADIENTS = ("autodiff", "forward", "reverse", "fd")
# "autodiff" resolves to the mode that makes a tuning run fastest for the 12 gains of the
# default arm (benchmarks/run.py, the `gradient` records of benchmarks/latest-full.json):
# forward mode, its tangents in `workers` groups side by side.
AUTODIFF_MODE = "forward"
# Central finite differences in the unbounded parameters: 1e-5 balances truncation (~h²)
# against the adaptive solver's tolerance-level noise (~rtol / h) at the default rtol = 1e-6.
DEFAULT_FD_STEP = 1e-5
DEFAULT_COST = TrackingCost()
_TRACES = [0]  # objective traces, process-wide: TuneResult.traces is a call's share


def _child(obj, name: str):
    """`obj.name`, or `obj[i]` for a whole number `name` into a tuple or list (a
    `Chain`'s stages: "stages.0")."""
    if name.isdigit() and isinstance(obj, (tuple, list)):
        try:
            return obj[int(name)]
        except IndexError:
            raise AttributeError(f"{type(obj).__name__} has no item {name}") from None
    return getattr(obj, name)


def get_path(obj, path: str):
    """`obj.a.b` for path "a.b"; a whole-number component indexes a tuple
    (`"stages.0.tau"` is `obj.stages[0].tau`)."""
    return functools.reduce(_child, path.split("."), obj)


# The loop's stages that a tunable path can name by its first component ("estimator.tau"):
# the modules `simulate` takes by these keywords.
STAGES = ("actuator", "sensor", "estimator")


def loop_parts(controller, simulate_kwargs=None) -> dict:
    """The loop's tunable modules, by name: `"controller"`, and each stage in `STAGES`
    that `simulate_kwargs` gives (not None)."""
    kw = simulate_kwargs or {}
    return {"controller": controller, **{s: kw[s] for s in STAGES if kw.get(s) is not None}}


def stage_of(path: str) -> str | None:
    """The stage a tunable path addresses: its first component when that names a stage
    (`STAGES`) and more follows ("estimator.tau" -> "estimator"); None for the
    controller (every other path)."""
    head, _, rest = path.partition(".")
    return head if head in STAGES and rest else None


def resolve(parts: dict, path: str) -> tuple[object, str]:
    """(module, path inside it) for a tunable `path` into the loop's `parts`
    (`loop_parts`): the stage `stage_of(path)` and the rest of the path, or the
    controller and the whole path. A `KeyError` if `parts` lacks that stage."""
    stage = stage_of(path)
    if stage is None:
        return parts["controller"], path
    return parts[stage], path[len(stage) + 1 :]


def get_param(parts: dict, path: str):
    """The value at the tunable `path` of the loop's `parts`."""
    return get_path(*resolve(parts, path))


def interval(controller, path: str) -> tuple[float, float] | None:
    """The open interval the parameter at `path` (inside `controller`, or any module)
    must stay in, as its owning module declares it (`intervals`, a class variable or,
    where it depends on the instance, a property: `GaoRate`'s q < 1/T), or None: a
    positive parameter."""
    *owner, name = path.split(".")
    module = get_path(controller, ".".join(owner)) if owner else controller
    return dict(getattr(module, "intervals", {})).get(name)


def param_interval(parts: dict, path: str) -> tuple[float, float] | None:
    """`interval` of the tunable `path` of the loop's `parts`."""
    return interval(*resolve(parts, path))


def to_unbounded(value, bounds):
    """log(value), or logit of value's place in `bounds`."""
    if bounds is None:
        return jnp.log(value)
    lo, hi = bounds
    p = (value - lo) / (hi - lo)
    return jnp.log(p) - jnp.log1p(-p)


def from_unbounded(x, bounds):
    """The inverse of `to_unbounded`, strictly inside the domain for every finite x.

    In floating point exp and the sigmoid saturate (sigmoid(40) rounds to 1, exp(710) to
    inf, exp(-746) to 0), so the value is clipped to the domain's representable inside: for
    an interval (lo, hi), to [the float after lo, the float before hi], or the smallest
    normal float away from an endpoint at 0 (XLA's CPU code flushes subnormals to zero);
    for a positive parameter, to [the smallest normal float, the largest finite float] (so
    its reciprocal is finite too). The clip changes nothing where the map does not
    saturate; where it does, the true derivative is below the float's resolution and the
    clipped one is 0.
    """
    x = as_float_array(x)
    tiny = jnp.finfo(x.dtype).tiny
    if bounds is None:
        return jnp.clip(jnp.exp(x), tiny, jnp.finfo(x.dtype).max)
    lo, hi = (jnp.asarray(b, x.dtype) for b in bounds)
    value = lo + (hi - lo) * jax.nn.sigmoid(x)
    low = jnp.maximum(jnp.nextafter(lo, hi), lo + tiny)
    high = jnp.minimum(jnp.nextafter(hi, lo), hi - tiny)
    return jnp.clip(value, low, high)


def tunable_paths(controller) -> tuple[str, ...]:
    """The dotted paths of the controller's floating array fields (`"surface.lam"`,
    `"reaching.k1"`, ...), after the aliases its class reads through to them (`"lam"`,
    `"K"` of the paper's controller). Tuples of modules are walked by index: a `Chain`'s
    `"stages.0.tau"`."""
    fields = []

    def walk(v, path):
        def child(name):
            return f"{path}.{name}" if path else str(name)

        if isinstance(v, eqx.Module):
            for f in dataclasses.fields(v):
                walk(getattr(v, f.name, None), child(f.name))
        elif isinstance(v, (tuple, list)):
            for i, item in enumerate(v):
                walk(item, child(i))
        elif isinstance(v, jax.Array) and jnp.issubdtype(v.dtype, jnp.floating):
            fields.append(path)

    walk(controller, "")
    leaves = [id(get_path(controller, p)) for p in fields]
    aliases = [
        name
        for name in dir(type(controller))
        if isinstance(getattr(type(controller), name), property)
        and id(_get_or_none(controller, name)) in leaves
    ]
    return tuple(aliases + fields)


def _get_or_none(obj, name):
    try:
        return getattr(obj, name)
    except Exception:  # an alias to a field this instance's parts lack
        return None


def loop_paths(parts: dict) -> tuple[str, ...]:
    """The tunable paths of the loop's `parts` (`loop_parts`): the controller's
    (`tunable_paths`), then each stage's, prefixed by its name (`"estimator.tau"`)."""
    paths = list(tunable_paths(parts["controller"]))
    for name, module in parts.items():
        if name != "controller":
            paths += [f"{name}.{p}" for p in tunable_paths(module)]
    return tuple(paths)


def as_sampled(controller, simulate_kwargs):
    """The controller as the loop runs it: its discrete-time laws given the loop's
    `sample_time` (`bind_sample_time`), where a parameter's domain depends on T
    (`GaoRate`'s q < 1/T); the controller itself without a sample time, or with one the
    loop refuses (`check_closed_loop` says why)."""
    T = (simulate_kwargs or {}).get("sample_time")
    if T is None:
        return controller
    try:
        return bind_sample_time(controller, T)
    except ValueError:
        return controller


def check_tunable(where: str, controller, tunable, simulate_kwargs=None) -> tuple[str, ...]:
    """`tunable` as a tuple of paths to floating array fields inside their domain, or a
    `ValueError` naming `where`, the path and the value. A path into a stage
    (`"estimator.tau"`) needs that stage in `simulate_kwargs`."""
    if isinstance(tunable, str) or not tunable:
        raise ValueError(
            f"{where}: tunable must be a non-empty tuple of field names, got {tunable!r}"
        )
    tunable = tuple(tunable)
    parts = loop_parts(as_sampled(controller, simulate_kwargs), simulate_kwargs)
    for path in tunable:
        try:
            module, inner = resolve(parts, path)
        except KeyError:
            stage = stage_of(path)
            raise ValueError(
                f"{where}: tunable field {path!r} names the {stage}, but the loop has none "
                f"(pass {stage}=... to tune it); its tunable paths are "
                f"{', '.join(loop_paths(parts))}"
            ) from None
        try:
            value = get_path(module, inner)
        except AttributeError:
            value = None
        if not isinstance(value, jax.Array) or not jnp.issubdtype(value.dtype, jnp.floating):
            raise ValueError(
                f"{where}: tunable field {path!r} is not an array field of "
                f"{type(module).__name__}; its tunable paths are "
                f"{', '.join(loop_paths(parts))}"
            )
        v, bounds = np.asarray(value), interval(module, inner)
        lo, hi = (0.0, np.inf) if bounds is None else bounds
        if not np.all((v > lo) & (v < hi)):
            space = "> 0 to tune in log space" if bounds is None else f"inside ({lo}, {hi})"
            raise ValueError(f"{where}: tunable field {path!r} must be {space}, got {v.tolist()}")
    return tunable


def tuned_stages(tunable) -> tuple[str, ...]:
    """The stages (`STAGES`) that the tunable paths address, in `STAGES` order."""
    named = {stage_of(p) for p in tunable}
    return tuple(s for s in STAGES if s in named)


def _broadcast(parts, tunable, n):
    return eqx.tree_at(
        lambda ps: [get_param(ps, p) for p in tunable],
        parts,
        [jnp.broadcast_to(get_param(parts, p), (n,)) for p in tunable],
    )


class _Problem(eqx.Module):
    """The objective as a pytree, so that its programs compile once per problem
    structure, across `Objective`s and `tune` calls."""

    plant: Plant
    controller: eqx.Module
    reference: AbstractReference
    cost: Callable
    model: Plant | None
    disturbance: eqx.Module | None
    conditions: Conditions
    simulate_kwargs: dict
    t1: float = eqx.field(static=True)
    tunable: tuple[str, ...] = eqx.field(static=True)
    intervals: tuple = eqx.field(static=True)
    mode: str = eqx.field(static=True)
    batch: int | None = eqx.field(static=True)

    def parts(self) -> dict:
        """The loop's tunable modules (`loop_parts`) as given."""
        return loop_parts(self.controller, self.simulate_kwargs)

    def parts_at(self, theta) -> dict:
        """The loop's tunable modules with the tunable parameters at unbounded values
        `theta`."""
        pairs = zip(self.tunable, self.intervals, strict=True)
        values = [from_unbounded(theta[p], b) for p, b in pairs]
        return eqx.tree_at(
            lambda ps: [get_param(ps, p) for p in self.tunable], self.parts(), values
        )

    def at(self, theta):
        """(controller, simulate keywords): the loop at unbounded values `theta`."""
        parts = self.parts_at(theta)
        controller = parts.pop("controller")
        return controller, {**self.simulate_kwargs, **parts}

    def controller_at(self, theta):
        """The controller with the tunable parameters at unbounded values `theta`."""
        return self.parts_at(theta)["controller"]

    def _runs(self, theta, key, adjoint, measure):
        """(measure(trajectory), ok) of each condition's closed loop at `theta` (a leading
        batch axis), or of the one nominal run when `batch` is None."""
        _TRACES[0] += 1  # runs only while tracing
        ctrl, simulate_kwargs = self.at(theta)

        def one(i):
            traj = self.conditions.run(
                self.plant,
                ctrl,
                self.reference,
                self.t1,
                key,
                i,
                model=self.model,
                disturbance=self.disturbance,
                adjoint=adjoint,
                **simulate_kwargs,
            )
            return measure(traj), traj.ok

        if self.batch is None:
            return one(0)
        return jax.vmap(one)(jnp.arange(self.batch, dtype=jnp.int32))

    def loss(self, theta, key, adjoint=None):
        """(mean cost, all solves ok) at `theta`, conditions drawn from `key`."""
        if adjoint is None:
            forward = self.mode == "forward"
            adjoint = diffrax.ForwardMode() if forward else diffrax.RecursiveCheckpointAdjoint()
        c, ok = self._runs(theta, key, adjoint, lambda traj: self.cost(traj, self.reference))
        if self.batch is None:
            return c, ok
        return jnp.mean(c), jnp.all(ok)

    def residuals(self, theta, key, adjoint):
        """(mean cost, residuals, all solves ok) at `theta`: with a batch, each
        condition's residuals divided by sqrt(batch), stacked, so that r·r is the mean."""

        def measure(traj):
            return self.cost(traj, self.reference), self.cost.residuals(traj, self.reference)

        (c, r), ok = self._runs(theta, key, adjoint, measure)
        if self.batch is None:
            return c, r, ok
        return jnp.mean(c), jnp.ravel(r) / math.sqrt(self.batch), jnp.all(ok)


@programs.kept("value", outputs=2)
@eqx.filter_jit
def _value(problem: _Problem, theta, key):
    return problem.loss(theta, key, diffrax.RecursiveCheckpointAdjoint())


@programs.kept("reverse", outputs=3)
@eqx.filter_jit
def _reverse(problem: _Problem, theta, key):
    """(cost, gradient, ok) in reverse mode."""
    (c, ok), g = jax.value_and_grad(problem.loss, has_aux=True)(theta, key)
    return c, ravel_pytree(g)[0], ok


@programs.kept("tangents", outputs=3)
@eqx.filter_jit
def _tangents(problem: _Problem, theta, key, V):
    """(cost, ok, V @ gradient) in forward mode: one tangent per row of V, through one
    solve (`jax.jacfwd` is this with V = I)."""
    flat, unravel = ravel_pytree(theta)

    def one(v):
        (c, ok), (dc, _) = jax.jvp(lambda x: problem.loss(unravel(x), key), (flat,), (v,))
        return c, ok, dc

    return jax.vmap(one, out_axes=(None, None, 0))(V)


@programs.kept("costs", outputs=2)
@eqx.filter_jit
def _costs(problem: _Problem, theta, X, key):
    """(costs, oks) at the parameters in the rows of X (flattened like `theta`), vmapped
    (finite differences)."""
    _, unravel = ravel_pytree(theta)
    return jax.vmap(lambda x: problem.loss(unravel(x), key))(X)


def _groups(X, workers):
    """The rows of X (numpy) in at most `workers` groups of one size, ceil(P / size) of
    them for P rows and size = ceil(P / workers), the last padded with X's last row: one
    compiled program serves every group, and no group is padding alone."""
    P = X.shape[0]
    size = -(-P // workers)
    count = -(-P // size)
    pad = np.repeat(X[-1:], size * count - P, axis=0)
    return list(np.concatenate([X, pad]).reshape(count, size, X.shape[1]))


def _unflatten(theta, flat):
    """The flat numpy vector as numpy arrays of `theta`'s pytree structure and shapes."""
    leaves, tree = jax.tree.flatten(theta)
    cuts = np.cumsum([leaf.size for leaf in leaves])[:-1]
    parts = np.split(np.asarray(flat), cuts)
    return jax.tree.unflatten(
        tree, [p.reshape(leaf.shape) for p, leaf in zip(parts, leaves, strict=True)]
    )


def _forward(problem, theta, key, flat, workers):
    P = flat.size
    groups = _groups(np.eye(P, dtype=flat.dtype), min(workers, P))
    outs = list(thread_map(lambda V: _tangents(problem, theta, key, V), groups, workers))
    g = np.concatenate([np.asarray(o[2]) for o in outs])[:P]
    return outs[0][0], g, all(bool(o[1]) for o in outs)


def _fd_points(flat, h):
    """The central-difference points: x, then x + h e_i, then x - h e_i (rows)."""
    steps = h * np.eye(flat.size, dtype=flat.dtype)
    return np.concatenate([flat[None], flat[None] + steps, flat[None] - steps])


def _finite_differences(problem, theta, key, flat, workers, h):
    P = flat.size
    points = _fd_points(flat, h)
    groups = _groups(points, min(workers, len(points)))
    outs = list(thread_map(lambda X: _costs(problem, theta, X, key), groups, workers))
    cs = np.concatenate([np.asarray(o[0]) for o in outs])[: len(points)]
    ok = bool(np.all(np.concatenate([np.asarray(o[1]) for o in outs])[: len(points)]))
    return cs[0], (cs[1 : 1 + P] - cs[1 + P :]) / (2 * h), ok


@programs.kept("residual_tangents", outputs=4)
@eqx.filter_jit
def _residual_tangents(problem: _Problem, theta, key, V):
    """(cost, residuals, ok, V @ Jᵀ) in forward mode: the residuals' tangent along each row
    of V, through one solve."""
    flat, unravel = ravel_pytree(theta)

    def one(v):
        run = lambda x: problem.residuals(unravel(x), key, diffrax.ForwardMode())  # noqa: E731
        (c, r, ok), (_, dr, _) = jax.jvp(run, (flat,), (v,))
        return c, r, ok, dr

    return jax.vmap(one, out_axes=(None, None, None, 0))(V)


@programs.kept("residual_points", outputs=3)
@eqx.filter_jit
def _residual_points(problem: _Problem, theta, X, key):
    """(costs, residuals, oks) at the parameters in the rows of X, vmapped."""
    _, unravel = ravel_pytree(theta)
    adjoint = diffrax.RecursiveCheckpointAdjoint()
    return jax.vmap(lambda x: problem.residuals(unravel(x), key, adjoint))(X)


def _forward_residuals(problem, theta, key, flat, workers):
    P = flat.size
    groups = _groups(np.eye(P, dtype=flat.dtype), min(workers, P))
    outs = list(thread_map(lambda V: _residual_tangents(problem, theta, key, V), groups, workers))
    jac = np.concatenate([np.asarray(o[3]) for o in outs])[:P].T
    return outs[0][0], np.asarray(outs[0][1]), jac, all(bool(o[2]) for o in outs)


def _fd_residuals(problem, theta, key, flat, workers, h):
    P = flat.size
    points = _fd_points(flat, h)
    groups = _groups(points, min(workers, len(points)))
    outs = list(thread_map(lambda X: _residual_points(problem, theta, X, key), groups, workers))
    n = len(points)
    cs, rs, oks = (np.concatenate([np.asarray(o[i]) for o in outs])[:n] for i in range(3))
    jac = (rs[1 : 1 + P] - rs[1 + P :]).T / (2 * h)
    return cs[0], rs[0], jac, bool(np.all(oks))


def has_residuals(cost) -> bool:
    """Whether `cost` is a sum of squares that shows its residuals: a method
    `cost.residuals(trajectory, reference)` giving r with cost = r·r (`TrackingCost`)."""
    return callable(getattr(cost, "residuals", None))


class Objective:
    """J(params): the cost of the closed loop, averaged over Monte-Carlo conditions, as a
    differentiable function of the controller's tunable parameters.

    **Arguments:**

    - `plant`, `controller`, `reference`, `t1`, `model`, `disturbance`: the closed loop,
      as for `simulate` (extra keywords go to `simulate`).
    - `cost`: a scalar function of (trajectory, reference); default `TrackingCost()`.
    - `tunable`: attribute paths of the tuned parameters (`"lam"`, `"surface.lam"`, ...),
      or of a stage given as a keyword (`"estimator.tau"`, `"actuator.limit"`: `STAGES`):
      floating arrays inside their domain (positive, or inside their module's declared
      `intervals`).
    - `conditions`: a `gdsmc.Conditions` (default: none, the nominal loop). Its noise is
      calibrated here, once, at the given controller.
    - `batch`: conditions per evaluation (sample i < batch of `key`'s draw); default 1 if
      `conditions` vary, else None (one nominal run).
    - `gradient`: `"autodiff"` (= `AUTODIFF_MODE`), `"forward"` (`jax.jvp` through
      diffrax `ForwardMode`, the tangents in `workers` groups side by side), `"reverse"`
      (`jax.grad`, diffrax `RecursiveCheckpointAdjoint`) or `"fd"` (central finite
      differences with step `fd_step`: the paper-style baseline).
    - `workers`: groups computed side by side from host threads (`gdsmc.parallel`);
      default `default_workers()`.

    **Attributes and methods:** `params` (dict path -> unbounded array, at the given
    controller), `controller(params)`, `stages(params)` (the tuned stages, by name),
    `value(params, key)`, `value_and_grad(params, key)` (exact for the autodiff modes;
    raise `RuntimeError` if a solve fails or a value is non-finite), and
    `evaluate(params, key) -> (cost, grad, ok)` and `evaluate_value(params, key) ->
    (cost, ok)` that report instead of raising; for a cost with residuals
    (`TrackingCost`), `evaluate_residuals(params, key) -> (cost, residuals, jacobian,
    ok)`; `values(params_batch, key) -> (costs, oks)` at a batch
    of points, vmapped. Gradients are with respect to the unbounded params.
    """

    def __init__(
        self,
        plant: Plant,
        controller: eqx.Module,
        reference: AbstractReference,
        t1: float,
        *,
        cost: Callable = DEFAULT_COST,
        tunable: Sequence[str] = ("lam", "K"),
        conditions: Conditions | None = None,
        batch: int | None = None,
        gradient: str = "autodiff",
        model: Plant | None = None,
        disturbance: eqx.Module | None = None,
        fd_step: float = DEFAULT_FD_STEP,
        workers: int | None = None,
        **simulate_kwargs,
    ):
        where = "Objective"
        tunable = check_tunable(where, controller, tunable, simulate_kwargs)
        if gradient not in GRADIENTS:
            raise ValueError(f"{where}: gradient must be one of {GRADIENTS}, got {gradient!r}")
        if batch is not None and (isinstance(batch, bool) or int(batch) != batch or batch < 1):
            raise ValueError(f"{where}: batch must be >= 1, got {batch!r}")
        if not (np.isfinite(fd_step) and fd_step > 0):
            raise ValueError(f"{where}: fd_step must be > 0, got {fd_step!r}")
        conditions = Conditions() if conditions is None else conditions
        if not isinstance(conditions, Conditions):
            raise ValueError(f"{where}: conditions must be a gdsmc.Conditions, got {conditions!r}")
        check_closed_loop(
            where, plant, controller, reference, t1, model=model, disturbance=disturbance,
            **simulate_kwargs,
        )  # fmt: skip
        conditions.check(plant, reference.q0)
        check_noise_or_disturbance(where, conditions.noise_level, disturbance)
        measurement = simulate_kwargs.get("measurement")
        check_noise_or_measurement(where, conditions.measurement_std, measurement)
        self.workers = default_workers() if workers is None else check_workers(where, workers)
        self.fd_step = float(fd_step)
        parts = _broadcast(loop_parts(controller, simulate_kwargs), tunable, reference.q0.shape[0])
        controller = parts.pop("controller")
        simulate_kwargs = {**simulate_kwargs, **parts}
        domains = loop_parts(as_sampled(controller, simulate_kwargs), simulate_kwargs)
        conditions = conditions.calibrated(
            plant, controller, reference, t1, model=model, **simulate_kwargs
        )
        if batch is None and conditions.random:
            batch = 1
        self._problem = _Problem(
            plant,
            controller,
            reference,
            cost,
            model,
            disturbance,
            conditions,
            simulate_kwargs,
            float(t1),
            tunable,
            tuple(param_interval(domains, p) for p in tunable),
            AUTODIFF_MODE if gradient == "autodiff" else gradient,
            None if batch is None else int(batch),
        )

    @property
    def tunable(self) -> tuple[str, ...]:
        return self._problem.tunable

    @property
    def mode(self) -> str:
        """The gradient mode that runs: "forward", "reverse" or "fd"."""
        return self._problem.mode

    @property
    def conditions(self) -> Conditions:
        """The conditions, calibrated."""
        return self._problem.conditions

    @property
    def params(self) -> dict:
        """The unbounded parameters at the controller given, as numpy-backed arrays (so
        every iterate has the same types: no retrace)."""
        p = self._problem
        parts = p.parts()
        return {
            path: jnp.asarray(np.asarray(to_unbounded(get_param(parts, path), b)))
            for path, b in zip(p.tunable, p.intervals, strict=True)
        }

    def controller(self, params) -> eqx.Module:
        """The controller at `params`."""
        return self._problem.controller_at(params)

    def stages(self, params) -> dict[str, eqx.Module]:
        """The tuned stages at `params`: {name: module} for each stage a tunable path
        names (`"estimator"` for `"estimator.tau"`); empty when none is tuned."""
        parts = self._problem.parts_at(params)
        return {name: parts[name] for name in tuned_stages(self.tunable)}

    def evaluate(self, params, key: PRNGKeyArray | None = None):
        """(cost, gradient (numpy, params' structure), ok): ok is False when a solve
        failed or the cost or gradient is not finite."""
        key = jax.random.key(0) if key is None else key
        leaves = jax.tree.leaves(params)
        flat = np.concatenate([np.ravel(np.asarray(leaf)) for leaf in leaves])
        p = self._problem
        if p.mode == "reverse":
            c, g, ok = _reverse(p, params, key)
        elif p.mode == "forward":
            c, g, ok = _forward(p, params, key, flat, self.workers)
        else:
            c, g, ok = _finite_differences(p, params, key, flat, self.workers, self.fd_step)
        c, g = float(c), np.asarray(g)
        ok = bool(ok) and np.isfinite(c) and bool(np.all(np.isfinite(g)))
        return c, _unflatten(params, g), ok

    def evaluate_residuals(self, params, key: PRNGKeyArray | None = None):
        """(cost, r, ∂r/∂params, ok) for a cost that is a sum of squares showing its
        residuals (`has_residuals`: `TrackingCost`), else a `ValueError` naming the cost.

        r (numpy, (R,)) has r·r = cost to rounding; with a batch, each condition's
        residuals divided by sqrt(batch), stacked (R = batch × one run's), so r·r is the
        mean cost. The Jacobian (numpy, (R, P)) is with respect to the unbounded params
        flattened in `jax.flatten_util.ravel_pytree` order (paths sorted), and 2 Jᵀr is
        the gradient. For the exact modes ("forward", "reverse") it is computed in forward
        mode, P tangents in the forward gradient's `workers` groups (R ≫ P: forward mode's
        shape, at the forward gradient's cost); for "fd" by central differences of r with
        step `fd_step`. ok is False when a solve failed or a value is not finite.
        """
        p = self._problem
        if not has_residuals(p.cost):
            raise ValueError(
                f"Objective: cost must show its residuals (a method cost.residuals(traj, "
                f"reference), as gdsmc.TrackingCost has) for evaluate_residuals, got a "
                f"{type(p.cost).__name__}"
            )
        key = jax.random.key(0) if key is None else key
        flat = np.concatenate([np.ravel(np.asarray(leaf)) for leaf in jax.tree.leaves(params)])
        if p.mode == "fd":
            c, r, jac, ok = _fd_residuals(p, params, key, flat, self.workers, self.fd_step)
        else:
            c, r, jac, ok = _forward_residuals(p, params, key, flat, self.workers)
        c = float(c)
        ok = bool(ok) and np.isfinite(c) and bool(np.all(np.isfinite(r)))
        return c, r, jac, ok and bool(np.all(np.isfinite(jac)))

    def value_and_grad(self, params, key: PRNGKeyArray | None = None):
        """(J, ∂J/∂params); a `RuntimeError` if a solve failed or a value is not finite."""
        c, g, ok = self.evaluate(params, key)
        if not ok:
            raise RuntimeError(_FAILED.format(what=f"cost {c} and its gradient"))
        return c, g

    def evaluate_value(self, params, key: PRNGKeyArray | None = None) -> tuple[float, bool]:
        """(cost, ok) without the gradient: one forward solve per condition."""
        key = jax.random.key(0) if key is None else key
        c, ok = _value(self._problem, params, key)
        return float(c), bool(ok) and bool(np.isfinite(float(c)))

    def values(self, params_batch, key: PRNGKeyArray | None = None):
        """(costs, oks), numpy (B,): J at each of a batch of params, without gradients
        (what a population-based search or a grid needs).

        `params_batch` is a params dict whose every leaf has a leading batch axis B (for
        instance `jax.vmap` of `obj.params`-shaped rows, or a stack of them). The points
        run as one vmapped program per group of rows, the groups side by side from
        `workers` threads, each point on `key`'s batch of conditions as `value` runs
        it. ok[i] is False when a solve of point i failed or its cost is not finite: its
        cost is then not a result (NaN here).
        """
        key = jax.random.key(0) if key is None else key
        p = self._problem
        X = np.asarray(jax.vmap(lambda t: ravel_pytree(t)[0])(params_batch))
        if X.ndim != 2 or X.shape[1] != ravel_pytree(self.params)[0].size:
            raise ValueError(
                f"Objective.values: params_batch must hold a batch of {self.tunable} "
                f"shaped like Objective.params, got flattened rows of shape {X.shape}"
            )
        groups = _groups(X, min(self.workers, len(X)))
        outs = list(thread_map(lambda G: _costs(p, self.params, G, key), groups, len(groups)))
        costs = np.concatenate([np.asarray(o[0]) for o in outs])[: len(X)]
        oks = np.concatenate([np.asarray(o[1]) for o in outs])[: len(X)] & np.isfinite(costs)
        return np.where(oks, costs, np.nan), oks

    def value(self, params, key: PRNGKeyArray | None = None) -> float:
        """J; a `RuntimeError` if a solve failed or the cost is not finite."""
        c, ok = self.evaluate_value(params, key)
        if not ok:
            raise RuntimeError(_FAILED.format(what=f"cost {c}"))
        return c


_FAILED = (
    "Objective: a closed-loop solve failed or gave a non-finite value ({what}); "
    "simulate the controller at these params with throw=True to see why"
)
