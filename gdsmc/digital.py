"""The digital loop: the controller sampled at its own rate, between actuators and sensors
and behind a state estimator, as it runs on hardware (`simulate(..., sample_time=T)`).

At each sample t_k = kT the controller measures y_k = sensor(q(t_k) + n(t_k)) (n the
`measurement` noise), updates a discrete estimator with it (or reads a continuous one),
evaluates its law on the estimate (q̂, q̂̇) with its own state x_k and the digital integral
z_k, subtracts the estimator's disturbance estimate d̂ from the generalized force and
sends the command F_k = B̂(q̂)⁻¹(u_k - d̂_k). Then, as a digital controller does
(forward Euler),

    z_{k+1} = z_k + T e_k,     x_{k+1} = x_k + T ẋ_k     (e_k = q̂_k - q_d(t_k)),

x by the controller's `discrete_update` (forward Euler unless the law defines its own).

The command is held (zero-order hold) and reaches the actuator at t_k + τ (`delay`,
0 ≤ τ ≤ T; until then the previous command acts, and before the first sample the first
command: F_{-1} = F_0). At its arrival an actuator stage takes its discrete update
(`sample`, e.g. `RateLimit`'s slew). Between samples diffrax integrates the plant, the
actuator's continuous state (`Lag`) and a continuous estimator's state under the held
input, one solve per interval (two when 0 < τ < T), so that no step straddles a sample.
A discrete estimator's `update` at t_k gets the model acceleration under the input the
actuator received just before t_k (zero before the first command).

Saves: on the sample grid the state is read from the samples; at a time inside an
interval it is flowed from the state at the interval's (or the delayed command's) start
under the same held input, one short solve per such time (vmapped). A solve that fails
(divergence, the plant's admissible set, max_steps) fails the run: `ok` is False, the
state is frozen from there on and the saved q, q̇ past the failure are NaN.

With `sample_time=None` and an actuator, sensor or estimator, the same stages run in the
continuous loop (the law evaluated along the solve, as `ClosedLoop` does): memoryless
stages and continuous states only (`simulate` refuses a stage that needs the sample time).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, PyTree

from . import programs
from .actuators import AbstractActuator
from .dynamics import forward_dynamics
from .estimators import AbstractEstimator, ModelAcceleration, TrueState
from .linalg import matvec
from .params import is_traced
from .reaching import AbstractSampledReaching, bind_sample_time, needs_sample_time
from .sensors import AbstractSensor
from .simulate import (
    DEFAULT_SAVE_POINTS,
    ClosedLoop,
    FixedStep,
    Trajectory,
    _fixed_adjoint,
    _fixed_solver,
    _Held,
    _step_counts,
    _stepping,
    _stop_conditions,
    _trajectory_tree,
    pid_controller,
)

# A save time within this relative distance of a sample time is read at that sample.
_ON_GRID = 1e-9
# Reverse mode's checkpoints per solve, for a `RecursiveCheckpointAdjoint()` left at its
# default (which sizes them for `max_steps`, ~1000): an interval takes a few steps, and
# on the arm's 1 kHz step test 4 compiled in about half the time and ran the gradient
# ~20x faster than the default (benchmarks/README.md, "The digital loop's default solver").
_CHECKPOINTS = 4


class _State(NamedTuple):
    """What a solve integrates: q, q̇; the integral z and the controller's state x (the
    continuous loop's; the sampled loop updates them at the samples: () there); the
    actuator's state; a continuous estimator's state (() for a discrete one)."""

    q: Array
    qd: Array
    z: PyTree
    x: PyTree
    act: PyTree
    est: PyTree


class _Carry(NamedTuple):
    """The sampled loop between samples: the solved state, the controller's discrete
    state (z, x, a discrete estimator's state), the previous command (for the delay),
    the last input the actuator received (a discrete estimator's model input), and how
    the solves went."""

    state: _State
    z: Array
    x: PyTree
    est: PyTree
    F_prev: Array
    F_sent: Array
    ok: Array
    result: diffrax.RESULTS
    admissible: Array
    t_fail: Array
    steps: Array


class _Record(NamedTuple):
    """One sample: what the controller computed and used, and the state at the start of
    each of the interval's solves with that solve's held input."""

    F: Array
    u: Array
    S: Array
    e: Array
    q_hat: Array
    qd_hat: Array
    d_hat: Array
    z: Array
    x: PyTree
    est: PyTree
    starts: _State | None = None
    G: Array | None = None


class DigitalLoop(eqx.Module):
    """The closed loop with its hardware: `loop`'s plant, law and signals, an `actuator`
    between the command and the plant, a `sensor` on the measured q, an `estimator` for
    what the law sees, and the `sample_time` (None: the continuous law) and `delay`."""

    loop: ClosedLoop
    actuator: AbstractActuator | None
    sensor: AbstractSensor | None
    estimator: AbstractEstimator
    sample_time: float | None = eqx.field(static=True)
    delay: float = eqx.field(static=True, default=0.0)

    @property
    def plant(self):
        return self.loop.plant

    @property
    def model(self):
        return self.loop.plant if self.loop.model is None else self.loop.model

    def segments(self) -> tuple[tuple[float, float | None, bool, bool], ...]:
        """Each solve of a sample interval: (start offset, end offset (None: the next
        sample), whether it holds the previous command, whether a command arrives at
        its start)."""
        T, tau = self.sample_time, self.delay
        if tau == 0:
            return ((0.0, None, False, True),)
        if tau == T:
            return ((0.0, None, True, True),)
        return ((0.0, tau, True, False), (tau, None, False, True))

    def measured(self, t, q, noise=None):
        """y = sensor(q + n(t)), what the controller and the estimator measure."""
        if noise is None and self.loop.measurement is not None:
            noise = self.loop.measurement(t)
        y = q if noise is None else q + noise
        return y if self.sensor is None else self.sensor.measure(y)

    def observe(self, t, q, qd, est, noise=None):
        """(y, Estimate) at t from the estimator state `est`."""
        y = self.measured(t, q, noise)
        return y, self.estimator.estimate(est, y, qd)

    def applied(self, act, F):
        """The actuator's output, the inputs the plant receives, for the input F."""
        return F if self.actuator is None else self.actuator.output(act, F)

    def rates(self, t, s: _State, F_in, held: _Held) -> _State:
        """d s/dt. `F_in`: the held actuator input (the sampled loop); None: the law's
        command at (t, s) (the continuous loop; `held` a `FixedStep`'s held values)."""
        dz, dx, est_rate = (), (), ()
        continuous_estimator = bool(jax.tree.leaves(s.est))
        if F_in is None:
            y, E = self.observe(t, s.q, s.qd, s.est, held.n)
            F_in, _, _, dz, dx = self.loop.control(t, E.q, E.qd, s.z, s.x, E.d)
            if held.F is not None:
                F_in, dx, dz = held.F, held.dx, held.e
        elif continuous_estimator:
            y = self.measured(t, s.q, held.n)
        if continuous_estimator:
            est_rate = self.estimator.derivative(s.est, y, ModelAcceleration(self.model, F_in))
        act_rate = () if self.actuator is None else self.actuator.derivative(s.act, F_in)
        Q = matvec(self.plant.input_matrix(s.q), self.applied(s.act, F_in))
        if self.loop.disturbance is not None:
            Q = Q + (self.loop.disturbance(t) if held.d is None else held.d)
        qdd = forward_dynamics(self.plant, s.q, s.qd, Q)
        return _State(s.qd, qdd, dz, dx, act_rate, est_rate)

    def sample(self, t, c: _Carry) -> tuple[_Record, _Carry]:
        """The controller at the sample time t: measure, estimate, command; then z one
        forward-Euler step on, x by the controller's `discrete_update`."""
        T, s = self.sample_time, c.state
        y = self.measured(t, s.q)
        est = c.est
        if self.estimator.discrete:
            est = self.estimator.update(est, y, ModelAcceleration(self.model, c.F_sent), T)
        E = self.estimator.estimate(est if self.estimator.discrete else s.est, y, s.qd)
        F, u, S, e, _ = self.loop.control(t, E.q, E.qd, c.z, c.x, E.d)
        d_hat = jnp.zeros_like(E.q) if E.d is None else E.d
        record = _Record(F, u, S, e, E.q, E.qd, d_hat, c.z, c.x, est)
        q_d, qd_d, _ = self.loop.reference(t)
        x = self.loop.controller.discrete_update(E.q, E.qd, q_d, qd_d, c.z, c.x, T)
        return record, c._replace(z=c.z + T * e, x=x, est=est)

    def arrive(self, s: _State, G) -> _State:
        """The state once the input G arrives at the actuator (its `sample`)."""
        if self.actuator is None:
            return s
        return s._replace(act=self.actuator.sample(s.act, G, self.sample_time))


class _Field(eqx.Module):
    """The right-hand side on a flat state (a `_State`'s leaves: diffrax's buffers hold
    arrays only), with the held input `F_in` (None: the continuous law)."""

    dl: DigitalLoop
    treedef: object = eqx.field(static=True)
    F_in: Array | None = None

    # what `_jump_ts` and a `FixedStep` step read of the loop
    @property
    def reference(self):
        return self.dl.loop.reference

    @property
    def disturbance(self):
        return self.dl.loop.disturbance

    @property
    def measurement(self):
        return self.dl.loop.measurement

    def state(self, y) -> _State:
        return jax.tree.unflatten(self.treedef, y)

    def law(self, t, y, noise=None):
        """What a `FixedStep(hold=True)` step samples (the continuous loop only)."""
        s = self.state(y)
        _, E = self.dl.observe(t, s.q, s.qd, s.est, noise)
        return self.dl.loop.control(t, E.q, E.qd, s.z, s.x, E.d)

    def __call__(self, t, y, args):
        return _rates(self, t, y, args)

    def flat_rates(self, t, y, args):
        held = args if isinstance(args, _Held) else _Held()
        rates, treedef = jax.tree.flatten(self.dl.rates(t, self.state(y), self.F_in, held))
        if treedef != self.treedef:
            raise ValueError(
                f"the closed loop's rates have the structure {treedef}, its state "
                f"{self.treedef}: an actuator's, estimator's or controller's derivative "
                "must have the structure of its state"
            )
        return tuple(rates)


# jitted for the reason `ClosedLoop.__call__` is: one trace of the right-hand side per
# signature, however often diffrax re-traces it
_rates = eqx.filter_jit(lambda field, t, y, args: field.flat_rates(t, y, args))


class _Stepper(eqx.Module):
    """How each solve of the sampled loop steps: `simulate`'s solver, tolerances, budget
    (per solve), divergence bound and adjoint; `jumps` the sampled noise's jump times
    inside the intervals (none when its sample time is a multiple of T)."""

    solver: object
    rtol: float
    atol: float
    divergence: float
    adjoint: diffrax.AbstractAdjoint
    max_steps: int = eqx.field(static=True)
    jumps: tuple = eqx.field(static=True, default=())

    def method(self, field, length: float, dtype):
        """(method, dt0, args, step-size controller, max_steps, adjoint) of a solve at
        most `length` long."""
        if isinstance(self.solver, FixedStep):
            fixed = FixedStep(self.solver.dt, hold=False, method=self.solver.method)
            steps = int(np.ceil(length / fixed.dt - _ON_GRID)) + 1
            adjoint = _fixed_adjoint(self.adjoint, steps)
            return _fixed_solver(fixed), fixed.dt, field, diffrax.ConstantStepSize(), steps, adjoint
        controller = pid_controller(self.rtol, self.atol, list(self.jumps), dtype)
        adjoint = self.adjoint
        if isinstance(adjoint, diffrax.RecursiveCheckpointAdjoint) and adjoint.checkpoints is None:
            adjoint = diffrax.RecursiveCheckpointAdjoint(checkpoints=_CHECKPOINTS)
        return self.solver, "span", None, controller, self.max_steps, adjoint

    def solve(self, dl: DigitalLoop, t0, t1, s: _State, G, length: float):
        """(state at t1, result, whether it left the admissible set, step counts) of the
        solve from s at t0 under the held input G."""
        leaves, treedef = jax.tree.flatten(s)
        field = _Field(dl, treedef, G)
        method, dt0, args, controller, max_steps, adjoint = self.method(field, length, s.q.dtype)
        if dt0 == "span":
            dt0 = jnp.where(t1 > t0, t1 - t0, length)
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(field),
            method,
            t0,
            t1,
            dt0,
            tuple(leaves),
            args,
            saveat=diffrax.SaveAt(t1=True),
            stepsize_controller=controller,
            adjoint=adjoint,
            event=diffrax.Event(stop := _stop_conditions(dl.plant, self.divergence)),
            max_steps=max_steps,
            throw=False,
        )
        new = jax.tree.unflatten(treedef, [y[-1] for y in sol.ys])
        inadmissible = sol.event_mask[1] if len(stop) > 1 else jnp.array(False)
        names = ("num_steps", "num_accepted_steps", "num_rejected_steps")
        return new, sol.result, inadmissible, jnp.stack([sol.stats[k] for k in names])


def _finite(tree) -> Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves(tree)]))


