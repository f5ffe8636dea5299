"""Sliding surfaces (gdsmc.surfaces) against their defining properties: the acceleration a
keeps Ṡ = 0 (checked by central differences of S along the flow, not by the closed forms);
the perfect-model identity Ṡ = (∂S/∂ė) D⁻¹ r on the arm; the smooth signed power."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import gdsmc
from gdsmc.surfaces import (
    AbstractSurface,
    FastTerminalSurface,
    LinearSurface,
    NonsingularTerminalSurface,
    PIDSurface,
    TerminalSurface,
    sig,
    sig_prime,
)

SETTINGS = settings(max_examples=30, deadline=None)
N = 6
ARM = gdsmc.ContinuumArm()


class TanhSurface(AbstractSurface):
    """A user's surface: S = ė + λ tanh(e/w), with only `value` written (its acceleration
    is the base class's, by autodiff)."""

    lam: jax.Array = eqx.field(converter=jnp.asarray)
    w: jax.Array = eqx.field(converter=jnp.asarray)

    def value(self, e, ed, z):
        return ed + self.lam * jnp.tanh(e / self.w)


SURFACES = {
    "linear": LinearSurface(jnp.array([1.0, 2, 3, 4, 5, 6])),
    "pid": PIDSurface(4.0),
    "terminal": TerminalSurface(2.0, 0.6, 1e-2),
    "fast-terminal": FastTerminalSurface(3.0, jnp.array([1.0, 1, 1, 2, 2, 2]), 0.5, 1e-2),
    "nonsingular-terminal": NonsingularTerminalSurface(2.0, 1.5, 1e-2),
    "user (autodiff)": TanhSurface(3.0, 0.05),
}


def _vec(lo, hi):
    return st.lists(st.floats(lo, hi), min_size=N, max_size=N).map(np.array)


@pytest.mark.parametrize("name", list(SURFACES))
@SETTINGS
@given(e=_vec(-0.3, 0.3), ed=_vec(-2.0, 2.0), z=_vec(-0.1, 0.1), qdd_d=_vec(-5.0, 5.0))
def test_acceleration_keeps_the_surface_still(name, e, ed, z, qdd_d):
    """Along the flow ė, ë = a - q̈_d, ż = e, dS/dt = 0 (central differences of S)."""
    surface = SURFACES[name]
    a = np.asarray(surface.acceleration(e, ed, z, qdd_d))
    edd = a - qdd_d
    h = 1e-6

    def S_at(sgn):
        return np.asarray(surface.value(e + sgn * h * ed, ed + sgn * h * edd, z + sgn * h * e))

    S_dot = (S_at(1) - S_at(-1)) / (2 * h)
    scale = 1 + np.abs(edd).max() + np.abs(ed).max()
    np.testing.assert_allclose(S_dot, 0.0, atol=1e-6 * scale)


@pytest.mark.parametrize("name", list(SURFACES))
def test_perfect_model_surface_dynamics_on_the_arm(name):
    """Plant = model: Ṡ = (∂S/∂ė) D⁻¹ r for r = -K tanh(S/φ), with q̈ from the arm's own
    forward dynamics and Ṡ, ∂S/∂ė by central differences."""
    rng = np.random.default_rng(0)
    ref = gdsmc.default_step(ARM)
    q_d, qd_d, qdd_d = (np.asarray(x) for x in ref(0.3))
    q = q_d + rng.normal(size=N) * np.array([0.005, 0.005, 0.005, 0.05, 0.05, 0.05])
    qd = rng.normal(size=N) * 0.3
    z = rng.normal(size=N) * 0.01
    reaching = gdsmc.ConstantRate(jnp.array([20.0, 20, 20, 0.5, 0.5, 0.5]), 0.2)
    ctrl = gdsmc.SlidingModeController(surface=SURFACES[name], reaching=reaching)
    F = ctrl(ARM, q, qd, q_d, qd_d, qdd_d, z)
    qdd = np.asarray(ARM.acceleration(q, qd, F))
    e, ed, edd = q - q_d, qd - qd_d, qdd - qdd_d
    value = SURFACES[name].value
    h = 1e-6
    S_dot = (
        np.asarray(value(e + h * ed, ed + h * edd, z + h * e))
        - np.asarray(value(e - h * ed, ed - h * edd, z - h * e))
    ) / (2 * h)
    dS_ded = (np.asarray(value(e, ed + h, z)) - np.asarray(value(e, ed - h, z))) / (2 * h)
    S = np.asarray(value(e, ed, z))
    r = -np.asarray(reaching.K) * np.tanh(S / 0.2)
    want = dS_ded * np.linalg.solve(np.asarray(ARM.mass_matrix(q)), r)
    np.testing.assert_allclose(S_dot, want, rtol=1e-5, atol=1e-6 * np.abs(want).max())


@SETTINGS
# |x| > 1e-100: below ~1e-154, x² underflows and sig(x; γ, 0) is computed from a rounded
# (subnormal or zero) square
@given(
    x=st.floats(-3.0, 3.0).filter(lambda v: v == 0 or abs(v) > 1e-100),
    gamma=st.floats(0.1, 1.9),
    eps=st.floats(1e-3, 0.5),
)
def test_sig_is_the_smooth_signed_power(x, gamma, eps):
    np.testing.assert_allclose(
        float(sig(x, gamma, 0.0)), math.copysign(abs(x) ** gamma, x) if x else 0.0, rtol=1e-12
    )
    np.testing.assert_allclose(
        float(sig(x, gamma, eps)), x * (x * x + eps * eps) ** ((gamma - 1) / 2), rtol=1e-12
    )
    h = 1e-6
    fd = (float(sig(x + h, gamma, eps)) - float(sig(x - h, gamma, eps))) / (2 * h)
    np.testing.assert_allclose(float(sig_prime(x, gamma, eps)), fd, rtol=1e-5, atol=1e-8)


def test_sig_gradients_are_finite_at_zero():
    """ε > 0 or not, no NaN in any derivative at x = 0 (for ε > 0 the slope is ε^(γ-1))."""
    for eps in (0.0, 1e-3):
        grads = jax.grad(lambda x, g, e: sig(x, g, e), argnums=(1, 2))(0.0, 0.5, eps)
        assert all(np.isfinite(float(g)) for g in grads)
    np.testing.assert_allclose(float(jax.grad(sig)(0.0, 0.5, 1e-3)), 1e-3**-0.5, rtol=1e-12)
    a = NonsingularTerminalSurface(2.0, 1.5, 0.0).acceleration(
        jnp.zeros(2), jnp.zeros(2), jnp.zeros(2), jnp.zeros(2)
    )
    np.testing.assert_array_equal(a, 0.0)  # ė / sig'(ė) → 0 at ė = 0, not 0/0


def test_bounded_parameters_declare_their_intervals():
    """What tuning reads to keep a bounded parameter inside its interval."""
    assert TerminalSurface.intervals == {"gamma": (0.0, 1.0)}
    assert FastTerminalSurface.intervals == {"gamma": (0.0, 1.0)}
    assert NonsingularTerminalSurface.intervals == {"rho": (1.0, 2.0)}
    assert gdsmc.PowerRate.intervals == {"alpha": (0.0, 1.0)}
    assert LinearSurface.intervals == {} and gdsmc.SuperTwisting.intervals == {}
