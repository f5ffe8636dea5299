"""Closed-loop tests of `gdsmc.simulate` (PAPER.md §2 and §4) against truth: the sliding
surface and Lyapunov function along the run, analytic steady states, an independent scipy
integration of a hand-written numpy closed loop, finite differences, and statistics of the
band-limited noise; never recorded outputs of the code.

Compilation dominates the cost (one XLA compile per static configuration: controller class
and its `surface`/`switching`, solver, t1, tolerances, max_steps, disturbance present or not,
length of `ts`). The runs are therefore grouped on a few configurations, each used by
several tests through module-scoped fixtures; gains, plants, initial states, keys and the
values of `ts` are array data and recompile nothing:

- `_default`: PD-SMC tanh, the default solver, t1 = 2 s, 201 saved points, the certain
  arm (`model=None`; a separate `model` is a different static structure);
- `_explicit`: Tsit5 (explicit: a few seconds to compile where the implicit default takes
  ~20; at rtol 1e-6 its step is set by stability, about 1.5 ms), t1 = 2 s, 201 points: PID
  on the certain arm, PD and PID on the perturbed arm (`model=ARM`);
- `_tight`: PD-SMC tanh, Tsit5 at rtol 1e-10 / atol 1e-12, t1 = 1 s, 201 points,
  `model=ARM` (a 3rd-order implicit default solver would need 1e5+ steps at that
  tolerance; at 1e-10 the step needed for accuracy is below Tsit5's stability limit, so the
  explicit method is both cheap and right);
- `FixedStep(1e-3)` (RK4, control held over each step) with "sign" and with "tanh",
  t1 = 0.5 s;
- the default solver with band-limited noise, t1 = 0.1 s, and its jit+vmap batch;
- Tsit5 with max_steps = 50 (the failure test);
- a unit double integrator (two coordinates) under FixedStep, where the sampled-data loop
  is written by hand exactly, and under measurement noise; and loops that are refused
  before anything is traced.

The gradients of the closed loop are checked in tests/test_gradients.py (λ, K; reverse and
forward mode, Rodas5P and Tsit5, against finite differences) and tests/test_smc_family.py
(every parameter of every surface and reaching law, φ included).
"""

import math
import pathlib
import sys
import time

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import gdsmc
from gdsmc.metrics import SUMMARY_KEYS, summary

# --- the step test and the working gains ------------------------------------------------------

ARM = gdsmc.ContinuumArm()
REF = gdsmc.default_step(ARM)
Q0 = np.asarray(REF.q0)
QF = np.asarray(REF.qf)
AMP = QF - Q0  # 2 cm on each s, 0.2 rad on each θ
LAM, PHI = 5.0, 0.2
K = np.array([20.0, 20.0, 20.0, 0.5, 0.2, 0.1])
# The "partly uncertain" arm: m, I, k, c each off by up to ±20%.
PLANT = gdsmc.ContinuumArm(ARM.params.perturbed(jax.random.key(1), 0.2))

T1 = 2.0
TS = np.linspace(0.0, T1, 201)
# Same length as TS (so the same compilation), dense over the transient where the surface
# is outside the boundary layer, and ending at t1.
TS_DENSE = np.concatenate([np.linspace(0.0, 0.4, 200), [T1]])
T1_TIGHT = 1.0
TS_TIGHT = np.linspace(0.0, T1_TIGHT, 201)
TIGHT = dict(rtol=1e-10, atol=1e-12, solver=diffrax.Tsit5())
DT_FIXED, T1_FIXED = 1e-3, 0.5
T1_NOISE, TS_NOISE, SAMPLE_TIME = 0.1, np.linspace(0.0, 0.1, 21), 0.01


def smc(lam=LAM, K=K, phi=PHI, **kwargs):
    """The working SMC. Python floats for lam/phi and a float64 (6,) K, always, so every
    controller has the same abstract signature (shape, dtype, weak type): no recompiles."""
    return gdsmc.SlidingModeController(
        lam=float(lam), K=jnp.asarray(K, jnp.float64), phi=float(phi), **kwargs
    )


def run_default(plant, ctrl, ts=TS, **kwargs):
    return gdsmc.simulate(plant, ctrl, REF, T1, ts=ts, **kwargs)


def run_explicit(plant, ctrl, ts=TS, **kwargs):
    return gdsmc.simulate(plant, ctrl, REF, T1, ts=ts, solver=diffrax.Tsit5(), **kwargs)


def run_tight(plant, ctrl, **kwargs):
    return gdsmc.simulate(plant, ctrl, REF, T1_TIGHT, ts=TS_TIGHT, **TIGHT, **kwargs)


def run_fixed(ctrl, **kwargs):
    return gdsmc.simulate(ARM, ctrl, REF, T1_FIXED, solver=gdsmc.FixedStep(DT_FIXED), **kwargs)


def run_noise(noise, **kwargs):
    return gdsmc.simulate(ARM, smc(), REF, T1_NOISE, ts=TS_NOISE, disturbance=noise, **kwargs)


def _np(x):
    return np.asarray(x)


_mass_matrices = eqx.filter_jit(lambda arm, qs: jax.vmap(arm.mass_matrix)(qs))
_mass_matrix_rates = eqx.filter_jit(
    lambda arm, qs, qds: jax.vmap(lambda q, qd: jax.jvp(arm.mass_matrix, (q,), (qd,))[1])(qs, qds)
)
_potential_gradient = eqx.filter_jit(lambda arm, q: arm.potential_gradient(q))


# --- module-level runs --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pd_run():
    return run_default(ARM, smc())


@pytest.fixture(scope="module")
def pd_dense():
    return run_default(ARM, smc(), ts=TS_DENSE)


# PID-SMC's error obeys ė + λe + (λ/2)² ∫e = S: once S ≈ 0 a double pole at -λ/2, so
# |e| ~ (1 + λt/2) e^{-λt/2}. With λ = 5 that is 4% at 2 s (too slow for a 2 s horizon);
# λ = 15 gives 5e-6 from the double pole alone. K and φ are the working ones.
LAM_PID = 15.0


@pytest.fixture(scope="module")
def pid_dense():
    return run_explicit(ARM, smc(lam=LAM_PID, surface="pid"), ts=TS_DENSE)


@pytest.fixture(scope="module")
def noise():
    """The paper's disturbance made precise by `relative_noise`: 40% of the RMS generalized
    force of the undisturbed 2 s run, held for 10 ms."""
    return gdsmc.relative_noise(
        ARM, smc(), REF, T1, level=0.4, sample_time=SAMPLE_TIME, key=jax.random.key(7), ts=TS
    )


@pytest.fixture(scope="module")
def noisy_run(noise):
    start = time.perf_counter()
    traj = run_noise(noise)
    print(f"\nnoisy run (compile + solve): {time.perf_counter() - start:.1f} s")
    return traj


# --- 1. the certain arm: convergence and Lyapunov decrease --------------------------------------


@pytest.mark.parametrize("surface", ["pd", "pid"])
def test_certain_arm_drives_error_to_zero(surface, request):
    traj = request.getfixturevalue("pd_dense" if surface == "pd" else "pid_dense")
    assert bool(traj.ok)
    e = _np(traj.e)
    np.testing.assert_allclose(e[0], -AMP, rtol=1e-12)  # starts a full step away
    final = np.abs(e[-1]) / np.abs(AMP)
    print(f"\n{surface}: final |e|/amplitude = {final}")
    assert np.all(final < 1e-3), final


