"""gdsmc.metrics against python-control's `step_info` and plain numpy, and its
reaching_time on closed loops whose reaching phase is known (analytic, scipy)."""

import math
import types

import control
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from gdsmc import SlidingModeController, SmoothStep, Step, simulate
from gdsmc.metrics import STEP_INFO_KEYS, SUMMARY_KEYS, step_info, summary

# One grid and one channel count throughout, so each jitted function compiles once.
T, N = 401, 3
TS = np.linspace(0.0, 10.0, T)

_step_info = jax.jit(step_info)
_summary = jax.jit(summary)

_CONTROL_KEYS = {
    "overshoot": "Overshoot",
    "rise_time": "RiseTime",
    "settling_time": "SettlingTime",
    "peak": "Peak",
    "peak_time": "PeakTime",
}


def second_order(ts, zeta, wn):
    """Unit step response of wn² / (s² + 2 zeta wn s + wn²)."""
    if zeta < 1:
        wd = wn * np.sqrt(1 - zeta**2)
        phi = np.arccos(zeta)
        return 1 - np.exp(-zeta * wn * ts) * np.sin(wd * ts + phi) / np.sqrt(1 - zeta**2)
    if zeta == 1:
        return 1 - (1 + wn * ts) * np.exp(-wn * ts)
    root = np.sqrt(zeta**2 - 1)
    p1, p2 = wn * (zeta - root), wn * (zeta + root)
    return 1 - (p2 * np.exp(-p1 * ts) - p1 * np.exp(-p2 * ts)) / (p2 - p1)


def reference_step_info(ts, y, y0, yf, settling=0.02, rise=(0.1, 0.9)):
    """python-control's step_info per channel on y - y0 with final value yf - y0.

    A channel that never reaches a rise threshold (python-control raises) gets None.
    """
    out = []
    for j in range(y.shape[1]):
        try:
            info = control.step_info(
                y[:, j] - y0[j],
                timepts=ts,
                final_output=yf[j] - y0[j],
                SettlingTimeThreshold=settling,
                RiseTimeLimits=rise,
            )
        except IndexError:
            info = None
        out.append(info)
    return out


def check_against_control(y, y0, yf, settling=0.02, rise=(0.1, 0.9)):
    got = {k: np.asarray(v) for k, v in _step_info(TS, y, y0, yf, settling, rise).items()}
    assert set(got) == set(STEP_INFO_KEYS)
    for key in STEP_INFO_KEYS:
        assert got[key].shape == (y.shape[1],)
    np.testing.assert_allclose(
        got["steady_state_error"], np.abs(y[-1] - yf), rtol=1e-14, atol=1e-14
    )
    for j, info in enumerate(reference_step_info(TS, y, y0, yf, settling, rise)):
        if info is None:
            assert np.isnan(got["rise_time"][j])
            continue
        for key, ckey in _CONTROL_KEYS.items():
            np.testing.assert_allclose(
                float(got[key][j]),
                info[ckey],
                rtol=1e-12,
                atol=1e-12,
                equal_nan=True,
                err_msg=f"{key}, channel {j}",
            )
    return got


def test_second_order_underdamped_overdamped_multichannel():
    y = np.stack([second_order(TS, z, 2.0) for z in (0.2, 0.6, 1.8)], axis=1)
    y0, yf = np.zeros(N), np.ones(N)
    got = check_against_control(y, y0, yf)
    # Analytic overshoot exp(-pi zeta / sqrt(1 - zeta²)) for the underdamped channels.
    for j, zeta in enumerate((0.2, 0.6)):
        analytic = 100 * np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2))
        np.testing.assert_allclose(got["overshoot"][j], analytic, rtol=1e-3)
    assert got["overshoot"][2] == 0.0


def test_steps_down_and_offsets():
    y0 = np.array([1.5, -0.3, 2.0])
    yf = np.array([-0.5, -2.3, 0.7])
    shapes = np.stack([second_order(TS, z, w) for z, w in ((0.3, 3.0), (1.0, 2.0), (0.5, 1.5))])
    y = y0 + (yf - y0) * shapes.T
    got = check_against_control(y, y0, yf)
    assert np.all(got["overshoot"][[0, 2]] > 0)
    np.testing.assert_array_equal(np.isfinite(got["settling_time"]), True)


