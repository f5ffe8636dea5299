"""Discrete-time sliding mode control: the sampled reaching laws (`ImplicitRate`, `GaoRate`),
`bind_sample_time`, the model-free `SlidingModeController(equivalent_control=False)` and
`switching="sign"` without a boundary layer.

The theory tests run on a double integrator with D = diag(m), no bias and B = I, whose
motion under a held input is exact: by a hand-written sampled loop (the controller
evaluated once per sample, its output held, q_{k+1} = q_k + T q̇_k + T² F_k/(2m),
q̇_{k+1} = q̇_k + T F_k/m) and through `gdsmc.simulate(..., sample_time=T)`. With the
surface S = ė + λe and its equivalent control held over the sample, one sample gives

    S_{k+1} = S_k + T r_k/m + (λT²/2)(r_k/m - λ ė_k),

so `ImplicitRate`'s r_k = clip(-m S_k/T, ±K) saturates while |S_k| > T K/m (S falls by
T K/m a sample: |S_0|/(T K/m) samples to reach) and then S_{k+1} = -(λT/2) S_k -
(λ²T²/2) ė_k: for λT ≤ 1, |S_k| ≤ c T² after reaching with c = λK/(2m) + λ² max|ė|.
`GaoRate` gives s_{k+1} = (1 - qT) s_k - εT sgn s_k + w_k with |w_k| ≤ W = (λT²/2)(2ε +
λ max|ė|) in the band: |s| ≤ (εT + W)/(1 - qT) after reaching (Gao's εT/(1 - qT) to first
order), and its 2-cycle ±εT/(2 - qT) keeps |s| above 0.4 εT.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gdsmc
from gdsmc.objective import check_tunable, tunable_paths
from gdsmc.reaching import (
    AbstractSampledReaching,
    AdaptiveRate,
    ConstantRate,
    ExponentialRate,
    GaoRate,
    ImplicitRate,
    SuperTwisting,
    bind_sample_time,
    needs_sample_time,
)


class Masses(eqx.Module):
    """m q̈ = F per coordinate: D = diag(m), no bias, B = I."""

    m: jax.Array

    def mass_matrix(self, q):
        return jnp.diag(self.m)

    def bias(self, q, qd):
        return jnp.zeros_like(q)

    def input_matrix(self, q):
        return jnp.eye(q.shape[0], dtype=q.dtype)


M = np.array([1.0, 2.0])
PLANT = Masses(jnp.asarray(M))
QF = np.array([0.1, -0.04])
REF = gdsmc.Step(jnp.zeros(2), jnp.asarray(QF))
LAM = 10.0
K = np.array([10.0, 6.0])
Q_GAO, EPS_GAO = 20.0, 5.0
T1 = 0.3
SAMPLE_TIMES = (1e-3, 5e-4)


def _smc(law):
    return gdsmc.SlidingModeController(surface=gdsmc.LinearSurface(LAM), reaching=law)


@eqx.filter_jit
def _zoh_scan(ctrl, T, steps):
    qf, zero = jnp.asarray(QF), jnp.zeros(2)

    def sample(x, _):
        q, qd = x
        F = ctrl(PLANT, q, qd, qf, zero, zero)
        S = qd + LAM * (q - qf)  # the surface, written out
        acc = F / PLANT.m
        return (q + T * qd + 0.5 * T**2 * acc, qd + T * acc), (qd, S, F)

    return jax.lax.scan(sample, (zero, zero), None, length=steps)[1]


def hand_loop(law, T):
    """(q̇_k, S_k, F_k) at t_k = kT, k < T1/T, of the hand-written sampled loop."""
    ctrl = bind_sample_time(_smc(law), T)
    return [np.asarray(a) for a in _zoh_scan(ctrl, T, int(round(T1 / T)))]


def sampled_loop(law, T):
    """(q̇_k, S_k, F_k) at t_k = kT from `gdsmc.simulate(..., sample_time=T)`."""
    ts = T * np.arange(int(round(T1 / T)))
    traj = gdsmc.simulate(PLANT, _smc(law), REF, T1, sample_time=T, ts=ts)
    assert bool(traj.ok)
    return [np.asarray(a) for a in (traj.qd, traj.S, traj.F)]


LOOPS = {"hand": hand_loop, "simulate": sampled_loop}


@pytest.fixture(scope="module", params=list(LOOPS))
def implicit_runs(request):
    """Per sample time: the ImplicitRate run of one loop, and the ConstantRate("sign") run
    it is compared with. The sign run is a yardstick, the same sampled loop in both, so
    it comes from the hand-written loop (two compiled closed loops fewer)."""
    run = LOOPS[request.param]
    runs = {}
    for T in SAMPLE_TIMES:
        implicit = run(ImplicitRate(jnp.asarray(K)), T)
        sign = hand_loop(ConstantRate(jnp.asarray(K), switching="sign"), T)
        runs[T] = implicit, sign
    return request.param, runs


def _reached(qd, S, T):
    """(c, k): the band constant c = λK/(2m) + λ² max|ė| and, per coordinate, the number
    of samples k before |S_k| ≤ c T² (the reaching samples)."""
    c = LAM * K / (2 * M) + LAM**2 * np.abs(qd).max(axis=0)
    inside = np.abs(S) <= c * T**2
    assert np.all(inside.any(axis=0)), "never reached"
    return c, np.argmax(inside, axis=0)


def test_implicit_rate_reaches_in_the_predicted_number_of_samples(implicit_runs):
    """|S_0|/(T K/m) samples to reach, within one, at both sample times."""
    name, runs = implicit_runs
    for T, ((qd, S, _), _) in runs.items():
        np.testing.assert_allclose(np.abs(S[0]), LAM * np.abs(QF), rtol=1e-12)
        predicted = np.abs(S[0]) * M / (T * K)
        _, n = _reached(qd, S, T)
        print(f"{name} T={T}: reaching samples {n}, predicted {predicted}")
        assert np.all(np.abs(n - predicted) <= 1), (T, n, predicted)


def test_implicit_rate_stays_in_a_T_squared_band(implicit_runs):
    """Once reached, |S_k| ≤ c T² at every later sample, c = λK/(2m) + λ² max|ė|, at T
    and T/2 (the band shrinks 4x when T halves); the sign law's S, from the same reaching
    sample on, leaves that band (it chatters in a band of O(T))."""
    name, runs = implicit_runs
    for T, ((qd, S, _), (_, S_sign, _)) in runs.items():
        c, n = _reached(qd, S, T)
        for j in range(2):
            assert len(S) - n[j] > 100  # samples enough after reaching to see it stay
            after = np.abs(S[n[j] :, j]).max()
            sign_after = np.abs(S_sign[n[j] :, j]).max()
            print(f"{name} T={T} coordinate {j}: max|S| {after:.3g}, c T² {c[j] * T**2:.3g}")
            assert after <= c[j] * T**2, (T, j)
            assert sign_after > 10 * c[j] * T**2, (T, j)


def test_implicit_rate_does_not_chatter(implicit_runs):
    """After reaching, the control's total variation is under 1% of ConstantRate("sign")'s
    at the same T, which switches by ~2K a sample."""
    name, runs = implicit_runs
    for T, ((qd, S, F), (_, _, F_sign)) in runs.items():
        _, n = _reached(qd, S, T)
        for j in range(2):
            tv = np.abs(np.diff(F[n[j] :, j])).sum()
            tv_sign = np.abs(np.diff(F_sign[n[j] :, j])).sum()
            print(f"{name} T={T} coordinate {j}: total variation {tv:.3g} vs sign {tv_sign:.3g}")
            assert tv < 0.01 * tv_sign, (T, j)
            assert tv_sign > K[j] * (len(F) - n[j])  # the sign law does chatter


@pytest.mark.parametrize("loop", list(LOOPS))
def test_gao_rate_keeps_the_quasi_sliding_band(loop):
    """After reaching (the first |S_k| ≤ εT/(1 - qT)), |S| ≤ (εT + W)/(1 - qT) and, on
    the 2-cycle ±εT/(2 - qT), max |S| ≥ 0.4 εT: per coordinate (m = 1 and 2, so the law's
    D scaling is checked), at both sample times."""
    for T in SAMPLE_TIMES:
        qd, S, _ = LOOPS[loop](GaoRate(Q_GAO, EPS_GAO), T)
        band = EPS_GAO * T / (1 - Q_GAO * T)
        for j in range(2):
            k0 = int(np.argmax(np.abs(S[:, j]) <= band))
            assert k0 > 0 and np.abs(S[k0, j]) <= band
            W = 0.5 * LAM * T**2 * (2 * EPS_GAO + LAM * np.abs(qd[k0:, j]).max())
            after = np.abs(S[k0:, j]).max()
            print(f"{loop} T={T} coordinate {j}: reached at {k0}, max|S| {after / band:.3f} band")
            assert after <= (EPS_GAO * T + W) / (1 - Q_GAO * T), (T, j)
            assert after >= 0.4 * EPS_GAO * T, (T, j)


# --- a law's own discrete update ----------------------------------------------------------


class ExactAdaptiveRate(AdaptiveRate):
    """`AdaptiveRate` with the exact update of K̂̇ = rate |S| - leak (K̂ - K0) over a sample
    with S held: K̂_{k+1} = K̄ + (K̂_k - K̄) e^(-leak T), K̄ = K0 + rate |S_k| / leak."""

    def discrete_update(self, S, state, sample_time):
        target = self.K0 + self.rate * jnp.abs(S) / self.leak
        return target + (state - target) * jnp.exp(-self.leak * sample_time)


K0_AD, RATE_AD, LEAK_AD, PHI_AD = np.array([2.0, 1.0]), 50.0, 200.0, 0.05
T_AD, T1_AD = 2e-3, 0.04


def adaptive_recursion(exact: bool):
    """(q_k, K̂_k, F_k) of the sampled adaptive SMC by hand: S_k = q̇_k + λ e_k, F_k =
    m (-λ q̇_k) - K̂_k tanh(S_k/φ), the exact double-integrator step under F_k, and K̂
    by the exact update (`exact`) or forward Euler."""
    q, qd, K_hat, out = np.zeros(2), np.zeros(2), K0_AD.copy(), []
    for _ in range(int(round(T1_AD / T_AD)) + 1):
        S = qd + LAM * (q - QF)
        F = M * (-LAM * qd) - K_hat * np.tanh(S / PHI_AD)
        out.append((q, K_hat, F))
        q, qd = q + T_AD * qd + 0.5 * T_AD**2 * F / M, qd + T_AD * F / M
        if exact:
            target = K0_AD + RATE_AD * np.abs(S) / LEAK_AD
            K_hat = target + (K_hat - target) * np.exp(-LEAK_AD * T_AD)
        else:
            K_hat = K_hat + T_AD * (RATE_AD * np.abs(S) - LEAK_AD * (K_hat - K0_AD))
    return [np.array(a) for a in zip(*out, strict=True)]


@pytest.mark.parametrize("exact", [True, False])
def test_a_law_with_its_own_discrete_update_is_updated_by_it(exact):
    """The sampled loop updates the law's state by its `discrete_update` when it defines
    one (`ExactAdaptiveRate`: the exact exponential update), and by forward Euler, x_{k+1}
    = x_k + T ẋ_k, when it does not (`AdaptiveRate`): each equals its hand-written
    recursion at every sample, and the two recursions differ."""
    law = (ExactAdaptiveRate if exact else AdaptiveRate)(K0_AD, RATE_AD, LEAK_AD, PHI_AD)
    traj = gdsmc.simulate(PLANT, _smc(law), REF, T1_AD, sample_time=T_AD, rtol=1e-12, atol=1e-14)
    q, K_hat, F = adaptive_recursion(exact)
    other = adaptive_recursion(not exact)[1]
    assert np.max(np.abs(K_hat - other)) > 0.05 * np.max(np.abs(K_hat - K0_AD))
    assert bool(traj.ok)
    np.testing.assert_allclose(traj.controller_state, K_hat, rtol=1e-12, atol=0)
    np.testing.assert_allclose(traj.q, q, rtol=0, atol=1e-13)
    np.testing.assert_allclose(traj.F, F, rtol=1e-12, atol=1e-12)


# --- the laws by themselves --------------------------------------------------------------


def test_sampled_laws_refuse_to_run_without_a_sample_time():
    S, D = jnp.array([0.1, -0.2]), jnp.diag(jnp.array([1.0, 2.0]))
    for law in (ImplicitRate(2.0), GaoRate(20.0, 1.0)):
        name = type(law).__name__
        with pytest.raises(ValueError, match=f"{name}.sample_time is None"):
            law.sampled_force(S, (), D)
        with pytest.raises(ValueError, match=f"{name} is a discrete-time law"):
            law.force(S, ())
        with pytest.raises(ValueError, match=f"{name}.sample_time is None"):
            _smc(law).generalized_force(PLANT, jnp.zeros(2), jnp.zeros(2), S, S, S)
        with pytest.raises(ValueError, match="discrete-time law .* needs sample_time=T"):
            gdsmc.simulate(PLANT, _smc(law), REF, T1)
    by_hand = _smc(ImplicitRate(1.0, sample_time=2e-3))
    with pytest.raises(ValueError, match=r"ImplicitRate.sample_time=0.002 was set by hand"):
        gdsmc.simulate(PLANT, by_hand, REF, T1, sample_time=1e-3)


def test_implicit_rate_zeroes_the_predicted_surface_when_it_can():
    """On a diagonal D: where |D S/T| ≤ K the force makes S + T D⁻¹ r zero; elsewhere it is
    -K sgn(S). A full D: the prediction is zero when no coordinate saturates."""
    T, D = 1e-2, jnp.diag(jnp.array([1.0, 2.0, 4.0]))
    law = ImplicitRate(jnp.array([5.0, 5.0, 1.0]), sample_time=T)
    S = jnp.array([0.03, -0.02, 0.5])  # |D S/T| = 3, 4, 200
    r = np.asarray(law.sampled_force(S, (), D))
    np.testing.assert_allclose(np.asarray(S)[:2] + T * r[:2] / np.array([1.0, 2.0]), 0, atol=1e-15)
    assert r[2] == -1.0
    full = jnp.array([[2.0, 0.5], [0.5, 1.0]])
    r = ImplicitRate(100.0, sample_time=T).sampled_force(S[:2], (), full)
    np.testing.assert_allclose(S[:2] + T * np.linalg.solve(full, r), 0, atol=1e-15)


def test_gao_rate_gives_gaos_recursion_on_the_model():
    """S + T D⁻¹ r = (1 - qT) S - εT sgn S, per coordinate, for a full D as well."""
    T, q, eps = 1e-3, jnp.array([20.0, 50.0]), jnp.array([1.0, 3.0])
    S, D = jnp.array([0.3, -0.01]), jnp.array([[2.0, 0.5], [0.5, 1.0]])
    r = GaoRate(q, eps, sample_time=T).sampled_force(S, (), D)
    expected = (1 - np.asarray(q) * T) * S - np.asarray(eps) * T * np.sign(S)
    np.testing.assert_allclose(S + T * np.linalg.solve(D, r), expected, rtol=1e-13)


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: ImplicitRate(-1.0), r"ImplicitRate.K must be >= 0, got -1.0"),
        (lambda: ImplicitRate(jnp.array([1.0, jnp.nan])), r"ImplicitRate.K must be finite"),
        (lambda: GaoRate(0.0, 1.0), r"GaoRate.q must be > 0, got 0.0"),
        (lambda: GaoRate(10.0, -1.0), r"GaoRate.eps must be > 0, got -1.0"),
        (lambda: GaoRate(2000.0, 1.0, sample_time=1e-3), r"GaoRate.q must satisfy q \* sample"),
        (lambda: ImplicitRate(1.0, sample_time=0.0), r"ImplicitRate.sample_time must be None"),
        (lambda: GaoRate(1.0, 1.0, sample_time=-1e-3), r"GaoRate.sample_time must be None or"),
    ],
)
def test_sampled_laws_refuse_bad_gains(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_tuning_keeps_gaos_q_inside_its_contraction():
    """In the sampled loop at T, tuning parametrises GaoRate.q by the logit of (0, 1/T):
    every unbounded value maps inside (x = 0 to the middle, 1/(2T)), so no step can leave
    Gao's qT < 1; box bounds past 1/T are refused."""
    T = 1e-3
    ctrl = _smc(GaoRate(Q_GAO, EPS_GAO))
    obj = gdsmc.Objective(PLANT, ctrl, REF, T1, tunable=("reaching.q",), sample_time=T)
    np.testing.assert_allclose(obj.controller(obj.params).reaching.q, Q_GAO, rtol=1e-12)
    for x in (-60.0, 0.0, 60.0):
        q = np.asarray(obj.controller({"reaching.q": jnp.full(2, x)}).reaching.q)
        assert np.all((q > 0) & (q * T < 1)), (x, q)
    middle = obj.controller({"reaching.q": jnp.zeros(2)}).reaching.q
    np.testing.assert_allclose(middle, 0.5 / T, rtol=1e-12)
    with pytest.raises(ValueError, match=r"bounds\['reaching.q'\] must be 0 < low < high < 1000"):
        gdsmc.tune(
            PLANT, ctrl, REF, T1, tunable=("reaching.q",), bounds={"reaching.q": (1.0, 2000.0)},
            sample_time=T,
        )  # fmt: skip