def _where(pred, a, b):
    """a where `pred` (a scalar, or one per leading index of b), else b, leaf by leaf."""

    def pick(x, y):
        p = jnp.reshape(pred, jnp.shape(pred) + (1,) * (jnp.ndim(y) - jnp.ndim(pred)))
        return jnp.where(p, x, y)

    return jax.tree.map(pick, a, b)


def _segment(dl, stepper: _Stepper, c: _Carry, t0, t1, G, length) -> _Carry:
    """The carry after the solve over [t0, t1] under G; after a failure nothing moves."""
    t1 = jnp.where(c.ok, t1, t0)
    new, result, inadmissible, steps = stepper.solve(dl, t0, t1, c.state, G, length)
    failed = c.ok & ((result != diffrax.RESULTS.successful) | ~_finite(new))
    ok = c.ok & ~failed
    return c._replace(
        state=_where(ok, new, c.state),
        ok=ok,
        result=diffrax.RESULTS.where(failed, result, c.result),
        admissible=c.admissible & ~(failed & inadmissible),
        t_fail=jnp.where(failed, t0, c.t_fail),
        steps=c.steps + steps.astype(c.steps.dtype),
    )


def _interval(dl: DigitalLoop, stepper: _Stepper, c: _Carry, times):
    """Sample k at t_k, then the solves of [t_k, t_{k+1}]: (carry at t_{k+1}, record)."""
    t0, t1 = times
    record, c = dl.sample(t0, c)
    s, starts, inputs = c.state, [], []
    for a, b, previous, arrives in dl.segments():
        G = c.F_prev if previous else record.F
        if arrives:
            s = dl.arrive(s, G)
        starts.append(s)
        inputs.append(G)
        length = (dl.sample_time if b is None else b) - a
        c = _segment(
            dl, stepper, c._replace(state=s), t0 + a, t1 if b is None else t0 + b, G, length
        )
        s = c.state
    record = record._replace(starts=_stack(starts), G=jnp.stack(inputs))
    return c._replace(F_prev=record.F, F_sent=inputs[-1]), record