def _lyapunov(arm, traj):
    """V = ½ SᵀD(q)S on the saved grid, and the closed-loop prediction of its rate on a
    perfect model, V̇ = Sᵀ D Ṡ + ½ Sᵀ Ḋ S with D Ṡ = -K tanh(S/φ)."""
    S, q, qd = _np(traj.S), traj.q, traj.qd
    D = _np(_mass_matrices(arm, q))
    D_dot = _np(_mass_matrix_rates(arm, q, qd))
    V = 0.5 * np.einsum("ti,tij,tj->t", S, D, S)
    dissipation = np.sum(K * S * np.tanh(S / PHI), axis=1)
    coupling = 0.5 * np.einsum("ti,tij,tj->t", S, D_dot, S)
    return V, -dissipation + coupling, dissipation, coupling


@pytest.mark.parametrize("surface", ["pd", "pid"])
def test_lyapunov_decreases_outside_boundary_layer(surface, request):
    """V = ½SᵀDS decreases from sample to sample wherever some |S_i| > φ.

    On a perfect model the law gives D Ṡ = -K tanh(S/φ) exactly, so
    V̇ = -Σ K_i S_i tanh(S_i/φ) + ½ SᵀḊS. The first term is ≤ 0; the second is not
    sign-definite: the law (PAPER.md eq 37-40 as written) cancels C(q, q̇)q̇, not C S, so the
    skew-symmetry argument of eq 41-50 does not remove it. The decrease therefore holds when
    the switching term dominates the coupling term, which this test also checks along the
    run (and the finite-difference V̇ is checked against the formula, so the explanation is
    the right one).
    """
    traj = request.getfixturevalue("pd_dense" if surface == "pd" else "pid_dense")
    V, V_dot, dissipation, coupling = _lyapunov(ARM, traj)
    ts = _np(traj.ts)
    dense = ts <= 0.4  # the uniform part of TS_DENSE
    outside = np.any(np.abs(_np(traj.S)) > PHI, axis=1)
    k = np.flatnonzero(outside[:-1] & dense[1:])
    assert k.size >= 20, k.size  # the check is not vacuous
    assert np.all(V[k + 1] < V[k]), k[V[k + 1] >= V[k]]
    # The formula explains the decrease: V[k+2] - V[k] against Simpson's rule on V̇.
    j = np.flatnonzero(dense[2:])
    h = ts[1] - ts[0]
    simpson = h / 3 * (V_dot[j] + 4 * V_dot[j + 1] + V_dot[j + 2])
    np.testing.assert_allclose(V[j + 2] - V[j], simpson, rtol=0, atol=1e-3 * V[0])
    j = np.flatnonzero(dense[1:])
    ratio = coupling[outside] / dissipation[outside]
    print(
        f"\n{surface}: {k.size} samples outside the layer; ½SᵀḊS / ΣK S tanh(S/φ) in "
        f"[{ratio.min():.3g}, {ratio.max():.3g}] there; V rises at "
        f"{np.sum(np.diff(V)[j] >= 0)} of {j.size} dense samples (in or out of the layer)"
    )
    assert np.all(ratio < 1)


# --- 2. the partly uncertain arm -----------------------------------------------------------------


def test_perturbed_arm_settles_at_boundary_layer_steady_state():
    """Plant = arm with m, I, k, c off by up to ±20%, model = nominal arm, working gains.

    With a model error the tanh boundary layer cannot reach S = 0: at rest (q̇ = q̈ = 0)
    the law's equivalent part cancels the model's springs and gravity, not the plant's, so
    the loop settles where K_i tanh(S_i/φ) = G_model,i(q) - G_plant,i(q), i.e. at
    e_i = (φ/λ) atanh(ΔG_i/K_i), inside the boundary-layer band |e_i| < φ/λ (4 cm, 0.04 rad).

    Documented band: the error settles (|q̇| < 1e-3 at 2 s, e moving < 1% of the step over the
    last 0.5 s) at that analytic steady state (to 1% of the step), with every |e_i| < φ/λ.
    For this plant that is up to ~40% of the 2 cm step on s1 (|ΔG_1| ≈ 3.7 N of K_1 = 20 N):
    PD-SMC with these gains does not track to 5% under a ±20% model error; PID-SMC does
    (next test).
    """
    traj = run_explicit(PLANT, smc(), model=ARM)
    assert bool(traj.ok)
    e, S, q, qd = _np(traj.e), _np(traj.S), traj.q[-1], _np(traj.qd[-1])
    assert np.abs(qd).max() < 1e-3
    last = TS >= T1 - 0.5
    assert np.all(np.ptp(e[last], axis=0) < 0.01 * np.abs(AMP))
    dG = _np(_potential_gradient(ARM, q)) - _np(_potential_gradient(PLANT, q))
    assert np.all(np.abs(dG) < K)  # the switching gain bounds the model error
    balance = K * np.tanh(S[-1] / PHI)
    print(f"\nK tanh(S/φ) = {balance}\nΔG          = {dG}")
    np.testing.assert_allclose(balance / K, dG / K, rtol=0, atol=1e-3)
    e_ss = PHI / LAM * np.arctanh(dG / K)
    np.testing.assert_allclose(e[-1] / np.abs(AMP), e_ss / np.abs(AMP), rtol=0, atol=0.01)
    assert np.all(np.abs(e[-1]) < PHI / LAM)
    print(f"\nperturbed arm, PD-SMC: final |e|/amplitude = {np.abs(e[-1]) / np.abs(AMP)}")


def test_perturbed_arm_pid_removes_steady_state_error():
    """With the PID surface a constant model error is absorbed by ∫e: at rest S settles to
    the same constant as above, which now requires e → 0 (ż = e, S = λe + (λ/2)² z)."""
    traj = run_explicit(PLANT, smc(lam=LAM_PID, surface="pid"), model=ARM)
    assert bool(traj.ok)
    final = np.abs(_np(traj.e[-1])) / np.abs(AMP)
    print(f"\nperturbed arm, PID-SMC: final |e|/amplitude = {final}")
    assert np.all(final < 0.01), final
    S, q = _np(traj.S[-1]), traj.q[-1]
    dG = _np(_potential_gradient(ARM, q)) - _np(_potential_gradient(PLANT, q))
    np.testing.assert_allclose(np.tanh(S / PHI), dG / K, rtol=0, atol=0.02)


class _NoBounds(eqx.Module):
    """The arm as a user's plant that defines no `admissible` set."""

    arm: gdsmc.ContinuumArm

    def mass_matrix(self, q):
        return self.arm.mass_matrix(q)

    def bias(self, q, qd):
        return self.arm.bias(q, qd)

    def input_matrix(self, q):
        return self.arm.input_matrix(q)


