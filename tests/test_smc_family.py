"""The SMC family in the closed loop, against theory: the paper's law through the new form
equals an independent copy of the old law's code; finite-time terminal sliding; the
exponential rate's decay; super-twisting's O(dt) band under sample-and-hold; the adaptive
gain's rise and bound; and the controller state integrated by every solver.

The theory runs use a unit double integrator (q̈ = F + d(t)), where the surface dynamics
are exactly Ṡ = r + d; the equivalence runs use the arm, the gradient checks a one-module
arm.
"""

import math
import sys

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gdsmc
from gdsmc import (
    AdaptiveRate,
    ConstantRate,
    ExponentialRate,
    LinearSurface,
    SlidingModeController,
    SuperTwisting,
    TerminalSurface,
)
from gdsmc.controllers import AbstractController
from gdsmc.dynamics import solve_input
from gdsmc.linalg import matvec
from gdsmc.params import as_float_array

ARM = gdsmc.ContinuumArm()
REF = gdsmc.default_step(ARM)


# --- the paper's law, as the code before the family was written -------------------------------


class PaperSMC(AbstractController):
    """The old `SlidingModeController`, its law copied from the code before this family
    (string switches, one class): the reference the new form must reproduce."""

    # arrays, as the old class's converter made them (a Python-float φ would be a
    # compile-time constant, and XLA turns S / φ into S · (1/φ), one rounding off)
    lam: jax.Array = eqx.field(converter=as_float_array)
    K: jax.Array = eqx.field(converter=as_float_array)
    phi: jax.Array = eqx.field(converter=as_float_array)
    surface: str = eqx.field(static=True, default="pd")
    switching: str = eqx.field(static=True, default="tanh")

    def switch(self, S):
        x = S / jnp.broadcast_to(self.phi, S.shape)
        if self.switching == "tanh":
            return jnp.tanh(x)
        if self.switching == "sat":
            return jnp.clip(x, -1.0, 1.0)
        return jnp.sign(x)

    def sliding_surface(self, q, qd, q_d, qd_d, z=None):
        e, ed = q - q_d, qd - qd_d
        lam = jnp.broadcast_to(self.lam, e.shape)
        S = ed + lam * e
        if self.surface == "pid":
            S = S + (lam / 2) ** 2 * (jnp.zeros_like(e) if z is None else z)
        return S

    def generalized_force(self, model, q, qd, q_d, qd_d, qdd_d, z=None, state=()):
        e, ed = q - q_d, qd - qd_d
        lam = jnp.broadcast_to(self.lam, e.shape)
        a = qdd_d - lam * ed
        if self.surface == "pid":
            a = a - (lam / 2) ** 2 * e
        S = self.sliding_surface(q, qd, q_d, qd_d, z)
        K = jnp.broadcast_to(self.K, e.shape)
        return matvec(model.mass_matrix(q), a) + model.bias(q, qd) - K * self.switch(S)

    def __call__(self, model, q, qd, q_d, qd_d, qdd_d, z=None, state=()):
        return solve_input(model, q, self.generalized_force(model, q, qd, q_d, qd_d, qdd_d, z))


K_PAPER = jnp.array([50.0, 50, 50, 1, 1, 1])
PERTURBED = gdsmc.ContinuumArm(ARM.params.perturbed(jax.random.key(2), 0.2))
# Each surface and each switching once, each with a solver of its own: the law is one
# function whichever solver calls it (the gradient checks below run it under sample-and-hold
# RK4), so two cases, two compiled pairs, cover the old law's switches.
EQUIVALENCE = {
    # the default solver (Rodas5P: its Jacobian differentiates the law) on the uncertain
    # arm, the PID surface's z in play
    "pid-sat-rodas": dict(
        surface="pid", switching="sat", t1=0.5, kw=dict(model=ARM, plant=PERTURBED)
    ),
    # band-limited input noise: Tsit5 with its steps clipped to the noise samples
    "pd-tanh-noise": dict(
        surface="pd",
        switching="tanh",
        t1=0.5,
        kw=dict(disturbance=gdsmc.noise_for_std(jnp.full(6, 0.5), 0.005, jax.random.key(4))),
    ),
}