def test_mixed_up_down_with_settling_band_and_rise_limits():
    y0 = np.array([0.2, 0.0, -1.0])
    yf = np.array([1.2, -3.0, -1.1])
    shapes = np.stack([second_order(TS, z, 1.2) for z in (0.4, 0.7, 2.5)])
    y = y0 + (yf - y0) * shapes.T
    check_against_control(y, y0, yf, settling=0.05, rise=(0.05, 0.95))


def test_unsettled_and_never_risen_are_nan():
    y0, yf = np.zeros(N), np.ones(N)
    y = np.stack(
        [
            1 + 0.5 * np.sin(3.0 * TS),  # rises but keeps oscillating: unsettled
            0.5 * (1 - np.exp(-TS)),  # stalls at half the step: never reaches 90%
            second_order(TS, 0.5, 3.0),
        ],
        axis=1,
    )
    got = check_against_control(y, y0, yf)
    assert np.isnan(got["settling_time"][0])
    assert np.isnan(got["rise_time"][1])
    assert np.isfinite(got["settling_time"][2])


def test_threshold_ties_fall_as_in_control():
    # Samples landing exactly on the rise thresholds (binary fractions of a step of 2), up
    # and down, tell python-control's ">=" from ">".
    stairs = np.repeat(
        [0.0, 0.2, 1.0, 1.8, 2.25, 1.75, 2.04, 2.0], [50, 50, 50, 50, 50, 50, 50, 51]
    )
    y0 = np.array([0.0, 1.0, 0.5])
    yf = y0 + np.array([2.0, -2.0, 2.0])
    y = np.stack([stairs, 1.0 - stairs, 0.5 + np.roll(stairs, 25)], axis=1)
    check_against_control(y, y0, yf, settling=0.02, rise=(0.1, 0.9))


def test_wrong_way_response_keeps_control_overshoot():
    # python-control compares |max(sgn y)| with |yfinal|, so a response that only ever goes
    # the wrong way by 3x a unit step reports 200 % overshoot; kept for exact agreement.
    y = np.full((T, N), -3.0)
    got = _step_info(TS, y, np.zeros(N), np.ones(N))
    np.testing.assert_allclose(got["overshoot"], 200.0)
    assert np.all(np.isnan(got["rise_time"]))


def test_zero_amplitude_channel_is_finite():
    y0 = np.array([0.4, 0.4, 1.0])
    yf = np.array([0.4, 0.4, 2.0])
    bump = 0.1 * np.exp(-TS) * np.sin(3 * TS)
    y = np.stack([y0[0] + bump, np.full(T, y0[1]), 1 + second_order(TS, 0.5, 2.0)], axis=1)
    got = _step_info(TS, y, y0, yf)
    for key in STEP_INFO_KEYS:
        assert np.all(np.isfinite(got[key])), key
    np.testing.assert_array_equal(got["overshoot"][:2], 0.0)
    np.testing.assert_array_equal(got["rise_time"][:2], 0.0)
    # Band relative to the channel's own largest excursion; a still channel settles at once.
    outside = np.nonzero(np.abs(bump) > 0.02 * np.abs(bump).max())[0]
    assert got["settling_time"][0] == TS[outside[-1] + 1]
    assert got["settling_time"][1] == TS[0]
    np.testing.assert_allclose(got["peak"][0], np.abs(bump).max(), rtol=1e-14)


def test_single_channel_and_eager():
    y = second_order(TS, 0.3, 2.0)
    got = step_info(TS, y, 0.0, 1.0)
    info = control.step_info(y, timepts=TS, final_output=1.0)
    for key, ckey in _CONTROL_KEYS.items():
        assert got[key].shape == ()
        np.testing.assert_allclose(float(got[key]), info[ckey], rtol=1e-12)


def test_vmap_over_batch():
    rng = np.random.default_rng(0)
    B = 4
    shapes = np.stack([second_order(TS, z, 2.0) for z in (0.25, 0.5, 1.5)], axis=1)
    y0 = rng.uniform(-1, 1, (B, N))
    yf = rng.uniform(-2, 2, (B, N))
    y = y0[:, None] + (yf - y0)[:, None] * shapes[None]
    batched = jax.jit(jax.vmap(step_info, in_axes=(None, 0, 0, 0)))(TS, y, y0, yf)
    for b in range(B):
        single = _step_info(TS, y[b], y0[b], yf[b])
        for key in STEP_INFO_KEYS:
            np.testing.assert_array_equal(batched[key][b], single[key])