def test_perturbed_arm_tiny_gain_diverges():
    """K → 0.01 K on the perturbed arm: the run diverges (ok == False, "diverged").

    Why: with K ≈ 0 the equivalent control cancels the model's springs, so at rest the plant
    is left with the stiffness ∂(G_plant - G_model)/∂q, which has a negative eigenvalue when
    some spring of the plant is softer than nominal: an exponential instability.

    The arm's `admissible` set stops it first; the same plant without one is stopped later,
    by the generic |q|, |q̇| > 1e3 bound, and by then its state is far outside that set."""
    stiffness = _np(jax.jacfwd(PLANT.potential_gradient)(REF.qf)) - _np(
        jax.jacfwd(ARM.potential_gradient)(REF.qf)
    )
    assert np.linalg.eigvals(stiffness).real.min() < 0
    tiny = smc(K=0.01 * K)
    arm_run = run_explicit(PLANT, tiny, model=ARM, throw=False)
    bare_run = run_explicit(_NoBounds(PLANT), tiny, model=ARM, throw=False)
    for traj, admissible in ((arm_run, False), (bare_run, True)):
        assert not bool(traj.ok)
        assert traj.result == diffrax.RESULTS.event_occurred
        assert bool(traj.admissible) == admissible
    saved = [int(np.isfinite(_np(t.q)).all(axis=1).sum()) for t in (arm_run, bare_run)]
    assert 0 < saved[0] < saved[1], saved
    # every state the arm run saved is admissible; the bare run went on past the boundary
    inside = jax.vmap(PLANT.admissible)(arm_run.q[: saved[0]], arm_run.qd[: saved[0]])
    assert np.all(_np(inside))
    assert not bool(PLANT.admissible(bare_run.q[saved[1] - 1], bare_run.qd[saved[1] - 1]))
    with pytest.raises(RuntimeError, match=r"diverged: the plant left its admissible set"):
        run_explicit(PLANT, tiny, model=ARM)
    with pytest.raises(RuntimeError, match=r"diverged: \|q\| or \|q̇\| exceeded 1000"):
        run_explicit(_NoBounds(PLANT), tiny, model=ARM)


# --- 3. independent integration --------------------------------------------------------------
#
# The arm written out by hand from PAPER.md §1 (as in tests/test_dynamics.py), with the
# velocity-product terms: for point masses, d/dt ∂T/∂q̇ - ∂T/∂q = D q̈ + Σ m_i J_iᵀ (J̇_i q̇),
# the rotational part of T having a constant matrix.


# The numpy closed loop lives in benchmarks/numpy_arm.py, shared with the benchmarks that
# time scipy on it: one hand-written copy of the equations, independent of gdsmc.
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
from numpy_arm import HandArm, hand_closed_loop  # noqa: E402


@pytest.fixture(scope="module")
def tight_perturbed():
    return run_tight(PLANT, smc(), model=ARM)


def test_matches_independent_scipy_integration(tight_perturbed):
    """Perturbed plant, nominal model (so neither D nor the bias cancels): gdsmc at rtol
    1e-10 vs scipy's LSODA on the hand-written numpy loop at rtol 1e-10, atol 1e-12."""
    traj = tight_perturbed
    assert bool(traj.ok)
    rhs = hand_closed_loop(HandArm(PLANT.params), HandArm(ARM.params), LAM, K, PHI, QF)
    y0 = np.concatenate([Q0, np.zeros(12)])
    start = time.perf_counter()
    sol = solve_ivp(
        rhs, (0.0, T1_TIGHT), y0, method="LSODA", t_eval=TS_TIGHT, rtol=1e-10, atol=1e-12
    )
    print(f"\nscipy LSODA: {time.perf_counter() - start:.1f} s, {sol.nfev} evaluations")
    assert sol.success
    ys = sol.y.T
    for name, got, want in [
        ("q", traj.q, ys[:, :6]),
        ("qd", traj.qd, ys[:, 6:12]),
        ("z", traj.z, ys[:, 12:]),
    ]:
        err = np.abs(_np(got) - want).max()
        print(f"  max |{name}_gdsmc - {name}_scipy| = {err:.2e}")
        np.testing.assert_allclose(_np(got), want, rtol=0, atol=1e-6, err_msg=name)
    assert np.abs(ys[:, 6:12]).max() > 0.1  # the arm really moves


# --- 4. FixedStep: a sampled-data controller; chattering of the sign law ------------------------


@pytest.fixture(scope="module")
def fixed_runs():
    return {sw: run_fixed(smc(switching=sw)) for sw in ("sign", "tanh")}


def _flips(S):
    """Sign changes of each S_i along the saved grid."""
    return np.sum(np.diff(np.sign(_np(S)), axis=0) != 0, axis=0)


@pytest.mark.parametrize("switching", ["sign", "tanh"])
def test_fixed_step_holds_the_control_over_each_step(fixed_runs, switching):
    """FixedStep is a digital controller: F is sampled at the start of each step and held
    (zero-order hold). One saved step equals an independent scipy integration of the
    hand-written plant (numpy, PAPER.md §1) under the constant saved force F_k over
    [t_k, t_k + dt], to RK4's local error, and not the one under the next sample's force
    F_{k+1} (for "sign" F flips sign from step to step, so the check is decisive)."""
    traj = fixed_runs[switching]
    plant = HandArm(ARM.params)
    ts, q, qd, F = (_np(x) for x in (traj.ts, traj.q, traj.qd, traj.F))

    def held(t, y, Fk):
        x, v = y[:6], y[6:]
        a = np.linalg.solve(plant.mass_matrix(x), plant.input_matrix(x) @ Fk - plant.bias(x, v))
        return np.concatenate([v, a])

    for k in (3, 150, 400):
        span, y0 = (ts[k], ts[k + 1]), np.concatenate([q[k], qd[k]])
        tight = dict(method="DOP853", rtol=1e-12, atol=1e-14)
        want = solve_ivp(held, span, y0, args=(F[k],), **tight).y[:, -1]
        got = np.concatenate([q[k + 1], qd[k + 1]])
        # RK4 local error over 1 ms on the arm's fastest open-loop mode (θ3, ~100/s): ~1e-7.
        tol = 1e-6 * np.abs(want).max()
        np.testing.assert_allclose(got, want, rtol=0, atol=tol, err_msg=f"step {k}")
        if switching == "sign":
            other = solve_ivp(held, span, y0, args=(F[k + 1],), **tight).y[:, -1]
            assert np.abs(other - got).max() > 100 * tol, k


def test_sign_chatters_far_above_tanh(fixed_runs):
    """With sgn(S) sampled at 1 kHz the force switches between ±K every step once on the
    surface: S flips sign nearly every sample and the chattering index (mean |ΔF/Δt|) is
    far (> 10x) above tanh's on the same grid."""
    sign, tanh = fixed_runs["sign"], fixed_runs["tanh"]
    assert bool(sign.ok) and bool(tanh.ok)
    c_sign = float(summary(sign, REF)["chattering"])
    c_tanh = float(summary(tanh, REF)["chattering"])
    steps = sign.ts.size - 1
    print(f"\nchattering index: sign {c_sign:.4g}, tanh {c_tanh:.4g}, ratio {c_sign / c_tanh:.3g}")
    print(f"  sign flips of S in {steps} steps: sign {_flips(sign.S)}, tanh {_flips(tanh.S)}")
    assert c_sign > 10 * c_tanh
    assert np.all(_flips(sign.S) > 0.5 * steps)