@pytest.mark.parametrize("case", list(EQUIVALENCE))
def test_paper_law_through_the_new_form_is_the_old_law(case):
    """Bit for bit: the same trajectory, control and surface on the saved grid, and the
    same steps (the noisy Tsit5 run, at its stability limit, would amplify any change in
    the last bit into a different step sequence)."""
    spec = EQUIVALENCE[case]
    kw = dict(spec["kw"])
    plant = kw.pop("plant", ARM)
    gains = dict(lam=5.0, K=K_PAPER, phi=0.2, surface=spec["surface"])
    gains["switching"] = spec["switching"]
    new = gdsmc.simulate(plant, SlidingModeController(**gains), REF, spec["t1"], **kw)
    old = gdsmc.simulate(plant, PaperSMC(**gains), REF, spec["t1"], **kw)
    assert bool(new.ok) and bool(old.ok)
    assert np.abs(np.asarray(old.q) - np.asarray(REF.q0)).max() > 1e-3  # it moved
    for name in ("q", "qd", "z", "F", "u", "S", "e"):
        np.testing.assert_array_equal(getattr(new, name), getattr(old, name), err_msg=name)
    assert new.stats["num_steps"] == old.stats["num_steps"]
    assert new.controller_state == ()


def test_old_and_new_constructors_build_the_same_modules():
    legacy = SlidingModeController(5.0, K_PAPER, 0.2, surface="pid", switching="sat")
    assert isinstance(legacy.surface, gdsmc.PIDSurface)
    assert isinstance(legacy.reaching, ConstantRate) and legacy.switching == "sat"
    new = SlidingModeController(
        surface=gdsmc.PIDSurface(5.0), reaching=ConstantRate(K_PAPER, 0.2, "sat")
    )
    assert eqx.tree_equal(legacy, new)
    # the shorthand fields are the very leaves, so tree_at finds them
    assert legacy.lam is legacy.surface.lam and legacy.K is legacy.reaching.K
    moved = eqx.tree_at(lambda c: (c.lam, c.phi), legacy, (jnp.asarray(7.0), jnp.asarray(0.3)))
    assert float(moved.surface.lam) == 7.0 and float(moved.reaching.phi) == 0.3


# --- a unit double integrator: Ṡ = r + d exactly ------------------------------------------------


class DoubleIntegrator(eqx.Module):
    """q̈ = F (unit mass per coordinate, no bias): the plant of the theory runs."""

    n: int = eqx.field(static=True, default=1)

    def mass_matrix(self, q):
        return jnp.eye(self.n, dtype=q.dtype)

    def bias(self, q, qd):
        return jnp.zeros_like(q)

    def input_matrix(self, q):
        return jnp.eye(self.n, dtype=q.dtype)


class Ramp(gdsmc.AbstractReference):
    """q_d = start_d + v t (a run starts at rest at `q_start`)."""

    q_start: jax.Array
    start_d: jax.Array
    v: jax.Array

    @property
    def q0(self):
        return self.q_start

    def __call__(self, t):
        return self.start_d + self.v * t, self.v, jnp.zeros_like(self.v)


class SineDisturbance(eqx.Module):
    """d(t) = A sin(ω t): bounded (A) and Lipschitz (A ω), matched."""

    A: float
    omega: float

    def __call__(self, t):
        return jnp.atleast_1d(self.A * jnp.sin(self.omega * t))


PLANT = DoubleIntegrator()
E0 = 0.3


def test_terminal_surface_reaches_zero_at_the_finite_time():
    """Started on S = 0 (q̇(0) = 0, so q̇_d = v = β sig(e0)), e follows ė = -β sig(e; γ, ε);
    for ε → 0: e(t) = (|e0|^(1-γ) - β(1-γ) t)^(1/(1-γ)), zero at t* = |e0|^(1-γ)/(β(1-γ))."""
    beta, gamma, eps = 2.0, 0.5, 1e-6
    v = beta * E0**gamma
    ref = Ramp(jnp.array([0.0]), jnp.array([-E0]), jnp.array([v]))  # e0 = +E0
    ctrl = SlidingModeController(
        surface=TerminalSurface(beta, gamma, eps), reaching=ConstantRate(1.0, 0.05)
    )
    t_star = E0 ** (1 - gamma) / (beta * (1 - gamma))
    ts = np.linspace(0.0, 1.5 * t_star, 301)
    traj = gdsmc.simulate(PLANT, ctrl, ref, float(ts[-1]), ts=ts, rtol=1e-9, atol=1e-12)
    e = np.asarray(traj.e[:, 0])
    exact = np.maximum(E0 ** (1 - gamma) - beta * (1 - gamma) * ts, 0) ** (1 / (1 - gamma))
    np.testing.assert_allclose(np.abs(traj.S[:, 0]), 0, atol=1e-7)  # it stays on S = 0
    np.testing.assert_allclose(e, exact, rtol=0, atol=0.01 * E0)
    # e is within 0.1% of e0 first at t*(1 - √1e-3) (the exact curve, γ = 1/2): t* to 3%
    t_hit = ts[np.argmax(np.abs(e) < 1e-3 * E0)]
    assert abs(t_hit - t_star * (1 - math.sqrt(1e-3))) < 0.01 * t_star, (t_hit, t_star)
    assert np.all(np.abs(e[ts > 1.05 * t_star]) < 1e-3 * E0)


