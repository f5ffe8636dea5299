"""The closed loop, integrated by diffrax: the one place gdsmc builds a solve.

State y = (q, q̇, z, x) with z = ∫ e dt and x the controller's own state (a pytree),
or y = (q, q̇, z) for a stateless controller (diffrax's save buffers cannot hold an empty
pytree, and the solve of a stateless law stays exactly what it was). Plant (true arm):

    D(q) q̈ + bias(q, q̇) = B(q) F + d(t),     F = controller(model, q + n(t), q̇, ref(t), z, x)
    ẋ = controller.state_derivative(q + n(t), q̇, ref(t), z, x)

with the controller's `model` (default: the plant itself, the certain case), an optional
input disturbance d(t) on the generalized forces and optional measurement noise n(t).
"""

from __future__ import annotations

import warnings
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, PRNGKeyArray, PyTree

from . import programs, reaching
from .controllers import AbstractController
from .disturbances import BandLimitedWhiteNoise, noise_for_std
from .dynamics import Plant, forward_dynamics, solve_input
from .linalg import matvec
from .params import is_traced
from .references import AbstractReference
from .rkc import RKC
from .rosenbrock import Rodas5P

# The default grid: 1001 uniform samples on [0, t1] (10 ms on the 10 s step test), enough
# for the metrics and the cost, cheap to save.
DEFAULT_SAVE_POINTS = 1001
# A run whose |q| or |q̇| exceeds this is stopped and failed, on any plant: far above any
# physical state of the arm (metres, radians, m/s). A plant can also say where its states
# stop being physical (`admissible`, as `ContinuumArm` does), which catches a divergence
# long before this bound does.
DEFAULT_DIVERGENCE = 1e3
# Enough for a 10 s run with 40% noise (~100 steps per 5 ms noise sample) with room.
DEFAULT_MAX_STEPS = 500_000


class RK4(diffrax.AbstractERK):
    """The classical 4th-order Runge-Kutta method (Simulink's ode4), fixed step only."""

    tableau: ClassVar[diffrax.ButcherTableau] = diffrax.ButcherTableau(
        c=np.array([0.5, 0.5, 1.0]),
        b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
        b_error=np.zeros(4),
        a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
    )
    interpolation_cls: ClassVar = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

    def order(self, terms):
        return 4


class _Held(eqx.Module):
    """What a `FixedStep` step holds constant over the step (None: evaluated per stage)."""

    F: Array | None = None  # the control, sampled at the step's start (zero-order hold)
    dx: object = None  # the controller state's rate, sampled with it (forward Euler)
    e: Array | None = None  # z's rate, the error, sampled with it (a digital integral)
    d: Array | None = None  # a sampled (piecewise-constant) disturbance: its step's sample
    n: Array | None = None  # a sampled measurement noise: its step's sample


def _sampled(signal) -> bool:
    """A zero-order-hold signal (such as `BandLimitedWhiteNoise`): constant between
    multiples of its `sample_time`."""
    return signal is not None and hasattr(signal, "sample_time")


def _held_noise(loop, t0, t1) -> _Held:
    """The sampled noise a `FixedStep` step holds: its value inside the step, read at the
    step's midpoint (so that a step ending on a jump does not see the next sample in its
    last stage: that would make RK4 first order)."""
    mid = 0.5 * (t0 + t1)
    d = loop.disturbance(mid) if _sampled(loop.disturbance) else None
    n = loop.measurement(mid) if _sampled(loop.measurement) else None
    return _Held(None, None, None, d, n)


def _held(loop, t0, y0, noise: _Held, hold: bool) -> _Held:
    """What a `FixedStep` step holds: the sampled `noise`, and with `hold` the control, the
    controller state's rate and the error (z's rate) sampled at the step's start t0."""
    if not hold:
        return noise
    F, _, _, e, dx = loop.law(t0, y0, noise.n)
    return _Held(F, dx, e, noise.d, noise.n)


class _Holds(eqx.Module):
    """Mixed into a `FixedStep` method: each step runs with what `_held` holds (the
    method stays a subclass, not a wrapper, because diffrax picks the stage scan of its
    Runge-Kutta solvers by adjoint, which forward mode needs). args is the loop."""

    hold: bool = eqx.field(static=True, default=True)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        held = _held(args, t0, y0, _held_noise(args, t0, t1), self.hold)
        return super().step(terms, t0, t1, y0, held, solver_state, made_jump)


class _Groups(_Holds):
    """Mixed into a `FixedStep` method: one diffrax step is `substeps` steps of the
    method, in a `fori_loop` (see `_substeps`). The group lies inside one sample of every
    sampled noise, so the noise is read once for the group; the control (with `hold`)
    is still sampled at each step's start. Saves fall on group ends only, where the
    linear interpolation is the step's value."""

    substeps: int = eqx.field(static=True, default=1)
    interpolation_cls: ClassVar = diffrax.LocalLinearInterpolation

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        h = (t1 - t0) / self.substeps
        noise = _held_noise(args, t0, t1)
        method = super(_Holds, self)  # the method's own step, past `_Holds`

        def one(j, y):
            a = t0 + j * h
            held = _held(args, a, y, noise, self.hold)
            return method.step(terms, a, a + h, y, held, None, False)[0]

        y1 = jax.lax.fori_loop(0, self.substeps, one, y0)
        return y1, None, dict(y0=y0, y1=y1), None, diffrax.RESULTS.successful


class _FixedRK4(_Holds, RK4):
    """RK4 for `FixedStep`."""


class _FixedRKC(_Holds, RKC):
    """RKC for `FixedStep`."""


class _GroupedRK4(_Groups, RK4):
    """RK4 for `FixedStep`, `substeps` steps per diffrax step."""


class _GroupedRKC(_Groups, RKC):
    """RKC for `FixedStep`, `substeps` steps per diffrax step."""


# The most steps one diffrax step groups: the stop conditions (divergence, the plant's
# admissible set) are checked at group ends, so a group stays short; past ~25 steps the
# per-step overhead it saves is already small (benchmarks/README.md).
MAX_SUBSTEPS = 50