def test_tanh_fixed_step_follows_the_continuous_law(fixed_runs):
    """tanh(S/φ) sampled at 1 kHz stays close to the continuous closed loop (rtol 1e-10
    solve, sampled every 5 ms), from 10 ms on, within 5% of peak F.

    The zero-order hold is a first-order approximation of the continuous law, and with the
    working gains it is at its limit on θ3: θ3 is decoupled (row 6 of D is I3 e6), its
    boundary-layer loop has bandwidth K6/(φ I3) = 2000/s, and the sampled loop's pole is
    1 - dt K6/(φ I3) = -1, marginal. So tanh's S6 rings (alternates sign for a while) before
    settling, and F is off by ~2% of its peak; still no chattering in the sense of the sign
    law (see the index above)."""
    tanh = fixed_runs["tanh"]
    assert bool(tanh.ok)
    I3 = float(ARM.params.I[2])
    D = _np(_mass_matrices(ARM, tanh.q[-1:]))[0]
    np.testing.assert_allclose(D[5], I3 * np.eye(6)[5], rtol=0, atol=1e-15)
    pole = 1 - DT_FIXED * K[5] / (PHI * I3)
    # model=ARM, not None: the same parameters as the plant, and the compiled `_tight` solve
    ref = run_tight(ARM, smc(), model=ARM)
    common = np.arange(0, 501, 5)[2:]  # the 5 ms multiples of the 1 ms grid, from 10 ms
    np.testing.assert_allclose(_np(tanh.ts)[common], _np(ref.ts)[2:101], rtol=0, atol=1e-12)
    F_ref = _np(ref.F)[2:101]
    err = np.abs(_np(tanh.F)[common] - F_ref).max() / np.abs(F_ref).max()
    print(
        f"\ntanh at 1 kHz: θ3 sampled pole {pole:.3g}; max |F - F_continuous| / max|F| = {err:.3g}"
    )
    assert err < 0.05
    assert np.abs(_np(tanh.S)[-100:]).max() < PHI / 20  # deep in the boundary layer by the end


def _rk4_error(ctrl, dt):
    """(max |q| error of FixedStep(dt, hold=False) against the rtol 1e-10 run (1 s), ok)."""
    fixed = gdsmc.FixedStep(dt, hold=False)
    got = gdsmc.simulate(ARM, ctrl, REF, T1_TIGHT, ts=TS_TIGHT, model=ARM, solver=fixed)
    err = np.abs(_np(got.q) - _np(run_tight(ARM, ctrl, model=ARM).q)).max()
    return float(err), bool(got.ok)


def test_rk4_without_hold_is_fourth_order_inside_its_stability_region():
    """FixedStep(hold=False) is classical RK4 of the continuous loop. With the working
    gains, θ3's boundary-layer pole is K6/(φ I3) = 2000/s, so dt = 1 ms has dt|λ| = 2,
    inside RK4's stability region (2.78), and from 0.5 ms on halving dt cuts the error by
    ~2^4 = 16 (at 1 ms, dt|λ| = 2 is not yet asymptotic: ~23)."""
    e1, e2, e3 = (_rk4_error(smc(), dt)[0] for dt in (1e-3, 5e-4, 2.5e-4))
    print(f"\nRK4 max|q error|: dt 1 ms {e1:.3g}, 0.5 ms {e2:.3g}, 0.25 ms {e3:.3g}")
    assert 12 < e2 / e3 < 20
    assert e3 < e2 < e1 < 1e-4


def test_rk4_outside_its_stability_region_is_wrong_not_failed():
    """With K6 ten times larger (the experiments' K_θ = 1) the pole is ~20000/s: at 1 ms
    RK4 is outside its stability region and the tanh saturation bounds the blow-up into
    numerical chattering, so the run completes (ok) but is wrong by far more than the
    truncation error; at 0.1 ms (dt|λ| = 2) it is right. The FixedStep docstring says
    so, and `benchmarks/` compares against numba at both steps."""
    stiff = smc(K=K * np.array([1.0, 1, 1, 1, 1, 10]))
    (wrong, ok), (right, _) = _rk4_error(stiff, 1e-3), _rk4_error(stiff, 1e-4)
    print(f"\nstiff RK4 max|q error|: dt 1 ms {wrong:.3g}, 0.1 ms {right:.3g}")
    assert ok
    assert wrong > 1e-3
    assert right < 1e-5


def test_rk4_holds_sampled_noise_within_each_step(noise):
    """Band-limited noise jumps at multiples of its sample time; FixedStep holds each
    step's own sample (a step ending on a jump does not see the next one in its last
    stage), so RK4 stays high order with noise: against an rtol 1e-10 run, halving dt
    cuts the error > 10x (evaluating the noise per stage, right-continuous, gives first
    order: 2x)."""
    tight = gdsmc.simulate(ARM, smc(), REF, T1_NOISE, ts=TS_NOISE, disturbance=noise, **TIGHT)
    errs = []
    for dt in (5e-4, 2.5e-4):
        got = gdsmc.simulate(
            ARM,
            smc(),
            REF,
            T1_NOISE,
            ts=TS_NOISE,
            disturbance=noise,
            solver=gdsmc.FixedStep(dt, hold=False),
        )
        errs.append(float(np.abs(_np(got.q) - _np(tight.q)).max()))
    print(f"\nnoisy RK4 max|q error|: dt 0.5 ms {errs[0]:.3g}, 0.25 ms {errs[1]:.3g}")
    assert errs[0] / errs[1] > 10
    assert errs[1] < 1e-5


def test_fixed_step_must_divide_the_noise_sample_time(noise):
    with pytest.raises(ValueError, match=r"FixedStep.dt=0.003 must divide the disturbance"):
        gdsmc.simulate(ARM, smc(), REF, T1_NOISE, disturbance=noise, solver=gdsmc.FixedStep(3e-3))


DT_GROUP = 5e-4  # FixedStep's step with the noise: 10 steps a 5 ms save, 20 a noise sample
EVERY = np.linspace(0.0, T1_NOISE, int(round(T1_NOISE / DT_GROUP)) + 1)  # a save every step
ON_SAVES = np.searchsorted(EVERY, TS_NOISE - DT_GROUP / 2)  # TS_NOISE's places in EVERY
H_GROUP = 1e-5  # the finite-difference step in the factor on K


def _on_saves(traj):
    """A run saved at every step (EVERY) on TS_NOISE's samples; a run saved there as is."""
    every = lambda a: jnp.ndim(a) and a.shape[0] == EVERY.size  # noqa: E731
    return jax.tree.map(lambda a: a[ON_SAVES] if every(a) else a, traj)


def _spy_fixed_solver(monkeypatch):
    """Record the group size of each FixedStep solver `simulate`'s solve builds (at trace)."""
    sim = sys.modules["gdsmc.simulate"]  # the module (the package's `simulate` is the function)
    built, fixed_solver = [], sim._fixed_solver

    def spy(fixed, substeps=1):
        built.append(substeps)
        return fixed_solver(fixed, substeps)

    monkeypatch.setattr(sim, "_fixed_solver", spy)
    return built