def test_exponential_rate_decays_at_k_over_phi_plus_k():
    """Inside the "sat" boundary layer r = -(K/φ + k) S, so Ṡ = -(K/φ + k) S."""
    K, k, phi, lam = 1.0, 2.0, 0.2, 1.0
    ref = gdsmc.Step(jnp.array([0.0]), jnp.array([-0.1]))  # S(0) = λ e0 = 0.1 < φ
    ctrl = SlidingModeController(
        surface=LinearSurface(lam), reaching=ExponentialRate(K, k, phi, "sat")
    )
    ts = np.linspace(0.0, 1.0, 101)
    traj = gdsmc.simulate(PLANT, ctrl, ref, 1.0, ts=ts, rtol=1e-10, atol=1e-12)
    S = np.asarray(traj.S[:, 0])
    np.testing.assert_allclose(S, 0.1 * np.exp(-(K / phi + k) * ts), rtol=1e-6, atol=1e-12)


# --- super-twisting under sample-and-hold -----------------------------------------------------

# d = sin(2t): |d| ≤ 1, |ḋ| ≤ L = 2. Gains above the classical sufficient ones
# (k2 > L, k1 ≥ 1.5 √L ≈ 2.1; Moreno & Osorio 2012).
DIST = SineDisturbance(1.0, 2.0)
ST_T1 = 4.0


def _run(reaching, dt, lam=2.0):
    ctrl = SlidingModeController(surface=LinearSurface(lam), reaching=reaching)
    ref = gdsmc.Step(jnp.array([0.0]), jnp.array([E0]))
    return gdsmc.simulate(PLANT, ctrl, ref, ST_T1, disturbance=DIST, solver=gdsmc.FixedStep(dt))


@pytest.fixture(scope="module")
def twisting():
    runs = {dt: _run(SuperTwisting(3.0, 4.0, 1.0, "sign"), dt) for dt in (1e-3, 5e-4)}
    runs["tanh"] = _run(SuperTwisting(3.0, 4.0, 0.01, "tanh"), 1e-3)
    # K = 3 gives the constant rate the super-twisting run's RMS error (0.0879 against
    # 0.0880; K = 2.5 and 3.5 give 0.0899 and 0.0863)
    runs["constant"] = _run(ConstantRate(3.0, 1.0, "sign"), 1e-3)
    return runs


def test_super_twisting_sign_reaches_an_order_dt_band_and_stays(twisting):
    """Levant (2003): sampled at τ, the 2-sliding accuracy is |S| ≤ μ τ², inside the
    issue's O(dt). Measured: max |S| over t ≥ 2 s is 8.5e-6 at dt = 1 ms, 2.1e-6 at 0.5 ms;
    S enters the band at 0.26 s (it crosses zero earlier while twisting)."""
    bands = {}
    for dt in (1e-3, 5e-4):
        traj = twisting[dt]
        assert bool(traj.ok)
        ts, S = np.asarray(traj.ts), np.abs(np.asarray(traj.S[:, 0]))
        band = 20 * dt**2  # m/s, with dt in s: μ = 20 m/s³
        outside = np.flatnonzero(S > band)
        t_reach = ts[outside[-1] + 1]  # from here on it stays inside
        assert t_reach < 1.0, t_reach  # finite time, well inside the 4 s run
        bands[dt] = S[ts >= ST_T1 / 2].max()
        # v took over the disturbance: v ≈ -d on the surface
        v = np.asarray(traj.controller_state[:, 0])
        late = ts >= ST_T1 / 2
        np.testing.assert_allclose(v[late], -np.sin(2 * ts[late]), atol=0.05)
    # halving dt shrinks the band by ~4 (O(dt²)), at least by the 2 of O(dt)
    assert bands[5e-4] <= 0.35 * bands[1e-3], bands