def _step_counts(times, dt) -> np.ndarray | None:
    """`times` as whole numbers of steps `dt`, or None if one is off that grid (beyond
    1e-9 relative rounding)."""
    k = np.asarray(times, dtype=float) / dt
    r = np.round(k)
    return None if np.any(np.abs(k - r) > 1e-9 * np.abs(k)) else r.astype(np.int64)


def _substeps(fixed, ts, t1, signals) -> int:
    """How many `fixed.dt` steps one diffrax step takes: the most (up to `MAX_SUBSTEPS`)
    whose group ends include every save time and t1 and whose groups each lie inside one
    sample of every sampled signal; 1 when `ts` is traced or off the step grid.

    diffrax's step loop costs a fixed-step solve more than its right-hand sides: the save
    and event bookkeeping of every step, and a noise draw (a threefry loop) per step.
    Grouped, the same steps compute the same states to rounding (1e-14)."""
    if not fixed.group or is_traced(ts):
        return 1
    marks = [np.asarray(ts, dtype=float).ravel(), [float(t1)]]
    marks += [[float(s.sample_time)] for s in signals if _sampled(s)]
    steps = _step_counts(np.concatenate(marks), fixed.dt)
    if steps is None:
        return 1
    g = int(np.gcd.reduce(steps))
    return max((n for n in range(1, MAX_SUBSTEPS + 1) if g % n == 0), default=1)


def _fixed_solver(fixed, substeps: int = 1) -> diffrax.AbstractSolver:
    """The diffrax solver that runs a `FixedStep`, `substeps` of its steps per diffrax step."""
    rkc = isinstance(fixed.method, RKC)
    method = (fixed.method.stages, fixed.method.damping) if rkc else ()
    if substeps > 1:
        cls = _GroupedRKC if rkc else _GroupedRK4
        return cls(*method, hold=fixed.hold, substeps=substeps)
    return (_FixedRKC if rkc else _FixedRK4)(*method, hold=fixed.hold)


def _fixed_max_steps(fixed, substeps: int, t1: float) -> int:
    """The diffrax steps a `FixedStep` solve over [0, t1] takes (one more for rounding)."""
    return int(np.ceil(t1 / (fixed.dt * substeps))) + 1


_warned_checkpoints: set = set()


def _fixed_adjoint(adjoint, steps: int):
    """`adjoint` for a `FixedStep` solve of `steps` diffrax steps: a
    `RecursiveCheckpointAdjoint` stores a checkpoint per step, whatever its `checkpoints`.

    diffrax 0.7's binomial checkpointing (any `checkpoints` below the number of steps)
    gives wrong reverse-mode gradients when the save times fall on the ends of
    constant-size steps, as every `FixedStep` save does (a pure-diffrax repro:
    benchmarks/README.md, "Upstream issues"); a checkpoint per step is exact. A smaller
    value is raised with a `UserWarning` (once per value and step count)."""
    if not isinstance(adjoint, diffrax.RecursiveCheckpointAdjoint):
        return adjoint
    given = adjoint.checkpoints
    if given is not None and given < steps and (given, steps) not in _warned_checkpoints:
        _warned_checkpoints.add((given, steps))
        warnings.warn(
            f"FixedStep: RecursiveCheckpointAdjoint(checkpoints={given}) raised to "
            f"checkpoints={steps}, one per step of this solve: diffrax's binomial "
            "checkpointing gives wrong reverse-mode gradients when the save times fall on "
            "the ends of constant-size steps (2.3% off in a 50-step pure-diffrax repro, "
            "benchmarks/README.md); a checkpoint per step is exact",
            UserWarning,
            stacklevel=3,
        )
    return diffrax.RecursiveCheckpointAdjoint(checkpoints=steps)


class FixedStep(eqx.Module):
    """Fixed-step classical RK4 with step `dt` (seconds), like Simulink's ode4, with the
    controller sampled at each step and its output held over the step (a digital
    controller at 1/dt Hz, zero-order hold).

    The controller's own state (super-twisting's v, an adaptive gain) and the integral z
    of the error are updated as a digital controller does: their rates are sampled with
    the control and held over the step, i.e. forward Euler at dt (a digital PID's
    z_{k+1} = z_k + dt e_k).

    This is what the discontinuous "sign" law needs: adaptive steps cannot resolve
    chattering, and evaluating sgn(S) inside the RK4 stages lets opposite-signed stages
    cancel, which hides it. Sample-and-hold makes the chattering physical: the sign law
    switches at most once per step, as on a real controller.

    `hold=False`: plain RK4 of the continuous-time loop, the law evaluated in every stage
    (what a hand-written fixed-step integrator does; `benchmarks/` compares it with numba).

    Explicit RK4 is stable only for |dt λ| < 2.78 over the closed loop's eigenvalues λ.
    The SMC's boundary layer makes the loop stiff: with the experiments' gains (K_θ = 1,
    φ = 0.2) the loop at the target has λ ≈ -20000/s, so dt must be below ~0.14 ms. At
    1 ms that mode is unstable and the tanh saturation bounds it into a wrong answer, not
    a failed solve: θ3 stalls 0.06 rad off target, the tanh changing sign between RK4's
    stages so that their increments cancel. The adaptive default solvers have no such
    limit.

    Sampled noise (a disturbance or measurement with a `sample_time`, such as
    `BandLimitedWhiteNoise`) is held at its value inside each step, so `dt` must divide
    the sample time: then no step straddles a jump and RK4 keeps its 4th order.

    Steps are grouped: when the save times `ts` and t1 fall on the step grid, one diffrax
    step runs up to `MAX_SUBSTEPS` of them in a loop (the most whose group ends include
    every save time and whose groups lie inside one noise sample). The states are those
    of stepping one by one, to rounding (1e-14), at ~1.5x less cost (diffrax's per-step
    save and event bookkeeping and the noise draw are paid once a group:
    `benchmarks/README.md`); the stop conditions (divergence, the plant's admissible set)
    are checked at group ends, and `stats` counts steps of `dt`. The default `ts`, every
    step, leaves every step on its own, and so does `group=False`.

    Reverse mode (`diffrax.RecursiveCheckpointAdjoint`, `simulate`'s default) stores a
    checkpoint at every diffrax step (every group), whatever `checkpoints` it is given:
    diffrax's binomial checkpointing, which a smaller `checkpoints` selects, gives wrong
    gradients when the save times fall on the ends of constant-size steps, as they do
    here. A smaller value is raised to one per step, with a `UserWarning`.

    `method`: the fixed-step method, default `RK4()`; `gdsmc.RKC(stages, damping)` is a
    stabilised explicit method whose stable step grows like the square of its stages
    (`gdsmc.rkc`): on the noisy step test, 0.2 ms with 4 stages gave the headline
    metrics within 1.4e-4 of a tight solve with half the right-hand sides of RK4 at
    0.1 ms (`benchmarks/noisy_curve.py`).
    """

    dt: float = eqx.field(static=True)
    hold: bool = eqx.field(static=True, default=True)
    method: RK4 | RKC = eqx.field(static=True, default=RK4())
    group: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        if not self.dt > 0:
            raise ValueError(f"FixedStep.dt must be > 0, got {self.dt}")
        if not isinstance(self.group, bool):
            raise ValueError(f"FixedStep.group must be True or False, got {self.group!r}")
        if type(self.method) not in (RK4, RKC):
            raise ValueError(f"FixedStep.method must be RK4() or RKC(...), got {self.method!r}")


