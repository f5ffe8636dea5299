"""State estimators (gdsmc.estimators) driven standalone by known signals, against the theory
they are built on: Levant's accuracy orders, the dirty derivative's frequency response, the
high-gain observer's O(ε) error and the extended-state observer's convergence to a constant
disturbance. No closed loop: each test integrates the estimator's own `derivative` (diffrax,
tight tolerances) or iterates its `update`."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from stage_checks import BAD_VALUES, assert_check_refuses_bad_shapes, assert_refuses_bad_value

from gdsmc.estimators import (
    DirtyDerivative,
    ExtendedStateObserver,
    HighGainObserver,
    LevantDifferentiator,
    ModelAcceleration,
)

TIGHT = dict(rtol=1e-12, atol=1e-12)


def _solve(field, y0, t1, ts, args):
    """y(ts) of y' = field(t, y, args) from y(0) = y0, by Tsit5 at tight tolerances."""
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        diffrax.Tsit5(),
        0.0,
        t1,
        1e-4,
        y0,
        args=args,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(**TIGHT),
        max_steps=100_000,
    )
    return sol.ys


# --- Levant's differentiator ---------------------------------------------------------

A, W, L = 1.0, 2.0, 8.0  # f = A sin(W t): |f''| <= A W² = 4 <= L


@eqx.filter_jit
def _levant_errors(T, K, noise):
    """|z1(t_k) - f'(t_k)| over K samples of f + noise (noise: (K,)), from t = 0."""
    est = LevantDifferentiator(L)
    t = jnp.arange(K, dtype=float) * T
    y = (A * jnp.sin(W * t) + noise)[:, None]

    def step(state, yk):
        state = est.update(state, yk, None, T)
        return state, est.estimate(state, yk, None).qd[0]

    _, z1 = jax.lax.scan(step, est.init_state(y[0]), y)
    return t, jnp.abs(z1 - A * W * jnp.cos(W * t))


def _max_error_after(T, t1, noise=None, t_conv=1.0):
    K = round(t1 / T)
    noise = jnp.zeros(K) if noise is None else noise
    t, err = _levant_errors(T, K, noise)
    return float(jnp.max(jnp.where(t >= t_conv, err, 0.0)))


def test_levant_derivative_error_is_first_order_in_the_sample_time():
    """Without noise, after convergence (it takes ~0.2 s here) max |z1 - f'| = c L T with
    c ≈ 2.3 (measured over t in [1, 2]: 2.25 at T = 1e-3, 2.29 at 2.5e-4; order 0.99)."""
    T1, T2 = 1e-3, 2.5e-4
    e1, e2 = _max_error_after(T1, 2.0), _max_error_after(T2, 2.0)
    order = np.log(e1 / e2) / np.log(T1 / T2)
    assert 0.8 <= order <= 1.3, (e1, e2, order)
    assert 1.0 <= e1 / (L * T1) <= 4.0, e1 / (L * T1)


def test_levant_derivative_error_scales_as_the_root_of_l_times_the_noise():
    """With noise uniform in [-ε, ε] and a small T (L T far below √(L ε)), max |z1 - f'| =
    c √(L ε), c ≈ 0.7 (measured: 0.75 at ε = 4e-4, 0.71 at 1.6e-3; ratio 1.91): 4x the
    noise doubles the error."""
    T, t1 = 1e-4, 2.0
    K = round(t1 / T)
    u = jax.random.uniform(jax.random.key(0), (K,), minval=-1.0, maxval=1.0)
    eps1, eps2 = 4e-4, 1.6e-3
    e1 = _max_error_after(T, t1, eps1 * u)
    e2 = _max_error_after(T, t1, eps2 * u)
    assert 1.5 <= e2 / e1 <= 2.7, (e1, e2)
    for e, eps in ((e1, eps1), (e2, eps2)):
        assert 0.4 <= e / np.sqrt(L * eps) <= 2.0, e / np.sqrt(L * eps)


