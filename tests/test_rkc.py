"""gdsmc.RKC (second-order Runge-Kutta-Chebyshev) against theory: its observed order, the
stability interval it claims (stable inside, divergent just outside), the published
asymptotic size of that interval, and on the noisy arm against a tight RK4 solve."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gdsmc
from gdsmc.rkc import coefficients


def _solve(solver, dt, L, t1):
    """y' = -L (y - cos t) - sin t, y(0) = 1: exact y = cos t for every L."""

    def f(t, y, args):
        return -L * (y - jnp.cos(t)) - jnp.sin(t)

    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(f),
        solver,
        0.0,
        t1,
        dt,
        jnp.array(1.0),
        saveat=diffrax.SaveAt(t1=True),
        stepsize_controller=diffrax.ConstantStepSize(),
        max_steps=100_000,
    )
    return float(sol.ys[-1]), float(np.cos(t1))


def test_second_order():
    solver = gdsmc.RKC(stages=5, damping=3.0)
    errs = [abs(np.subtract(*_solve(solver, dt, 1.0, 2.0))) for dt in (0.1, 0.05, 0.025)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 1.8) & (orders < 2.3)), orders


@pytest.mark.parametrize("damping", [2 / 13, 3.0])
def test_stable_inside_its_interval_and_not_outside(damping):
    solver = gdsmc.RKC(stages=6, damping=damping)
    dt, beta = 0.01, solver.stability_bound
    inside, exact = _solve(solver, dt, 0.95 * beta / dt, 5.0)
    assert abs(inside - exact) < 1e-3
    outside, _ = _solve(solver, dt, 1.1 * beta / dt, 5.0)
    assert not abs(outside) < 1e3  # diverged (or overflowed)


def test_stability_bound_matches_the_published_asymptotics():
    # Sommeijer, Shampine & Verwer (1998): beta(s) ~ (2/3)(s^2 - 1)(1 - 2 eps / 15)
    for s in (4, 8, 16, 32):
        eps = 2 / 13
        assert coefficients(s, eps)[-1] == pytest.approx(
            (2 / 3) * (s**2 - 1) * (1 - 2 * eps / 15), rel=0.02
        )


def test_stages_for_covers_the_spectral_radius():
    s = gdsmc.RKC.stages_for(20000.0, 2.5e-4)
    assert gdsmc.RKC(s).stability_bound >= 1.25 * 2.5e-4 * 20000.0
    assert gdsmc.RKC(s - 1).stability_bound < 1.25 * 2.5e-4 * 20000.0


ARM = gdsmc.ContinuumArm()
REF = gdsmc.default_step(ARM)
CTRL = gdsmc.SlidingModeController(lam=5.0, K=jnp.array([50.0, 50, 50, 1, 1, 1]), phi=0.2)
T1 = 1.0
TS = np.linspace(0.0, T1, 201)


def test_noisy_arm_against_tight_rk4():
    """The SMC loop's spectral radius is ~20,000/s (K_θ/(φ I) at the target): 0.25 ms
    with 5 stages, strongly damped, against RK4 at 25 µs."""
    noise = gdsmc.relative_noise(ARM, CTRL, REF, T1, key=jax.random.key(1))

    def run(method, dt):
        fixed = gdsmc.FixedStep(dt, hold=False, method=method)
        tr = gdsmc.simulate(ARM, CTRL, REF, T1, disturbance=noise, solver=fixed, ts=TS)
        m = gdsmc.metrics.summary(tr, REF)
        return np.array([float(m[k]) for k in ("rms_error", "control_rms")])

    ref = run(gdsmc.RK4(), 2.5e-5)
    got = run(gdsmc.RKC(stages=5, damping=3.0), 2.5e-4)
    np.testing.assert_allclose(got, ref, rtol=2e-3)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(stages=1), "RKC.stages"),
        (dict(stages=2.5), "RKC.stages"),
        (dict(stages=True), "RKC.stages"),
        (dict(damping=0.0), "RKC.damping"),
        (dict(damping=float("nan")), "RKC.damping"),
    ],
)
def test_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gdsmc.RKC(**kwargs)
    with pytest.raises(ValueError, match="FixedStep.method"):
        gdsmc.FixedStep(1e-3, method="rk4")
    with pytest.raises(ValueError, match="stages_for"):
        gdsmc.RKC.stages_for(0.0, 1e-3)
