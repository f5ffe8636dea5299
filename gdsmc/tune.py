"""Gradient descent on the sliding surface slope λ and the switching gain K (PAPER.md §3).

The paper iterates x_{n+1} = x_n - γ ∇F(x_n) (eq 51-53) with an estimated gradient. Here
∇F is exact: `jax.grad` (or forward mode) through the diffrax solve of the closed loop.

Parametrisation: the tuned fields are optimised in log space, x = log(gain), so they stay
positive whatever the step; the objective handed to the optimizer is J(x) / J(x_0), so
the default step size is dimensionless and does not depend on the cost's units.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree
from jaxtyping import PRNGKeyArray

from .controllers import AbstractController
from .cost import TrackingCost
from .dynamics import ContinuumArm, Plant
from .parallel import check_workers, default_workers, thread_map
from .references import AbstractReference
from .simulate import relative_noise_std, sample_condition, simulate

GRADIENTS = ("autodiff", "forward", "reverse", "fd")
# "autodiff" resolves to the mode that makes a tuning run fastest for the 12 gains of the
# default arm (benchmarks/run.py, the `gradient` records of benchmarks/latest-full.json):
# forward mode, its tangents in `workers` groups side by side, 28.5 ms a gradient on the
# 10 s step test with a 9 s compile, against reverse mode's 51 ms and 23 s.
AUTODIFF_MODE = "forward"
# Plain gradient descent on J/J0 in log-gains: a step of 0.5 moves a gain by at most a
# few percent per iteration on the default arm, and converges there without rejections.
DEFAULT_LEARNING_RATE = 0.5
# Central finite differences in log-gain: 1e-5 balances truncation (~h²) against the
# adaptive solver's tolerance-level noise (~rtol / h) at the default rtol = 1e-6.
DEFAULT_FD_STEP = 1e-5
DEFAULT_COST = TrackingCost()


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """What `tune` returns.

    - `controller`: the controller at the last accepted iterate.
    - `best`: the controller with the lowest cost seen; `best_cost` that cost.
    - `initial_cost`: the cost at the start.
    - `history`: per accepted iterate (0 = start): `cost`, `grad_norm` (of the gradient of
      J/J0 in log-gains), `step_scale` (1, or less after rejected steps), `time` (s since
      the start) and one (iterations, n) array per tuned field.
    - `message`: why tuning stopped.
    - `traces`: how many times the objective was traced (compiled) in this call.
    """

    controller: AbstractController
    best: AbstractController
    best_cost: float
    initial_cost: float
    history: dict[str, np.ndarray]
    message: str
    traces: int


def _set_gains(controller, tunable, theta):
    return eqx.tree_at(
        lambda c: [getattr(c, n) for n in tunable], controller, [jnp.exp(theta[n]) for n in tunable]
    )


def _check(controller, tunable, gradient, steps, batch):
    if gradient not in GRADIENTS:
        raise ValueError(f"tune: gradient must be one of {GRADIENTS}, got {gradient!r}")
    if int(steps) < 0:
        raise ValueError(f"tune: steps must be >= 0, got {steps}")
    if batch is not None and int(batch) < 1:
        raise ValueError(f"tune: batch must be >= 1, got {batch}")
    if isinstance(tunable, str) or not tunable:
        raise ValueError(f"tune: tunable must be a non-empty tuple of field names, got {tunable!r}")
    for name in tunable:
        value = getattr(controller, name, None)
        if not isinstance(value, jax.Array) or not jnp.issubdtype(value.dtype, jnp.floating):
            raise ValueError(
                f"tune: tunable field {name!r} is not an array field of {type(controller).__name__}"
            )
        if not np.all(np.asarray(value) > 0):
            raise ValueError(
                f"tune: tunable field {name!r} must be > 0 to tune in log "
                f"space, got {np.asarray(value).tolist()}"
            )


def tune(
    plant: Plant,
    controller: AbstractController,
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
    uncertainty: float = 0.0,
    noise_level: float | None = None,
    noise_sample_time: float = 0.005,
    resample: bool = True,
    key: PRNGKeyArray | None = None,
    max_retries: int = 6,
    fd_step: float = DEFAULT_FD_STEP,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_every: int = 10,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[int, float, AbstractController], None] | None = None,
    workers: int | None = None,
    **simulate_kwargs,
) -> TuneResult:
    """Tune the controller's gains by gradient descent on `cost(simulate(...), reference)`.

    **Arguments:**
    - `plant`, `controller`, `reference`, `t1`, `model`, `disturbance`: the closed loop, as
      for `simulate` (extra keywords go to `simulate`). The paper's protocol: the certain
      arm (`model=None`), no disturbance.
    - `cost`: a scalar function of (trajectory, reference); default `TrackingCost()`.
    - `optimizer`: any optax optimizer; default `optax.sgd(0.5)` (plain gradient descent,
      eq 51-52) on J/J0 in log-gains.
    - `steps`: iterations.
    - `tunable`: the controller fields tuned (positive arrays; scalars are broadcast to
      one gain per coordinate first).
    - `gradient`: `"autodiff"` (the faster exact mode, see `AUTODIFF_MODE`), `"forward"`
      (`jax.jacfwd`, diffrax `ForwardMode`), `"reverse"` (`jax.grad`, diffrax
      `RecursiveCheckpointAdjoint`) or `"fd"` (central finite differences: the paper-style
      baseline, 2P + 1 solves for P gains).
    - `bounds`: optional `{field: (low, high)}` box bounds on the gains.
    - Robust tuning (beyond the paper): `batch` samples per iteration, each a plant with
      m, I, k, c perturbed by ±`uncertainty` (`ArmParams.perturbed`; `plant` must be a
      `ContinuumArm`) and, if `noise_level` is set, its own `relative_noise` key at that
      level. The objective is their mean cost. `resample=True` draws fresh samples every
      iteration (stochastic gradient descent); False keeps one sample (sample-average).
    - `key`: PRNG key for the samples (default `jax.random.key(0)`).
    - `max_retries`: a step whose cost or gradient is non-finite, or whose solve failed,
      is rejected and retried with half the step, at most this many times; then tuning
      stops and returns the best controller so far.
    - `checkpoint`, `checkpoint_every`, `resume`: write the tuning state to `checkpoint`
      every `checkpoint_every` iterations (atomically); with `resume=True` continue from it.
    - `progress`: show a progress bar with the current cost.
    - `callback`: called as `callback(iteration, cost, controller)` after each step.
    - `workers`: forward mode splits the gradient's tangents, and `"fd"` its points, into
      this many groups computed side by side from host threads (`gdsmc.parallel`; on a
      2-core CPU two 6-tangent halves take half the time of the 12 tangents in one
      program). Default `gdsmc.parallel.default_workers()`: the cores this process may
      use, 1 on accelerators. The gradient is the same to rounding.

    **Returns:** a `TuneResult`.
    """
    n = reference.q0.shape[0]
    if isinstance(tunable, str):
        raise ValueError(f"tune: tunable must be a non-empty tuple of field names, got {tunable!r}")
    tunable = tuple(tunable)
    # Check before broadcasting, so a missing field is a ValueError naming it.
    _check(controller, tunable, gradient, steps, batch)
    if workers is not None:
        workers = check_workers("tune", workers)
    controller = eqx.tree_at(
        lambda c: [getattr(c, name) for name in tunable],
        controller,
        [jnp.broadcast_to(getattr(controller, name), (n,)) for name in tunable],
    )
    if (batch is not None or uncertainty) and not isinstance(plant, ContinuumArm):
        raise ValueError("tune: uncertainty/batch sampling needs a ContinuumArm plant")
    mode = AUTODIFF_MODE if gradient == "autodiff" else gradient
    key = jax.random.key(0) if key is None else key
    optimizer = optax.sgd(DEFAULT_LEARNING_RATE) if optimizer is None else optimizer

    noise_std = relative_noise_std(
        plant,
        controller,
        reference,
        t1,
        noise_level,
        noise_sample_time,
        model=model,
        **simulate_kwargs,
    )

    objective = _Objective(
        plant,
        controller,
        reference,
        cost,
        model,
        disturbance,
        noise_std,
        simulate_kwargs,
        t1,
        tunable,
        mode,
        batch,
        uncertainty,
        noise_sample_time,
        fd_step,
    )
    traces_before = _TRACES[0]

    workers = default_workers() if workers is None else workers

    def evaluate(theta, k):
        return _evaluate(objective, theta, k, workers)

    log_bounds = {name: (np.log(lo), np.log(hi)) for name, (lo, hi) in (bounds or {}).items()}
    for name in log_bounds:
        if name not in tunable:
            raise ValueError(f"tune: bounds names {name!r}, which is not tunable {tunable}")

    @eqx.filter_jit
    def propose(theta, opt_state, g, inv_j0, scale):
        g = jax.tree.map(lambda x: x * inv_j0, g)
        updates, new_state = optimizer.update(g, opt_state, theta)
        new = jax.tree.map(lambda x, u: x + scale * u, theta, updates)
        new = {
            name: jnp.clip(v, *log_bounds[name]) if name in log_bounds else v
            for name, v in new.items()
        }
        return new, new_state

    def key_at(it):
        return jax.random.fold_in(key, it if resample else 0)

    # From numpy, so the start is strongly typed like every later iterate: no retrace.
    theta = {name: jnp.asarray(np.log(np.asarray(getattr(controller, name)))) for name in tunable}
    state = _load(checkpoint, tunable) if (resume and checkpoint is not None) else None
    t_start = time.perf_counter()
    if state is None:
        c, g, ok = evaluate(theta, key_at(0))
        if not bool(ok):
            raise RuntimeError(
                "tune: the closed loop at the initial gains failed or gave a "
                "non-finite cost/gradient; start from gains that simulate"
            )
        state = {
            "theta": theta,
            "opt_state": optimizer.init(theta),
            "c": float(c),
            "g": g,
            "iteration": 0,
            "j0": float(c),
            "best": (float(c), theta),
            "history": {
                "cost": [float(c)],
                "grad_norm": [_norm(g, float(c))],
                "step_scale": [1.0],
                "time": [0.0],
                **{name: [np.asarray(jnp.exp(theta[name]))] for name in tunable},
            },
        }
    hist = state["history"]
    t_offset = hist["time"][-1]
    message = f"completed {steps} iterations"
    bar = _progress(range(state["iteration"], steps), progress)
    for it in bar:
        scale, accepted = 1.0, False
        for _ in range(max_retries + 1):
            cand, cand_opt = propose(
                state["theta"],
                state["opt_state"],
                state["g"],
                jnp.asarray(1.0 / state["j0"]),
                jnp.asarray(scale),  # arrays, not floats: a new step scale is no recompile
            )
            c, g, ok = evaluate(cand, key_at(it + 1))
            if bool(ok):
                accepted = True
                break
            scale *= 0.5
        if not accepted:
            message = (
                f"stopped at iteration {it}: {max_retries + 1} tries, down to step "
                f"scale {2 * scale:g}, all gave a failed solve or a non-finite "
                "cost/gradient; returning the best controller so far"
            )
            warnings.warn("tune: " + message, stacklevel=2)
            break
        c = float(c)
        state.update(theta=cand, opt_state=cand_opt, c=c, g=g, iteration=it + 1)
        if c < state["best"][0]:
            state["best"] = (c, cand)
        hist["cost"].append(c)
        hist["grad_norm"].append(_norm(g, state["j0"]))
        hist["step_scale"].append(scale)
        hist["time"].append(t_offset + time.perf_counter() - t_start)
        for name in tunable:
            hist[name].append(np.asarray(jnp.exp(cand[name])))
        if progress:
            bar.set_postfix(cost=f"{c:.4g}")
        if callback is not None:
            callback(it + 1, c, _set_gains(controller, tunable, cand))
        if checkpoint is not None and ((it + 1) % checkpoint_every == 0 or it + 1 == steps):
            _save(checkpoint, tunable, state)

    history = {k: np.asarray(v) for k, v in hist.items()}
    return TuneResult(
        controller=_set_gains(controller, tunable, state["theta"]),
        best=_set_gains(controller, tunable, state["best"][1]),
        best_cost=state["best"][0],
        initial_cost=state["j0"],
        history=history,
        message=message,
        traces=_TRACES[0] - traces_before,
    )


_TRACES = [0]  # objective traces, process-wide: TuneResult.traces is this call's share


class _Objective(eqx.Module):
    """The tuning objective as a pytree, so that `_evaluate` compiles once per problem
    structure, across `tune` calls, not once per call."""

    plant: Plant
    controller: AbstractController
    reference: AbstractReference
    cost: Callable
    model: Plant | None
    disturbance: eqx.Module | None
    noise_std: jax.Array | None
    simulate_kwargs: dict
    t1: float = eqx.field(static=True)
    tunable: tuple[str, ...] = eqx.field(static=True)
    mode: str = eqx.field(static=True)
    batch: int | None = eqx.field(static=True)
    uncertainty: float = eqx.field(static=True)
    noise_sample_time: float = eqx.field(static=True)
    fd_step: float = eqx.field(static=True)

    def sample(self, k):
        """One robust-tuning sample: a perturbed plant and a noise realisation."""
        return sample_condition(
            self.plant,
            k,
            self.uncertainty,
            self.noise_std,
            self.noise_sample_time,
            self.disturbance,
        )

    def loss(self, theta, k):
        """(mean cost, all solves ok) at log-gains `theta`, samples drawn from `k`."""
        _TRACES[0] += 1  # runs only while tracing
        ctrl = _set_gains(self.controller, self.tunable, theta)
        adjoint = (
            diffrax.ForwardMode()
            if self.mode == "forward"
            else diffrax.RecursiveCheckpointAdjoint()
        )

        def one(p, d):
            traj = simulate(
                p,
                ctrl,
                self.reference,
                self.t1,
                model=self.model,
                disturbance=d,
                adjoint=adjoint,
                throw=False,
                **self.simulate_kwargs,
            )
            return self.cost(traj, self.reference), traj.ok

        if self.batch is None:
            return one(self.plant, self.disturbance)
        plants, dists = eqx.filter_vmap(self.sample)(jax.random.split(k, self.batch))
        c, ok = eqx.filter_vmap(one)(plants, dists)
        return jnp.mean(c), jnp.all(ok)


@eqx.filter_jit
def _reverse(objective: _Objective, theta, k):
    """(cost, gradient in log-gains, ok) in reverse mode."""
    (c, ok), g = jax.value_and_grad(objective.loss, has_aux=True)(theta, k)
    return c, ravel_pytree(g)[0], ok


@eqx.filter_jit
def _tangents(objective: _Objective, theta, k, V):
    """(cost, ok, V @ gradient) in forward mode: one tangent per row of V, through one
    solve (`jax.jacfwd` is this with V = I)."""
    flat, unravel = ravel_pytree(theta)

    def one(v):
        (c, ok), (dc, _) = jax.jvp(lambda x: objective.loss(unravel(x), k), (flat,), (v,))
        return c, ok, dc

    return jax.vmap(one, out_axes=(None, None, 0))(V)


@eqx.filter_jit
def _costs(objective: _Objective, theta, X, k):
    """(costs, oks) at the log-gains in the rows of X (flattened like `theta`), vmapped
    (finite differences)."""
    _, unravel = ravel_pytree(theta)
    return jax.vmap(lambda x: objective.loss(unravel(x), k))(X)


def _groups(X, workers):
    """The rows of X (numpy) in `workers` groups of one size, the last padded with its
    own last row, so that one compiled program serves every group."""
    size = -(-X.shape[0] // workers)
    pad = np.repeat(X[-1:], size * workers - X.shape[0], axis=0)
    return list(np.concatenate([X, pad]).reshape(workers, size, X.shape[1]))


def _unflatten(theta, flat):
    """The flat numpy vector as numpy arrays of `theta`'s pytree structure and shapes."""
    leaves, tree = jax.tree.flatten(theta)
    cuts = np.cumsum([leaf.size for leaf in leaves])[:-1]
    parts = np.split(np.asarray(flat), cuts)
    return jax.tree.unflatten(
        tree, [p.reshape(leaf.shape) for p, leaf in zip(parts, leaves, strict=True)]
    )


