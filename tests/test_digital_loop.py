"""The digital loop (`simulate(..., sample_time=T)`, gdsmc.digital) against theory: a
linear plant under a held input moves by its matrix exponential, so the sampled loop is a
recursion x_{k+1} = A_d x_k + B_d u_k written here by hand (with delays, saturation, a
digital integral, estimators and a lagging actuator), and its gradients are central
differences'."""

import functools

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from jax.flatten_util import ravel_pytree

import gdsmc
from gdsmc.actuators import Chain, Lag, RateLimit, Saturation
from gdsmc.estimators import AbstractEstimator, DirtyDerivative, Estimate, LevantDifferentiator
from gdsmc.sensors import Quantizer


class MassSpringDamper(eqx.Module):
    """m q̈ + c q̇ + k q = F per coordinate (D = diag m, B = I): linear, so its motion
    under a held input is exact by the matrix exponential."""

    m: jax.Array
    c: jax.Array
    k: jax.Array

    def mass_matrix(self, q):
        return jnp.diag(self.m)

    def bias(self, q, qd):
        return self.c * qd + self.k * q

    def input_matrix(self, q):
        return jnp.eye(q.shape[0], dtype=q.dtype)


M, C, KS = np.array([1.0, 2.0]), np.array([0.5, 0.3]), np.array([4.0, 9.0])
PLANT = MassSpringDamper(jnp.asarray(M), jnp.asarray(C), jnp.asarray(KS))
QF = np.array([0.3, -0.2])
REF = gdsmc.Step(jnp.zeros(2), jnp.asarray(QF))
T, T1 = 0.01, 0.3
STEPS = int(round(T1 / T))
KP, KD = np.array([20.0, 30.0]), np.array([6.0, 8.0])
TIGHT = dict(rtol=1e-12, atol=1e-14)
GRID = np.arange(STEPS + 1) * T


def pid(ki=(0.0, 0.0)):
    return gdsmc.LinearPID(kp=KP, ki=np.asarray(ki), kd=KD)


def plant_matrices():
    """(A, B) of x = (q, q̇): ẋ = A x + B F."""
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [-np.diag(KS / M), -np.diag(C / M)]])
    return A, np.vstack([np.zeros((2, 2)), np.diag(1 / M)])


def exact_step(A, B, s):
    """(A_s, B_s): x(t + s) = A_s x(t) + B_s u for u held over [t, t + s] (the
    exponential of the augmented matrix [[A, B], [0, 0]])."""
    nx, nu = B.shape
    aug = np.zeros((nx + nu, nx + nu))
    aug[:nx, :nx], aug[:nx, nx:] = A, B
    E = scipy.linalg.expm(aug * s)
    return E[:nx, :nx], E[:nx, nx:]


def pid_recursion(ki=(0.0, 0.0), qd0=(0.0, 0.0), delay=0.0, limit=None):
    """The digital PID by hand: u_k = -(kp e_k + ki z_k + kd q̇_k) from the sampled state,
    z_{k+1} = z_k + T e_k; the input clipped to ±limit; with a delay τ the previous input
    acts over [t_k, t_k + τ) (u_{-1} = u_0). Returns (x_k, z_k, u_k) at every sample."""
    A, B = plant_matrices()
    first, rest = exact_step(A, B, delay), exact_step(A, B, T - delay)
    ki, x, z, u_prev = np.asarray(ki), np.concatenate([np.zeros(2), qd0]), np.zeros(2), None
    xs, zs, us = [], [], []
    for _ in range(STEPS + 1):
        e = x[:2] - QF
        u = -(KP * e + ki * z + KD * x[2:])
        u = u if limit is None else np.clip(u, -limit, limit)
        u_prev = u if u_prev is None else u_prev
        xs.append(x), zs.append(z), us.append(u)
        x = first[0] @ x + first[1] @ u_prev
        x = rest[0] @ x + rest[1] @ u
        z, u_prev = z + T * e, u
    return np.array(xs), np.array(zs), np.array(us)


@pytest.fixture(scope="module")
def zoh():
    """One program: the sampled PID at its default save grid (every sample), run with
    the values each test needs (ki and qd0 are leaves)."""

    def run(ki=(0.0, 0.0), qd0=None):
        return gdsmc.simulate(PLANT, pid(ki), REF, T1, sample_time=T, qd0=qd0, **TIGHT)

    return run