@st.composite
def noisy_responses(draw):
    floats = lambda lo, hi: st.floats(lo, hi, allow_nan=False)  # noqa: E731
    zeta = draw(st.lists(floats(0.1, 2.5), min_size=N, max_size=N))
    wn = draw(st.lists(floats(0.8, 6.0), min_size=N, max_size=N))
    amp = np.array(draw(st.lists(floats(0.1, 4.0), min_size=N, max_size=N)))
    sign = np.array(draw(st.lists(st.sampled_from([-1.0, 1.0]), min_size=N, max_size=N)))
    y0 = np.array(draw(st.lists(floats(-3.0, 3.0), min_size=N, max_size=N)))
    noise = draw(floats(0.0, 0.2))
    seed = draw(st.integers(0, 2**32 - 1))
    settling = draw(st.sampled_from([0.02, 0.05]))
    rise = draw(st.sampled_from([(0.1, 0.9), (0.05, 0.95)]))
    yf = y0 + sign * amp
    shapes = np.stack([second_order(TS, z, w) for z, w in zip(zeta, wn, strict=True)], axis=1)
    eps = np.random.default_rng(seed).normal(size=(T, N))
    y = y0 + (yf - y0) * (shapes + noise * eps)
    return y, y0, yf, settling, rise


@settings(max_examples=20, deadline=None)
@given(noisy_responses())
def test_random_noisy_responses_match_control(case):
    y, y0, yf, settling, rise = case
    check_against_control(y, y0, yf, settling, rise)


class FakeTrajectory(eqx.Module):
    ts: jax.Array
    q: jax.Array
    qd: jax.Array
    z: jax.Array
    F: jax.Array
    u: jax.Array
    S: jax.Array
    e: jax.Array
    ok: jax.Array


class FakeStep(eqx.Module):
    q0: jax.Array
    qf: jax.Array

    def __call__(self, t):
        zero = jnp.zeros_like(self.qf)
        return self.qf, zero, zero


M = 2


def make_case(seed, q0, qf):
    rng = np.random.default_rng(seed)
    shapes = np.stack([second_order(TS, z, 2.5) for z in (0.3, 0.7, 1.4)], axis=1)
    q = q0 + (qf - q0) * shapes + 1e-3 * rng.normal(size=(T, N))
    F = np.sin(TS)[:, None] * np.array([1.0, -2.0]) + 0.3 * np.sign(rng.normal(size=(T, M)))
    arrays = dict(
        ts=TS,
        q=q,
        qd=np.gradient(q, TS, axis=0),
        z=np.zeros((T, N)),
        F=F,
        u=rng.normal(size=(T, N)),
        S=np.exp(-TS / TS[-1] * 6)[:, None] * (1 + rng.normal(size=(T, N))),
        e=q - qf,
        ok=np.array(True),
    )
    return arrays, FakeStep(jnp.asarray(q0), jnp.asarray(qf))


def expected_summary(a, q0, qf):
    ts, e, F = a["ts"], a["e"], a["F"]
    stepped = qf != q0
    infos = reference_step_info(ts, a["q"], q0, qf)
    overshoot = max((infos[j]["Overshoot"] for j in np.nonzero(stepped)[0]), default=0.0)
    settle = max(infos[j]["SettlingTime"] for j in np.nonzero(stepped)[0])
    return {
        "rms_error": np.sqrt(np.mean(e**2)),
        "rms_error_joint": np.sqrt(np.mean(e**2, axis=0)),
        "iae": np.trapezoid(np.abs(e).sum(1), ts),
        "ise": np.trapezoid((e**2).sum(1), ts),
        "itae": np.trapezoid(ts * np.abs(e).sum(1), ts),
        "overshoot_pct": overshoot,
        "settling_time": settle,
        "control_rms": np.sqrt(np.mean(F**2)),
        "control_peak": np.abs(F).max(),
        "chattering": np.mean(np.abs(np.diff(F, axis=0) / np.diff(ts)[:, None])),
        **smc_metrics(ts, e, a["S"], F),
    }