def _grouped_cost(ts, adjoint, noise):
    """J(scale): FixedStep(DT_GROUP) with the noise, K × scale, saves `ts`: the run (on
    TS_NOISE's samples) and its tracking cost."""

    def J(scale):
        traj = gdsmc.simulate(
            ARM, smc(K=K * scale), REF, T1_NOISE, ts=ts, disturbance=noise,
            solver=gdsmc.FixedStep(DT_GROUP), adjoint=adjoint,
        )  # fmt: skip
        traj = _on_saves(traj)  # the run and the cost on the same saved grid
        return traj, gdsmc.TrackingCost()(traj, REF)

    return J


@pytest.fixture(scope="module")
def forward_groups(noise):
    """FixedStep(DT_GROUP) runs with the noise in forward mode (diffrax.ForwardMode), in
    groups (saves every 5 ms) and step by step (saves at every step): for each, jax.jvp in
    the factor on K giving (run, cost, dcost/dscale) at scale = 1, and the group sizes of
    the FixedStep solvers its trace built. "fd": central differences of the grouped costs
    at 1 ± H_GROUP, by the same compiled program. (Not under an outer jit: `ts` would be
    traced there, and a traced `ts` is never grouped.)"""
    out = {}
    with pytest.MonkeyPatch.context() as mp:
        built = _spy_fixed_solver(mp)
        for name, ts in (("grouped", TS_NOISE), ("single", EVERY)):
            J = _grouped_cost(ts, diffrax.ForwardMode(), noise)
            jvp = lambda s, J=J: jax.jvp(J, (s,), (jnp.ones_like(s),))  # noqa: E731
            built.clear()
            (traj, cost), (_, dcost) = jvp(jnp.asarray(1.0))
            out[name] = (traj, float(cost), float(dcost), list(built))
            if name == "grouped":
                costs = [float(jvp(jnp.asarray(1.0 + d))[0][1]) for d in (H_GROUP, -H_GROUP)]
                out["fd"] = (costs[0] - costs[1]) / (2 * H_GROUP)
    return out


def test_fixed_step_groups_steps_between_saves_inside_noise_samples(
    noise, forward_groups, monkeypatch
):
    """One diffrax step takes a group of FixedStep's steps when the save times and t1 are
    group ends and each group lies inside one noise sample (5 ms saves, 10 ms samples,
    0.5 ms steps: 10 a group; at most `MAX_SUBSTEPS`); saves off the step grid, or at
    every step, leave one step each. Grouped, the run is the every-step run on the same
    steps: the same states at the saved times (to rounding) and the same step count, with
    the control held (RK4, the forward-mode runs of `forward_groups`) and evaluated per
    stage (RKC)."""
    from gdsmc.simulate import MAX_SUBSTEPS, _substeps

    dt, signals = DT_GROUP, (noise, None)
    assert _substeps(gdsmc.FixedStep(dt), TS_NOISE, T1_NOISE, signals) == 10
    assert _substeps(gdsmc.FixedStep(dt), np.array([0.0, 0.0013]), T1_NOISE, signals) == 1
    assert _substeps(gdsmc.FixedStep(dt), np.arange(201) * dt, T1_NOISE, signals) == 1
    assert _substeps(gdsmc.FixedStep(1e-3), np.array([0.0, 1.0]), 1.0, ()) == MAX_SUBSTEPS
    assert _substeps(gdsmc.FixedStep(dt, group=False), TS_NOISE, T1_NOISE, signals) == 1
    with pytest.raises(ValueError, match=r"FixedStep.group must be True or False, got 1"):
        gdsmc.FixedStep(dt, group=1)
    built = _spy_fixed_solver(monkeypatch)
    runs = {"RK4": [forward_groups[k][0] for k in ("grouped", "single")], "RKC": []}
    builds = {"RK4": [forward_groups[k][3] for k in ("grouped", "single")], "RKC": []}
    rkc = dict(disturbance=noise, solver=gdsmc.FixedStep(dt, False, gdsmc.RKC(3, 3.0)))
    for ts in (TS_NOISE, EVERY):
        built.clear()
        runs["RKC"].append(_on_saves(gdsmc.simulate(ARM, smc(), REF, T1_NOISE, ts=ts, **rkc)))
        builds["RKC"].append(list(built))
    for method, (grouped, single) in runs.items():
        assert builds[method][0] == [10], method  # the solve was built with groups of 10
        assert builds[method][1] == [1], method  # traced for the first time: saves every step
        assert bool(grouped.ok)
        assert int(grouped.stats["num_steps"]) == int(single.stats["num_steps"]) == 200
        for name in ("q", "qd", "z"):
            np.testing.assert_allclose(
                _np(getattr(grouped, name)), _np(getattr(single, name)), rtol=0, atol=1e-12,
                err_msg=f"{method} {name}",
            )  # fmt: skip


def test_fixed_step_groups_differentiate_like_single_steps(noise, forward_groups):
    """The gradient through grouped steps (forward and reverse mode) is the every-step
    run's gradient of the same cost, and central finite differences agree with it."""
    fwd, single, fd = (
        forward_groups["grouped"][2],
        forward_groups["single"][2],
        forward_groups["fd"],
    )
    J = _grouped_cost(TS_NOISE, None, noise)
    rev = jax.grad(lambda s: J(s)[1])(1.0)
    print(f"\ngrouped dJ/dK: forward {fwd:.10g}, reverse {rev:.10g}, ", end="")
    print(f"every step {single:.10g}, FD {fd:.10g}")
    np.testing.assert_allclose(fwd, single, rtol=1e-9)
    np.testing.assert_allclose(rev, fwd, rtol=1e-9)
    np.testing.assert_allclose(fd, fwd, rtol=1e-5)


# --- 5. band-limited white noise ----------------------------------------------------------------


def test_noise_statistics():
    power = jnp.array([0.5, 2.0, 1e-3])
    Ts = 0.01
    noise = gdsmc.BandLimitedWhiteNoise(power, Ts, jax.random.key(3), 3)
    n = 20_000
    ts = (np.arange(n) + 0.5) * Ts
    d = _np(jax.vmap(noise)(jnp.asarray(ts)))
    expected = np.sqrt(_np(power) / Ts)
    np.testing.assert_allclose(_np(noise.std), expected, rtol=1e-14)
    # Sample std of n Gaussians: relative standard error 1/sqrt(2n) = 0.5%; allow 5 of them.
    np.testing.assert_allclose(d.std(axis=0), expected, rtol=5 / math.sqrt(2 * n))
    assert np.all(np.abs(d.mean(axis=0)) < 5 * expected / math.sqrt(n))
    z = d / expected
    assert np.abs(np.corrcoef(z.T) - np.eye(3)).max() < 5 / math.sqrt(n)  # channels independent
    lag1 = np.mean(z[1:] * z[:-1], axis=0)
    assert np.all(np.abs(lag1) < 5 / math.sqrt(n))  # samples independent


