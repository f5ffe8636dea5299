"""TrackingCost against an independent numpy computation on synthetic trajectories.

No closed-loop solve here: the cost only reads `ts`, `e` and `F` of a `Trajectory`, so a
hand-made one with known content checks every term exactly and compiles in milliseconds.
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from gdsmc import Step, TrackingCost, Trajectory
from gdsmc.cost import time_average

T, N = 41, 6
RNG = np.random.default_rng(0)
# A non-uniform grid, so trapezoid weights and interval lengths are not all equal.
TS_NONUNIFORM = np.concatenate([[0.0], np.cumsum(RNG.uniform(0.005, 0.03, T - 1))])
TS_UNIFORM = np.linspace(0.0, 0.8, T)
Q0 = np.array([0.2, 0.2, 0.2, -0.1, 0.05, 0.0])
# Joints 2 and 5 do not move: their error scale must be 1, not 0.
AMPLITUDE = np.array([0.02, -0.03, 0.0, 0.2, -0.1, 0.0])
REF = Step(Q0, Q0 + AMPLITUDE)


def fake_trajectory(ts, e, F, e_measured=None):
    """A trajectory with tracking error `e`, actuator inputs `F` and, as measured by the
    controller, `e_measured` (default `e`: no measurement noise)."""
    ts = jnp.asarray(ts)
    zeros = jnp.zeros((ts.shape[0], N))
    return Trajectory(
        ts=ts,
        q=zeros,
        qd=zeros,
        z=zeros,
        F=jnp.asarray(F),
        u=zeros,
        S=zeros,
        e=jnp.asarray(e),
        e_measured=jnp.asarray(e if e_measured is None else e_measured),
        ok=jnp.array(True),
        admissible=jnp.array(True),
        result=diffrax.RESULTS.successful,
        stats={},
    )


def random_trajectory(ts, seed):
    rng = np.random.default_rng(seed)
    e = rng.normal(size=(T, N)) * np.array([0.01, 0.01, 0.01, 0.1, 0.1, 0.1])
    F = rng.normal(size=(T, N)) * 10.0
    return fake_trajectory(ts, e, F), e, F


def numpy_terms(ts, e, F, scale):
    """The three terms written out with plain loops."""
    duration = ts[-1] - ts[0]

    def trapezoid(y):
        return sum(0.5 * (y[k] + y[k + 1]) * (ts[k + 1] - ts[k]) for k in range(len(ts) - 1))

    err = np.array([sum((e[k, j] / scale[j]) ** 2 for j in range(N)) for k in range(T)])
    eff = np.array([sum(F[k, i] ** 2 for i in range(N)) for k in range(T)])
    chat = 0.0
    for k in range(T - 1):
        dt = ts[k + 1] - ts[k]
        rate = (F[k + 1] - F[k]) / dt
        chat += np.sum(rate**2) * dt  # piecewise-constant rate: integral over the interval
    return {
        "error": trapezoid(err) / duration,
        "effort": trapezoid(eff) / duration,
        "chatter": chat / duration,
    }


EXPECTED_SCALE = np.where(np.abs(AMPLITUDE) > 0, np.abs(AMPLITUDE), 1.0)

terms_jit = eqx.filter_jit(lambda cost, traj, ref: cost.terms(traj, ref))
call_jit = eqx.filter_jit(lambda cost, traj, ref: cost(traj, ref))


def test_time_average_is_trapezoid():
    x = RNG.normal(size=T)
    got = time_average(jnp.asarray(TS_NONUNIFORM), jnp.asarray(x))
    want = np.trapezoid(x, TS_NONUNIFORM) / (TS_NONUNIFORM[-1] - TS_NONUNIFORM[0])
    np.testing.assert_allclose(got, want, rtol=1e-13)
    # The average of a constant is the constant, whatever the grid and start time.
    ts = TS_NONUNIFORM + 3.0
    np.testing.assert_allclose(time_average(jnp.asarray(ts), jnp.full(T, 2.5)), 2.5, rtol=1e-14)


def test_error_scale_is_step_amplitude_with_ones_for_still_joints():
    scale = TrackingCost().error_scale(REF, 1.0)
    np.testing.assert_allclose(scale, EXPECTED_SCALE, rtol=1e-14)
    assert scale[2] == 1.0 and scale[5] == 1.0  # exactly 1 where the joint does not move
    # An explicit scale overrides the amplitudes.
    given = np.arange(1.0, N + 1)
    np.testing.assert_array_equal(
        TrackingCost(scale=jnp.asarray(given)).error_scale(REF, 1.0), given
    )


@pytest.mark.parametrize("ts", [TS_UNIFORM, TS_NONUNIFORM], ids=["uniform", "nonuniform"])
def test_terms_match_numpy(ts):
    traj, e, F = random_trajectory(ts, seed=1)
    got = terms_jit(TrackingCost(), traj, REF)
    want = numpy_terms(np.asarray(ts), e, F, EXPECTED_SCALE)
    assert set(got) == {"error", "effort", "chatter"}
    for name in want:
        np.testing.assert_allclose(got[name], want[name], rtol=1e-12, err_msg=name)


def test_the_tracking_term_is_the_true_error_not_the_measured_one():
    """Under measurement noise the controller measures e + n (`e_measured`); the cost's
    tracking term is the true error's, whatever was measured."""
    _, e, F = random_trajectory(TS_NONUNIFORM, seed=3)
    measured = e + np.random.default_rng(4).normal(size=e.shape) * 0.05
    traj = fake_trajectory(TS_NONUNIFORM, e, F, e_measured=measured)
    got = terms_jit(TrackingCost(), traj, REF)
    want = numpy_terms(TS_NONUNIFORM, e, F, EXPECTED_SCALE)
    np.testing.assert_allclose(got["error"], want["error"], rtol=1e-12)