def smc_metrics(ts, e, S, F):
    """The issue's definitions, by loops over the samples."""
    T = len(ts)
    variation = sum(abs(F[k + 1, j] - F[k, j]) for k in range(T - 1) for j in range(F.shape[1]))
    power = (F**2).sum(1)
    effort = sum(0.5 * (power[k] + power[k + 1]) * (ts[k + 1] - ts[k]) for k in range(T - 1))
    S_norm = [math.sqrt(sum(x * x for x in row)) for row in S]
    peak = S_norm.index(max(S_norm))  # the search starts at the peak
    reached = [ts[k] for k in range(peak, T) if S_norm[k] <= 0.01 * S_norm[peak]]
    t_late = ts[0] + 0.9 * (ts[-1] - ts[0])
    late = [np.linalg.norm(row) for t, row in zip(ts, e, strict=True) if t >= t_late]
    return {
        "chattering_index": variation / (ts[-1] - ts[0]),
        "control_effort": effort,
        "reaching_time": reached[0] if reached else math.nan,
        "steady_state_error": sum(late) / len(late),
    }


def test_reaching_time_is_nan_when_the_surface_never_gets_there():
    """A surface that only ever halves never reaches 1% of its peak: NaN, not a time."""
    ts = np.linspace(0.0, 1.0, 11)
    S = np.ones((11, 2)) * np.where(ts < 0.5, 1.0, 0.5)[:, None]
    traj = types.SimpleNamespace(ts=ts, q=np.zeros((11, 2)), e=np.zeros((11, 2)), S=S, F=S)
    ref = FakeStep(jnp.zeros(2), jnp.zeros(2))
    got = summary(traj, ref)
    assert np.isnan(got["reaching_time"])
    np.testing.assert_allclose(got["chattering_index"], 2 * 0.5 / 1.0, rtol=1e-14)


# --- reaching_time on closed loops whose reaching phase is known -----------------------------


class Cart(eqx.Module):
    """m q̈ + c q̇ = F: one cart, the simplest plant with a reaching phase."""

    m: jax.Array
    c: jax.Array

    def mass_matrix(self, q):
        return jnp.diag(self.m)

    def bias(self, q, qd):
        return self.c * qd

    def input_matrix(self, q):
        return jnp.eye(q.shape[0], dtype=q.dtype)


LAM, K, PHI = 5.0, 2.0, 0.05  # S = ė + λe, r = -K tanh(S/φ)
CART = Cart(jnp.array([1.0]), jnp.array([0.0]))
CART_CTRL = SlidingModeController(lam=LAM, K=K, phi=PHI)
T1_CART, DQ = 0.6, 0.1
TS_CART = np.linspace(0.0, T1_CART, 601)  # 1 ms
LATE_STEP = Step(jnp.zeros(1), jnp.array([DQ]), t0=0.1)
DURATION = 0.2
SMOOTH = SmoothStep(jnp.zeros(1), jnp.array([DQ]), duration=DURATION)


def smooth_run(c):
    """The SmoothStep on a cart with damping c that the controller's model (CART) lacks."""
    plant = Cart(jnp.array([1.0]), jnp.array([c]))
    return simulate(plant, CART_CTRL, SMOOTH, T1_CART, ts=TS_CART, model=CART, throw=False)


def test_reaching_time_after_a_late_step_is_the_analytic_one():
    """A step at t0 = 0.1 s on a cart at rest: S = 0 until t0 (where the old rule stopped:
    0.0), then S(t0) = -λ Δq and, the model exact, Ṡ = -(K/m) tanh(S/φ), so
    sinh(|S|/φ) = sinh(λΔq/φ) exp(-(K/(mφ))(t - t0)): ‖S‖ is down to 1% of its peak at
    t0 + (mφ/K) ln(sinh(λΔq/φ) / sinh(0.01 λΔq/φ)) = 0.3902 s. The metric is the first
    saved t from then on."""
    traj = simulate(CART, CART_CTRL, LATE_STEP, T1_CART, ts=TS_CART)
    S0 = LAM * DQ
    t_true = 0.1 + (1.0 * PHI / K) * np.log(np.sinh(S0 / PHI) / np.sinh(0.01 * S0 / PHI))
    got = float(summary(traj, LATE_STEP)["reaching_time"])
    print(f"reaching time {got} s, analytic {t_true:.6f} s")
    assert t_true <= got < t_true + TS_CART[1]


