"""Tests of the control laws (PAPER.md §2) against the formulas written out independently in
numpy, the closed-loop identities they imply on a perfect model, and finite differences;
never recorded outputs of the code.

Every law evaluation goes through one `eqx.filter_jit` function, so hypothesis examples of
one (controller class, surface, switching, gain shapes) reuse a single compilation.
"""

import math

import equinox as eqx
import hypothesis
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import gdsmc
from gdsmc import ComputedTorqueController, LinearPID, SlidingModeController

SETTINGS = settings(max_examples=25, deadline=None)
ARM = gdsmc.ContinuumArm()
N = 6

SWITCH = {
    "tanh": np.tanh,
    "sat": lambda x: np.clip(x, -1.0, 1.0),
    "sign": np.sign,
}


@eqx.filter_jit
def evaluate(ctrl, model, q, qd, q_d, qd_d, qdd_d, z):
    """The law and everything of the model the checks need, at one state."""
    F = ctrl(model, q, qd, q_d, qd_d, qdd_d, z)
    return dict(
        u=ctrl.generalized_force(model, q, qd, q_d, qd_d, qdd_d, z),
        F=F,
        S=ctrl.sliding_surface(q, qd, q_d, qd_d, z),
        D=model.mass_matrix(q),
        bias=model.bias(q, qd),
        B=model.input_matrix(q),
        # the perfect-model plant driven by F
        qdd=gdsmc.forward_dynamics(model, q, qd, model.input_matrix(q) @ F),
    )


def _np(r):
    return {k: np.asarray(v) for k, v in r.items()}


def _close(a, b, rtol=1e-10, atol=1e-10, err_msg=""):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=rtol, atol=atol, err_msg=err_msg)


# --- strategies ------------------------------------------------------------------------------


def _vec(lo, hi, n=N):
    return st.lists(st.floats(lo, hi), min_size=n, max_size=n).map(
        lambda xs: np.array(xs, dtype=np.float64)
    )


@st.composite
def situations(draw):
    """A state, a reference point and an integrated error, all random."""
    q = np.concatenate([draw(_vec(0.05, 0.5, 3)), draw(_vec(-math.pi, math.pi, 3))])
    return dict(
        q=q,
        qd=draw(_vec(-3.0, 3.0)),
        q_d=q + draw(_vec(-0.3, 0.3)),
        qd_d=draw(_vec(-2.0, 2.0)),
        qdd_d=draw(_vec(-10.0, 10.0)),
        z=draw(_vec(-0.2, 0.2)),
    )


@st.composite
def smc_gains(draw):
    return dict(lam=draw(_vec(0.1, 40.0)), K=draw(_vec(0.0, 50.0)), phi=draw(_vec(0.01, 2.0)))


def _args(x):
    return tuple(jnp.asarray(x[k]) for k in ("q", "qd", "q_d", "qd_d", "qdd_d", "z"))


def _scale(r):
    return 1.0 + np.abs(r["u"]).max() + np.abs(r["bias"]).max()


# --- 1. construction ---------------------------------------------------------------------------


GOOD = dict(lam=5.0, K=np.array([20.0, 20, 20, 0.5, 0.2, 0.1]), phi=0.2)


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("lam", 0.0, r"SlidingModeController\.lam must be > 0, got 0\.0"),
        ("lam", -1.0, r"SlidingModeController\.lam must be > 0, got -1\.0"),
        ("lam", [5.0, 5, 5, 0, 5, 5], r"SlidingModeController\.lam must be > 0, got \[5\.0"),
        ("K", -0.1, r"SlidingModeController\.K must be >= 0, got -0\.1"),
        ("K", [1.0, 1, 1, 1, 1, -1e-9], r"SlidingModeController\.K must be >= 0"),
        ("phi", 0.0, r"SlidingModeController\.phi must be > 0, got 0\.0"),
        ("phi", -0.2, r"SlidingModeController\.phi must be > 0"),
        ("lam", math.nan, r"SlidingModeController\.lam must be finite, got nan"),
        ("lam", math.inf, r"SlidingModeController\.lam must be finite, got inf"),
        ("K", [1.0, math.nan, 1, 1, 1, 1], r"SlidingModeController\.K must be finite"),
        ("K", math.inf, r"SlidingModeController\.K must be finite, got inf"),
        ("phi", -math.inf, r"SlidingModeController\.phi must be finite, got -inf"),
        (
            "surface",
            "pdd",
            r"SlidingModeController\.surface must be one of \('pd', 'pid'\), "
            r"got 'pdd'",
        ),
        (
            "switching",
            "sgn",
            r"SlidingModeController\.switching must be one of "
            r"\('tanh', 'sat', 'sign'\), got 'sgn'",
        ),
    ],
)
def test_smc_refuses_bad_values(field, value, match):
    kwargs = {**GOOD, field: value}
    with pytest.raises(ValueError, match=match):
        SlidingModeController(**kwargs)