def _stack(trees):
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


def _initial(dl: DigitalLoop, q0, qd0, x0) -> _Carry:
    """The carry at t = 0: the estimator from the first measurement, the actuator from
    the first command (it is already delivering it), which is also the 'previous' one."""
    y0 = dl.measured(jnp.zeros((), q0.dtype), q0)
    est0 = dl.estimator.init_state(y0)
    discrete = dl.estimator.discrete
    zeros = jnp.zeros_like(q0)
    c = _Carry(
        _State(q0, qd0, (), (), (), () if discrete else est0),
        zeros, x0, est0 if discrete else (), zeros, zeros,
        jnp.array(True), diffrax.RESULTS.successful, jnp.array(True),
        jnp.array(jnp.inf, q0.dtype), jnp.zeros(3, jnp.int32),
    )  # fmt: skip
    first, _ = dl.sample(jnp.zeros((), q0.dtype), c)
    act0 = () if dl.actuator is None else dl.actuator.init_state(first.F)
    return c._replace(state=c.state._replace(act=act0), F_prev=first.F)


@eqx.filter_jit
def _solve_sampled(dl: DigitalLoop, q0, qd0, x0, ts, grid, stepper: _Stepper, flows: bool):
    c = _initial(dl, q0, qd0, x0)
    # remat: reverse mode keeps one carry per sample, not every solve's checkpoints
    body = jax.checkpoint(lambda c, times: _interval(dl, stepper, c, times))
    c, records = jax.lax.scan(body, c, (grid[:-1], grid[1:]))
    last, _ = dl.sample(grid[-1], c)
    G = c.F_prev if dl.segments()[0][2] else last.F
    s = dl.arrive(c.state, G) if dl.segments()[0][3] else c.state
    n_seg = len(dl.segments())
    last = last._replace(starts=_stack([s] * n_seg), G=jnp.stack([G] * n_seg))
    records = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), records, last)
    return _saved(dl, stepper, records, c, ts, grid, flows)


