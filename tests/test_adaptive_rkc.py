"""gdsmc.rkc.AdaptiveRKC (RKC with error control and the stages chosen per step) against
theory: its order at fixed and adaptive steps against the matrix exponential, the
stability interval of the stages it picks, exact gradients in both modes against central
differences, its spectral-radius estimate against a known spectrum, a problem far stiffer
than `max_stages` covers at the first step, and bad input."""

import functools

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from gdsmc.rkc import AdaptiveRKC, coefficients

# y' = A y: a slow mode (-1), a coupled one (-3) and a stiff one (-400), not symmetric
A = np.array([[-1.0, 0.5, 0.0], [0.0, -3.0, 2.0], [0.0, 0.0, -400.0]])
Y0 = np.array([1.0, -0.5, 2.0])
T1 = 1.0


def _linear(t, y, args):
    return jnp.asarray(A) @ y


@pytest.fixture(scope="module")
def linear_solve():
    """(dt or rtol, constant?) -> (y(T1), steps) of y' = A y, one program per controller."""

    @jax.jit
    def constant(dt):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(_linear), AdaptiveRKC(), 0.0, T1, dt, jnp.asarray(Y0),
            stepsize_controller=diffrax.ConstantStepSize(), max_steps=4096,
        )  # fmt: skip
        return sol.ys[-1], sol.stats["num_accepted_steps"]

    @jax.jit
    def adaptive(rtol):
        controller = diffrax.PIDController(rtol=rtol, atol=rtol * 1e-2, pcoeff=0.4, icoeff=0.3)
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(_linear), AdaptiveRKC(), 0.0, T1, None, jnp.asarray(Y0),
            stepsize_controller=controller, max_steps=100_000,
        )  # fmt: skip
        return sol.ys[-1], sol.stats["num_accepted_steps"]

    return lambda x, fixed: (constant if fixed else adaptive)(jnp.asarray(x))


EXACT = scipy.linalg.expm(A * T1) @ Y0


def test_second_order_at_constant_steps(linear_solve):
    # h |λ| = 8 and 4 at the stiff mode: the stages are chosen for it (s > 2)
    errors = [np.linalg.norm(np.asarray(linear_solve(dt, True)[0]) - EXACT) for dt in (0.02, 0.01)]
    order = np.log2(errors[0] / errors[1])
    assert 1.8 < order < 2.3, (errors, order)


def test_second_order_under_the_step_controller(linear_solve):
    runs = [linear_solve(rtol, False) for rtol in (1e-6, 1e-8)]
    errors = [np.linalg.norm(np.asarray(y) - EXACT) for y, _ in runs]
    steps = [int(n) for _, n in runs]
    order = np.log(errors[0] / errors[1]) / np.log(steps[1] / steps[0])  # error ∝ N^-p
    assert 1.7 < order < 2.4, (errors, steps, order)
    assert errors[1] < 1e-6


def _claimed(t, y, args):
    return args[1]


@functools.partial(jax.jit, static_argnums=2)
def _decay(rho, claimed, stages, steps=200):
    """|y(steps h)| for y' = -rho y, y(0) = 1, at h = 1, the solver told the spectral radius
    is `claimed` (so that it takes `stages` stages whatever the truth)."""
    solver = AdaptiveRKC(max_stages=stages, safety=1.0, spectral_radius=_claimed)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, args: -args[0] * y), solver, 0.0, float(steps), 1.0,
        jnp.array(1.0), (rho, claimed), stepsize_controller=diffrax.ConstantStepSize(),
        max_steps=steps + 1,
    )  # fmt: skip
    return jnp.abs(sol.ys[-1])


@pytest.mark.parametrize("stages", [6, 10])
def test_stable_inside_the_interval_of_its_stages_and_not_outside(stages):
    beta = coefficients(stages, 3.0)[-1]
    assert beta > coefficients(stages - 1, 3.0)[-1] * 1.1  # so 0.95 beta picks `stages`
    assert float(_decay(0.95 * beta, 0.95 * beta, stages)) < 1.0
    # just outside, with the solver told it is inside: the same stages, growing
    assert not float(_decay(1.1 * beta, 0.95 * beta, stages)) < 1e3


def _nonlinear(t, y, theta):
    """A stiff nonlinear problem: a slow oscillator driving a fast relaxation (-800/s)."""
    return jnp.stack([y[1], -theta * jnp.sin(y[0]), -800.0 * (y[2] - jnp.tanh(theta * y[0]))])


def _final(theta, adjoint):
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_nonlinear), AdaptiveRKC(), 0.0, 1.0, 1e-3, jnp.array([1.0, 0.0, 0.0]),
        theta, stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-12),
        adjoint=adjoint, max_steps=100_000,
    )  # fmt: skip
    return jnp.sum(sol.ys[-1] * jnp.array([1.0, 0.3, 2.0]))