def _evaluate(objective: _Objective, theta, k, workers: int = 1):
    """(cost, gradient in log-gains, ok) by the objective's gradient mode. Forward mode
    splits its tangents, and finite differences their points, into `workers` groups
    computed side by side (`gdsmc.parallel`); reverse mode is one program. The glue is
    numpy on the host: no small programs of its own to compile."""
    leaves = jax.tree.leaves(theta)
    flat = np.concatenate([np.ravel(np.asarray(leaf)) for leaf in leaves])
    P = flat.size
    if objective.mode == "reverse":
        c, g, ok = _reverse(objective, theta, k)
    elif objective.mode == "forward":
        groups = _groups(np.eye(P, dtype=flat.dtype), min(workers, P))
        outs = list(thread_map(lambda V: _tangents(objective, theta, k, V), groups, workers))
        c, ok = outs[0][0], all(bool(o[1]) for o in outs)
        g = np.concatenate([np.asarray(o[2]) for o in outs])[:P]
    else:
        h = objective.fd_step * np.eye(P, dtype=flat.dtype)
        points = np.concatenate([flat[None], flat[None] + h, flat[None] - h])
        groups = _groups(points, min(workers, len(points)))
        outs = list(thread_map(lambda X: _costs(objective, theta, X, k), groups, workers))
        cs = np.concatenate([np.asarray(o[0]) for o in outs])[: len(points)]
        ok = bool(np.all(np.concatenate([np.asarray(o[1]) for o in outs])[: len(points)]))
        c, g = cs[0], (cs[1 : 1 + P] - cs[1 + P :]) / (2 * objective.fd_step)
    c, g = float(c), np.asarray(g)
    return c, _unflatten(theta, g), bool(ok) and np.isfinite(c) and bool(np.all(np.isfinite(g)))