def _on_samples(r, xp):
    """Whether times r, in samples (t / T), fall on a sample time: the one rule
    `_save_index` (which reads such saves) and `_needs_flows` (whether any save must be
    flowed) share; `xp` is numpy or jax.numpy."""
    k = xp.round(r)
    return xp.abs(r - k) <= _ON_GRID * xp.maximum(k, 1.0)


def _save_index(dl: DigitalLoop, ts, grid):
    """(k, j, on): each save time's interval k, solve j inside it, and whether it is the
    sample time t_k itself (read, not flowed)."""
    r = ts / dl.sample_time
    on = _on_samples(r, jnp)
    k = jnp.round(r)
    k = jnp.clip(jnp.where(on, k, jnp.floor(r)), 0, grid.shape[0] - 1).astype(jnp.int32)
    j = jnp.zeros_like(k)
    if len(dl.segments()) > 1:
        j = (~on & (ts - grid[k] >= dl.delay)).astype(jnp.int32)
    return k, j, on


def _saved(dl, stepper, records: _Record, c: _Carry, ts, grid, flows: bool) -> Trajectory:
    """The trajectory at the save times `ts` from the samples' records."""
    k, j, on = _save_index(dl, ts, grid)
    s = jax.tree.map(lambda a: a[k, j], records.starts)
    G = records.G[k, j]
    if flows:
        offsets = jnp.asarray([seg[0] for seg in dl.segments()], ts.dtype)
        t0 = grid[k] + offsets[j]
        t = jnp.where(ts > c.t_fail, t0, jnp.maximum(ts, t0))  # nothing to flow past a failure

        def flow(t0, t, s, G):
            return stepper.solve(dl, t0, t, s, G, dl.sample_time)[0]

        s = _where(on, s, jax.vmap(flow)(t0, t, s, G))
    held = jax.tree.map(lambda a: a[k], records._replace(starts=None, G=None))
    past = ts > c.t_fail
    q, qd = _where(past, jnp.nan, s.q), _where(past, jnp.nan, s.qd)
    q_d = jax.vmap(lambda t: dl.loop.reference(t)[0])(ts)
    finite = _finite((q, qd, held.z, held.F, held.x))
    names = ("num_steps", "num_accepted_steps", "num_rejected_steps")
    return Trajectory(
        ts, q, qd, held.z, held.F, held.u, held.S, q - q_d, held.e, c.ok & finite,
        c.admissible, c.result, dict(zip(names, c.steps, strict=True)), held.x,
        F_applied=jax.vmap(dl.applied)(s.act, G),
        q_hat=held.q_hat, qd_hat=held.qd_hat, d_hat=held.d_hat,
        estimator_state=held.est if dl.estimator.discrete else s.est,
        actuator_state=s.act,
    )  # fmt: skip