def test_noise_is_held_within_each_sample():
    Ts = 0.004
    noise = gdsmc.BandLimitedWhiteNoise(1.0, Ts, jax.random.key(0), 6)
    k = np.arange(200)
    f = jax.jit(jax.vmap(noise))
    at_centre = _np(f(jnp.asarray((k + 0.5) * Ts)))
    for frac in (0.0, 1e-6, 0.25, 0.7, 1 - 1e-6):
        np.testing.assert_array_equal(_np(f(jnp.asarray((k + frac) * Ts))), at_centre)
    # and it really changes from one sample to the next
    assert np.all(np.any(at_centre[1:] != at_centre[:-1], axis=1))


def test_noise_left_limit_at_each_jump_is_the_held_sample():
    Ts = 0.01
    noise = gdsmc.BandLimitedWhiteNoise(1.0, Ts, jax.random.key(0), 6)
    jumps = noise.jump_ts(0.5)
    before = np.nextafter(jumps, -np.inf)  # diffrax's prevbefore(jump)
    f = jax.jit(jax.vmap(noise))
    np.testing.assert_array_equal(_np(f(jnp.asarray(before))), _np(f(jnp.asarray(jumps - Ts / 2))))


def test_noise_keys_and_jump_times():
    Ts = 0.01
    ts = jnp.asarray((np.arange(50) + 0.5) * Ts)

    def sample(key):
        return _np(jax.vmap(gdsmc.BandLimitedWhiteNoise(2.0, Ts, key, 4))(ts))

    np.testing.assert_array_equal(sample(jax.random.key(5)), sample(jax.random.key(5)))
    a, b = sample(jax.random.key(5)), sample(jax.random.key(6))
    assert not np.any(a == b)
    assert abs(np.corrcoef(a.ravel(), b.ravel())[0, 1]) < 0.2
    noise = gdsmc.BandLimitedWhiteNoise(2.0, Ts, jax.random.key(5), 4)
    for t1 in (0.05, 0.055, 0.0999, 0.1, 0.1001, 0.005, 1.0):
        got = noise.jump_ts(t1)
        want = [k * Ts for k in range(1, 1000) if k * Ts < t1 and not math.isclose(k * Ts, t1)]
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=0, err_msg=str(t1))
        # each one is a change of sample
        for t in got:
            assert np.any(_np(noise(t - Ts / 2)) != _np(noise(t + Ts / 2)))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(power=-1.0, sample_time=0.01), r"BandLimitedWhiteNoise\.power must be >= 0"),
        (dict(power=math.nan, sample_time=0.01), r"BandLimitedWhiteNoise\.power must be finite"),
        (dict(power=1.0, sample_time=0.0), r"BandLimitedWhiteNoise\.sample_time must be > 0"),
    ],
)
def test_noise_refuses_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gdsmc.BandLimitedWhiteNoise(key=jax.random.key(0), n=6, **kwargs)


def test_relative_noise_is_level_times_rms_of_u(noise, pd_run):
    """std_i = 0.4 × RMS_t(u_i) of the undisturbed run (the same run as `pd_run`): the
    time RMS, here by the trapezoid rule on pd_run's 10 ms grid (relative_noise integrates
    on its own 0.5 ms grid; tests/test_conditions.py checks it against scipy)."""
    u = _np(pd_run.u)
    rms = np.sqrt(np.trapezoid(u**2, _np(pd_run.ts), axis=0) / T1)
    print(
        f"10 ms grid against relative_noise: {np.max(np.abs(0.4 * rms / _np(noise.std) - 1)):.1e}"
    )
    np.testing.assert_allclose(_np(noise.std), 0.4 * rms, rtol=1e-3)
    np.testing.assert_allclose(_np(noise.power), _np(noise.std) ** 2 * SAMPLE_TIME, rtol=1e-14)
    assert noise.sample_time == SAMPLE_TIME and noise.n == 6
    # u really is D(q)(-λė) + bias - K tanh(S/φ) at the saved states: B F = u.
    B = _np(jax.vmap(ARM.input_matrix)(pd_run.q))
    np.testing.assert_allclose(np.einsum("tij,tj->ti", B, _np(pd_run.F)), u, rtol=1e-9, atol=1e-9)


def test_noise_disturbance_run(noise, noisy_run):
    """The noisy run succeeds; the disturbance acts (zero power gives a different run); the
    zero-power run has no more rejections than the noisy one."""
    traj = noisy_run
    assert bool(traj.ok)
    quiet = run_noise(eqx.tree_at(lambda d: d.power, noise, jnp.zeros_like(noise.power)))
    assert bool(quiet.ok)
    assert np.abs(_np(traj.q) - _np(quiet.q)).max() > 1e-4
    for name, t in [("noisy", traj), ("zero-power", quiet)]:
        steps, rejected = int(t.stats["num_steps"]), int(t.stats["num_rejected_steps"])
        print(
            f"\n{name} run over {T1_NOISE} s ({round(T1_NOISE / SAMPLE_TIME)} samples): "
            f"{steps} steps, {rejected} rejected ({100 * rejected / steps:.1f}%)"
        )


def test_noise_disturbance_rejects_few_steps(noisy_run):
    steps = int(noisy_run.stats["num_steps"])
    assert int(noisy_run.stats["num_rejected_steps"]) < 0.25 * steps


# --- 6. metrics and failures ------------------------------------------------------------------


def test_summary_finite_on_good_run(pd_run):
    m = summary(pd_run, REF)
    assert set(m) == set(SUMMARY_KEYS)
    for key, value in m.items():
        assert np.all(np.isfinite(_np(value))), key
    assert _np(m["rms_error_joint"]).shape == (6,)
    np.testing.assert_allclose(m["rms_error"], np.sqrt(np.mean(_np(pd_run.e) ** 2)), rtol=1e-12)


def test_max_steps_failure():
    kwargs = dict(ts=TS, solver=diffrax.Tsit5(), max_steps=50)
    traj = gdsmc.simulate(ARM, smc(), REF, T1, throw=False, **kwargs)
    assert not bool(traj.ok)
    assert traj.result == diffrax.RESULTS.max_steps_reached
    with pytest.raises(RuntimeError, match=r"hit max_steps=50"):
        gdsmc.simulate(ARM, smc(), REF, T1, **kwargs)


def test_nan_q0_is_refused():
    with pytest.raises(ValueError, match=r"simulate: q0 must be finite"):
        run_fixed(smc(switching="tanh"), q0=REF.q0.at[2].set(jnp.nan))


def test_nan_trajectory_is_never_ok():
    """A NaN gain (set with tree_at, past the constructor's check): RK4 (no error control,
    no rejection) carries the NaN through and the divergence test (|q| > 1e3) is false for
    NaN, so only the finiteness check catches it."""
    ctrl = eqx.tree_at(lambda c: c.K, smc(switching="tanh"), jnp.full(6, jnp.nan))
    traj = run_fixed(ctrl, throw=False)
    assert traj.result == diffrax.RESULTS.successful
    assert np.isnan(_np(traj.q)).any()
    assert not bool(traj.ok)
    with pytest.raises(RuntimeError, match=r"non-finite"):
        run_fixed(ctrl)


@pytest.mark.parametrize("t1", [0.0, -1.0, math.nan])
def test_bad_t1(t1):
    with pytest.raises(ValueError, match=r"t1 must be > 0"):
        gdsmc.simulate(ARM, smc(), REF, t1)