def test_custom_scale_matches_numpy():
    traj, e, F = random_trajectory(TS_NONUNIFORM, seed=2)
    scale = np.array([0.5, 0.1, 2.0, 0.3, 1.5, 0.7])
    got = terms_jit(TrackingCost(scale=jnp.asarray(scale)), traj, REF)
    want = numpy_terms(TS_NONUNIFORM, e, F, scale)
    np.testing.assert_allclose(got["error"], want["error"], rtol=1e-12)


def test_known_closed_forms():
    """e = 0 and a linear ramp F = r t: error 0, ⟨ΣF²⟩ = Σr² t1²/3 (trapezoid is exact to
    O(Δt²)), ⟨ΣḞ²⟩ = Σr² exactly."""
    ts = np.linspace(0.0, 2.0, 2001)
    r = np.array([1.0, -2.0, 3.0, 0.5, 0.0, -1.0])
    traj = fake_trajectory(ts, np.zeros((ts.size, N)), ts[:, None] * r[None, :])
    got = TrackingCost().terms(traj, REF)
    assert float(got["error"]) == 0.0
    np.testing.assert_allclose(got["chatter"], np.sum(r**2), rtol=1e-12)
    np.testing.assert_allclose(got["effort"], np.sum(r**2) * 4.0 / 3.0, rtol=1e-6)
    # A constant force does not chatter.
    traj = fake_trajectory(ts, np.zeros((ts.size, N)), np.ones((ts.size, N)) * r[None, :])
    assert float(TrackingCost().terms(traj, REF)["chatter"]) == 0.0


def test_weights_combine_linearly():
    traj, _, _ = random_trajectory(TS_NONUNIFORM, seed=3)
    t = {k: float(v) for k, v in terms_jit(TrackingCost(), traj, REF).items()}
    # Unweighted terms do not depend on the weights.
    t2 = terms_jit(TrackingCost(w_error=3.0, w_effort=0.1, w_chatter=7.0), traj, REF)
    for k in t:
        np.testing.assert_allclose(t2[k], t[k], rtol=1e-14)
    for w in [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (2.0, 3e-3, 4e-4)]:
        cost = TrackingCost(w_error=w[0], w_effort=w[1], w_chatter=w[2])
        want = w[0] * t["error"] + w[1] * t["effort"] + w[2] * t["chatter"]
        np.testing.assert_allclose(call_jit(cost, traj, REF), want, rtol=1e-13)
    # Defaults as documented.
    default = TrackingCost()
    want = t["error"] + 5e-6 * t["effort"] + 5e-6 * t["chatter"]
    np.testing.assert_allclose(call_jit(default, traj, REF), want, rtol=1e-13)


def test_cost_is_differentiable_in_trajectory_and_weights():
    traj, e0, F0 = random_trajectory(TS_NONUNIFORM, seed=4)
    # Chatter weight large enough that all three terms matter in the gradient.
    cost = TrackingCost(w_error=1.0, w_effort=1e-3, w_chatter=1e-5)

    @jax.jit
    def f(e, F):
        return cost(eqx.tree_at(lambda tr: (tr.e, tr.F), traj, (e, F)), REF)

    e0, F0 = jnp.asarray(e0), jnp.asarray(F0)
    ge, gF = jax.jit(jax.grad(f, argnums=(0, 1)))(e0, F0)
    assert np.all(np.isfinite(ge)) and np.all(np.isfinite(gF))
    # Directional derivative vs central differences (the cost is quadratic in (e, F):
    # central differences are exact up to rounding).
    rng = np.random.default_rng(5)
    for _ in range(3):
        de, dF = jnp.asarray(rng.normal(size=e0.shape)), jnp.asarray(rng.normal(size=F0.shape))
        h = 1e-3
        fd = (f(e0 + h * de, F0 + h * dF) - f(e0 - h * de, F0 - h * dF)) / (2 * h)
        ad = jnp.sum(ge * de) + jnp.sum(gF * dF)
        np.testing.assert_allclose(ad, fd, rtol=1e-9)
    check_grads(f, (e0, F0), order=2, modes=["fwd", "rev"])
    # With respect to the weights, the gradient is the vector of terms.
    t = cost.terms(traj, REF)
    gw = jax.grad(lambda c: c(traj, REF))(cost)
    np.testing.assert_allclose(gw.w_error, t["error"], rtol=1e-13)
    np.testing.assert_allclose(gw.w_effort, t["effort"], rtol=1e-13)
    np.testing.assert_allclose(gw.w_chatter, t["chatter"], rtol=1e-13)


def test_analytic_gradient_of_error_term():
    """d⟨Σ(e/a)²⟩/de_kj = 2 w_k e_kj / a_j² / duration, w_k the trapezoid weights."""
    traj, e0, _ = random_trajectory(TS_NONUNIFORM, seed=6)
    cost = TrackingCost(w_error=1.0, w_effort=0.0, w_chatter=0.0)
    g = jax.grad(lambda e: cost(eqx.tree_at(lambda tr: tr.e, traj, e), REF))(jnp.asarray(e0))
    ts = TS_NONUNIFORM
    w = np.zeros(T)
    w[:-1] += 0.5 * np.diff(ts)
    w[1:] += 0.5 * np.diff(ts)
    want = 2 * w[:, None] * e0 / EXPECTED_SCALE[None, :] ** 2 / (ts[-1] - ts[0])
    np.testing.assert_allclose(g, want, rtol=1e-12, atol=1e-300)