@eqx.filter_jit
def _solve_continuous(dl: DigitalLoop, q0, qd0, x0, ts, t1, integration):
    solver, rtol, atol, max_steps, divergence, adjoint, substeps = integration
    s = _State(q0, qd0, jnp.zeros_like(q0), x0, (), dl.estimator.init_state(dl.measured(0.0, q0)))
    if dl.actuator is not None:
        _, E = dl.observe(0.0, q0, qd0, s.est)
        F0 = dl.loop.control(0.0, E.q, E.qd, s.z, s.x, E.d)[0]
        s = s._replace(act=dl.actuator.init_state(F0))
    leaves, treedef = jax.tree.flatten(s)
    field = _Field(dl, treedef)
    method, dt0, args, controller, max_steps = _stepping(
        field, solver, ts.dtype, t1, rtol, atol, max_steps, substeps
    )
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field), method, 0.0, t1, dt0, tuple(leaves), args,
        saveat=diffrax.SaveAt(ts=ts), stepsize_controller=controller, adjoint=adjoint,
        event=diffrax.Event(stop := _stop_conditions(dl.plant, divergence)),
        max_steps=max_steps, throw=False,
    )  # fmt: skip
    return _continuous_trajectory(dl, sol, jax.tree.unflatten(treedef, sol.ys), len(stop), substeps)