def _norm(g, j0):
    return float(np.linalg.norm(np.concatenate([np.ravel(x) for x in jax.tree.leaves(g)])) / j0)


def _progress(iterable, enabled):
    if not enabled:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, desc="tune", unit="it")


def _save(path, tunable, state):
    """Write the tuning state atomically: a temporary file in the same folder, renamed."""
    path = os.fspath(path)
    payload = {"tunable": tunable, **jax.tree.map(np.asarray, state)}
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tune-", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            pickle.dump(payload, f)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def _load(path, tunable):
    if not os.path.exists(path):
        return None
    with open(path, "rb") as f:
        payload = pickle.load(f)
    if tuple(payload.pop("tunable")) != tunable:
        raise ValueError(f"tune: checkpoint {path} tunes different fields than {tunable}")
    state = jax.tree.map(jnp.asarray, {k: payload[k] for k in ("theta", "opt_state", "g")})
    state.update({k: payload[k] for k in ("c", "iteration", "j0", "history")})
    state["best"] = (float(payload["best"][0]), jax.tree.map(jnp.asarray, payload["best"][1]))
    state["c"], state["j0"] = float(state["c"]), float(state["j0"])
    state["iteration"] = int(state["iteration"])
    state["history"] = {k: list(v) for k, v in state["history"].items()}
    return state