class Trajectory(eqx.Module):
    """A closed-loop run on the saved grid `ts` (T,).

    `q`, `qd`, `z` (T, n) the state; `controller_state` the controller's own state (its
    `init_state` pytree, each leaf with a leading T axis; `()` for a stateless law);
    `e` (T, n) = q - q_d, the true tracking error, what the metrics and the cost measure.

    What the controller saw, the law evaluated at the saved states from the measured
    q + n(t) (with `measurement` noise n; the true q without): `F` (T, m) actuator inputs,
    `u` (T, n) generalized forces, `S` (T, n) the sliding surface, and `e_measured` (T, n)
    = q + n - q_d, the error it measured (equal to `e` without measurement noise). z is
    the controller's integral of it, z = ∫ e_measured dt.

    The loop's hardware (`simulate`'s `actuator`, `sensor`, `estimator`): `F_applied`
    (T, m) the actuator's output, the inputs the plant receives (`F` without an
    actuator); `q_hat`, `qd_hat` (T, n) the estimate the controller used (the measured
    q and the true q̇ without an estimator), `d_hat` (T, n) its disturbance estimate
    (zeros for none); `estimator_state`, `actuator_state` their states (pytrees, each
    leaf with a leading T axis; `()` for none). In the sampled loop (`sample_time`) `F`,
    `u`, `S`, `e_measured`, `z`, `controller_state`, `q_hat`, `qd_hat`, `d_hat` (and a
    discrete estimator's state) are the values held over the sample interval that
    contains t (at a sample time t_k: those computed at t_k); q, q̇, `e`, `F_applied`
    and the continuous states are those at t.

    `ok`: the solve succeeded and every saved value is finite;
    `admissible`: False when the run was stopped because the plant left its `admissible`
    set (always True for a plant without one); `result` the diffrax result; `stats` the
    solver's step counts.
    """

    ts: Float[Array, " T"]
    q: Float[Array, "T n"]
    qd: Float[Array, "T n"]
    z: Float[Array, "T n"]
    F: Float[Array, "T m"]
    u: Float[Array, "T n"]
    S: Float[Array, "T n"]
    e: Float[Array, "T n"]
    e_measured: Float[Array, "T n"]
    ok: Bool[Array, ""]
    admissible: Bool[Array, ""]
    result: diffrax.RESULTS
    stats: dict
    controller_state: PyTree = ()
    F_applied: Float[Array, "T m"] | None = None
    q_hat: Float[Array, "T n"] | None = None
    qd_hat: Float[Array, "T n"] | None = None
    d_hat: Float[Array, "T n"] | None = None
    estimator_state: PyTree = ()
    actuator_state: PyTree = ()


class ClosedLoop(eqx.Module):
    """The closed-loop vector field and the control law along it."""

    plant: Plant
    controller: AbstractController
    reference: AbstractReference
    # None: the certain case, the controller's model is the plant. Kept None rather than a
    # second copy so that XLA sees one set of parameters and shares D(q), bias(q, q̇)
    # between the controller and the plant.
    model: Plant | None = None
    disturbance: eqx.Module | None = None
    measurement: eqx.Module | None = None

    def law(self, t, y, noise=None):
        """(F, u, S, e) at time t and state y, as the controller sees it (`noise`: the
        measurement noise's value, if already known), and the controller state's rate."""
        q, qd, z, x = _unpack(y)
        if noise is None and self.measurement is not None:
            noise = self.measurement(t)
        q_meas = q if noise is None else q + noise
        return self.control(t, q_meas, qd, z, x)

    def control(self, t, q, qd, z, x, d=None):
        """(F, u, S, e, ẋ): the law at time t on the state the controller sees, q and q̇
        (measured or estimated), with the integral z and its own state x; `d` a
        disturbance estimate (generalized forces) subtracted from u before it is mapped to
        the actuators. e = q - q_d, the error it sees."""
        q_d, qd_d, qdd_d = self.reference(t)
        c = self.controller
        m = self.plant if self.model is None else self.model
        u = c.generalized_force(m, q, qd, q_d, qd_d, qdd_d, z, x)
        if d is not None:
            u = u - d
        F = solve_input(m, q, u)
        S = c.sliding_surface(q, qd, q_d, qd_d, z)
        dx = c.state_derivative(q, qd, q_d, qd_d, z, x)
        return F, u, S, q - q_d, dx

    def __call__(self, t, y, args):
        # A nested jit: diffrax and lineax re-trace the vector field many times (each
        # implicit stage's linearisation, every while-loop body, shape checks); jitted,
        # JAX traces it once per signature and reuses the jaxpr, which halves the
        # tracing time of a solve (benchmarks/compile_times.py) at no run-time cost.
        return _vector_field(self, t, y, args)

    def vector_field(self, t, y, args):
        """(q̇, q̈, e, ẋ): the closed loop's right-hand side (what `__call__` jits)."""
        q, qd = y[0], y[1]
        held = args if isinstance(args, _Held) else _Held()  # FixedStep's held values
        F, _, _, e, dx = self.law(t, y, held.n)
        if held.F is not None:
            F, dx, e = held.F, held.dx, held.e
        Q = matvec(self.plant.input_matrix(q), F)
        if self.disturbance is not None:
            Q = Q + (self.disturbance(t) if held.d is None else held.d)
        return _pack(qd, forward_dynamics(self.plant, q, qd, Q), e, dx)