def test_levant_gradient_in_l_is_finite_and_matches_finite_differences():
    """The first sample has z0 = y exactly (where |z0 - y|^(1/2) has an infinite slope):
    the gradient in L must still be finite, and exact (the sign pattern is locally fixed)."""
    T, K = 1e-3, 200
    t = jnp.arange(K, dtype=float) * T
    y = jnp.stack([jnp.sin(W * t), 0.5 * jnp.cos(3.0 * t)], axis=1)

    def final_z1(Lv):
        est = LevantDifferentiator(Lv)
        state = jax.lax.fori_loop(
            0, K, lambda k, s: est.update(s, y[k], None, T), est.init_state(y[0])
        )
        return jnp.sum(state[1])

    Lv = jnp.array([8.0, 6.0])
    g = jax.grad(final_z1)(Lv)
    h = 1e-6
    fd = [(final_z1(Lv.at[i].add(h)) - final_z1(Lv.at[i].add(-h))) / (2 * h) for i in range(2)]
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, fd, rtol=1e-5)


# --- dirty derivative ----------------------------------------------------------------


@eqx.filter_jit
def _dirty_response(tau, omega, ts):
    """q̂̇(ts) of DirtyDerivative(tau) on y = sin(ω t), from x(0) = y(0) = 0."""
    est = DirtyDerivative(tau)

    def field(t, x, args):
        return est.derivative(x, jnp.sin(omega * t)[None], None)

    xs = _solve(field, est.init_state(jnp.zeros(1)), ts[-1], ts, None)
    return jax.vmap(lambda t, x: est.estimate(x, jnp.sin(omega * t)[None], None).qd[0])(ts, xs)


@pytest.mark.parametrize("omega", [10.0, 40.0])
def test_dirty_derivative_steady_state_gain_and_phase(omega):
    """After the transient (exp(-t/τ), gone to 1e-17 at t = 40 τ) the output is
    G sin(ω t + φ) with G = ω/√(1 + (ωτ)²) and φ = π/2 - atan(ωτ), the response of
    s/(τs + 1); the amplitude fitted by least squares on sin/cos."""
    tau = 0.05
    ts = jnp.linspace(2.0, 3.0, 201)
    qd = np.asarray(_dirty_response(jnp.asarray(tau), jnp.asarray(omega), ts))
    basis = np.stack([np.sin(omega * ts), np.cos(omega * ts)], axis=1)
    (a, b), *_ = np.linalg.lstsq(basis, qd, rcond=None)
    gain = omega / np.sqrt(1 + (omega * tau) ** 2)
    np.testing.assert_allclose(np.hypot(a, b), gain, rtol=1e-6)
    np.testing.assert_allclose(np.arctan2(b, a), np.pi / 2 - np.arctan(omega * tau), atol=1e-6)


# --- high-gain observer --------------------------------------------------------------


@eqx.filter_jit
def _hgo_velocity_error(eps, delta, ts):
    """q̇ - x̂2 on a double integrator q̈ = u(t) + δ, u = cos 3t, q(0) = 0.1, q̇(0) = 1,
    observed by HighGainObserver(eps) whose model knows u but not δ."""
    est = HighGainObserver(eps)

    def field(t, s, args):
        (q, qd), obs = s
        u = jnp.cos(3.0 * t)[None]
        rates = est.derivative(obs, q, lambda q_hat, qd_hat: u)
        return ((qd, u + delta), rates)

    q0, qd0 = jnp.array([0.1]), jnp.array([1.0])
    s = _solve(field, ((q0, qd0), est.init_state(q0)), ts[-1], ts, None)
    (q, qd), obs = s
    return jax.vmap(lambda o, y, v: v - est.estimate(o, y, v).qd)(obs, q, qd)[:, 0]


def test_high_gain_observer_error_decays_and_is_order_eps():
    """Error dynamics ė1 = e2 - (2/ε) e1, ė2 = δ - e1/ε²: both poles at -1/ε, and for a
    constant model error δ the velocity error settles at exactly 2 ε δ (order 1 in ε);
    with a perfect model (δ = 0) it decays to nothing. Checked from t = 0.5 (50 ε)."""
    ts = jnp.linspace(0.5, 1.0, 11)
    perfect = _hgo_velocity_error(jnp.asarray(0.01), 0.0, ts)
    assert np.max(np.abs(perfect)) < 1e-9
    delta = 0.5
    errs = []
    for eps in (0.01, 0.005):
        e2 = np.asarray(_hgo_velocity_error(jnp.asarray(eps), delta, ts))
        np.testing.assert_allclose(e2, 2 * eps * delta, rtol=1e-6)
        errs.append(np.max(np.abs(e2)))
    order = np.log(errs[0] / errs[1]) / np.log(2.0)
    assert 0.95 <= order <= 1.05, order