def test_gradients_are_exact_in_both_modes():
    theta = 1.7
    forward = jax.jit(jax.jacfwd(lambda p: _final(p, diffrax.ForwardMode())))(jnp.asarray(theta))
    reverse = jax.jit(jax.grad(lambda p: _final(p, diffrax.RecursiveCheckpointAdjoint())))(
        jnp.asarray(theta)
    )
    f = jax.jit(lambda p: _final(p, diffrax.RecursiveCheckpointAdjoint()))
    d = 1e-5
    central = (float(f(theta + d)) - float(f(theta - d))) / (2 * d)
    assert float(forward) == pytest.approx(central, rel=1e-6)
    assert float(reverse) == pytest.approx(central, rel=1e-6)
    assert float(forward) == pytest.approx(float(reverse), rel=1e-10)


def test_spectral_radius_estimate_within_ten_percent():
    # a non-normal matrix with the known spectrum {-1500, -700 ± 300 i, -20, -3}
    rng = np.random.default_rng(0)
    V = np.eye(5) + 0.3 * rng.standard_normal((5, 5))
    block = np.diag([-1500.0, -700.0, -700.0, -20.0, -3.0])
    block[1, 2], block[2, 1] = 300.0, -300.0
    M = V @ block @ np.linalg.inv(V)
    rho_true = np.max(np.abs(np.linalg.eigvals(M)))
    assert rho_true == pytest.approx(1500.0)
    term = diffrax.ODETerm(lambda t, y, args: jnp.asarray(M) @ y)
    rho, v = AdaptiveRKC().estimate(term, 0.0, jnp.ones(5), None)
    assert abs(float(rho) - rho_true) < 0.1 * rho_true
    assert float(jnp.linalg.norm(v)) == pytest.approx(1.0)


def test_far_stiffer_than_max_stages_covers_still_matches():
    """y' = -L (y - cos t) - sin t, exact y = cos t: at the first step dt0 = 0.1, h L is
    10x what 4 stages cover; the steps must shrink under the bound, not go unstable."""
    solver = AdaptiveRKC(max_stages=4)
    beta = coefficients(4, 3.0)[-1]
    L = 10 * beta / (solver.safety * 0.1)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, args: -L * (y - jnp.cos(t)) - jnp.sin(t)), solver,
        0.0, 2.0, 0.1, jnp.array(1.0), saveat=diffrax.SaveAt(t1=True, steps=True),
        stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-8), max_steps=20_000,
    )  # fmt: skip
    ts = np.asarray(sol.ts)
    ys = np.asarray(sol.ys)[np.isfinite(ts)]  # diffrax pads the unused saves with inf
    ts = ts[np.isfinite(ts)]
    assert abs(ys[-1] - np.cos(2.0)) < 1e-5
    assert ts[-1] == pytest.approx(2.0)
    assert np.max(np.diff(ts)) <= beta / (solver.safety * L) * (1 + 1e-9)
    assert int(sol.stats["num_rejected_steps"]) >= 1


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(max_stages=1), "AdaptiveRKC.max_stages"),
        (dict(max_stages=4.5), "AdaptiveRKC.max_stages"),
        (dict(max_stages=True), "AdaptiveRKC.max_stages"),
        (dict(safety=0.0), "AdaptiveRKC.safety"),
        (dict(safety=-1.0), "AdaptiveRKC.safety"),
        (dict(safety=float("nan")), "AdaptiveRKC.safety"),
        (dict(damping=0.0), "AdaptiveRKC.damping"),
        (dict(power_iterations=0), "AdaptiveRKC.power_iterations"),
        (dict(spectral_radius=3.0), "AdaptiveRKC.spectral_radius"),
    ],
)
def test_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AdaptiveRKC(**kwargs)


@pytest.mark.parametrize("value", [-1.0, float("nan"), float("inf")])
def test_bad_spectral_radius_refused(value):
    solver = AdaptiveRKC(spectral_radius=lambda t, y, args: value)
    with pytest.raises(ValueError, match=r"AdaptiveRKC.spectral_radius .*" + str(value)[:3]):
        solver.check(0.0, jnp.ones(2))
    if value == -1.0:  # and in a solve, when it runs
        with pytest.raises(Exception, match="AdaptiveRKC.spectral_radius"):
            diffrax.diffeqsolve(
                diffrax.ODETerm(lambda t, y, args: -y), solver, 0.0, 1.0, 0.1, jnp.ones(2),
                stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-8),
            )  # fmt: skip