def test_gains_are_leaves_and_the_sample_time_is_static():
    """K, q, ε are the laws' leaves (gradients reach them); T is in the structure."""
    law = GaoRate(20.0, 1.0, sample_time=1e-3)
    assert len(jax.tree.leaves(law)) == 2
    assert jax.tree.structure(law) != jax.tree.structure(GaoRate(20.0, 1.0, sample_time=2e-3))
    S, D = jnp.array([0.1, -0.2]), jnp.diag(jnp.array([1.0, 2.0]))
    g = jax.grad(lambda e: GaoRate(20.0, e, sample_time=1e-3).sampled_force(S, (), D).sum())(1.0)
    np.testing.assert_allclose(g, -(1.0 - 2.0))  # -Σ D_jj sgn S_j
    gK = jax.grad(lambda k: ImplicitRate(k, sample_time=1e-3).sampled_force(S, (), D).sum())
    np.testing.assert_allclose(gK(jnp.array([1.0, 1.0])), [-1.0, 1.0])  # both saturated


def test_bind_sample_time():
    """Every sampled law gets T (checked again: qT ≥ 1 refused); other laws and controllers
    come back untouched; a law set by hand to another T is refused, naming it."""
    ctrl = _smc(GaoRate(20.0, 1.0))
    assert needs_sample_time(ctrl) and needs_sample_time(_smc(ImplicitRate(1.0)))
    bound = bind_sample_time(ctrl, 1e-3)
    assert bound.reaching.sample_time == 1e-3 and ctrl.reaching.sample_time is None
    np.testing.assert_array_equal(bound.reaching.q, ctrl.reaching.q)
    assert bind_sample_time(bound, 1e-3).reaching.sample_time == 1e-3  # the same T: fine
    plain = gdsmc.SlidingModeController(4.0, 2.0, 0.1)
    assert not needs_sample_time(plain) and bind_sample_time(plain, 1e-3) is plain
    assert not needs_sample_time(gdsmc.LinearPID(1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match=r"GaoRate.q must satisfy q \* sample_time < 1"):
        bind_sample_time(ctrl, 0.05)
    by_hand = _smc(ImplicitRate(1.0, sample_time=2e-3))
    with pytest.raises(ValueError, match=r"ImplicitRate.sample_time=0.002 was set by hand"):
        bind_sample_time(by_hand, 1e-3)
    for T in (0.0, -1.0, float("nan"), True, "1e-3"):
        with pytest.raises(ValueError, match="bind_sample_time: sample_time must be > 0"):
            bind_sample_time(ctrl, T)
    assert issubclass(ImplicitRate, AbstractSampledReaching)


# --- the model-free form and the sign law without φ ----------------------------------------


STATE_Q, STATE_QD = jnp.array([0.02, -0.01]), jnp.array([0.3, 0.1])


def test_equivalent_control_false_gives_the_reaching_force_alone():
    """u = r(S, state) exactly, S = ė + λe written out; with the equivalent control the
    model part D a + bias is there too (u ≠ r)."""
    S = STATE_QD + LAM * (STATE_Q - jnp.asarray(QF))
    zero = jnp.zeros(2)
    v = jnp.array([0.5, -0.25])
    for law, state in ((ConstantRate(K, 0.1), ()), (SuperTwisting(3.0, 5.0, 0.2), v)):
        free = gdsmc.SlidingModeController(
            surface=gdsmc.LinearSurface(LAM), reaching=law, equivalent_control=False
        )
        u = free.generalized_force(
            PLANT, STATE_Q, STATE_QD, jnp.asarray(QF), zero, zero, None, state
        )
        np.testing.assert_array_equal(u, law.force(S, state))
        full = _smc(law).generalized_force(
            PLANT, STATE_Q, STATE_QD, jnp.asarray(QF), zero, zero, None, state
        )
        np.testing.assert_allclose(full - u, M * (-LAM * STATE_QD), rtol=1e-14)
    paper = gdsmc.SlidingModeController(LAM, 2.0, 0.1, equivalent_control=False)
    u = paper.generalized_force(PLANT, STATE_Q, STATE_QD, jnp.asarray(QF), zero, zero)
    np.testing.assert_allclose(u, -2.0 * np.tanh(np.asarray(S) / 0.1), rtol=1e-14)
    with pytest.raises(ValueError, match="SlidingModeController.equivalent_control must be"):
        gdsmc.SlidingModeController(LAM, 2.0, 0.1, equivalent_control="no")


def test_sign_needs_no_phi_and_the_others_do():
    """switching="sign" without φ: r = -K sgn(S), in the law and the paper's form, whose
    tunable paths skip the missing φ; "tanh" and "sat" without φ are refused."""
    S = jnp.array([0.3, -0.2, 0.0])
    law = ConstantRate(jnp.array([2.0, 3.0, 4.0]), switching="sign")
    assert law.phi is None
    np.testing.assert_array_equal(law.force(S, ()), [-2.0, 3.0, 0.0])
    ctrl = gdsmc.SlidingModeController(LAM, 2.0, switching="sign")
    with_phi = gdsmc.SlidingModeController(LAM, 2.0, 0.1, switching="sign")
    zero = jnp.zeros(2)
    args = (PLANT, STATE_Q, STATE_QD, jnp.asarray(QF), zero, zero)
    np.testing.assert_array_equal(ctrl.generalized_force(*args), with_phi.generalized_force(*args))
    assert ctrl.phi is None and "phi" not in tunable_paths(ctrl)
    assert set(tunable_paths(ctrl)) == {"lam", "K", "surface.lam", "reaching.K"}
    assert check_tunable("test", ctrl, ("lam", "K")) == ("lam", "K")
    for build in (
        lambda: ConstantRate(2.0),
        lambda: ExponentialRate(2.0, 1.0, switching="sat"),
        lambda: SuperTwisting(1.0, 1.0),
    ):
        with pytest.raises(ValueError, match=r"\.phi is required with switching='(tanh|sat)'"):
            build()
    with pytest.raises(ValueError, match=r"SlidingModeController.phi is required"):
        gdsmc.SlidingModeController(LAM, 2.0)