# --- extended-state observer ---------------------------------------------------------


class _TwoLink(eqx.Module):
    """A 2-DOF mechanical plant of the test's own, with a configuration-dependent mass
    matrix (SPD: det = (2 + c) - (0.3 + 0.2 c)² > 0) and input matrix."""

    def mass_matrix(self, q):
        c = jnp.cos(q[1])
        return jnp.array([[2.0 + c, 0.3 + 0.2 * c], [0.3 + 0.2 * c, 1.0]])

    def bias(self, q, qd):
        return jnp.array([4.0 * q[0] + 0.5 * qd[0], 3.0 * jnp.sin(q[1] - 1.0) + 0.4 * qd[1]])

    def input_matrix(self, q):
        return jnp.array([[1.0, 0.2 * jnp.sin(q[0])], [0.0, 1.0]])


def _command(t):
    return jnp.stack([2.0 * jnp.sin(2.0 * t), 1.5 * jnp.cos(3.0 * t)])


@eqx.filter_jit
def _eso_run(omega, d, ts):
    """(d̂, q̂̇ - q̇) at ts on D q̈ + bias = B F(t) + d, d constant, seen by the ESO."""
    plant, est = _TwoLink(), ExtendedStateObserver(omega)

    def field(t, s, args):
        (q, qd), obs = s
        F = _command(t)
        qdd = ModelAcceleration(plant, F)(q, qd) + jnp.linalg.solve(plant.mass_matrix(q), d)
        return ((qd, qdd), est.derivative(obs, q, ModelAcceleration(plant, F)))

    q0, qd0 = jnp.array([0.2, -0.4]), jnp.array([0.5, -0.3])
    (q, qd), obs = _solve(field, ((q0, qd0), est.init_state(q0)), ts[-1], ts, None)
    estimates = jax.vmap(lambda o, y, v: est.estimate(o, y, v))(obs, q, qd)
    return estimates.d, estimates.qd - qd, q


def test_extended_state_observer_converges_to_a_constant_disturbance():
    """d̂ → d (generalized forces) while the arm moves and D(q) varies: relative error
    < 1e-3 from 30/ω on (the error poles are at -ω), and q̂̇ → q̇."""
    omega = 60.0
    d = jnp.array([0.3, -0.2])
    ts = jnp.linspace(0.5, 1.0, 11)
    d_hat, qd_err, q = _eso_run(jnp.asarray(omega), d, ts)
    assert np.ptp(np.cos(np.asarray(q[:, 1]))) > 0.2  # D(q) does change along the run
    rel = np.linalg.norm(np.asarray(d_hat) - np.asarray(d), axis=1) / np.linalg.norm(d)
    assert np.max(rel) < 1e-3, rel
    assert np.max(np.abs(qd_err)) < 1e-4


def test_model_acceleration_solves_the_equations_of_motion():
    """D(q) q̈ + bias(q, q̇) = B(q) F at the acceleration ModelAcceleration returns."""
    plant = _TwoLink()
    q, qd, F = jnp.array([0.3, 0.7]), jnp.array([-0.2, 0.4]), jnp.array([1.0, -2.0])
    accel = ModelAcceleration(plant, F)
    qdd = np.asarray(accel(q, qd))
    D, B = np.asarray(plant.mass_matrix(q)), np.asarray(plant.input_matrix(q))
    np.testing.assert_allclose(
        D @ qdd + np.asarray(plant.bias(q, qd)), B @ np.asarray(F), atol=1e-12
    )
    np.testing.assert_allclose(accel.mass_matrix(q), D, atol=0)


# --- bad input -----------------------------------------------------------------------

ESTIMATORS = [
    (DirtyDerivative, "tau"),
    (LevantDifferentiator, "L"),
    (HighGainObserver, "eps"),
    (ExtendedStateObserver, "omega"),
]


@pytest.mark.parametrize("cls, field", ESTIMATORS)
@pytest.mark.parametrize("value, shown", BAD_VALUES)
def test_estimators_refuse_non_positive_or_non_finite_gains(cls, field, value, shown):
    assert_refuses_bad_value(cls, field, value, shown)


@pytest.mark.parametrize("cls, field", ESTIMATORS)
def test_estimators_check_refuses_gains_not_scalar_or_per_coordinate(cls, field):
    assert_check_refuses_bad_shapes(cls, field)