def test_smc_accepts_good_values():
    ctrl = SlidingModeController(**GOOD, surface="pid", switching="sat")
    assert ctrl.lam.dtype == jnp.float64 and ctrl.K.shape == (6,)
    SlidingModeController(lam=1, K=0, phi=1)  # ints become floats; K = 0 is allowed (K ≥ 0)
    assert SlidingModeController(lam=1, K=0, phi=1).lam.dtype == jnp.float64


@pytest.mark.parametrize(
    "cls, kwargs, match",
    [
        (
            ComputedTorqueController,
            dict(kp=-1.0, kd=5.0),
            r"ComputedTorqueController\.kp must be >= 0",
        ),
        (
            ComputedTorqueController,
            dict(kp=25.0, kd=0.0),
            r"ComputedTorqueController\.kd must be > 0",
        ),
        (
            ComputedTorqueController,
            dict(kp=25.0, kd=-1.0),
            r"ComputedTorqueController\.kd must be > 0",
        ),
        (
            ComputedTorqueController,
            dict(kp=math.nan, kd=5.0),
            r"ComputedTorqueController\.kp must be finite",
        ),
        (
            ComputedTorqueController,
            dict(kp=25.0, kd=math.inf),
            r"ComputedTorqueController\.kd must be finite",
        ),
        (LinearPID, dict(kp=-1.0, ki=1.0, kd=1.0), r"LinearPID\.kp must be >= 0"),
        (LinearPID, dict(kp=1.0, ki=-1.0, kd=1.0), r"LinearPID\.ki must be >= 0"),
        (LinearPID, dict(kp=1.0, ki=1.0, kd=0.0), r"LinearPID\.kd must be > 0"),
        (LinearPID, dict(kp=1.0, ki=math.inf, kd=1.0), r"LinearPID\.ki must be finite"),
        (LinearPID, dict(kp=[1.0, math.nan], ki=1.0, kd=1.0), r"LinearPID\.kp must be finite"),
    ],
)
def test_baselines_refuse_bad_values(cls, kwargs, match):
    with pytest.raises(ValueError, match=match):
        cls(**kwargs)


@pytest.mark.parametrize(
    "ctrl, match",
    [
        (
            ComputedTorqueController(kp=np.ones((2, 2)), kd=5.0),
            r"ComputedTorqueController\.kp must be a scalar or one value per coordinate "
            r"\(shape \(2,\)\), got shape \(2, 2\)",
        ),
        (
            LinearPID(kp=1.0, ki=[1.0, 2.0, 3.0], kd=1.0),
            r"LinearPID\.ki must be a scalar or one value per coordinate \(shape \(2,\)\), "
            r"got shape \(3,\)",
        ),
    ],
    ids=["computed-torque-kp-2x2", "linear-pid-ki-of-3"],
)
def test_baselines_refuse_gains_of_another_dimension(ctrl, match):
    """Like the SMC, the baselines' `init_state(n)` (what `simulate` calls before tracing)
    refuses a gain that is neither scalar nor one per coordinate, naming it and its shape;
    scalar and per-coordinate gains pass."""
    with pytest.raises(ValueError, match=match):
        ctrl.init_state(2)
    assert ComputedTorqueController(kp=[1.0, 2.0], kd=5.0).init_state(2) == ()
    assert LinearPID(kp=1.0, ki=[1.0, 2.0], kd=1.0).init_state(2) == ()


def test_traced_gains_skip_value_checks():
    """Inside jit the values are unknown: construction must not raise, whatever they are."""

    @jax.jit
    def build(lam):
        return SlidingModeController(lam=lam, K=1.0, phi=0.1).lam

    _close(build(jnp.asarray(-3.0)), -3.0)