def _unpack(y):
    """(q, q̇, z, x) from a closed-loop state, x = () for a stateless controller."""
    return (*y, ()) if len(y) == 3 else y


def _pack(q, qd, z, x):
    """The closed-loop state (q, q̇, z, x), or (q, q̇, z) when x has no leaves."""
    return (q, qd, z, x) if jax.tree.leaves(x) else (q, qd, z)


_vector_field = eqx.filter_jit(lambda loop, t, y, args: loop.vector_field(t, y, args))


def _stop_conditions(plant, divergence):
    """diffrax event conditions that stop (and fail) a run: |q| or |q̇| above
    `divergence`, and, if the plant defines `admissible(q, q̇)`, leaving that set."""

    def diverged(t, y, args, **kwargs):
        q, qd = y[0], y[1]
        return jnp.maximum(jnp.max(jnp.abs(q)), jnp.max(jnp.abs(qd))) > divergence

    if not hasattr(plant, "admissible"):
        return (diverged,)

    def inadmissible(t, y, args, **kwargs):
        q, qd = y[0], y[1]
        return ~plant.admissible(q, qd)

    return diverged, inadmissible


def _jump_ts(loop: ClosedLoop, t1: float) -> list[float]:
    """Where the closed loop's inputs jump in (0, t1): the reference's `jump_ts()` and
    those of any disturbance or measurement noise that defines `jump_ts(t1)` (as
    `BandLimitedWhiteNoise` does; a disturbance of your own can too)."""
    jumps = set(loop.reference.jump_ts())
    for signal in (loop.disturbance, loop.measurement):
        if hasattr(signal, "jump_ts"):
            jumps |= {float(t) for t in np.asarray(signal.jump_ts(t1)) if 0 < t < t1}
    return sorted(jumps)


def _outputs(loop: ClosedLoop, ts, ys):
    """(F, u, S, e, e_measured) on the saved grid: the law at every saved state, and the
    true error q - q_d beside the measured one."""
    F, u, S, e_measured, _ = jax.vmap(loop.law)(ts, ys)
    if loop.measurement is None:
        return F, u, S, e_measured, e_measured
    q_d = jax.vmap(lambda t: loop.reference(t)[0])(ts)
    return F, u, S, ys[0] - q_d, e_measured


def pid_controller(rtol, atol, jumps, dtype) -> diffrax.AbstractStepSizeController:
    """The adaptive solves' step-size controller: PI at `rtol`, `atol`, its steps clipped
    to land on the times `jumps` (a list, possibly empty) where an input jumps.

    A PI step-size controller: on this stiff loop, where the step sits near the explicit
    solver's stability limit or the implicit one's Newton limit, the default I-controller
    oscillates and rejects 13-16% of steps; PI (Hairer's 0.4/0.3) rejects 3-7% at equal
    or lower cost (measured on the default step test, with and without noise)."""
    controller = diffrax.PIDController(rtol=rtol, atol=atol, pcoeff=0.4, icoeff=0.3)
    if jumps:
        jump_ts = jnp.asarray(jumps, dtype=dtype)
        controller = diffrax.ClipStepSizeController(controller, jump_ts=jump_ts)
    return controller


def _stepping(loop, solver, dtype, t1, rtol, atol, max_steps, substeps):
    """(method, dt0, args, step-size controller, max_steps) of the solve of `loop` over
    [0, t1] by `solver` (a `FixedStep` passes the loop as args: its steps read the law)."""
    if isinstance(solver, FixedStep):
        ode_solver, dt0, args = _fixed_solver(solver, substeps), solver.dt * substeps, loop
        return (
            ode_solver,
            dt0,
            args,
            diffrax.ConstantStepSize(),
            _fixed_max_steps(solver, substeps, t1),
        )
    # a fixed step holds sampled noise instead of landing on its jumps
    return solver, None, None, pid_controller(rtol, atol, _jump_ts(loop, t1), dtype), max_steps


@eqx.filter_jit
def _solve(loop, y0, ts, t1, solver, rtol, atol, max_steps, divergence, adjoint, substeps):
    ode_solver, dt0, args, controller, max_steps = _stepping(
        loop, solver, ts.dtype, t1, rtol, atol, max_steps, substeps
    )
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(loop),
        ode_solver,
        0.0,
        t1,
        dt0,
        y0,
        args,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=controller,
        adjoint=adjoint,
        event=diffrax.Event(stop := _stop_conditions(loop.plant, divergence)),
        max_steps=max_steps,
        throw=False,
    )
    q, qd, z, x = _unpack(sol.ys)
    F, u, S, e, e_measured = _outputs(loop, sol.ts, sol.ys)
    finite = jnp.all(
        jnp.stack([jnp.all(jnp.isfinite(a)) for a in (q, qd, z, F, *jax.tree.leaves(x))])
    )
    ok = (sol.result == diffrax.RESULTS.successful) & finite
    admissible = ~sol.event_mask[1] if len(stop) > 1 else jnp.array(True)
    # in steps of the solver (a `FixedStep` group of `substeps` steps is one diffrax step)
    stats = {
        k: sol.stats[k] * substeps
        for k in ("num_steps", "num_accepted_steps", "num_rejected_steps")
    }
    q_hat = q if loop.measurement is None else q + jax.vmap(loop.measurement)(sol.ts)
    return Trajectory(
        sol.ts, q, qd, z, F, u, S, e, e_measured, ok, admissible, sol.result, stats, x,
        F_applied=F, q_hat=q_hat, qd_hat=qd, d_hat=jnp.zeros_like(q),
    )  # fmt: skip


def _trajectory_tree(x0, estimator_state=(), actuator_state=()):
    """The tree structure of a solve's output for a controller state like `x0` (and the
    sampled loop's estimator and actuator states)."""
    z = np.zeros(())
    stats = dict.fromkeys(("num_steps", "num_accepted_steps", "num_rejected_steps"), z)
    return jax.tree.structure(
        Trajectory(
            z,
            z,
            z,
            z,
            z,
            z,
            z,
            z,
            z,
            z,
            z,
            diffrax.RESULTS.successful,
            stats,
            x0,
            z,
            z,
            z,
            z,
            estimator_state,
            actuator_state,
        )  # fmt: skip
    )