def test_zero_order_hold_equals_the_exact_discretization(zoh):
    """x_{k+1} = A_d x_k + B_d u_k (A_d, B_d from the matrix exponential) at every
    sample; F is the held command u_k, applied as it is without an actuator."""
    traj = zoh()
    x, _, u = pid_recursion()
    np.testing.assert_allclose(traj.ts, GRID, rtol=0, atol=1e-15)
    np.testing.assert_allclose(traj.q, x[:, :2], rtol=0, atol=1e-10)
    np.testing.assert_allclose(traj.qd, x[:, 2:], rtol=0, atol=1e-10)
    np.testing.assert_allclose(traj.F, u, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(traj.F_applied, traj.F)
    assert bool(traj.ok)


def test_the_integral_is_digital(zoh):
    """With ki > 0 the integral is updated once per sample, z_{k+1} = z_k + T e_k."""
    ki = np.array([15.0, 25.0])
    traj = zoh(ki=ki)
    x, z, _ = pid_recursion(ki=ki)
    assert np.max(np.abs(z[-1])) > 0.01  # the integral term acts
    np.testing.assert_allclose(traj.z, z, rtol=0, atol=1e-10)
    np.testing.assert_allclose(traj.q, x[:, :2], rtol=0, atol=1e-10)


def test_the_initial_velocity_is_honoured(zoh):
    qd0 = np.array([0.8, -1.5])
    traj = zoh(qd0=jnp.asarray(qd0))
    x, _, _ = pid_recursion(qd0=qd0)
    np.testing.assert_allclose(traj.qd[0], qd0, rtol=0, atol=0)
    np.testing.assert_allclose(traj.q, x[:, :2], rtol=0, atol=1e-10)
    np.testing.assert_allclose(traj.qd, x[:, 2:], rtol=0, atol=1e-10)


def test_a_one_sample_delay_equals_the_delayed_recursion():
    """delay = T: the command of t_k acts over [t_{k+1}, t_{k+2}), the first one from 0."""
    traj = gdsmc.simulate(PLANT, pid(), REF, T1, sample_time=T, delay=T, **TIGHT)
    x, _, u = pid_recursion(delay=T)
    undelayed, _, _ = pid_recursion()
    assert np.max(np.abs(x - undelayed)) > 1e-3  # the delay matters
    np.testing.assert_allclose(traj.q, x[:, :2], rtol=0, atol=1e-10)
    np.testing.assert_allclose(traj.F, u, rtol=0, atol=1e-9)
    # the plant receives the previous command (the first one at t = 0)
    np.testing.assert_allclose(traj.F_applied[1:], u[:-1], rtol=0, atol=1e-9)


def test_a_delay_inside_the_sample_equals_the_two_segment_recursion():
    """0 < τ < T: u_{k-1} over [t_k, t_k + τ), u_k over [t_k + τ, t_{k+1}); by fixed RK4
    steps that divide T and τ (the plant's own motion at 1 ms: RK4 is exact to 1e-13)."""
    tau = 0.004
    solver = gdsmc.FixedStep(0.001)
    traj = gdsmc.simulate(PLANT, pid(), REF, T1, sample_time=T, delay=tau, solver=solver)
    x, _, _ = pid_recursion(delay=tau)
    for other in (0.0, T):
        assert np.max(np.abs(x - pid_recursion(delay=other)[0])) > 1e-4
    np.testing.assert_allclose(traj.q, x[:, :2], rtol=0, atol=1e-10)
    np.testing.assert_allclose(traj.qd, x[:, 2:], rtol=0, atol=1e-10)


LIMIT = np.array([3.0, 4.0])


@pytest.fixture(scope="module")
def saturated():
    """The sampled PID behind `Saturation(LIMIT)`, a limit the command exceeds."""
    return gdsmc.simulate(PLANT, pid(), REF, T1, sample_time=T, actuator=Saturation(LIMIT), **TIGHT)


def test_saturation_equals_the_clipped_recursion(saturated):
    limit, traj = LIMIT, saturated
    x, _, u = pid_recursion(limit=limit)
    assert np.sum(np.abs(u) == limit) >= 4  # the limit binds
    np.testing.assert_allclose(traj.q, x[:, :2], rtol=0, atol=1e-10)
    np.testing.assert_allclose(traj.F_applied, u, rtol=0, atol=1e-9)
    # the trajectory keeps the unclipped command too
    assert np.max(np.abs(traj.F)) > np.max(limit) + 1


def test_control_metrics_and_the_cost_read_the_applied_force(saturated):
    """What the arm receives is the clipped force: `summary`'s control RMS, peak and
    chattering index and `TrackingCost`'s effort are those of np.clip(command, ±limit)
    (and of the saved applied force), computed here by numpy, not the command's."""
    traj = saturated
    ts, command, applied = (np.asarray(a) for a in (traj.ts, traj.F, traj.F_applied))
    clipped = np.clip(command, -LIMIT, LIMIT)
    rms = np.sqrt(np.mean(clipped**2))
    assert np.sqrt(np.mean(command**2)) > 1.2 * rms  # the limit is far below the command
    m = gdsmc.metrics.summary(traj, REF)
    np.testing.assert_allclose(m["control_rms"], rms, rtol=1e-12)
    np.testing.assert_allclose(m["control_rms"], np.sqrt(np.mean(applied**2)), rtol=1e-12)
    np.testing.assert_allclose(m["control_peak"], LIMIT.max(), rtol=1e-12)
    tv = np.sum(np.abs(np.diff(clipped, axis=0))) / T1
    np.testing.assert_allclose(m["chattering_index"], tv, rtol=1e-9)
    effort = np.trapezoid(np.sum(clipped**2, axis=1), ts) / T1
    np.testing.assert_allclose(gdsmc.TrackingCost().terms(traj, REF)["effort"], effort, rtol=1e-9)


def test_rate_limit_then_saturation_equals_their_recursion():
    """Chain(RateLimit(r), Saturation(L)): at each sample F_k = F_{k-1} + clip(u_k -
    F_{k-1}, ±rT) (F_0 = u_0), then clipped to ±L, held over the interval."""
    rate, limit = np.array([20.0, 15.0]), np.array([5.0, 4.5])
    actuator = Chain(RateLimit(rate), Saturation(limit))
    traj = gdsmc.simulate(PLANT, pid(), REF, T1, sample_time=T, actuator=actuator, **TIGHT)
    A, B = plant_matrices()
    Ad, Bd = exact_step(A, B, T)
    x, F, xs, applied, slewed = np.zeros(4), None, [], [], 0
    for _ in range(STEPS + 1):
        u = -(KP * (x[:2] - QF) + KD * x[2:])
        step = np.clip(u - (u if F is None else F), -rate * T, rate * T)
        slewed += np.sum(np.abs(step) == rate * T)
        F = (u if F is None else F) + step
        xs.append(x), applied.append(np.clip(F, -limit, limit))
        x = Ad @ x + Bd @ applied[-1]
    applied = np.array(applied)
    assert slewed >= 4 and np.sum(np.abs(applied) == limit) >= 2  # both stages bind
    np.testing.assert_allclose(traj.q, np.array(xs)[:, :2], rtol=0, atol=1e-10)
    np.testing.assert_allclose(traj.F_applied, applied, rtol=0, atol=1e-9)


class BackwardDifference(AbstractEstimator):
    """A discrete estimator for the test: q̂̇_k = (y_k - y_{k-1}) / T (0 at the first
    sample); it also keeps the model acceleration `accel(y_k, 0)` the loop hands it."""

    discrete = True

    def init_state(self, y0):
        return (y0, jnp.zeros_like(y0), jnp.zeros_like(y0))

    def update(self, state, y, accel, T):
        return (y, (y - state[0]) / T, accel(y, jnp.zeros_like(y)))

    def estimate(self, state, y, qd):
        return Estimate(y, state[1])


def test_a_discrete_estimator_is_updated_at_each_sample():
    """The law sees q̂̇_k = (q_k - q_{k-1}) / T, updated with y_k before the command; the
    estimator's model input is the command the actuator received before t_k (zero before
    the first), so accel(q_k, 0) = (u_{k-1} - k q_k) / m."""
    traj = gdsmc.simulate(
        PLANT, pid(), REF, T1, sample_time=T, estimator=BackwardDifference(), **TIGHT
    )
    A, B = plant_matrices()
    Ad, Bd = exact_step(A, B, T)
    x, q_prev, u_prev, xs, vs, accels = np.zeros(4), np.zeros(2), np.zeros(2), [], [], []
    for _ in range(STEPS + 1):
        v = (x[:2] - q_prev) / T
        u = -(KP * (x[:2] - QF) + KD * v)
        xs.append(x), vs.append(v), accels.append((u_prev - KS * x[:2]) / M)
        q_prev, u_prev, x = x[:2], u, Ad @ x + Bd @ u
    np.testing.assert_allclose(traj.q, np.array(xs)[:, :2], rtol=0, atol=1e-10)
    np.testing.assert_allclose(traj.qd_hat, np.array(vs), rtol=0, atol=1e-8)
    np.testing.assert_allclose(traj.estimator_state[2], np.array(accels), rtol=0, atol=1e-8)


TAU_FILTER, TAU_LAG = 0.05, 0.02


def filtered_lagged_matrices():
    """(A, B) of X = (q, q̇, x, F_a) under a held command u: the plant driven by the
    lagging actuator τ_a Ḟ_a = u - F_a, and the dirty-derivative filter ẋ = (q - x)/τ."""
    A, B = plant_matrices()
    AX = np.zeros((8, 8))
    AX[:4, :4], AX[:4, 6:] = A, B
    AX[4:6, 0:2], AX[4:6, 4:6] = np.eye(2) / TAU_FILTER, -np.eye(2) / TAU_FILTER
    AX[6:, 6:] = -np.eye(2) / TAU_LAG
    return AX, np.vstack([np.zeros((6, 2)), np.eye(2) / TAU_LAG])


def filtered_law(X):
    """The PID on the dirty derivative q̂̇ = (q - x)/τ."""
    return -(KP * (X[:2] - QF) + KD * (X[:2] - X[4:6]) / TAU_FILTER)


def test_continuous_states_join_the_solve_and_saves_inside_intervals_are_exact():
    """A `DirtyDerivative` filter and a `Lag` actuator: their states are integrated with
    the plant under the held command, so the sampled loop is the exact discretization of
    the 8-state linear system; a save time inside an interval is its exact solution
    x(t_k + s) = A_s x_k + B_s u_k (the exponential over the partial interval)."""
    ts = np.sort(np.concatenate([GRID[::3], GRID[:-1:4] + 0.0037, [0.2961]]))
    traj = gdsmc.simulate(
        PLANT, pid(), REF, T1, sample_time=T, ts=ts, estimator=DirtyDerivative(TAU_FILTER),
        actuator=Lag(TAU_LAG), **TIGHT,
    )  # fmt: skip
    AX, BX = filtered_lagged_matrices()
    X = np.zeros(8)
    X[6:] = filtered_law(X)  # the lag starts at the first command
    samples, commands = [], []
    for _ in range(STEPS + 1):
        samples.append(X), commands.append(filtered_law(X))
        X = exact_step(AX, BX, T)[0] @ X + exact_step(AX, BX, T)[1] @ commands[-1]
    k = np.minimum(np.floor(ts / T + 1e-9).astype(int), STEPS)
    expected = np.array(
        [exact_step(AX, BX, t - k_ * T)[0] @ samples[k_] + exact_step(AX, BX, t - k_ * T)[1]
         @ commands[k_] for t, k_ in zip(ts, k, strict=True)]
    )  # fmt: skip
    assert np.sum(np.abs(ts / T - np.round(ts / T)) > 0.1) >= 8  # saves inside intervals
    np.testing.assert_allclose(traj.q, expected[:, :2], rtol=0, atol=1e-10)
    np.testing.assert_allclose(traj.qd, expected[:, 2:4], rtol=0, atol=1e-10)
    np.testing.assert_allclose(traj.estimator_state, expected[:, 4:6], rtol=0, atol=1e-10)
    np.testing.assert_allclose(traj.F_applied, expected[:, 6:], rtol=0, atol=1e-9)
    np.testing.assert_allclose(traj.F, np.array(commands)[k], rtol=0, atol=1e-9)


def test_continuous_loop_with_continuous_stages_equals_the_linear_solution():
    """No sample time: the filter and the lag run in the continuous loop, Ẋ = A_cl X + b,
    whose solution at t is the exponential of the augmented matrix."""
    ts = np.linspace(0.0, T1, 16)
    traj = gdsmc.simulate(
        PLANT, pid(), REF, T1, ts=ts, estimator=DirtyDerivative(TAU_FILTER),
        actuator=Lag(TAU_LAG), **TIGHT,
    )  # fmt: skip
    AX, BX = filtered_lagged_matrices()
    gain = np.zeros((2, 8))  # u = gain X + KP QF
    gain[:, :2] = -np.diag(KP) - np.diag(KD) / TAU_FILTER
    gain[:, 4:6] = np.diag(KD) / TAU_FILTER
    X0 = np.zeros(8)
    X0[6:] = filtered_law(X0)
    affine = np.zeros((9, 9))
    affine[:8, :8], affine[:8, 8] = AX + BX @ gain, BX @ (KP * QF)
    expected = np.array([(scipy.linalg.expm(affine * t) @ np.append(X0, 1.0))[:8] for t in ts])
    np.testing.assert_allclose(traj.q, expected[:, :2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(traj.F_applied, expected[:, 6:], rtol=0, atol=1e-8)
    np.testing.assert_allclose(traj.qd_hat, (expected[:, :2] - expected[:, 4:6]) / TAU_FILTER,
                               rtol=0, atol=1e-8)  # fmt: skip


def test_without_the_new_keywords_the_continuous_loop_is_unchanged():
    """The keywords at their defaults are the plain continuous loop, exactly; its new
    fields: F_applied = F, q̂ = q, q̂̇ = q̇, d̂ = 0."""
    plain = gdsmc.simulate(PLANT, pid(), REF, T1)
    given = gdsmc.simulate(
        PLANT, pid(), REF, T1, sample_time=None, delay=0.0, actuator=None, sensor=None,
        estimator=None, qd0=None,
    )  # fmt: skip
    for name in ("q", "qd", "z", "F", "u", "S", "e"):
        np.testing.assert_array_equal(getattr(given, name), getattr(plain, name))
    np.testing.assert_array_equal(plain.F_applied, plain.F)
    np.testing.assert_array_equal(plain.q_hat, plain.q)
    np.testing.assert_array_equal(plain.qd_hat, plain.qd)
    np.testing.assert_array_equal(plain.d_hat, np.zeros_like(plain.q))


def test_a_diverging_digital_loop_fails_and_stops_there():
    """k_d T / m = 5: the sampled derivative feedback is unstable (the continuous loop
    is not), |q̇| grows ~4x a sample. The interval where it crosses `divergence` fails the
    run: saves after its start are NaN, those before equal the recursion."""
    kd = np.array([500.0, 1000.0])
    ctrl = gdsmc.LinearPID(kp=KP, ki=np.zeros(2), kd=kd)
    kw = dict(sample_time=T, divergence=50.0, **TIGHT)
    traj = gdsmc.simulate(PLANT, ctrl, REF, T1, throw=False, **kw)
    A, B = plant_matrices()
    Ad, Bd = exact_step(A, B, T)
    x, xs = np.zeros(4), []
    for _ in range(STEPS + 1):
        xs.append(x)
        x = Ad @ x + Bd @ -(KP * (x[:2] - QF) + kd * x[2:])
    big = np.max(np.abs(np.array(xs)), axis=1) > 50.0
    assert not bool(traj.ok) and traj.result == diffrax.RESULTS.event_occurred
    finite = np.isfinite(np.asarray(traj.q)).all(axis=1)
    last = int(np.argmin(finite)) - 1  # the last sample before the failed interval
    assert last >= 3
    assert finite[: last + 1].all() and not finite[last + 1 :].any()
    assert not big[: last + 1].any() and big[last + 1]
    np.testing.assert_allclose(traj.q[: last + 1], np.array(xs)[: last + 1, :2], atol=1e-9)
    with pytest.raises(RuntimeError, match=r"diverged: \|q\| or \|q̇\| exceeded 50"):
        gdsmc.simulate(PLANT, ctrl, REF, T1, **kw)


# --- tuning the loop's stages by dotted path ---------------------------------------------

SMC = gdsmc.SlidingModeController(jnp.array([4.0, 6.0]), jnp.array([2.0, 1.5]), 0.5)
# the stages each case tunes beside the SMC's gains, its tunable paths (with the boundary
# layer φ beside τ: its derivative through tanh(S/φ) in the sampled loop), and the exact
# modes checked. Reverse mode in both; forward mode where the estimator's state joins the
# solve: JAX's reverse mode transposes the same linearization, so forward mode adds
# `Objective`'s tangents and diffrax's ForwardMode through the loop, the same whatever the
# estimator (the discrete updates of z ride the scan in both cases). The first case also
# tunes a `Chain`'s lag by index ("actuator.stages.0.tau"; the saturation after it, at 1e3
# N, never binds: |F| < 2 N here), its state integrated with the plant's.
DIRTY = dict(
    estimator=DirtyDerivative(0.03), actuator=Chain(Lag(jnp.array([0.02, 0.01])), Saturation(1e3))
)
DIRTY_PATHS = ("lam", "K", "phi", "estimator.tau", "actuator.stages.0.tau")
STAGE_CASES = {
    "dirty": (DIRTY, DIRTY_PATHS, ("forward", "reverse")),
    "levant": (
        dict(estimator=LevantDifferentiator(20.0)),
        ("lam", "K", "estimator.L"),
        ("reverse",),
    ),
}


def stage_objective(case, gradient):
    stages, tunable, _ = STAGE_CASES[case]
    return gdsmc.Objective(
        PLANT, SMC, REF, T1, tunable=tunable, gradient=gradient, workers=1, sample_time=T,
        **stages, **TIGHT,
    )  # fmt: skip


@pytest.fixture(scope="module", params=list(STAGE_CASES))
def stage_gradients(request):
    """The case's name; the central differences of J in the unbounded parameters, at x ±
    h e_i; the gradient of each of its exact modes (by name), flat in `params` order (K,
    the estimator's parameter, λ, then φ if tuned). J at the points is the cost the
    reverse-mode objective evaluates (its program's primal, the same J as `value`'s: one
    compiled program fewer)."""
    modes = STAGE_CASES[request.param][2]
    objectives = {mode: stage_objective(request.param, mode) for mode in modes}
    reverse = objectives["reverse"]
    flat, unravel = ravel_pytree(reverse.params)
    flat, h = np.asarray(flat), 1e-5

    def cost(x):
        c, _, ok = reverse.evaluate(unravel(jnp.asarray(x)))
        assert ok
        return c

    fd = np.array([(cost(flat + h * e) - cost(flat - h * e)) / (2 * h) for e in np.eye(flat.size)])
    grads = {}
    for mode, obj in objectives.items():
        _, g, ok = obj.evaluate(obj.params)
        assert ok
        grads[mode] = np.asarray(ravel_pytree(g)[0])
    return request.param, fd, grads


def test_stage_parameters_have_exact_gradients(stage_gradients):
    """The SMC's λ, K (and φ beside `DirtyDerivative`), per coordinate, and the estimator's τ
    (`DirtyDerivative`, with the lag of a `Chain` by index) or L (`LevantDifferentiator`),
    tuned by dotted path in the sampled loop: each exact mode of the case (reverse for
    both, forward too for τ) equals central differences of J to 1e-5 relative, per
    component."""
    case, fd, grads = stage_gradients
    stages = len([p for p in STAGE_CASES[case][1] if "." in p])
    size = 2 * len(STAGE_CASES[case][1])  # each path one value per coordinate
    assert fd.shape == (size,) and np.all(np.abs(fd) > 1e-6 * np.max(np.abs(fd)))
    # params in sorted order: K, then the stages' parameters: each moves J
    assert np.abs(fd[2 : 2 + 2 * stages]).min() > 0
    assert set(grads) == set(STAGE_CASES[case][2])
    for mode, g in grads.items():
        np.testing.assert_allclose(g, fd, rtol=1e-5, err_msg=mode)


def test_tune_moves_a_stage_parameter_and_resumes_its_checkpoint(tmp_path):
    """`tune` with "estimator.tau" among the tunable paths: τ moves, the cost falls, and
    `TuneResult.stages["estimator"]` is the estimator at the history's last row; a
    checkpoint of two steps resumes to the third, and a run tuning another set of
    parameters refuses it."""
    kw = dict(
        tunable=("lam", "K", "phi", "estimator.tau"), optimizer=gdsmc.ArmijoDescent(),
        gradient="forward", workers=1, progress=False, sample_time=T,
        estimator=DIRTY["estimator"], checkpoint=tmp_path / "ck",
        **TIGHT,
    )  # fmt: skip
    first = gdsmc.tune(PLANT, SMC, REF, T1, steps=2, **kw)
    result = gdsmc.tune(PLANT, SMC, REF, T1, steps=3, resume=True, **kw)
    h = result.history
    assert len(h["cost"]) == 4 and h["cost"][-1] < h["cost"][0]
    for name in ("cost", "estimator.tau", "lam"):
        np.testing.assert_array_equal(h[name][:3], first.history[name])
    tau = h["estimator.tau"]
    assert np.all(np.abs(tau[-1] - tau[0]) > 1e-6)  # τ moved, per coordinate
    assert set(result.stages) == {"estimator"} and set(result.best_stages) == {"estimator"}
    np.testing.assert_array_equal(result.stages["estimator"].tau, tau[-1])
    np.testing.assert_array_equal(result.controller.lam, h["lam"][-1])
    with pytest.raises(ValueError, match=r"tune: checkpoint .* it tunes \['lam', 'K', "):
        gdsmc.tune(PLANT, SMC, REF, T1, steps=3, resume=True, **{**kw, "tunable": ("lam", "K")})


@pytest.mark.parametrize(
    "where, kwargs, match",
    [
        ("Objective", dict(tunable=("lam", "estimator.tau")),
         r"tunable field 'estimator.tau' names the estimator, but the loop has none \(pass "
         r"estimator=\.\.\. to tune it\); its tunable paths are K, lam, phi, surface.lam, "
         r"reaching.K, reaching.phi$"),
        ("Objective", dict(tunable=("estimator.tau",), estimator=LevantDifferentiator(1.0)),
         r"tunable field 'estimator.tau' is not an array field of LevantDifferentiator; its "
         r"tunable paths are .*reaching.phi, estimator.L$"),
        ("tune", dict(tunable=("lam", "estimator.lambda0"), estimator=LevantDifferentiator(1.0)),
         r"tunable field 'estimator.lambda0' is not an array field of LevantDifferentiator"),
        ("tune", dict(tunable=("actuator.limit",)),
         r"tunable field 'actuator.limit' names the actuator"),
        ("Objective",
         dict(tunable=("actuator.stages.2.tau",), actuator=Chain(Lag(0.01), Saturation(1e3))),
         r"tunable field 'actuator.stages.2.tau' is not an array field of Chain; its tunable "
         r"paths are .*reaching.phi, actuator.stages.0.tau, actuator.stages.1.limit$"),
    ],
)  # fmt: skip
def test_a_bad_stage_path_is_refused_before_compiling(where, kwargs, match):
    before = len(COMPILES)
    run = gdsmc.Objective if where == "Objective" else functools.partial(gdsmc.tune, steps=1)
    with pytest.raises(ValueError, match=f"^{where}: " + match):
        run(PLANT, SMC, REF, T1, sample_time=T, **kwargs)
    assert len(COMPILES) == before


def scaled_masses(key):
    """A Monte-Carlo plant: each mass scaled by U[0.8, 1.2]."""
    scale = jax.random.uniform(key, (2,), minval=0.8, maxval=1.2)
    return MassSpringDamper(PLANT.m * scale, PLANT.c, PLANT.k)


def test_a_sweep_of_the_sampled_loop_equals_each_sample_simulated():
    """Each vmapped sample is the sampled loop of its own plant (drawn from
    split(fold_in(key, i))[0]) under the nominal model, with its own input noise (from
    split(...)[1]) of std 0.4 x the RMS of u in the nominal digital loop, where u is held
    over each sample: RMS² = Σ_k T u_k² / t1. The noise's 5 ms samples jump inside the
    10 ms intervals."""
    ctrl = gdsmc.SlidingModeController(jnp.array([4.0, 6.0]), jnp.array([2.0, 1.5]), 0.5)
    key = jax.random.key(7)
    loose = dict(rtol=1e-10, atol=1e-12)
    conditions = gdsmc.Conditions(sampler=scaled_masses, noise_level=0.4)
    result = gdsmc.sweep(
        PLANT, ctrl, REF, T1, n=3, key=key, conditions=conditions, chunk=3, workers=1,
        metrics=("rms_error", "control_rms"), sample_time=T, **loose,
    )  # fmt: skip
    assert result.ok.all()
    nominal = gdsmc.simulate(PLANT, ctrl, REF, T1, sample_time=T, ts=GRID, **loose)
    std = 0.4 * np.sqrt(np.sum(np.asarray(nominal.u[:-1]) ** 2, axis=0) * T / T1)
    for i in range(3):
        k_plant, k_noise = jax.random.split(jax.random.fold_in(key, i))
        noise = gdsmc.noise_for_std(jnp.asarray(std), 0.005, k_noise)
        traj = gdsmc.simulate(
            scaled_masses(k_plant), ctrl, REF, T1, model=PLANT, disturbance=noise,
            sample_time=T, **loose,
        )  # fmt: skip
        m = gdsmc.metrics.summary(traj, REF)
        for name in ("rms_error", "control_rms"):
            np.testing.assert_allclose(result.metrics[name][i], m[name], rtol=1e-8)
    assert np.ptp(result.metrics["rms_error"]) > 1e-6  # the samples differ


COMPILES = []
jax.monitoring.register_event_duration_secs_listener(
    lambda event, duration, **kw: (
        COMPILES.append(event) if event == "/jax/core/compile/backend_compile_duration" else None
    )
)
SAMPLED = gdsmc.SlidingModeController(surface=gdsmc.LinearSurface(4.0),
                                      reaching=gdsmc.reaching.ImplicitRate(2.0))  # fmt: skip


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(sample_time=0.0), r"sample_time must be a finite number > 0 \(seconds\), got 0.0"),
        (dict(sample_time=-0.01), r"sample_time must be .* > 0 .*got -0.01"),
        (dict(sample_time=float("nan")), r"sample_time must be .*got nan"),
        (dict(sample_time=T, delay=-0.001), r"delay must be a finite number >= 0 .*got -0.001"),
        (dict(sample_time=T, delay=0.02), r"delay must be in \[0, sample_time=0.01\].*got 0.02"),
        (dict(sample_time=0.007), r"t1=0.3 must be a whole number of sample_time=0.007"),
        (dict(sample_time=T, solver=gdsmc.FixedStep(0.003)),
         r"FixedStep.dt=0.003 must divide sample_time=0.01"),
        (dict(sample_time=T, delay=0.0025, solver=gdsmc.FixedStep(0.001)),
         r"FixedStep.dt=0.001 must divide delay=0.0025"),
        (dict(delay=0.005), r"delay=0.005 needs sample_time"),
        (dict(actuator=RateLimit(10.0)), r"the actuator RateLimit runs once per sample: it "
         r"needs sample_time"),
        (dict(actuator=Chain(Saturation(1.0), RateLimit(10.0))), r"the actuator Chain runs"),
        (dict(estimator=LevantDifferentiator(1.0)), r"LevantDifferentiator runs once per sample"),
        (dict(controller=SAMPLED), r"ImplicitRate.*needs sample_time=T"),
        (dict(controller=gdsmc.SlidingModeController(
            surface=gdsmc.LinearSurface(4.0),
            reaching=gdsmc.reaching.ImplicitRate(2.0, sample_time=0.02)), sample_time=T),
         r"ImplicitRate.sample_time=0.02 was set by hand"),
        (dict(sample_time=T, actuator=Saturation(np.ones(3))),
         r"Saturation.limit must be a scalar or have shape \(2,\).*got shape \(3,\)"),
        (dict(sensor=Quantizer(np.ones(3))), r"Quantizer.step must be a scalar or one value"),
        (dict(estimator=DirtyDerivative(np.ones(3))), r"DirtyDerivative.tau must be a scalar"),
        (dict(qd0=np.array([np.nan, 0.0])), r"qd0 must be finite, got \[nan, 0.0\]"),
        (dict(qd0=np.zeros(3)), r"qd0 has shape \(3,\).*must have shape \(2,\)"),
        (dict(actuator="saturate"), r"actuator must be a gdsmc.actuators.AbstractActuator, "
         r"got 'saturate'"),
    ],
)  # fmt: skip
def test_bad_input_is_refused_before_compiling(kwargs, match):
    kwargs = {"controller": pid(), **kwargs}
    controller = kwargs.pop("controller")
    before = len(COMPILES)
    with pytest.raises(ValueError, match="simulate: .*" + match):
        gdsmc.simulate(PLANT, controller, REF, T1, **kwargs)
    assert len(COMPILES) == before


def test_sweep_refuses_a_bad_sample_time_before_compiling():
    before = len(COMPILES)
    with pytest.raises(ValueError, match=r"sweep: sample_time must be .* > 0 .*got -1"):
        gdsmc.sweep(PLANT, pid(), REF, T1, n=2, key=jax.random.key(0), sample_time=-1)
    assert len(COMPILES) == before