# --- 2. the law's algebra against PAPER.md §2 -----------------------------------------------------


def smc_reference(r, x, lam, K, phi, surface, switching):
    """S and u of PAPER.md §2 in numpy, from the model's D and bias."""
    e, ed = x["q"] - x["q_d"], x["qd"] - x["qd_d"]
    S = ed + lam * e
    a = x["qdd_d"] - lam * ed
    if surface == "pid":
        S = S + (lam / 2) ** 2 * x["z"]
        a = a - (lam / 2) ** 2 * e
    u = r["D"] @ a + r["bias"] - K * SWITCH[switching](S / phi)
    return S, u


@pytest.mark.parametrize("switching", ["tanh", "sat", "sign"])
@pytest.mark.parametrize("surface", ["pd", "pid"])
@SETTINGS
@given(x=situations(), g=smc_gains())
def test_smc_law_matches_formula(surface, switching, x, g):
    ctrl = SlidingModeController(**g, surface=surface, switching=switching)
    r = _np(evaluate(ctrl, ARM, *_args(x)))
    S, u = smc_reference(r, x, g["lam"], g["K"], g["phi"], surface, switching)
    scale = _scale(r)
    _close(r["S"], S, rtol=1e-12, atol=1e-12 * (1 + np.abs(S).max()))
    # sgn is discontinuous at 0: where S is zero up to rounding the two sides may differ
    hypothesis.assume(switching != "sign" or np.all(np.abs(S) > 1e-9 * (1 + np.abs(S).max())))
    _close(r["u"], u, rtol=0, atol=1e-10 * scale)
    # F are actuator forces: F_coeff(q) F = u
    _close(r["B"] @ r["F"], r["u"], rtol=0, atol=1e-10 * scale)


@pytest.mark.parametrize("switching", ["tanh", "sat", "sign"])
@pytest.mark.parametrize("surface", ["pd", "pid"])
@SETTINGS
@given(x=situations(), g=smc_gains())
def test_smc_surface_dynamics_on_a_perfect_model(surface, switching, x, g):
    """Plant = model: q̈ = arm.acceleration(q, q̇, F) gives D Ṡ = -K switch(S/φ), with
    Ṡ = ë + λė [+ (λ/2)² e] (ż = e) for any reference (q_d, q̇_d, q̈_d)."""
    ctrl = SlidingModeController(**g, surface=surface, switching=switching)
    r = _np(evaluate(ctrl, ARM, *_args(x)))
    lam = g["lam"]
    e, ed, edd = x["q"] - x["q_d"], x["qd"] - x["qd_d"], r["qdd"] - x["qdd_d"]
    S_dot = edd + lam * ed + ((lam / 2) ** 2 * e if surface == "pid" else 0.0)
    want = -g["K"] * SWITCH[switching](r["S"] / g["phi"])
    _close(r["D"] @ S_dot, want, rtol=0, atol=1e-9 * _scale(r))


def test_surface_dynamics_on_the_step_test():
    """The same identity at a point of the default step (q̈_d = 0), with arm.acceleration."""
    ref = gdsmc.default_step(ARM)
    q_d, qd_d, qdd_d = ref(0.3)
    q = ref.q0 + jnp.array([0.004, -0.003, 0.002, 0.05, -0.02, 0.1])
    qd = jnp.array([0.1, -0.05, 0.02, 0.5, -0.3, 0.8])
    ctrl = SlidingModeController(**GOOD)
    F = ctrl(ARM, q, qd, q_d, qd_d, qdd_d)
    qdd = np.asarray(ARM.acceleration(q, qd, F))
    S = np.asarray(q - q_d) * 5.0 + np.asarray(qd)
    S_dot = qdd + 5.0 * np.asarray(qd)
    D = np.asarray(ARM.mass_matrix(q))
    _close(D @ S_dot, -GOOD["K"] * np.tanh(S / 0.2), rtol=1e-9, atol=1e-10)


def test_pid_without_z_is_pid_with_zero_z():
    x = dict(
        q=jnp.array([0.2, 0.21, 0.19, 0.1, -0.2, 0.3]),
        qd=jnp.ones(6) * 0.1,
        q_d=jnp.array([0.21, 0.2, 0.2, 0.0, 0.0, 0.2]),
        qd_d=jnp.zeros(6),
        qdd_d=jnp.zeros(6),
    )
    ctrl = SlidingModeController(**GOOD, surface="pid")
    a = ctrl.generalized_force(ARM, *x.values())
    b = ctrl.generalized_force(ARM, *x.values(), jnp.zeros(6))
    _close(a, b, rtol=0, atol=0)


