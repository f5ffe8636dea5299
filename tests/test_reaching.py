"""Reaching laws (gdsmc.reaching) against the issue's definitions written out in numpy, and a
user's own law with state (the README example) against the theory it is built on."""

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import gdsmc
from gdsmc.reaching import (
    AdaptiveRate,
    ConstantRate,
    ExponentialRate,
    PowerRate,
    SuperTwisting,
)

N = 4
SW = {"tanh": np.tanh, "sat": lambda x: np.clip(x, -1, 1), "sign": np.sign}


def _vec(lo, hi):
    return st.lists(st.floats(lo, hi), min_size=N, max_size=N).map(np.array)


def _nonzero_vec(hi):
    """Entries in [-hi, -1e-9] or [1e-9, hi]: sgn(S) is defined (drawn directly, not
    filtered: hypothesis often draws 0.0, and filtering failed its health check)."""
    entry = st.tuples(st.floats(1e-9, hi), st.booleans()).map(lambda p: p[0] if p[1] else -p[0])
    return st.lists(entry, min_size=N, max_size=N).map(np.array)


@pytest.mark.parametrize("switching", list(SW))
@settings(max_examples=25, deadline=None)
@given(S=_nonzero_vec(2.0), x=_vec(0.0, 5.0), K=_vec(0.0, 10.0), phi=_vec(0.01, 1.0))
def test_laws_match_their_definitions(switching, S, x, K, phi):
    sw = SW[switching](S / phi)
    eps, alpha, k = 0.01, 0.4, 3.0
    cases = [
        (ConstantRate(K, phi, switching), -K * sw, ()),
        (ExponentialRate(K, k, phi, switching), -K * sw - k * S, ()),
        (PowerRate(K, alpha, phi, switching, eps), -K * (S**2 + eps**2) ** (alpha / 2) * sw, ()),
    ]
    for law, want, _ in cases:
        np.testing.assert_allclose(law.force(jnp.asarray(S), ()), want, rtol=1e-12, atol=1e-12)
        assert law.init_state(N) == ()
    st_law = SuperTwisting(K, 2 * K, phi, switching, eps)
    v = x - 2.5
    np.testing.assert_allclose(
        st_law.force(jnp.asarray(S), jnp.asarray(v)),
        -K * (S**2 + eps**2) ** 0.25 * sw + v,
        rtol=1e-12,
        atol=1e-12,
    )
    np.testing.assert_allclose(st_law.state_derivative(jnp.asarray(S), v), -2 * K * sw, atol=1e-12)
    np.testing.assert_array_equal(st_law.init_state(N), np.zeros(N))
    ad = AdaptiveRate(K, 2.0, 0.5, phi, switching)
    np.testing.assert_allclose(ad.force(jnp.asarray(S), jnp.asarray(x)), -x * sw, atol=1e-12)
    np.testing.assert_allclose(
        ad.state_derivative(jnp.asarray(S), jnp.asarray(x)),
        2.0 * np.abs(S) - 0.5 * (x - K),
        rtol=1e-12,
        atol=1e-12,
    )
    np.testing.assert_array_equal(ad.init_state(N), K)


# --- the README's user law ---------------------------------------------------------------------


class IntegralRate(gdsmc.AbstractReaching):
    """r = -K tanh(S/φ) - k_i w, ẇ = S: a constant rate plus the integral of S, which
    absorbs a constant matched disturbance that the boundary layer alone cannot."""

    K: jax.Array = eqx.field(converter=jnp.asarray)
    ki: jax.Array = eqx.field(converter=jnp.asarray)
    phi: jax.Array = eqx.field(converter=jnp.asarray)
    switching: str = eqx.field(static=True, default="tanh")
    positive: ClassVar = ("phi",)
    nonneg: ClassVar = ("K", "ki")

    def force(self, S, w):
        return -self.K * self.sw(S) - self.ki * w

    def init_state(self, n):
        return jnp.zeros(n)

    def state_derivative(self, S, w):
        return S


class UnitMass(eqx.Module):
    def mass_matrix(self, q):
        return jnp.eye(1, dtype=q.dtype)

    def bias(self, q, qd):
        return jnp.zeros_like(q)

    def input_matrix(self, q):
        return jnp.eye(1, dtype=q.dtype)


class Constant(eqx.Module):
    d: float

    def __call__(self, t):
        return jnp.array([self.d])


def test_a_user_law_with_state_plugs_in():
    """Against d = 0.5 with K = 1, φ = 0.1 on a unit mass (Ṡ = r + d): the boundary layer
    alone settles where -K tanh(S/φ) + d = 0, at S = φ atanh(d/K); with the integral,
    the equilibrium is ẇ = S = 0 and k_i w = d."""
    ref = gdsmc.Step(jnp.array([0.0]), jnp.array([0.2]))
    surface, d, K, phi, ki = gdsmc.LinearSurface(2.0), 0.5, 1.0, 0.1, 20.0
    runs = {}
    for name, law in (("constant", ConstantRate(K, phi)), ("integral", IntegralRate(K, ki, phi))):
        ctrl = gdsmc.SlidingModeController(surface=surface, reaching=law)
        runs[name] = gdsmc.simulate(UnitMass(), ctrl, ref, 8.0, disturbance=Constant(d))
    S_const = float(runs["constant"].S[-1, 0])
    np.testing.assert_allclose(S_const, phi * np.arctanh(d / K), rtol=1e-5)
    traj = runs["integral"]
    assert abs(float(traj.S[-1, 0])) < 1e-4 * S_const
    np.testing.assert_allclose(float(ki * traj.controller_state[-1, 0]), d, rtol=1e-4)
    with pytest.raises(ValueError, match=r"IntegralRate\.ki must be >= 0, got -1\.0"):
        IntegralRate(1.0, -1.0, 0.1)