def default_solver(noisy: bool = False) -> diffrax.AbstractSolver:
    """The solver `simulate` uses when given none, as measured on the default step test
    (`benchmarks/`; 10 s, rtol 1e-6, atol 1e-8, the experiments' gains).

    Without noise the closed loop is stiff and smooth (an eigenvalue near -20000/s at the
    target: the switching gain over the rod inertia). The Rosenbrock `Rodas5P` takes ~144
    steps (~5 ms on one core): one Jacobian and one inversion per step, no Newton
    iterations. diffrax's implicit `Kvaerno5` takes ~350 steps and 7x the time,
    `Kvaerno3` ~740, `Tsit5` ~70,000. With band-limited noise every sample time kicks the
    stiff mode and the error estimates of the stiff solvers chase each transient
    (`Rodas5P` ~7,000 steps per second of simulated time, `Kvaerno5` ~25,000); the
    explicit `Tsit5` runs at its stability limit (~10,000 cheap steps per second, more
    accurate than asked) and is 2.2x faster than `Rodas5P` (one core, 2 s noisy: 0.26
    against 0.56 s).
    """
    return diffrax.Tsit5() if noisy else Rodas5P()


# An adaptive solve needs a tolerance this many times the state's unit roundoff: below it
# rounding, not truncation, decides the error estimate and the steps shrink to nothing.
# float32, 3 s step test (Rodas5P, atol = rtol / 100): rtol 1e-6 (8 eps) took 5,213
# steps, 3e-6 (25 eps) 188, 1e-5 108 (benchmarks/README.md).
RESOLUTION_FACTOR = 20
_warned_precision: set = set()


def check_precision(dtype, rtol, atol, scale=1.0) -> bool:
    """Warn (once per dtype and tolerances, a `UserWarning`) and return False when an
    adaptive solve in `dtype` cannot meet `rtol` and `atol` for a state of magnitude
    `scale`: when atol / scale + rtol < `RESOLUTION_FACTOR` × the dtype's eps (float32:
    2.4e-6 at the default atol; float64: 4.4e-15)."""
    eps = float(jnp.finfo(dtype).eps)
    reachable = float(atol) / max(float(scale), 1e-30) + float(rtol) >= RESOLUTION_FACTOR * eps
    key = (jnp.dtype(dtype).name, float(rtol), float(atol))
    if not reachable and key not in _warned_precision:
        _warned_precision.add(key)
        floor = RESOLUTION_FACTOR * eps
        warnings.warn(
            f"simulate: rtol={rtol:g}, atol={atol:g} are below what a {key[0]} state can "
            f"resolve (eps {eps:.1e}; an adaptive solve needs rtol >= {floor:.1e}): its "
            "steps shrink until rounding stops dominating (the float32 step test at rtol "
            "1e-6 took 5,213 steps instead of 188). Turn on float64 "
            f"(jax.config.update('jax_enable_x64', True)) or pass rtol >= {floor:.1e}.",
            UserWarning,
            stacklevel=3,
        )
    return reachable


def check_closed_loop(
    where: str,
    plant: Plant,
    controller: AbstractController,
    reference: AbstractReference,
    t1: float,
    *,
    model: Plant | None = None,
    disturbance: eqx.Module | None = None,
    measurement: eqx.Module | None = None,
    q0: Float[Array, " n"] | None = None,
    ts: Float[Array, " T"] | None = None,
    solver: diffrax.AbstractSolver | FixedStep | None = None,
    sample_time: float | None = None,
    delay: float = 0.0,
    actuator: eqx.Module | None = None,
    sensor: eqx.Module | None = None,
    estimator: eqx.Module | None = None,
    qd0: Float[Array, " n"] | None = None,
    **options,
) -> None:
    """Refuse a closed loop that `simulate` cannot run, before anything is traced: a
    `ValueError` that starts with `where`, the public entry point the user called
    (`"simulate"`, `"sweep"`, `"Objective"`, `"tune"`), and names the argument.

    Refused: t1 ≤ 0; a `ts` that is not a finite, strictly increasing 1-D grid in
    [0, t1]; a `FixedStep` whose dt does not divide a sampled noise's `sample_time`; a
    non-finite q0; and, by shapes only (`jax.eval_shape`: nothing is compiled), a q0,
    reference, model, disturbance or measurement of another dimension than the plant's n
    (the size of its mass matrix), an input matrix that is not n x n (every controller
    solves B(q) F = u for the actuator inputs), and controller parameters that are
    neither scalar nor one per coordinate (`controller.init_state(n)`). The digital loop's
    (`gdsmc.digital.check_digital`): T ≤ 0, a delay outside [0, T], t1 not a whole number
    of samples, a `FixedStep` dt that does not divide T and the delay, and without
    `sample_time` a delay or a stage or law that runs once per sample; a non-finite qd0,
    and stage parameters neither scalar nor one per coordinate (`check(n)`).

    **Arguments:** `where`, then `simulate`'s arguments (`options`: its other keywords,
    not checked here). Tracers pass the value checks (their values are unknown at trace
    time) and go through the shape checks.
    """
    if not is_traced(t1) and not float(t1) > 0:
        raise ValueError(f"{where}: t1 must be > 0, got {t1}")
    if ts is not None and not is_traced(ts):
        _check_ts(where, ts, float(t1))
    if isinstance(solver, FixedStep):
        for name, signal in (("disturbance", disturbance), ("measurement", measurement)):
            if _sampled(signal) and _step_counts(signal.sample_time, solver.dt) is None:
                raise ValueError(
                    f"{where}: FixedStep.dt={solver.dt} must divide the {name}'s "
                    f"sample_time={signal.sample_time} (a step must not straddle a jump)"
                )
    from . import digital  # it builds on this module

    digital.check_digital(
        where, t1, solver, controller, sample_time, delay, actuator, sensor, estimator
    )
    q = reference.q0 if q0 is None else jnp.asarray(q0)
    for name, value in (("q0", q), ("qd0", qd0)):
        if value is not None and not is_traced(value) and not np.all(np.isfinite(value)):
            raise ValueError(f"{where}: {name} must be finite, got {np.asarray(value).tolist()}")
    stages = (actuator, sensor, estimator, None if qd0 is None else jnp.shape(qd0))
    loop = (plant, controller, reference, model, disturbance, measurement, q, q0 is None, stages)
    key = _signature(loop)
    if key is None or key not in _shapes_passed:
        _check_loop_shapes(where, *loop)
        if key is not None and len(_shapes_passed) < 1024:
            _shapes_passed.add(key)