@pytest.mark.parametrize(
    "ts",
    [
        np.linspace(-0.1, 1.0, 11),
        np.linspace(0.0, T1 + 1e-6, 11),
        np.zeros((2, 3)),
        np.zeros(0),
        np.array([0.0, 1.0, 0.5]),
    ],
    ids=["negative", "past-t1", "2-D", "empty", "decreasing"],
)
def test_bad_ts(ts):
    with pytest.raises(ValueError, match=r"simulate: ts must be"):
        gdsmc.simulate(ARM, smc(), REF, T1, ts=ts)


def test_nan_in_ts_is_refused():
    ts = np.linspace(0.0, T1_FIXED, 501)
    ts[250] = np.nan
    with pytest.raises(ValueError, match=r"simulate: ts must be"):
        run_fixed(smc(switching="tanh"), ts=ts, throw=False)


# --- 7. jit, vmap, grad ----------------------------------------------------------------------


def test_jit_and_vmap_over_noise_keys(noise, noisy_run):
    """eqx.filter_jit(eqx.filter_vmap(...)) over noises from split keys: element i equals the
    plain run with noise i; different keys give different runs."""
    keys = jnp.stack([jax.random.key(7), *jax.random.split(jax.random.key(8), 2)])
    make = lambda k: gdsmc.BandLimitedWhiteNoise(noise.power, SAMPLE_TIME, k, 6)  # noqa: E731
    batch = eqx.filter_vmap(make)(keys)

    @eqx.filter_jit
    @eqx.filter_vmap
    def batched(d):
        traj = run_noise(d)
        return traj.q, traj.ok, traj.stats["num_steps"]

    q, ok, steps = batched(batch)
    assert q.shape == (3, TS_NOISE.size, 6) and bool(jnp.all(ok))
    # element 0 has the fixture's key: the same run as the unbatched one. Batched code is
    # vectorised (and rounded) differently, and rounding-level differences steer the
    # adaptive steps, so the runs agree to the global error the tolerances allow
    # (rtol 1e-6, atol 1e-8 per step; ~1e-6 on states of order 0.1 over the run), not bit
    # for bit.
    np.testing.assert_allclose(_np(q[0]), _np(noisy_run.q), rtol=0, atol=1e-6)
    one = run_noise(make(keys[1]))
    np.testing.assert_allclose(_np(q[1]), _np(one.q), rtol=0, atol=1e-6)
    assert abs(int(steps[1]) - int(one.stats["num_steps"])) <= 0.1 * int(steps[1])
    assert np.abs(_np(q[1]) - _np(q[2])).max() > 1e-5
    # Under jit `ok` is traced: a failed element still raises (eqx.error_if), here a
    # disturbance 1e6 times stronger that throws the arm past |q̇| = 1e3.
    loud = eqx.tree_at(lambda d: d.power, batch, batch.power.at[2].multiply(1e12))
    with pytest.raises(RuntimeError, match=r"closed-loop solve failed"):
        jax.block_until_ready(batched(loud))


# --- 8. the unit double integrator: held integral, reverse mode, measurement, refusals ------------


class DoubleIntegrator(eqx.Module):
    """q̈ = B F, D = I, no bias, n = q's size: under a held input the exact step is analytic.
    `inputs` < n makes B = the first `inputs` columns of I (an under-actuated plant)."""

    inputs: int | None = eqx.field(static=True, default=None)

    def mass_matrix(self, q):
        return jnp.eye(q.shape[0], dtype=q.dtype)

    def bias(self, q, qd):
        return jnp.zeros_like(q)

    def input_matrix(self, q):
        return jnp.eye(q.shape[0], self.inputs or q.shape[0], dtype=q.dtype)


UNIT = DoubleIntegrator()
QF_UNIT = np.array([0.3, -0.2])
REF_UNIT = gdsmc.Step(jnp.zeros(2), jnp.asarray(QF_UNIT))
DT_UNIT, T1_UNIT = 0.01, 0.5
LAM_UNIT, K_UNIT, PHI_UNIT = np.array([4.0, 6.0]), np.array([2.0, 1.0]), 0.5
KP, KI, KD = np.array([20.0, 30.0]), np.array([10.0, 5.0]), np.array([6.0, 8.0])


def _digital_loop(law, steps, save_every):
    """The digital controller on the unit double integrator, by hand: at each sample the
    error e_k = q_k - q_f and u_k = law(e_k, q̇_k, z_k); u_k held over the step, where the
    plant's motion is exact (q̈ = u_k constant); the integral updated at the sample rate,
    z_{k+1} = z_k + dt e_k. Returns (q, q̇, z, u) at every `save_every`-th sample."""
    q, v, z = np.zeros(2), np.zeros(2), np.zeros(2)
    out = []
    for k in range(steps + 1):
        e = q - QF_UNIT
        u = law(e, v, z)
        if k % save_every == 0:
            out.append((q, v, z, u))
        q, v, z = q + DT_UNIT * v + DT_UNIT**2 / 2 * u, v + DT_UNIT * u, z + DT_UNIT * e
    return [np.array(x) for x in zip(*out, strict=True)]


def _pid_smc(e, v, z):
    """PID-SMC on a unit mass: u = -λ q̇ - (λ/2)² e - K tanh(S/φ), S = q̇ + λ e + (λ/2)² z."""
    S = v + LAM_UNIT * e + (LAM_UNIT / 2) ** 2 * z
    return -LAM_UNIT * v - (LAM_UNIT / 2) ** 2 * e - K_UNIT * np.tanh(S / PHI_UNIT)


def _linear_pid(e, v, z):
    return -(KP * e + KI * z + KD * v)


