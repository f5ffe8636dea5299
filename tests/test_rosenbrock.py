"""Tests of the Rosenbrock solvers (`gdsmc.rosenbrock`) against truth: empirical orders
of convergence and of the error estimate on problems with known solutions, L-stability on
a very stiff problem, and agreement with a tight-tolerance solve of gdsmc's closed loop.
Forward- and reverse-mode gradients through Rodas5P (the default solver) are checked
against central differences in tests/test_gradients.py.

The orders check the tableaus (copied from OrdinaryDiffEq.jl): a wrong digit in a
coefficient breaks an order condition and shows up as a lower observed order.
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gdsmc
from gdsmc.rosenbrock import Rodas4, Rodas5P

SOLVERS = [(Rodas4(), 4), (Rodas5P(), 5)]
IDS = ["Rodas4", "Rodas5P"]


def _solve_const(vf, solver, y0, t1, n, ts=None):
    """A constant-step solve with n steps, saving at `ts` (and t1)."""
    saveat = diffrax.SaveAt(t1=True) if ts is None else diffrax.SaveAt(ts=ts)
    return diffrax.diffeqsolve(
        diffrax.ODETerm(vf), solver, 0.0, t1, t1 / n, y0, saveat=saveat, max_steps=10_000
    )


def _orders(errors):
    errors = np.asarray(errors)
    return np.log2(errors[:-1] / errors[1:])


# A nonlinear system (a PyTree state, as gdsmc's) with a known solution:
# a' = -a², b' = a b  =>  a = 1 / (1 + t), b = 1 + t (b = 1/a).
def _nonlinear(t, y, args):
    a, b = y
    return -(a**2), a * b


def _nonlinear_exact(t):
    return 1 / (1 + t), 1 + t


@pytest.mark.parametrize(("solver", "order"), SOLVERS, ids=IDS)
def test_convergence_order(solver, order):
    """Global error ~ h^order with constant steps; the dense output converges too."""
    y0 = (jnp.array([1.0]), jnp.array([1.0]))
    t1, ts = 2.0, jnp.array([0.33, 1.1, 1.77, 2.0])  # interior ts exercise the dense output
    errors, dense = [], []
    for n in (16, 32, 64, 128):
        ys = _solve_const(_nonlinear, solver, y0, t1, n, ts).ys
        a_ex, b_ex = _nonlinear_exact(np.asarray(ts))
        err = np.maximum(np.abs(ys[0][:, 0] - a_ex), np.abs(ys[1][:, 0] - b_ex))
        errors.append(err[-1])
        dense.append(err[:-1].max())
    observed = _orders(errors)
    assert np.all(np.abs(observed[1:] - order) < 0.35), observed
    # the dense output is of order `order - 1` locally: at least that globally
    assert np.all(_orders(dense)[1:] > order - 1 - 0.3), _orders(dense)


@pytest.mark.parametrize(("solver", "order"), SOLVERS, ids=IDS)
def test_error_estimate_order(solver, order):
    """One step of size h: the local error is O(h^(order+1)), the embedded estimate
    O(h^order) (the embedded method is one order lower)."""
    term = diffrax.ODETerm(_nonlinear)
    y0 = (jnp.array([1.0]), jnp.array([1.0]))
    local, estimate = [], []
    for h in (0.1, 0.05, 0.025, 0.0125):
        y1, y_err, *_ = solver.step(term, 0.0, h, y0, None, None, False)
        a_ex, b_ex = _nonlinear_exact(h)
        local.append(max(abs(float(y1[0][0]) - a_ex), abs(float(y1[1][0]) - b_ex)))
        estimate.append(max(abs(float(y_err[0][0])), abs(float(y_err[1][0]))))
    assert np.all(np.abs(_orders(local)[1:] - (order + 1)) < 0.4), _orders(local)
    assert np.all(np.abs(_orders(estimate)[1:] - order) < 0.4), _orders(estimate)


@pytest.mark.parametrize(("solver", "order"), SOLVERS, ids=IDS)
def test_non_autonomous_order(solver, order):
    """y' = -(y - sin t) + cos t, y = sin t: the stages' times and the h d_i ∂f/∂t terms
    must be right for the full order (measured without the ∂f/∂t terms: order 1 for
    Rodas4, 2 for Rodas5P). Non-stiff on purpose: at h |λ| ~ 1 Rodas4 shows the known
    order reduction of Rosenbrock methods on this (Prothero-Robinson) problem."""
    L = 1.0

    def vf(t, y, args):
        return -L * (y - jnp.sin(t)) + jnp.cos(t)

    t1 = 2.0
    errors = [
        abs(float(_solve_const(vf, solver, jnp.array([0.0]), t1, n).ys[-1, 0]) - np.sin(t1))
        for n in (16, 32, 64, 128)
    ]
    observed = _orders(errors)
    assert np.all(np.abs(observed[1:] - order) < 0.4), observed


@pytest.mark.parametrize(("solver", "order"), SOLVERS, ids=IDS)
def test_stiff_large_steps(solver, order):
    """y' = -1e6 (y - cos t): steps of 0.1 (h λ = -1e5) stay on the slow solution
    y ≈ cos t + sin(t) / 1e6 (L-stability and stiff accuracy), from an initial layer too."""
    L = 1e6

    def vf(t, y, args):
        return -L * (y - jnp.cos(t))

    t1, n = 3.0, 30
    y = _solve_const(vf, solver, jnp.array([2.0]), t1, n).ys[-1, 0]
    slow = (L**2 * np.cos(t1) + L * np.sin(t1)) / (L**2 + 1)
    assert abs(float(y) - slow) < 1e-7


# A state component the vector field never reads (its Jacobian column is zero, and the
# solver leaves it out of the Jacobian's jvp): c' = a, c = log(1 + t), placed first so
# that the columns it skips shift the others.
def _partly_read(t, y, args):
    c, a, b = y
    return a, -(a**2), a * b


def test_unread_components_are_found():
    """`_read_components` finds the unread leaf, also through a nested jit (as gdsmc's
    `ClosedLoop` is), and counts a leaf read by `0 * c` as read."""
    from gdsmc.rosenbrock import _read_components

    y0 = (jnp.zeros(2), jnp.ones(2), jnp.ones(2))
    expected = [False, False, True, True, True, True]
    for vf in (_partly_read, eqx.filter_jit(_partly_read)):
        read = _read_components(diffrax.ODETerm(vf), jnp.array(0.0), y0, None)
        np.testing.assert_array_equal(read, expected)

    def reads_all(t, y, args):
        c, a, b = y
        return a + 0 * c[0], -(a**2), a * b

    read = _read_components(diffrax.ODETerm(reads_all), jnp.array(0.0), y0, None)
    assert read.all()


def test_unread_components_fall_back_to_all(monkeypatch):
    """Where the liveness pass fails or returns the wrong shape, every component counts as
    read (slower, never wrong); a leaf read only inside a loop or a custom derivative
    counts as read (the pass does not look inside those)."""
    import gdsmc.rosenbrock as rb

    y0 = (jnp.zeros(2), jnp.ones(2), jnp.ones(2))

    def inside_a_loop(t, y, args):
        c, a, b = y
        return a, jax.lax.fori_loop(0, 2, lambda i, x: x + 0 * c, -(a**2)), a * b

    read = rb._read_components(diffrax.ODETerm(inside_a_loop), jnp.array(0.0), y0, None)
    assert read.all()

    def broken(*args, **kwargs):
        raise TypeError("a jaxpr it does not know")

    for live in (broken, lambda jaxpr, out: [True]):
        monkeypatch.setattr(rb, "_live_inputs", live)
        read = rb._read_components(diffrax.ODETerm(_partly_read), jnp.array(0.0), y0, None)
        assert read.all()


@pytest.mark.parametrize(("solver", "order"), SOLVERS, ids=IDS)
def test_convergence_order_with_unread_component(solver, order, monkeypatch):
    """The Jacobian assembled from the read columns only keeps the full order in every
    component (a column put in the wrong place would break the order conditions); the
    solver's steps did leave the unread column out (a spy on `_read_components`)."""
    import gdsmc.rosenbrock as rb

    seen = []
    real = rb._read_components
    monkeypatch.setattr(rb, "_read_components", lambda *a: seen.append(real(*a)) or seen[-1])
    y0 = (jnp.array([0.0]), jnp.array([1.0]), jnp.array([1.0]))
    t1 = 2.0
    errors = []
    for n in (16, 32, 64, 128):
        c, a, b = (float(x[-1, 0]) for x in _solve_const(_partly_read, solver, y0, t1, n).ys)
        a_ex, b_ex = _nonlinear_exact(t1)
        errors.append(max(abs(c - np.log1p(t1)), abs(a - a_ex), abs(b - b_ex)))
    assert seen and all(r.tolist() == [False, True, True] for r in seen), seen
    observed = _orders(errors)
    assert np.all(np.abs(observed[1:] - order) < 0.35), observed