@SETTINGS
@given(x=situations())
def test_scalar_and_per_coordinate_gains_agree(x):
    scalar = SlidingModeController(lam=3.0, K=7.0, phi=0.3, surface="pid")
    per = SlidingModeController(
        lam=jnp.full(6, 3.0), K=jnp.full(6, 7.0), phi=jnp.full(6, 0.3), surface="pid"
    )
    a = _np(evaluate(scalar, ARM, *_args(x)))
    b = _np(evaluate(per, ARM, *_args(x)))
    for k in ("u", "F", "S"):
        _close(a[k], b[k], rtol=1e-14, atol=1e-14 * (1 + np.abs(b[k]).max()), err_msg=k)


@SETTINGS
@given(x=situations(), kp=_vec(0.0, 400.0), kd=_vec(0.1, 40.0), ki=_vec(0.0, 100.0))
def test_baseline_laws_match_formula(x, kp, kd, ki):
    e, ed = x["q"] - x["q_d"], x["qd"] - x["qd_d"]
    ct = _np(evaluate(ComputedTorqueController(kp=kp, kd=kd), ARM, *_args(x)))
    scale = _scale(ct)
    _close(
        ct["u"], ct["D"] @ (x["qdd_d"] - kd * ed - kp * e) + ct["bias"], rtol=0, atol=1e-10 * scale
    )
    _close(ct["S"], ed + kp / kd * e, rtol=1e-12, atol=1e-12)
    _close(ct["B"] @ ct["F"], ct["u"], rtol=0, atol=1e-10 * scale)
    # on a perfect model the error is the linear ODE ë + k_d ė + k_p e = 0
    _close(ct["qdd"] - x["qdd_d"], -kd * ed - kp * e, rtol=0, atol=1e-9 * scale)
    pid = _np(evaluate(LinearPID(kp=kp, ki=ki, kd=kd), ARM, *_args(x)))
    u = -(kp * e + ki * x["z"] + kd * ed)
    _close(pid["u"], u, rtol=1e-12, atol=1e-12 * (1 + np.abs(u).max()))
    _close(pid["S"], ed + (kp * e + ki * x["z"]) / kd, rtol=1e-12, atol=1e-12)
    _close(pid["B"] @ pid["F"], u, rtol=0, atol=1e-10 * (1 + np.abs(u).max()))


# --- 3. traced gains: grad and vmap ---------------------------------------------------------------

X0 = dict(
    q=jnp.array([0.21, 0.19, 0.23, 0.3, -0.4, 0.5]),
    qd=jnp.array([0.1, -0.2, 0.3, 1.0, -2.0, 1.5]),
    q_d=jnp.array([0.22, 0.2, 0.21, 0.35, -0.3, 0.45]),
    qd_d=jnp.array([0.05, 0.0, -0.1, 0.2, 0.0, -0.3]),
    qdd_d=jnp.array([1.0, -2.0, 0.5, 3.0, -1.0, 2.0]),
    z=jnp.array([0.01, -0.02, 0.005, 0.03, -0.01, 0.02]),
)
W = jnp.array([1.0, -2.0, 0.5, 0.3, -0.7, 1.1])


def _objective(lam, surface="pd"):
    """w · F, with the controller built from a (traced) λ inside the function."""
    ctrl = SlidingModeController(lam=lam, K=GOOD["K"], phi=0.2, surface=surface)
    return W @ ctrl(ARM, *X0.values())