def _continuous_trajectory(dl, sol, s: _State, n_stop: int, substeps: int) -> Trajectory:
    """The continuous staged loop's trajectory: the law at every saved state."""

    def outputs(t, s):
        _, E = dl.observe(t, s.q, s.qd, s.est)
        F, u, S, e, _ = dl.loop.control(t, E.q, E.qd, s.z, s.x, E.d)
        d_hat = jnp.zeros_like(E.q) if E.d is None else E.d
        return F, u, S, e, E.q, E.qd, d_hat, dl.applied(s.act, F)

    F, u, S, e_measured, q_hat, qd_hat, d_hat, F_applied = jax.vmap(outputs)(sol.ts, s)
    q_d = jax.vmap(lambda t: dl.loop.reference(t)[0])(sol.ts)
    ok = (sol.result == diffrax.RESULTS.successful) & _finite((s.q, s.qd, s.z, F, s.x))
    admissible = ~sol.event_mask[1] if n_stop > 1 else jnp.array(True)
    names = ("num_steps", "num_accepted_steps", "num_rejected_steps")
    return Trajectory(
        sol.ts, s.q, s.qd, s.z, F, u, S, s.q - q_d, e_measured, ok, admissible, sol.result,
        {k: sol.stats[k] * substeps for k in names}, s.x,
        F_applied=F_applied, q_hat=q_hat, qd_hat=qd_hat, d_hat=d_hat,
        estimator_state=s.est, actuator_state=s.act,
    )  # fmt: skip


def default_solver(noisy: bool = False) -> diffrax.AbstractSolver:
    """The solver of the sampled loop's intervals when `simulate` is given none.

    Between samples the command is held, so the loop's stiff boundary-layer mode (the
    law's feedback, ~-20000/s on the arm's step test) is not in the interval's dynamics:
    what is left is the plant's own, which an explicit method steps at its accuracy
    (benchmarks/README.md compares it with `Rodas5P`)."""
    return diffrax.Tsit5()