def test_super_twisting_tanh_stays_within_order_phi(twisting):
    traj = twisting["tanh"]
    ts, S = np.asarray(traj.ts), np.abs(np.asarray(traj.S[:, 0]))
    assert S[ts >= ST_T1 / 2].max() < 0.01  # φ


def test_super_twisting_chatters_less_than_a_constant_rate(twisting):
    """At equal RMS error (same surface, same start; 0.0880 and 0.0879), the sign law's
    control switches ±K every sample (chattering index 4456 N/s); super-twisting's is
    continuous (3.7 N/s)."""
    st, const = (gdsmc.metrics.summary(twisting[k], _ref1()) for k in (1e-3, "constant"))
    rms_st, rms_c = float(st["rms_error"]), float(const["rms_error"])
    assert abs(rms_st - rms_c) < 0.005 * rms_c, (rms_st, rms_c)
    assert float(st["chattering_index"]) < 1e-2 * float(const["chattering_index"]), (
        float(st["chattering_index"]),
        float(const["chattering_index"]),
    )


def _ref1():
    return gdsmc.Step(jnp.array([0.0]), jnp.array([E0]))


# --- adaptive gain ---------------------------------------------------------------------------


def test_adaptive_gain_rises_while_far_then_settles_and_leak_bounds_it():
    """Without a disturbance K̂ rises while |S| is large, then S → 0 and K̂ settles. Under
    the persistent d(t), with the boundary layer S never reaches 0 and without leak K̂
    keeps drifting up; with leak, K̂ ≤ K0 + rate max|S| / leak for all t (comparison with
    K̂̇ = rate max|S| - leak (K̂ - K0))."""
    K0, rate, leak = 0.2, 5.0, 2.0
    ts = np.linspace(0, 6, 601)

    def run(leak, disturbance):
        ctrl = SlidingModeController(
            surface=LinearSurface(2.0), reaching=AdaptiveRate(K0, rate, leak, 0.05)
        )
        traj = gdsmc.simulate(PLANT, ctrl, _ref1(), 6.0, disturbance=disturbance, ts=ts)
        return np.asarray(traj.controller_state[:, 0]), np.asarray(traj.S[:, 0])

    K_hat, S = run(0.0, None)
    assert K_hat[0] == K0
    assert np.all(np.diff(K_hat) >= -1e-12)  # no leak: K̂̇ = rate |S| ≥ 0
    rise = K_hat[-1] - K0
    assert rise > 0.1 and np.abs(S[ts >= 3.0]).max() < 1e-3 * np.abs(S).max()
    assert K_hat[-1] - K_hat[ts >= 3.0][0] < 1e-3 * rise  # settled
    assert K_hat[ts >= 1.0][0] - K0 > 0.9 * rise  # the rise is in the first second
    drift, _ = run(0.0, DIST)
    bounded, S_leak = run(leak, DIST)
    assert np.all(bounded <= K0 + rate * np.abs(S_leak).max() / leak + 1e-9)
    late = ts >= 3.0
    assert np.all(np.diff(drift[late]) >= 0) and drift[-1] > bounded[late].max()