@pytest.mark.parametrize("surface", ["pd", "pid"])
def test_grad_wrt_lam_matches_analytic_and_fd(surface):
    grad = jax.jit(jax.grad(_objective), static_argnums=1)
    f = jax.jit(_objective, static_argnums=1)
    lam = 5.0
    g = float(grad(lam, surface))
    h = 1e-6
    fd = float((f(lam + h, surface) - f(lam - h, surface)) / (2 * h))
    _close(g, fd, rtol=1e-7, atol=0)
    # analytic: du/dλ = D(-ė [- (λ/2) e]) - K sech²(S/φ) (e [+ (λ/2) z]) / φ, F = B⁻¹u
    x = {k: np.asarray(v) for k, v in X0.items()}
    e, ed = x["q"] - x["q_d"], x["qd"] - x["qd_d"]
    D, B = np.asarray(ARM.mass_matrix(X0["q"])), np.asarray(ARM.input_matrix(X0["q"]))
    S, dS, da = ed + lam * e, e, -ed
    if surface == "pid":
        S, dS, da = S + (lam / 2) ** 2 * x["z"], dS + lam / 2 * x["z"], da - lam / 2 * e
    du = D @ da - GOOD["K"] * (1 - np.tanh(S / 0.2) ** 2) * dS / 0.2
    _close(g, np.asarray(W) @ np.linalg.solve(B, du), rtol=1e-10, atol=0)


@pytest.mark.parametrize(
    "build",
    [
        lambda k: ComputedTorqueController(kp=k, kd=10.0),
        lambda k: ComputedTorqueController(kp=25.0, kd=k),
        lambda k: LinearPID(kp=k, ki=10.0, kd=20.0),
        lambda k: LinearPID(kp=100.0, ki=k, kd=20.0),
        lambda k: SlidingModeController(lam=5.0, K=k, phi=0.2),
        lambda k: SlidingModeController(lam=5.0, K=GOOD["K"], phi=k),
    ],
    ids=["ct-kp", "ct-kd", "pid-kp", "pid-ki", "smc-K", "smc-phi"],
)
def test_baselines_built_from_traced_gains_differentiate(build):
    """Construction inside jax.grad (traced gain: value checks skipped), against a central
    difference."""

    def f(k):
        return W @ build(k)(ARM, *X0.values())

    k0, h = 3.0, 1e-4
    g = float(jax.jit(jax.grad(f))(k0))
    fd = float((f(k0 + h) - f(k0 - h)) / (2 * h))
    assert g != 0
    _close(g, fd, rtol=1e-6, atol=0)


def test_vmap_and_grad_over_gains():
    lams = jnp.array([0.5, 2.0, 5.0, 12.0])
    batched = jax.jit(jax.vmap(_objective))(lams)
    for lam, value in zip(lams, batched, strict=True):
        _close(value, _objective(lam), rtol=1e-12, atol=1e-12)
    grads = jax.jit(jax.vmap(jax.grad(_objective)))(lams)
    assert np.all(np.isfinite(np.asarray(grads)))

    # every gain of every controller is a leaf jax.grad reaches
    def objective(ctrl):
        return W @ ctrl(ARM, *X0.values())

    for ctrl in (
        SlidingModeController(**GOOD, surface="pid"),
        ComputedTorqueController(kp=25.0, kd=10.0),
        LinearPID(kp=100.0, ki=10.0, kd=20.0),
    ):
        g = eqx.filter_grad(objective)(ctrl)
        leaves = jax.tree_util.tree_leaves(g)
        assert leaves and all(np.all(np.isfinite(np.asarray(x))) for x in leaves)
        assert any(np.any(np.asarray(x) != 0) for x in leaves), type(ctrl).__name__


# --- 4. a user-written plant ---------------------------------------------------------------


class TwoLinkArm(eqx.Module):
    """A planar two-link arm (point masses at the link ends, joint viscous friction, gravity
    along -y, angles from the +x axis), with a coupled transmission: joint torques
    τ = B F, B = [[1, 0.5], [0, 1]] (so F ≠ u). Written here, against the `Plant` protocol."""

    m: jax.Array = eqx.field(converter=jnp.asarray, default=(1.0, 0.6))
    l: jax.Array = eqx.field(converter=jnp.asarray, default=(0.5, 0.4))
    b: jax.Array = eqx.field(converter=jnp.asarray, default=(0.3, 0.2))
    g: float = 9.81

    def mass_matrix(self, q):
        (m1, m2), (l1, l2) = self.m, self.l
        c2 = jnp.cos(q[1])
        d11 = (m1 + m2) * l1**2 + m2 * l2**2 + 2 * m2 * l1 * l2 * c2
        d12 = m2 * l2**2 + m2 * l1 * l2 * c2
        return jnp.array([[d11, d12], [d12, m2 * l2**2]])

    def bias(self, q, qd):
        (m1, m2), (l1, l2) = self.m, self.l
        h = m2 * l1 * l2 * jnp.sin(q[1])
        coriolis = jnp.array([-h * (2 * qd[0] * qd[1] + qd[1] ** 2), h * qd[0] ** 2])
        c1, c12 = jnp.cos(q[0]), jnp.cos(q[0] + q[1])
        gravity = self.g * jnp.array([(m1 + m2) * l1 * c1 + m2 * l2 * c12, m2 * l2 * c12])
        return coriolis + self.b * qd + gravity

    def input_matrix(self, q):
        return jnp.array([[1.0, 0.5], [0.0, 1.0]], dtype=q.dtype)