# The abstract signatures (`_signature`) of the closed loops whose shapes passed: checked
# once, since tracing the plant for its shapes costs a fast solve's run time (~20 ms on
# the arm).
_shapes_passed: set = set()


def _signature(tree):
    """A hashable key of what shapes depend on: `tree`'s structure (static fields
    included), its arrays' shapes and dtypes and its other leaves' values; None where
    something in it is unhashable."""
    leaves, treedef = jax.tree.flatten(tree)
    key = (treedef, tuple((x.shape, x.dtype) if eqx.is_array(x) else x for x in leaves))
    try:
        hash(key)
    except TypeError:
        return None
    return key


def _check_loop_shapes(
    where, plant, controller, reference, model, disturbance, measurement, q, q0_is_reference,
    stages,
) -> None:  # fmt: skip
    """`check_closed_loop`'s shape checks (shapes only: nothing is compiled)."""
    from . import digital

    n = _plant_dimension(where, plant, q)
    shapes = {"reference.q0": jnp.shape(reference.q0)}
    if not q0_is_reference:
        shapes["q0"] = q.shape
    *modules, qd0_shape = stages
    if qd0_shape is not None:
        shapes["qd0"] = qd0_shape
    digital.check_stages(where, n, *modules)
    signals = {"disturbance": disturbance, "measurement": measurement}
    _check_shapes(where, plant, n, reference, shapes, signals)
    for role, p in (("plant", plant), ("model", model)):
        if p is not None:
            _check_input_matrix(where, role, p, n, q)
    try:
        controller.init_state(n)
    except ValueError as err:
        raise ValueError(f"{where}: {err} (the plant has n = {n} coordinates)") from None


def _check_ts(where: str, ts, t1: float) -> None:
    """Refuse a save grid that is not a finite, strictly increasing 1-D grid in [0, t1]
    (a repeated time would divide the chattering index's and the cost's Ḟ by zero)."""
    ts = np.asarray(ts, dtype=float)
    if ts.ndim != 1 or ts.size == 0:
        raise ValueError(f"{where}: ts must be a non-empty 1-D grid, got shape {ts.shape}")
    if not (np.all(np.isfinite(ts)) and ts.min() >= 0 and ts.max() <= t1):
        raise ValueError(
            f"{where}: ts must be a finite grid inside [0, t1={t1}], got {ts.size} "
            f"points in [{np.nanmin(ts)}, {np.nanmax(ts)}] "
            f"({int(np.sum(~np.isfinite(ts)))} non-finite)"
        )
    steps = np.diff(ts)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0))
        a, b = float(ts[i]), float(ts[i + 1])
        what = f"repeats t={a!r}" if a == b else f"decreases from t={a!r} to t={b!r}"
        raise ValueError(
            f"{where}: ts must be strictly increasing, but it {what} (ts[{i}] and ts[{i + 1}])"
        )


def _shape(where: str, what: str, f, *args):
    """The shapes of `f(*args)`, traced abstractly (nothing is compiled); a `ValueError`
    naming `what` if it fails on these shapes."""
    try:
        return eqx.filter_eval_shape(f, *args)
    except Exception as err:  # a user's plant or signal that cannot take these shapes
        shapes = ", ".join(str(jnp.shape(a)) for a in args if eqx.is_array(a))
        raise ValueError(f"{where}: {what} fails on inputs of shape {shapes}: {err}") from err


def _plant_dimension(where: str, plant: Plant, q) -> int:
    """The plant's n: the size of its (square) mass matrix at q."""
    name = f"{type(plant).__name__}.mass_matrix(q)"
    D = _shape(where, name, lambda p, q: p.mass_matrix(q), plant, q).shape
    if len(D) != 2 or D[0] != D[1]:
        raise ValueError(f"{where}: {name} must be a square (n, n) matrix, got shape {D}")
    return D[0]


def _check_shapes(where: str, plant: Plant, n: int, reference, shapes: dict, signals: dict):
    """`shapes` (name -> shape), the reference's q_d, q̇_d, q̈_d and the values of the
    `signals` (name -> d(t), n(t) or None) are each of shape (n,)."""
    t = jnp.zeros(())
    out = _shape(where, "reference(t)", lambda r, t: r(t), reference, t)
    if not (isinstance(out, tuple) and len(out) == 3):
        raise ValueError(f"{where}: reference(t) must return (q_d, q̇_d, q̈_d), got {out}")
    names = ("q_d", "q̇_d", "q̈_d")
    shapes = shapes | {f"reference(t)'s {k}": o.shape for k, o in zip(names, out, strict=True)}
    for name, signal in signals.items():
        if signal is not None:
            shapes[f"{name}(t)"] = _shape(where, f"{name}(t)", lambda s, t: s(t), signal, t).shape
    for name, shape in shapes.items():
        if tuple(shape) != (n,):
            raise ValueError(
                f"{where}: {name} has shape {tuple(shape)}, but the plant "
                f"({type(plant).__name__}) has n = {n} coordinates: it must have shape ({n},)"
            )


def _check_input_matrix(where: str, role: str, plant: Plant, n: int, q) -> None:
    """The `role` ("plant" or "model") has n coordinates and an n x n input matrix."""
    name = type(plant).__name__
    if role == "model":
        what = f"the model's {name}.mass_matrix(q)"
        D = _shape(where, what, lambda p, q: p.mass_matrix(q), plant, q).shape
        if D != (n, n):
            raise ValueError(
                f"{where}: the model ({name}) has a {D} mass matrix, the plant ({n}, {n}): "
                "the model must have the plant's coordinates"
            )
    B = _shape(where, f"{name}.input_matrix(q)", lambda p, q: p.input_matrix(q), plant, q).shape
    if B != (n, n):
        raise ValueError(
            f"{where}: the {role}'s input matrix {name}.input_matrix(q) has shape {B} for "
            f"n = {n} coordinates: the sliding mode controller needs a square, invertible "
            f"input matrix ({n}, {n}), one actuator input per coordinate (every controller "
            "solves B(q) F = u for its actuator inputs F); an under-actuated plant is not "
            "supported"
        )