# --- bad input ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "build, match",
    [
        (
            lambda: TerminalSurface(1.0, 1.0),
            r"TerminalSurface\.gamma must be in the open interval \(0, 1\), got 1\.0",
        ),
        (lambda: TerminalSurface(1.0, -0.5), r"TerminalSurface\.gamma .*got -0\.5"),
        (
            lambda: gdsmc.FastTerminalSurface(1.0, 1.0, 1.5),
            r"FastTerminalSurface\.gamma .*\(0, 1\).*1\.5",
        ),
        (
            lambda: gdsmc.NonsingularTerminalSurface(1.0, 2.0),
            r"NonsingularTerminalSurface\.rho .*\(1, 2\), got 2\.0",
        ),
        (
            lambda: gdsmc.NonsingularTerminalSurface(1.0, 0.9),
            r"NonsingularTerminalSurface\.rho .*0\.9",
        ),
        (lambda: gdsmc.PowerRate(1.0, 1.0, 0.2), r"PowerRate\.alpha .*\(0, 1\), got 1\.0"),
        (
            lambda: TerminalSurface(1.0, 0.5, -1e-3),
            r"TerminalSurface\.eps must be >= 0, got -0\.001",
        ),
        (
            lambda: gdsmc.PowerRate(1.0, 0.5, 0.2, eps=-1.0),
            r"PowerRate\.eps must be >= 0, got -1\.0",
        ),
        (lambda: LinearSurface(-2.0), r"LinearSurface\.lam must be > 0, got -2\.0"),
        (lambda: LinearSurface(math.nan), r"LinearSurface\.lam must be finite, got nan"),
        (lambda: ConstantRate(-1.0, 0.2), r"ConstantRate\.K must be >= 0, got -1\.0"),
        (lambda: ExponentialRate(1.0, -3.0, 0.2), r"ExponentialRate\.k must be >= 0, got -3\.0"),
        (lambda: SuperTwisting(1.0, math.inf, 0.2), r"SuperTwisting\.k2 must be finite, got inf"),
        (lambda: SuperTwisting(-1.0, 1.0, 0.2), r"SuperTwisting\.k1 must be >= 0, got -1\.0"),
        (lambda: AdaptiveRate(1.0, -1.0, 0.0, 0.2), r"AdaptiveRate\.rate must be >= 0, got -1\.0"),
        (lambda: AdaptiveRate(1.0, 1.0, 0.0, 0.0), r"AdaptiveRate\.phi must be > 0, got 0\.0"),
        (
            lambda: ConstantRate(1.0, 0.2, "sgn"),
            r"ConstantRate\.switching must be one of \('tanh', 'sat', 'sign'\), got 'sgn'",
        ),
        (
            lambda: SuperTwisting(1.0, 1.0, 0.2, "relay"),
            r"SuperTwisting\.switching must be one of .*'relay'",
        ),
        (
            lambda: SlidingModeController(surface=LinearSurface(1.0), reaching="tanh"),
            r"SlidingModeController\.reaching must be an AbstractReaching, got 'tanh'",
        ),
        (
            lambda: SlidingModeController(
                lam=1.0, surface=LinearSurface(1.0), reaching=ConstantRate(1.0, 0.1)
            ),
            r"SlidingModeController: with surface and reaching modules, \['lam'\]",
        ),
    ],
)
def test_bad_parameters_raise_naming_class_field_value(build, match):
    with pytest.raises(ValueError, match=match):
        build()


class WrongStateRate(gdsmc.AbstractReaching):
    """A user law whose state has the wrong shape."""

    phi: jax.Array = eqx.field(converter=jnp.asarray, default=0.1)
    switching: str = eqx.field(static=True, default="tanh")

    def force(self, S, state):
        return -self.sw(S)

    def init_state(self, n):
        return {"v": jnp.zeros(n + 1)}

    def state_derivative(self, S, state):
        return {"v": jnp.zeros_like(state["v"])}


@pytest.mark.parametrize(
    "ctrl, match",
    [
        (
            SlidingModeController(surface=LinearSurface(1.0), reaching=WrongStateRate()),
            r"WrongStateRate\.init_state\(6\): every state leaf must have shape \(6,\), got "
            r"shape \(7,\) at \['v'\]",
        ),
        (
            SlidingModeController(
                surface=LinearSurface(jnp.ones(3)), reaching=ConstantRate(1.0, 0.2)
            ),
            r"LinearSurface\.lam must be a scalar or one value per coordinate \(shape \(6,\)\), "
            r"got shape \(3,\)",
        ),
        (
            SlidingModeController(
                surface=LinearSurface(1.0), reaching=AdaptiveRate(jnp.ones(2), 1.0, 0.0, 0.2)
            ),
            r"AdaptiveRate\.K0 must be a scalar or one value per coordinate .*got shape \(2,\)",
        ),
    ],
)
def test_wrong_shapes_raise_before_compiling(ctrl, match, monkeypatch):
    def no_compile(*args, **kwargs):
        raise AssertionError("compiled before checking the controller's shapes")

    monkeypatch.setattr(sys.modules["gdsmc.simulate"], "_solve", no_compile)
    with pytest.raises(ValueError, match=match):
        gdsmc.simulate(ARM, ctrl, REF, 0.1)