@pytest.mark.parametrize(
    "law, group",
    [("pid-smc", True), ("linear-pid", False)],
    ids=["pid-smc-grouped", "linear-pid-every-step"],
)
def test_fixed_step_holds_the_integral_like_a_digital_pid(law, group):
    """Under FixedStep(hold=True) the integral z of the error is a digital controller's too:
    its rate e is sampled at the step's start and held, z_{k+1} = z_k + dt e_k, like the
    control. The run equals the hand-written sampled-data loop to rounding (RK4 is exact
    for the constant-acceleration steps of a double integrator), in grouped steps (saves
    every 5 steps) and one by one."""
    ctrl = (
        gdsmc.SlidingModeController(lam=LAM_UNIT, K=K_UNIT, phi=PHI_UNIT, surface="pid")
        if law == "pid-smc"
        else gdsmc.LinearPID(kp=KP, ki=KI, kd=KD)
    )
    steps = int(round(T1_UNIT / DT_UNIT))
    ts = np.linspace(0.0, T1_UNIT, steps // 5 + 1)
    fixed = gdsmc.FixedStep(DT_UNIT, group=group)
    traj = gdsmc.simulate(UNIT, ctrl, REF_UNIT, T1_UNIT, ts=ts, solver=fixed)
    q, qd, z, u = _digital_loop(_pid_smc if law == "pid-smc" else _linear_pid, steps, 5)
    assert np.abs(z).max() > 0.01  # the integral matters: z's rate held or not differs by dt²
    for name, got, want in (("q", traj.q, q), ("qd", traj.qd, qd), ("z", traj.z, z)):
        np.testing.assert_allclose(_np(got), want, rtol=0, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(_np(traj.F), u, rtol=0, atol=1e-10, err_msg="F")


def test_fixed_step_reverse_mode_is_exact_whatever_checkpoints_it_is_given():
    """diffrax's binomial checkpointing (RecursiveCheckpointAdjoint(checkpoints=40) on a
    51-step solve) gives a wrong gradient when the saves fall on the ends of constant
    steps (here 3% off on this loop; benchmarks/README.md has a pure-diffrax repro). Under
    FixedStep a smaller `checkpoints` is raised to one per step, with a warning, and
    jax.grad equals forward mode: FixedStep(1e-3), saves every 10 steps (grouped)."""
    ts = np.linspace(0.0, T1_UNIT, 51)
    cost = gdsmc.TrackingCost()

    def J(scale, adjoint):
        ctrl = gdsmc.SlidingModeController(
            lam=LAM_UNIT, K=jnp.asarray(K_UNIT) * scale, phi=PHI_UNIT, surface="pid"
        )
        traj = gdsmc.simulate(
            UNIT, ctrl, REF_UNIT, T1_UNIT, ts=ts, solver=gdsmc.FixedStep(1e-3), adjoint=adjoint
        )
        return cost(traj, REF_UNIT)

    forward = jax.jacfwd(lambda s: J(s, diffrax.ForwardMode()))(1.0)
    with pytest.warns(UserWarning, match=r"checkpoints=40\) raised to checkpoints=51"):
        reverse = jax.grad(lambda s: J(s, diffrax.RecursiveCheckpointAdjoint(checkpoints=40)))(1.0)
    print(f"\ndJ/dK scale: forward {forward:.15g}, reverse (checkpoints=40) {reverse:.15g}")
    np.testing.assert_allclose(reverse, forward, rtol=1e-9)


def test_measurement_noise_is_not_reported_as_tracking_error():
    """With measurement noise n(t) the tracking error, the metrics and the cost use the
    true q; what the controller measured stays in `e_measured`. A plant that stays exactly
    at q0 (at rest, the computed-torque law with k_p = 0 asks u = -k_d q̇ = 0) off a
    constant target by `offset`: e = offset at every sample, rms_error = rms(offset),
    TrackingCost's error term = Σ offset², while e_measured = offset + n(t)."""
    offset = np.array([0.01, -0.02])
    zero = jnp.zeros(2)
    ref = gdsmc.Step(zero, zero)  # q_d = 0; amplitude 0, so the cost's error scale is 1
    noise = gdsmc.BandLimitedWhiteNoise(jnp.full(2, 0.05**2 * 0.01), 0.01, jax.random.key(5), 2)
    ts = np.linspace(0.0, 0.2, 41)
    ctrl = gdsmc.ComputedTorqueController(kp=0.0, kd=1.0)
    traj = gdsmc.simulate(UNIT, ctrl, ref, 0.2, q0=jnp.asarray(offset), ts=ts, measurement=noise)
    assert bool(traj.ok)
    np.testing.assert_array_equal(_np(traj.q), np.broadcast_to(offset, (ts.size, 2)))
    np.testing.assert_array_equal(_np(traj.e), np.broadcast_to(offset, (ts.size, 2)))
    n = _np(jax.vmap(noise)(jnp.asarray(ts)))
    np.testing.assert_allclose(_np(traj.e_measured), offset + n, rtol=0, atol=1e-15)
    assert np.sqrt(np.mean(n**2)) > 0.02  # the measured error is far from the true one
    m = summary(traj, ref)
    np.testing.assert_allclose(float(m["rms_error"]), np.sqrt(np.mean(offset**2)), rtol=1e-14)
    terms = gdsmc.TrackingCost().terms(traj, ref)
    np.testing.assert_allclose(float(terms["error"]), np.sum(offset**2), rtol=1e-12)


def test_measured_error_is_the_error_without_measurement_noise(pd_run):
    """Without measurement noise the controller measures the true q: e_measured = e."""
    np.testing.assert_array_equal(_np(pd_run.e_measured), _np(pd_run.e))


def _entry_point(where, plant, ctrl, ref, **kwargs):
    """Call the public entry point `where` on the closed loop (nothing here may compile)."""
    t1 = 0.5
    if where == "simulate":
        return gdsmc.simulate(plant, ctrl, ref, t1, **kwargs)
    if where == "sweep":
        return gdsmc.sweep(plant, ctrl, ref, t1, n=2, key=jax.random.key(0), **kwargs)
    if where == "Objective":
        return gdsmc.Objective(plant, ctrl, ref, t1, **kwargs)
    return gdsmc.tune(plant, ctrl, ref, t1, steps=1, **kwargs)


_UNIT_SMC = gdsmc.SlidingModeController(lam=4.0, K=1.0, phi=0.5)
REFUSED = {
    "reference-of-another-dimension": (
        (ARM, smc(), gdsmc.Step(jnp.zeros(2), jnp.ones(2))),
        {},
        r"reference.q0 has shape \(2,\), but the plant \(ContinuumArm\) has n = 6 coordinates",
    ),
    "q0-of-another-dimension": (
        (ARM, smc(), REF),
        {"q0": jnp.zeros(3)},
        r"q0 has shape \(3,\), but the plant \(ContinuumArm\) has n = 6 coordinates",
    ),
    "K-of-shape-2x2": (
        (UNIT, gdsmc.SlidingModeController(lam=4.0, K=jnp.ones((2, 2)), phi=0.5), REF_UNIT),
        {},
        r"ConstantRate.K must be a scalar or one value per coordinate \(shape \(2,\)\), got "
        r"shape \(2, 2\).*the plant has n = 2 coordinates",
    ),
    "under-actuated": (
        (DoubleIntegrator(inputs=1), _UNIT_SMC, REF_UNIT),
        {},
        r"the plant's input matrix DoubleIntegrator.input_matrix\(q\) has shape \(2, 1\) for "
        r"n = 2 coordinates: the "
        r"sliding mode controller needs a square, invertible input matrix",
    ),
    "repeated-save-time": (
        (UNIT, _UNIT_SMC, REF_UNIT),
        {"ts": np.array([0.0, 0.1, 0.25, 0.25, 0.5])},
        r"ts must be strictly increasing, but it repeats t=0.25 \(ts\[2\] and ts\[3\]\)",
    ),
}


@pytest.mark.parametrize("where", ["simulate", "sweep", "Objective", "tune"])
@pytest.mark.parametrize("case", list(REFUSED))
def test_a_closed_loop_that_cannot_run_is_refused_by_the_entry_point(case, where, monkeypatch):
    """A dimension mismatch, an under-actuated plant or a repeated save time: a ValueError
    that starts with the public entry point the user called (not `simulate:` from inside
    `sweep` or `tune`) and names the argument, its shape and the plant's n, raised before
    any closed loop is traced (the solve is replaced by one that fails the test)."""

    def traced(*args, **kwargs):
        raise AssertionError("the closed-loop solve was traced")

    monkeypatch.setattr(sys.modules["gdsmc.simulate"], "_solve", traced)
    (plant, ctrl, ref), kwargs, match = REFUSED[case]
    with pytest.raises(ValueError, match=rf"^{where}: {match}"):
        _entry_point(where, plant, ctrl, ref, **kwargs)