def test_float32_stiff_coupled():
    """In float32 (a user without x64), adaptive Rodas5P on a coupled, non-normal stiff
    linear system y' = A (y - (cos t, 0, 0)), eigenvalues -1e4, -100, -1: W = I - hγJ is
    inverted in the working precision, and the solution still matches float64's exact one
    to the tolerance asked (rtol 1e-4)."""
    V = np.array([[1.0, 0.5, 0.2], [0.0, 1.0, 0.7], [0.3, 0.0, 1.0]])
    A64 = V @ np.diag([-1e4, -100.0, -1.0]) @ np.linalg.inv(V)
    t1 = 2.0

    def solve(dtype):
        A = jnp.asarray(A64, dtype)
        g = jnp.asarray([1.0, 0.0, 0.0], dtype)

        def vf(t, y, args):
            return A @ (y - jnp.cos(t) * g)

        ctrl = diffrax.PIDController(rtol=1e-4, atol=1e-6)
        # times in the state's dtype too, as they are without x64
        t0, t1_, dt0 = (jnp.asarray(x, dtype) for x in (0.0, t1, 1e-4))
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(vf),
            Rodas5P(),
            t0,
            t1_,
            dt0,
            jnp.ones(3, dtype),
            stepsize_controller=ctrl,
            max_steps=10_000,
        )
        return sol.ys[-1], int(sol.stats["num_steps"])

    y32, steps32 = solve(jnp.float32)
    assert y32.dtype == jnp.float32
    # exact: y = x_p(t) + e^{At}(y0 - x_p(0)), x_p the particular solution of the forcing
    # -A g cos t, x_p = Re[(iI - A)⁻¹ (-A g) e^{it}]
    g = np.array([1.0, 0.0, 0.0])
    c = np.linalg.solve(1j * np.eye(3) - A64, -A64 @ g)
    w, U = np.linalg.eig(A64)
    expAt = (U @ np.diag(np.exp(w * t1)) @ np.linalg.inv(U)).real
    exact = (c * np.exp(1j * t1)).real + expAt @ (np.ones(3) - c.real)
    np.testing.assert_allclose(np.asarray(y32, np.float64), exact, rtol=1e-3, atol=1e-4)
    assert steps32 < 500  # stiff-stable: an explicit method needs > 2 t1 1e4 / 3.5 steps