def simulate(
    plant: Plant,
    controller: AbstractController,
    reference: AbstractReference,
    t1: float,
    *,
    model: Plant | None = None,
    disturbance: eqx.Module | None = None,
    measurement: eqx.Module | None = None,
    q0: Float[Array, " n"] | None = None,
    ts: Float[Array, " T"] | None = None,
    solver: diffrax.AbstractSolver | FixedStep | None = None,
    rtol: float = 1e-6,
    atol: float = 1e-8,
    max_steps: int = DEFAULT_MAX_STEPS,
    divergence: float = DEFAULT_DIVERGENCE,
    adjoint: diffrax.AbstractAdjoint | None = None,
    throw: bool = True,
    sample_time: float | None = None,
    delay: float = 0.0,
    actuator: eqx.Module | None = None,
    sensor: eqx.Module | None = None,
    estimator: eqx.Module | None = None,
    qd0: Float[Array, " n"] | None = None,
) -> Trajectory:
    """Integrate the closed loop from `q0` (at rest, or at velocity `qd0`) over [0, t1].

    **Arguments:**

    - `plant`: the true system (a `Plant`: `ContinuumArm` or your own).
    - `controller`: an `AbstractController` (e.g. `SlidingModeController`).
    - `reference`: an `AbstractReference`, called as `reference(t)`.
    - `t1`: the final time, seconds (> 0).
    - `model`: the controller's model of the plant; default `plant` (the certain case).
      Pass the nominal arm with a perturbed `plant` for the paper's "partly uncertain" arm.
    - `disturbance`: d(t), added to the generalized forces at the plant input, e.g.
      `BandLimitedWhiteNoise` or `relative_noise(...)`.
    - `measurement`: n(t), added to the q the controller sees.
    - `q0`: the initial configuration (at rest unless `qd0` is given, z = 0, the
      controller's state `controller.init_state(n)`); default `reference.q0`.
    - `ts`: the save grid in [0, t1]; default 1001 uniform points (for `FixedStep`, every
      step).
    - `solver`: a diffrax solver (adaptive, with a PID step-size controller at `rtol`,
      `atol`, and steps clipped to land on the disturbance's and reference's jump times)
      or `FixedStep(dt)`. Default `default_solver(noisy)`: `Rodas5P`, or `Tsit5` when
      a disturbance or measurement noise is present.
    - `rtol`, `atol`: the adaptive solver's tolerances. In float32 (JAX's default) the
      defaults are below what the state resolves: `simulate` warns once
      (`check_precision`; use rtol >= 2.4e-6, or float64).
    - `max_steps`: the adaptive solver's step budget.
    - `divergence`: the run is stopped, and fails, when |q| or |q̇| exceeds this. It is
      also stopped, and fails, when the plant defines `admissible(q, q̇)` and it turns
      False (`ContinuumArm.admissible`: a module length outside (0, 3 s0) or a bend angle
      outside (-π, π)).
    - `adjoint`: how to differentiate the solve; default diffrax's
      `RecursiveCheckpointAdjoint` (reverse mode); `diffrax.ForwardMode()` for `jax.jacfwd`.
    - `throw`: if True (default) a failed solve raises `RuntimeError` saying what failed
      and when; if False it comes back with `ok == False`.
    - `sample_time`: T (seconds), the digital loop (`gdsmc.digital`): the controller (and
      a discrete estimator) runs at t_k = kT, its command held until the next sample,
      its own state and z updated by forward Euler; t1 must be a whole number of
      samples. Each interval is one solve (`solver`'s steps never straddle a sample;
      `max_steps` is per solve; a `FixedStep`'s dt must divide T and the delay, and its
      steps integrate the plant under the held command: its `hold` plays no part).
      Default solver `gdsmc.digital.default_solver()`, default `ts` every j-th sample
      time (`gdsmc.digital.default_ts`). None: the continuous law.
    - `delay`: τ in [0, T], the command computed at t_k reaches the actuator at t_k + τ
      (τ = T: the classic one-sample delay). Needs `sample_time`.
    - `actuator`: a `gdsmc.actuators` stage (or `Chain`) between the command and the
      plant (`Trajectory.F_applied`).
    - `sensor`: a `gdsmc.sensors` sensor on the measured q + n(t) (e.g. `Quantizer`).
    - `estimator`: a `gdsmc.estimators` estimator of what the controller sees (q̂, q̂̇
      and a disturbance d̂ it subtracts); default the measured q with the true q̇.
    - `qd0`: the initial velocity (default zeros).

    **Returns:** a `Trajectory`.
    """
    check_closed_loop(
        "simulate", plant, controller, reference, t1, model=model, disturbance=disturbance,
        measurement=measurement, q0=q0, ts=ts, solver=solver, sample_time=sample_time,
        delay=delay, actuator=actuator, sensor=sensor, estimator=estimator, qd0=qd0,
    )  # fmt: skip
    from . import digital  # it builds on this module

    t1 = float(t1)
    noisy = disturbance is not None or measurement is not None
    if solver is None:
        solver = default_solver(noisy) if sample_time is None else digital.default_solver(noisy)
    if ts is None and sample_time is not None:
        ts = digital.default_ts(t1, float(sample_time))
    elif ts is None:
        num = (
            int(round(t1 / solver.dt)) + 1 if isinstance(solver, FixedStep) else DEFAULT_SAVE_POINTS
        )
        ts = np.linspace(0.0, t1, num)
    q0 = reference.q0 if q0 is None else jnp.asarray(q0)
    dtype = q0.dtype
    if not isinstance(solver, FixedStep) and not any(map(is_traced, (rtol, atol, q0))):
        check_precision(dtype, rtol, atol, float(np.max(np.abs(np.asarray(q0)), initial=1.0)))
    ts = jnp.asarray(ts, dtype=dtype)
    if sample_time is not None:
        controller = reaching.bind_sample_time(controller, float(sample_time))
    x0 = jax.tree.map(lambda a: jnp.asarray(a, dtype), controller.init_state(q0.shape[0]))
    qd0 = jnp.zeros_like(q0) if qd0 is None else jnp.asarray(qd0, dtype)
    loop = ClosedLoop(plant, controller, reference, model, disturbance, measurement)
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    substeps = 1
    if isinstance(solver, FixedStep) and sample_time is None:
        substeps = _substeps(solver, ts, t1, (disturbance, measurement))
        adjoint = _fixed_adjoint(adjoint, _fixed_max_steps(solver, substeps, t1))
    if sample_time is not None or any(m is not None for m in (actuator, sensor, estimator)):
        stages = (actuator, sensor, estimator)
        integration = (solver, rtol, atol, max_steps, divergence, adjoint, substeps)
        traj = digital.solve(loop, stages, sample_time, delay, q0, qd0, x0, ts, t1, integration)
    else:
        y0 = _pack(q0, qd0, jnp.zeros_like(q0), x0)
        args = (loop, y0, ts, t1, solver, rtol, atol, max_steps, divergence, adjoint, substeps)
        traj = programs.call(_solve, args, lambda: _trajectory_tree(x0), "simulate")
    if throw:
        traj = _raise_if_failed(traj, max_steps, divergence)
    return traj