# --- controller state with every solver -----------------------------------------------------


@pytest.mark.parametrize(
    "solver",
    [gdsmc.Rodas5P(), diffrax.Tsit5(), diffrax.Kvaerno5(), gdsmc.FixedStep(1e-3)],
    ids=["rodas5p", "tsit5", "kvaerno5", "fixed"],
)
def test_controller_state_is_integrated_by_every_solver(solver):
    """v of super-twisting with tanh: v̇ = -k2 tanh(S/φ) along the run, so v(t) equals the
    quadrature of the saved S to the solver's accuracy."""
    k2, phi = 4.0, 0.1
    ctrl = SlidingModeController(
        surface=LinearSurface(2.0), reaching=SuperTwisting(3.0, k2, phi, "tanh")
    )
    ts = np.linspace(0.0, 2.0, 2001)
    traj = gdsmc.simulate(
        PLANT, ctrl, _ref1(), 2.0, disturbance=DIST, ts=ts, solver=solver, rtol=1e-8, atol=1e-10
    )
    v = np.asarray(traj.controller_state[:, 0])
    rate = -k2 * np.tanh(np.asarray(traj.S[:, 0]) / phi)
    if isinstance(solver, gdsmc.FixedStep):
        # sample-and-hold: v is the digital controller's forward-Euler sum, exactly
        quad = np.concatenate([[0.0], np.cumsum(rate[:-1] * np.diff(ts))])
        tol = 1e-12
    else:
        quad = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(ts))])
        tol = 1e-4  # the trapezoid rule's error on the 1 ms grid
    np.testing.assert_allclose(v, quad, rtol=0, atol=tol * np.abs(quad).max())
    assert traj.controller_state.shape == (2001, 1)


# --- exact gradients of every parameter, against central differences ----------------------------

# Each surface and each reaching law once, on a one-module arm's step test, under
# sample-and-hold RK4 (dt = 0.1 ms, inside the loop's explicit stability limit): on a fixed
# grid the derivative is that of the computed cost, so central differences confirm it to
# ~1e-8, with no adaptive-step noise. The paper's law runs with "sat" on the ±20% perturbed
# arm (the controller's model the nominal one): the kink of sat at |S| = φ, which an
# adaptive solve's sensitivity resolves only like ~√rtol, and the model error, both in the
# gradient. One module: the laws' derivatives do not depend on the arm's size, and each
# family's forward and reverse programs compile about twice as long on three modules.
GRAD_ARM = gdsmc.ContinuumArm(gdsmc.ArmParams.uniform(1))
GRAD_REF = gdsmc.default_step(GRAD_ARM)
GRAD_PERTURBED = gdsmc.ContinuumArm(GRAD_ARM.params.perturbed(jax.random.key(2), 0.2))
K_ARM = jnp.array([20.0, 0.5])
GRAD_FAMILIES = {
    "linear+constant": (LinearSurface(5.0), ConstantRate(K_ARM, 0.2, "sat"), GRAD_PERTURBED),
    "pid+exponential": (gdsmc.PIDSurface(5.0), ExponentialRate(K_ARM, 2.0, 0.2), GRAD_ARM),
    "terminal+power": (
        TerminalSurface(3.0, 0.6, 1e-2),
        gdsmc.PowerRate(K_ARM, 0.5, 0.2, eps=1e-2),
        GRAD_ARM,
    ),
    "fast-terminal+super-twisting": (
        gdsmc.FastTerminalSurface(4.0, 1.0, 0.6, 1e-2),
        SuperTwisting(K_ARM, 2 * K_ARM, 0.2, eps=1e-2),
        GRAD_ARM,
    ),
    "nonsingular-terminal+adaptive": (
        gdsmc.NonsingularTerminalSurface(2.0, 1.5, 1e-2),
        AdaptiveRate(K_ARM, 50.0, 1.0, 0.2),
        GRAD_ARM,
    ),
}
GRAD_T1, GRAD_DT, FD_STEP = 0.3, 1e-4, 1e-4


def _parameters(ctrl):
    """(dotted path, leaf) of every parameter of the controller's surface and reaching law."""
    return [
        (f"{part}.{name}", leaf)
        for part in ("surface", "reaching")
        for name, leaf in gdsmc.surfaces.array_fields(getattr(ctrl, part)).items()
    ]