# --- gdsmc's closed loop: the step test with the experiments' trial gains ------------------

ARM = gdsmc.ContinuumArm()
REF = gdsmc.default_step(ARM)
T1 = 1.0
TS = np.linspace(0.0, T1, 101)
LAM, K, PHI = 5.0, np.array([50.0, 50, 50, 1, 1, 1]), 0.2


def _smc(K=K):
    return gdsmc.SlidingModeController(lam=LAM, K=jnp.asarray(K, jnp.float64), phi=PHI)


def test_closed_loop_against_tight_reference():
    """At the default tolerances Rodas5P agrees with Tsit5 at rtol 1e-10 (explicit but
    accurate: at that tolerance its step is below its stability limit) to 1e-5, in fewer
    steps than Kvaerno5's ~350 on the 10 s run (the transient is in the first second).
    Rodas4 is left to the order tests, to keep this file's compilations few."""
    tight = dict(solver=diffrax.Tsit5(), rtol=1e-10, atol=1e-12)
    ref = gdsmc.simulate(ARM, _smc(), REF, T1, ts=TS, **tight)
    traj = gdsmc.simulate(ARM, _smc(), REF, T1, ts=TS, solver=Rodas5P())
    assert bool(traj.ok)
    assert np.max(np.abs(np.asarray(traj.q - ref.q))) < 1e-5
    assert np.max(np.abs(np.asarray(traj.qd - ref.qd))) < 1e-4
    assert int(traj.stats["num_steps"]) < 300