def default_ts(t1: float, sample_time: float) -> np.ndarray:
    """The sampled loop's default save grid: every j-th sample time, j the largest
    divisor of the number of samples K not above K / 1000 (so 1001 points for K =
    1000 j, and never more than ~2000: on the grid, no save needs a solve of its own)."""
    K = int(round(t1 / sample_time))
    most = max(1, K // (DEFAULT_SAVE_POINTS - 1))
    j = max(d for d in range(1, most + 1) if K % d == 0)
    return np.arange(0, K + 1, j) * sample_time


def check_digital(where, t1, solver, controller, sample_time, delay, actuator, sensor,
                  estimator) -> None:  # fmt: skip
    """Refuse (a `ValueError` starting with `where`, naming the argument and its value)
    what the digital loop cannot run: a stage of the wrong kind; without `sample_time`, a
    delay, a stage or law that needs it; with it, T ≤ 0, τ outside [0, T], t1 not a
    whole number of samples, a `FixedStep` whose dt does not divide T and τ."""
    kinds = (
        ("actuator", actuator, AbstractActuator, "gdsmc.actuators.AbstractActuator"),
        ("sensor", sensor, AbstractSensor, "gdsmc.sensors.AbstractSensor"),
        ("estimator", estimator, AbstractEstimator, "gdsmc.estimators.AbstractEstimator"),
    )
    for name, value, cls, path in kinds:
        if value is not None and not isinstance(value, cls):
            raise ValueError(f"{where}: {name} must be a {path}, got {value!r}")
    if sample_time is None:
        _check_continuous(where, controller, delay, actuator, estimator)
        return
    T = _time(where, "sample_time", sample_time, positive=True)
    tau = _time(where, "delay", delay)
    if not 0 <= tau <= T:
        raise ValueError(
            f"{where}: delay must be in [0, sample_time={T!r}] (the command computed at "
            f"t_k reaches the actuator at t_k + delay, within the sample), got {delay!r}"
        )
    if not is_traced(t1) and _step_counts([float(t1)], T) is None:
        raise ValueError(
            f"{where}: t1={t1!r} must be a whole number of sample_time={T!r} samples "
            "(the sampled loop runs whole sample intervals)"
        )
    if isinstance(solver, FixedStep):
        for name, value in (("sample_time", T), ("delay", tau)):
            if value > 0 and _step_counts([value], solver.dt) is None:
                raise ValueError(
                    f"{where}: FixedStep.dt={solver.dt!r} must divide {name}={value!r} "
                    "(a step must not straddle a sample or the delayed command's arrival)"
                )
    try:
        bind_sample_time(controller, T)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None


def _check_continuous(where, controller, delay, actuator, estimator) -> None:
    """The continuous loop's refusals: a delay, and what runs only at samples."""
    if _time(where, "delay", delay) != 0:
        raise ValueError(
            f"{where}: delay={delay!r} needs sample_time (the command computed at a "
            "sample t_k reaches the actuator at t_k + delay)"
        )
    needs = []
    if actuator is not None and actuator.needs_sample_time:
        needs.append(f"the actuator {type(actuator).__name__}")
    if estimator is not None and estimator.discrete:
        needs.append(f"the discrete estimator {type(estimator).__name__}")
    if needs_sample_time(controller):
        laws = jax.tree.leaves(controller, is_leaf=_is_sampled)
        names = sorted({type(x).__name__ for x in laws if _is_sampled(x)})
        needs.append(f"the controller's discrete-time law {', '.join(names)}")
    if needs:
        raise ValueError(
            f"{where}: {' and '.join(needs)} runs once per sample: it needs "
            "sample_time=T (the sampled loop), got sample_time=None"
        )


def _is_sampled(x) -> bool:
    return isinstance(x, AbstractSampledReaching)


def _time(where: str, name: str, value, positive: bool = False) -> float:
    """`value` as a finite float >= 0 (> 0 if `positive`), a concrete real scalar, else a
    `ValueError` naming it."""
    ok = not (is_traced(value) or isinstance(value, bool | str)) and np.ndim(value) == 0
    try:
        x = float(value) if ok else np.nan
    except (TypeError, ValueError):
        x = np.nan
    if not (np.isfinite(x) and (x > 0 if positive else x >= 0)):
        rule = "> 0" if positive else ">= 0"
        raise ValueError(f"{where}: {name} must be a finite number {rule} (seconds), got {value!r}")
    return x


def check_stages(where: str, n: int, actuator, sensor, estimator) -> None:
    """Each stage's parameters are scalars or one per coordinate (n inputs, n
    coordinates: the loop's input matrix is square)."""
    for stage in (actuator, sensor, estimator):
        if stage is None:
            continue
        try:
            stage.check(n)
        except ValueError as err:
            raise ValueError(f"{where}: {err} (the plant has n = {n} coordinates)") from None


def solve(loop: ClosedLoop, stages, sample_time, delay, q0, qd0, x0, ts, t1, integration):
    """The digital (or staged continuous) loop's `Trajectory`: what `simulate` runs when
    given a `sample_time`, an actuator, a sensor or an estimator.

    **Arguments:** `loop` the `ClosedLoop`; `stages` (actuator, sensor, estimator), each
    possibly None; `sample_time` (None: the continuous law), `delay`; the initial state
    q0, qd0 and controller state x0; the save grid `ts` and t1; `integration` = (solver,
    rtol, atol, max_steps, divergence, adjoint, substeps) as `simulate` resolved them.
    """
    actuator, sensor, estimator = stages
    estimator = TrueState() if estimator is None else estimator
    if sample_time is not None:
        sample_time, delay = float(sample_time), float(delay)
    dl = DigitalLoop(loop, actuator, sensor, estimator, sample_time, delay)
    est0 = estimator.init_state(q0)
    act0 = () if actuator is None else actuator.init_state(jnp.zeros_like(q0))
    tree = functools.partial(_trajectory_tree, x0, est0, act0)
    if sample_time is None:
        args = (dl, q0, qd0, x0, ts, t1, integration)
        return programs.call(_solve_continuous, args, tree, "simulate_staged")
    K = int(round(t1 / sample_time))
    grid = jnp.asarray(np.arange(K + 1) * sample_time, ts.dtype)
    solver, rtol, atol, max_steps, divergence, adjoint, _ = integration
    stepper = _Stepper(solver, rtol, atol, divergence, adjoint, max_steps, _inner_jumps(dl, t1))
    args = (dl, q0, qd0, x0, ts, grid, stepper, _needs_flows(dl, ts))
    return programs.call(_solve_sampled, args, tree, "simulate_sampled")


def _needs_flows(dl: DigitalLoop, ts) -> bool:
    """Whether a save time falls inside a sample interval (a traced grid: assume so)."""
    if is_traced(ts):
        return True
    return not bool(np.all(_on_samples(np.asarray(ts, dtype=float) / dl.sample_time, np)))


def _inner_jumps(dl: DigitalLoop, t1: float) -> tuple[float, ...]:
    """The jump times of the sampled noise inside the solves (off every sample time and
    every delayed arrival): the adaptive steps must land on them. The reference is read
    only at the samples."""
    T, bounds = dl.sample_time, np.asarray([a for a, *_ in dl.segments()] + [dl.sample_time])
    inner = []
    for signal in (dl.loop.disturbance, dl.loop.measurement):
        if not hasattr(signal, "jump_ts"):
            continue
        for t in np.asarray(signal.jump_ts(t1), dtype=float):
            position = t - np.floor(t / T) * T  # in [0, T)
            if 0 < t < t1 and np.min(np.abs(position - bounds)) > _ON_GRID * max(t, T):
                inner.append(float(t))
    return tuple(sorted(set(inner)))