def _scaled_cost(s, ctrl, plant, adjoint):
    """The tracking cost with parameter i scaled by exp(s_i) (a log-space direction), on
    `plant` under the nominal arm as the controller's model."""
    paths = [p for p, _ in _parameters(ctrl)]

    def where(c):
        return [getattr(getattr(c, p.split(".")[0]), p.split(".")[1]) for p in paths]

    scaled = eqx.tree_at(
        where, ctrl, [x * jnp.exp(si) for x, si in zip(where(ctrl), s, strict=True)]
    )
    traj = gdsmc.simulate(
        plant,
        scaled,
        GRAD_REF,
        GRAD_T1,
        model=GRAD_ARM,
        solver=gdsmc.FixedStep(GRAD_DT),
        adjoint=adjoint,
    )
    return gdsmc.TrackingCost()(traj, GRAD_REF)


@eqx.filter_jit
def _forward_at(s, v, ctrl, plant):
    """(cost, jvp) at the point s along the tangent v: at s = 0 along the basis tangents
    it gives the gradient, at the ±h points the central differences. One unbatched
    program called point by point: vmapped over the points, JAX's batching of the solve's
    loops made it trace and compile about twice as long, for runs of a few ms each."""
    return jax.jvp(lambda x: _scaled_cost(x, ctrl, plant, diffrax.ForwardMode()), (s,), (v,))


@eqx.filter_jit
def _reverse_at(s, ctrl, plant):
    """(cost, gradient) at the point s in reverse mode: at s = 0 the gradient, at the ±h
    points (the gradient unused) the central differences of a family without a forward
    program."""
    adjoint = diffrax.RecursiveCheckpointAdjoint()
    return jax.value_and_grad(_scaled_cost)(s, ctrl, plant, adjoint)


# Forward mode on two families, reverse mode on all: JAX's reverse mode is the transpose
# of the same linearization (the laws' derivative rules are one), so what forward mode
# adds is diffrax's ForwardMode through the solve, the same for every law. These two
# carry it through the model error and the sat kink, and through a controller state.
FORWARD_FAMILIES = ("linear+constant", "nonsingular-terminal+adaptive")


def _central_differences(family, ctrl, plant):
    """(central differences of the cost at 0 along the log-space basis, by the family's
    forward program, or its reverse one; the forward-mode (cost, gradient) at 0, or None
    for a family checked in reverse mode only)."""
    eye = np.eye(len(_parameters(ctrl)))
    forward = family in FORWARD_FAMILIES

    def cost(p):  # the tangent, or the gradient, unused
        return float(
            _forward_at(p, p, ctrl, plant)[0] if forward else _reverse_at(p, ctrl, plant)[0]
        )

    fd = np.array([(cost(FD_STEP * v) - cost(-FD_STEP * v)) / (2 * FD_STEP) for v in eye])
    if not forward:
        return fd, None
    pairs = [_forward_at(0 * v, v, ctrl, plant) for v in eye]
    return fd, (float(pairs[0][0]), np.array([float(jvp) for _, jvp in pairs]))


@pytest.mark.parametrize("family", list(GRAD_FAMILIES))
def test_exact_gradients_match_central_differences(family):
    """Reverse mode for every family, forward mode too for `FORWARD_FAMILIES`: each
    component within 1e-4 relative of the central difference."""
    surface, reaching, plant = GRAD_FAMILIES[family]
    ctrl = SlidingModeController(surface=surface, reaching=reaching)
    fd, forward = _central_differences(family, ctrl, plant)
    value, rev = _reverse_at(jnp.zeros(fd.size), ctrl, plant)
    names = [p for p, _ in _parameters(ctrl)]
    assert np.all(np.abs(fd) > 1e-6 * float(value)), dict(zip(names, fd, strict=True))
    modes = [("reverse", np.asarray(rev))]
    if forward is not None:
        np.testing.assert_allclose(float(value), forward[0], rtol=1e-12)  # the same solve
        modes.append(("forward", forward[1]))
    for mode, g in modes:
        err = np.abs(g - fd) / np.abs(fd)
        assert np.all(err < 1e-4), (mode, dict(zip(names, err, strict=True)))