def test_reaching_time_of_a_smooth_step_against_scipy():
    """A quintic SmoothStep (S starts at 0 and grows with the move) on a cart whose damping
    c q̇ the controller's model lacks: S rises to its peak during the move and decays
    after it, one-signed. The truth is the same loop written out by hand and integrated
    by scipy (DOP853, rtol 1e-12), |S| = 1% of its peak found by root finding after
    the peak: the metric is the first saved t from then on."""
    c, dur = 2.0, DURATION
    traj = smooth_run(c)
    assert bool(traj.ok)

    def desired(t):
        tau = np.clip(t / dur, 0.0, 1.0)
        return (
            DQ * tau**3 * (10 - 15 * tau + 6 * tau**2),
            DQ * 30 * tau**2 * (1 - tau) ** 2 / dur,
            DQ * 60 * tau * (1 - tau) * (1 - 2 * tau) / dur**2,
        )

    def surface(t, q, qd):
        q_d, qd_d, _ = desired(t)
        return (qd - qd_d) + LAM * (q - q_d)

    def rhs(t, y):
        q, qd = y
        _, qd_d, qdd_d = desired(t)
        u = 1.0 * (qdd_d - LAM * (qd - qd_d)) - K * np.tanh(surface(t, q, qd) / PHI)
        return [qd, (u - c * qd) / 1.0]

    sol = solve_ivp(
        rhs, (0, T1_CART), [0.0, 0.0], "DOP853", rtol=1e-12, atol=1e-14, dense_output=True
    )
    fine = np.linspace(0.0, T1_CART, 600_001)
    S = surface(fine, *sol.sol(fine))
    assert np.all(S[1:] < 0)  # one-signed: no zero crossing for a rule to mistake
    peak = np.argmax(np.abs(S))
    j = peak + np.argmax(np.abs(S[peak:]) <= 0.01 * np.abs(S[peak]))
    level = 0.01 * np.abs(S[peak])
    t_true = brentq(lambda t: abs(surface(t, *sol.sol(t))) - level, fine[j - 1], fine[j])
    got = float(summary(traj, SMOOTH)["reaching_time"])
    print(f"reaching time {got} s, scipy {t_true:.6f} s (peak at {fine[peak]:.4f} s)")
    assert 0.2 < t_true <= got < t_true + TS_CART[1]


def test_reaching_time_of_a_failed_run_is_nan():
    """The smooth step's run with a negative damping c = -300 the model lacks diverges; the
    solve saves inf past the stop, so max ‖S‖ is inf (the old rule then found its 1% at
    the first sample: 0.0). A failed run has no reaching time."""
    traj = smooth_run(-300.0)
    assert not bool(traj.ok)
    assert np.isnan(float(summary(traj, SMOOTH)["reaching_time"]))


@pytest.mark.parametrize(
    "q0, qf",
    [
        (np.zeros(N), np.array([0.3, -0.2, 0.5])),
        (np.array([0.2, 0.1, -0.4]), np.array([0.2, 0.6, -1.0])),  # joint 0 not stepped
    ],
)
def test_summary_matches_numpy(q0, qf):
    arrays, ref = make_case(1, q0, qf)
    want = expected_summary(arrays, q0, qf)
    traj = FakeTrajectory(**{k: jnp.asarray(v) for k, v in arrays.items()})
    got_jit = _summary(traj, ref)
    got_eager = summary(types.SimpleNamespace(**arrays), ref)
    assert set(got_jit) == set(SUMMARY_KEYS)
    for key in SUMMARY_KEYS:
        np.testing.assert_allclose(got_jit[key], want[key], rtol=1e-12, atol=1e-14, err_msg=key)
        np.testing.assert_allclose(got_eager[key], want[key], rtol=1e-12, atol=1e-14, err_msg=key)
    assert got_jit["rms_error_joint"].shape == (N,)
    assert got_jit["overshoot_pct"].shape == ()


def test_summary_vmap_over_trajectories():
    q0, qf = np.zeros(N), np.array([0.3, -0.2, 0.5])
    cases = [make_case(seed, q0, qf)[0] for seed in range(3)]
    ref = FakeStep(jnp.asarray(q0), jnp.asarray(qf))
    batch = FakeTrajectory(**{k: jnp.stack([c[k] for c in cases]) for k in cases[0]})
    got = jax.jit(jax.vmap(summary, in_axes=(0, None)))(batch, ref)
    for b, c in enumerate(cases):
        want = expected_summary(c, q0, qf)
        for key in SUMMARY_KEYS:
            np.testing.assert_allclose(got[key][b], want[key], rtol=1e-12, atol=1e-14)