def _raise_if_failed(traj: Trajectory, max_steps, divergence) -> Trajectory:
    if is_traced(traj.ok):
        return eqx.error_if(
            traj,
            ~traj.ok,
            "simulate: the closed-loop solve failed "
            "(max_steps, divergence or non-finite state); use throw=False "
            "to inspect it",
        )
    if bool(traj.ok):
        return traj
    finite = np.all(np.isfinite(np.asarray(traj.q)), axis=1) & np.all(
        np.isfinite(np.asarray(traj.qd)), axis=1
    )
    ts = np.asarray(traj.ts)
    last = ts[finite][-1] if finite.any() else ts[0]
    nxt = ts[min(int(finite.sum()), ts.size - 1)]
    # after a divergence event diffrax saves t = inf past the stop
    when = (
        f"between t={last:.6g} s and t={nxt:.6g} s" if np.isfinite(nxt) else f"after t={last:.6g} s"
    )
    if traj.result == diffrax.RESULTS.max_steps_reached:
        why = f"hit max_steps={max_steps} {when}"
    elif traj.result == diffrax.RESULTS.event_occurred and not bool(traj.admissible):
        why = f"diverged: the plant left its admissible set (plant.admissible) {when}"
    elif traj.result == diffrax.RESULTS.event_occurred:
        why = f"diverged: |q| or |q̇| exceeded {divergence:g} {when}"
    elif traj.result != diffrax.RESULTS.successful:
        why = f"{diffrax.RESULTS[traj.result]} ({when})"
    else:
        why = f"the state or the control went non-finite (NaN/inf) {when}"
    raise RuntimeError(
        f"simulate: the closed-loop solve failed: {why}. "
        "Pass throw=False to get the trajectory with ok=False."
    )


def relative_noise(
    plant: Plant,
    controller: AbstractController,
    reference: AbstractReference,
    t1: float,
    level: float = 0.4,
    sample_time: float = 0.005,
    key: PRNGKeyArray | None = None,
    *,
    loop_sample_time: float | None = None,
    **simulate_kwargs,
) -> BandLimitedWhiteNoise:
    """The paper's disturbance, "40% relative to the input signal amplitude", made precise.

    gdsmc's reading: per channel i, band-limited white noise (Simulink's block, held for
    `sample_time`) with standard deviation `level` × RMS over [0, t1] of u_i, the
    generalized force the controller applies in the undisturbed closed loop. It is added
    to the generalized forces at the plant input.

    The RMS is the time RMS, sqrt((1/t1) ∫₀^t1 u_i² dt), by the trapezoid rule on a grid
    of its own, whatever `ts` the caller saves on (a `ts` keyword is ignored here): uniform
    with at most 0.5 ms spacing and at least 1001 points (on the arm's step test the
    integral is then within 5e-5 of a 30001-point one, the solver's own interpolation
    accuracy at rtol 1e-6; at 1001 points over 3 s it is 1.5e-3 off: u's boundary-layer
    transient is a few ms long), or every step under `FixedStep`. In the digital loop
    (`loop_sample_time`) u is held between samples and the integral is its exact sum
    over the samples.

    **Arguments:** the closed loop as for `simulate` (extra keywords go to it), `level`
    (0.4 in the paper), `sample_time` (the noise's Ts, seconds), `key` (default
    `jax.random.key(0)`), `loop_sample_time` (the controller's: `simulate`'s
    `sample_time`, named apart from the noise's).

    **Returns:** a `BandLimitedWhiteNoise` with power = (level × RMS(u_i))² × Ts.
    """
    if not is_traced(level) and not float(level) >= 0:
        raise ValueError(f"relative_noise: level must be >= 0, got {level}")
    key = jax.random.key(0) if key is None else key
    kwargs = {k: v for k, v in simulate_kwargs.items() if k != "ts"}
    if loop_sample_time is not None:
        T = float(loop_sample_time)
        ts = np.arange(int(round(float(t1) / T)) + 1) * T  # every sample
        traj = simulate(plant, controller, reference, t1, ts=ts, sample_time=T, **kwargs)
        integral = jnp.sum(traj.u[:-1] ** 2, axis=0) * T  # u_k held over [t_k, t_k+1)
        return noise_for_std(level * jnp.sqrt(integral / t1), sample_time, key)
    ts = None  # FixedStep: every step
    if not isinstance(kwargs.get("solver"), FixedStep):
        ts = np.linspace(0.0, t1, max(DEFAULT_SAVE_POINTS, int(np.ceil(t1 / 5e-4)) + 1))
    traj = simulate(plant, controller, reference, t1, ts=ts, **kwargs)
    u2 = traj.u**2
    integral = jnp.sum(0.5 * (u2[1:] + u2[:-1]) * jnp.diff(traj.ts)[:, None], axis=0)
    rms = jnp.sqrt(integral / t1)
    return noise_for_std(level * rms, sample_time, key)
