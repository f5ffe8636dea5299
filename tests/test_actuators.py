"""Actuator stages (gdsmc.actuators) and sensors (gdsmc.sensors) standalone: hand-computed
rate-limited ramps, the lag's exponential step response (integrated by RK4), the order of a
chain's stages, the quantizer's rounding, and their refusal of bad parameters."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from stage_checks import BAD_VALUES, assert_check_refuses_bad_shapes, assert_refuses_bad_value

from gdsmc.actuators import Chain, Lag, RateLimit, Saturation
from gdsmc.sensors import Quantizer


def _rk4_outputs(actuator, u, t1, dt=5e-4):
    """(t, F(t)) of `actuator` driven by the constant input u from init_state(0), by fixed
    RK4 on its `derivative`, every step saved."""
    n = round(t1 / dt)

    def f(s):
        return actuator.derivative(s, u)

    def step(s, _):
        k1 = f(s)
        k2 = f(jax.tree.map(lambda a, b: a + dt / 2 * b, s, k1))
        k3 = f(jax.tree.map(lambda a, b: a + dt / 2 * b, s, k2))
        k4 = f(jax.tree.map(lambda a, b: a + dt * b, s, k3))
        s = jax.tree.map(
            lambda a, b1, b2, b3, b4: a + dt / 6 * (b1 + 2 * b2 + 2 * b3 + b4), s, k1, k2, k3, k4
        )
        return s, actuator.output(s, u)

    _, F = jax.lax.scan(step, actuator.init_state(jnp.zeros_like(u)), None, length=n)
    return dt * np.arange(1, n + 1), np.asarray(F)


def _samples(actuator, inputs, T, F0):
    """The applied F after each sample, inputs one per sample, from init_state(F0)."""
    state, out = actuator.init_state(F0), []
    for u in inputs:
        state = actuator.sample(state, u, T)
        out.append(np.asarray(actuator.output(state, u)))
    return np.array(out)


def test_rate_limit_moves_by_the_clipped_increment_per_sample():
    """From rest, rate (100, 10) N/s at T = 0.01 s: at most (1, 0.1) N per sample, so a step
    to 2 N ramps as min(k rate T, 2) and a small change passes whole."""
    act = RateLimit(jnp.array([100.0, 10.0]))
    T, zero = 0.01, jnp.zeros(2)
    np.testing.assert_allclose(act.init_state(jnp.array([3.0, -1.0])), [3.0, -1.0])
    np.testing.assert_allclose(act.sample(zero, jnp.array([10.0, 0.05]), T), [1.0, 0.05])
    np.testing.assert_allclose(act.sample(zero, jnp.array([-10.0, -10.0]), T), [-1.0, -0.1])
    F = _samples(act, [jnp.full(2, 2.0)] * 30, T, zero)
    k = np.arange(1, 31)
    want = np.stack([np.minimum(k * 1.0, 2.0), np.minimum(k * 0.1, 2.0)], axis=1)
    np.testing.assert_allclose(F, want, atol=1e-12)
    assert act.needs_sample_time
    np.testing.assert_array_equal(act.derivative(zero, zero), zero)  # held between samples


def test_lag_step_response_is_one_minus_exp():
    """τ Ḟ = u - F from F(0) = 0 with u = 1: F(t) = 1 - exp(-t/τ), per input."""
    tau = np.array([0.1, 0.05])
    t, F = _rk4_outputs(Lag(jnp.asarray(tau)), jnp.ones(2), 0.5)
    np.testing.assert_allclose(F, 1 - np.exp(-t[:, None] / tau), atol=1e-10)
    act = Lag(0.1)
    np.testing.assert_allclose(act.init_state(jnp.array([2.0])), [2.0])  # starts at F0
    assert not act.needs_sample_time


def test_chain_applies_its_stages_in_order_on_a_large_step():
    """A 10 N step, limit 1 N, τ = 0.05 s: Lag then Saturation clips the lagged force,
    min(10 (1 - e^(-t/τ)), 1), which reaches the limit at t = -τ ln 0.9; Saturation then
    Lag lags the clipped command, 1 - e^(-t/τ)."""
    tau, u = 0.05, jnp.array([10.0])
    t, lag_sat = _rk4_outputs(Chain(Lag(tau), Saturation(1.0)), u, 0.3)
    _, sat_lag = _rk4_outputs(Chain(Saturation(1.0), Lag(tau)), u, 0.3)
    np.testing.assert_allclose(
        lag_sat[:, 0], np.minimum(10 * (1 - np.exp(-t / tau)), 1.0), atol=1e-10
    )
    np.testing.assert_allclose(sat_lag[:, 0], 1 - np.exp(-t / tau), atol=1e-10)
    assert not Chain(Lag(tau), Saturation(1.0)).needs_sample_time


def test_chain_of_sampled_stages_winds_up_only_when_the_limiter_comes_first():
    """Step to 10 N for 40 samples then to 0, rate 30 N/s at T = 0.01 (0.3 N per sample),
    limit 1 N. Saturation then RateLimit: ramps 0.3, 0.6, 0.9, 1 and comes straight back
    down from 1. RateLimit then Saturation: the same ramp out, but its limiter has wound
    up to 10 N behind the clip, so the output stays at 1 N until it has ramped down to 1
    (30 samples)."""
    T, F0 = 0.01, jnp.zeros(1)
    inputs = [jnp.array([10.0])] * 40 + [jnp.array([0.0])] * 40
    sat_rate = _samples(Chain(Saturation(1.0), RateLimit(30.0)), inputs, T, F0)[:, 0]
    rate_sat = _samples(Chain(RateLimit(30.0), Saturation(1.0)), inputs, T, F0)[:, 0]
    np.testing.assert_allclose(sat_rate[:5], [0.3, 0.6, 0.9, 1.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(rate_sat[:5], [0.3, 0.6, 0.9, 1.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(sat_rate[40:45], [0.7, 0.4, 0.1, 0.0, 0.0], atol=1e-12)
    # limiter at 10 after 40 samples (34 reach it); down by 0.3 per sample: below 1 at sample 30
    down = 10.0 - 0.3 * np.arange(1, 41)
    np.testing.assert_allclose(rate_sat[40:], np.clip(np.maximum(down, 0.0), -1.0, 1.0), atol=1e-12)
    assert rate_sat[40 + 28] == 1.0 and rate_sat[40 + 30] < 1.0
    assert Chain(Saturation(1.0), RateLimit(30.0)).needs_sample_time


def test_quantizer_rounds_to_the_nearest_step_per_coordinate():
    """Resolution (0.01 m, 0.1 rad): 0.123 → 0.12, 0.26 → 0.3, -0.047 → -0.05, 0.04 → 0.0;
    every output is a multiple of its step within half a step of q; zero gradient in q."""
    sensor = Quantizer(jnp.array([0.01, 0.1]))
    np.testing.assert_allclose(sensor.measure(jnp.array([0.123, 0.26])), [0.12, 0.3], atol=1e-15)
    np.testing.assert_allclose(sensor.measure(jnp.array([-0.047, 0.04])), [-0.05, 0.0], atol=1e-15)
    q = jax.random.uniform(jax.random.key(0), (100, 2), minval=-1.0, maxval=1.0)
    step = np.array([0.01, 0.1])
    y = np.asarray(jax.vmap(sensor.measure)(q))
    assert np.all(np.abs(y - np.asarray(q)) <= step / 2 + 1e-15)
    np.testing.assert_allclose(y / step, np.round(y / step), atol=1e-9)
    grad = jax.grad(lambda q: jnp.sum(sensor.measure(q)))(jnp.array([0.123, 0.26]))
    np.testing.assert_array_equal(grad, [0.0, 0.0])


# --- bad input -----------------------------------------------------------------------

STAGES = [(Saturation, "limit"), (RateLimit, "rate"), (Lag, "tau"), (Quantizer, "step")]


@pytest.mark.parametrize("cls, field", STAGES)
@pytest.mark.parametrize("value, shown", BAD_VALUES)
def test_stages_refuse_non_positive_or_non_finite_parameters(cls, field, value, shown):
    assert_refuses_bad_value(cls, field, value, shown)


@pytest.mark.parametrize("cls, field", STAGES)
def test_check_refuses_parameters_not_scalar_or_one_per_input(cls, field):
    assert_check_refuses_bad_shapes(cls, field)


def test_chain_refuses_no_stage_or_a_non_stage_and_checks_every_stage():
    with pytest.raises(ValueError, match="Chain.stages"):
        Chain()
    with pytest.raises(ValueError, match="Chain.stages"):
        Chain(Lag(0.1), "saturation")
    chain = Chain(Lag(0.1), Chain(Saturation(jnp.ones(3))))
    chain.check(3)
    with pytest.raises(ValueError, match=r"Saturation\.limit .*got shape \(3,\)"):
        chain.check(2)