def test_two_link_mass_matrix_is_the_kinetic_energy():
    """The test plant itself is right: ½ q̇ᵀDq̇ is the point masses' kinetic energy, and its
    bias is the Euler-Lagrange remainder (checked by autodiff of T and V)."""
    arm = TwoLinkArm()
    (m1, m2), (l1, l2), g = (1.0, 0.6), (0.5, 0.4), 9.81

    def positions(q):
        p1 = l1 * jnp.array([jnp.cos(q[0]), jnp.sin(q[0])])
        return p1, p1 + l2 * jnp.array([jnp.cos(q[0] + q[1]), jnp.sin(q[0] + q[1])])

    def lagrangian(q, qd):
        v1, v2 = jax.jvp(positions, (q,), (qd,))[1]
        p1, p2 = positions(q)
        return 0.5 * (m1 * v1 @ v1 + m2 * v2 @ v2) - g * (m1 * p1[1] + m2 * p2[1])

    q, qd = jnp.array([0.3, -1.1]), jnp.array([0.7, 1.9])
    D = jax.hessian(lagrangian, argnums=1)(q, qd)
    _close(arm.mass_matrix(q), D, rtol=1e-12, atol=1e-12)
    # bias = (∂²L/∂q̇∂q) q̇ - ∂L/∂q + friction
    mixed = jax.jacfwd(jax.grad(lagrangian, argnums=1), argnums=0)(q, qd)
    bias = mixed @ qd - jax.grad(lagrangian, argnums=0)(q, qd) + jnp.array([0.3, 0.2]) * qd
    _close(arm.bias(q, qd), bias, rtol=1e-12, atol=1e-12)


def test_smc_drives_a_user_plant_to_a_step():
    """PD-SMC (tanh) on the two-link arm under gdsmc.simulate: from hanging (-π/2, 0) to a
    step of (0.6, 0.4) rad; e → 0, and at every saved state the surface dynamics of a perfect
    model hold: D Ṡ = -K tanh(S/φ) with q̈ from the plant's own forward dynamics."""
    plant = TwoLinkArm()
    q0 = jnp.array([-math.pi / 2, 0.0])
    amp = np.array([0.6, 0.4])
    ref = gdsmc.Step(q0, q0 + amp)
    lam, K, phi = 6.0, np.array([8.0, 3.0]), 0.1
    ctrl = SlidingModeController(lam=lam, K=K, phi=phi)
    ts = np.linspace(0.0, 2.0, 101)
    traj = gdsmc.simulate(plant, ctrl, ref, 2.0, ts=ts)
    assert bool(traj.ok)
    e = np.asarray(traj.e)
    _close(e[0], -amp, rtol=1e-14, atol=0)
    assert np.all(np.abs(e[-1]) < 1e-3 * amp), e[-1]
    # the identity along the run
    q, qd, F, S = traj.q, traj.qd, traj.F, np.asarray(traj.S)
    B = np.asarray(jax.vmap(plant.input_matrix)(q))
    _close(np.einsum("tij,tj->ti", B, np.asarray(F)), traj.u, rtol=1e-12, atol=1e-12)
    qdd = np.asarray(
        jax.vmap(lambda a, b, c: gdsmc.forward_dynamics(plant, a, b, c))(q, qd, traj.u)
    )
    S_dot = qdd + lam * np.asarray(qd)  # step: q̇_d = q̈_d = 0
    D = np.asarray(jax.vmap(plant.mass_matrix)(q))
    lhs = np.einsum("tij,tj->ti", D, S_dot)
    _close(lhs, -K * np.tanh(S / phi), rtol=0, atol=1e-9 * K.max())
    assert np.abs(S).max() > phi  # it started outside the boundary layer
