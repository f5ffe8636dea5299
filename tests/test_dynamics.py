"""Tests of the arm model (PAPER.md §1) against truth: hand-derived formulas, physical
invariants and independent integration, never recorded outputs of the code.

Every function called repeatedly is wrapped in `eqx.filter_jit` once, at module level, with
the arm passed as an argument, so hypothesis examples reuse one compilation.
"""

import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gdsmc.dynamics import ContinuumArm
from gdsmc.params import ArmParams

SETTINGS = settings(max_examples=25, deadline=None)

# --- compiled once per module ----------------------------------------------------------------


@eqx.filter_jit
def mass_matrix(arm, q):
    return arm.mass_matrix(q)


@eqx.filter_jit
def terms(arm, q, qd):
    """Everything of eq 13 at one state, in one compilation."""
    D = arm.mass_matrix(q)
    _, D_dot = jax.jvp(arm.mass_matrix, (q,), (qd,))
    return dict(
        D=D,
        D_dot=D_dot,
        C=arm.coriolis_matrix(q, qd),
        G=arm.potential_gradient(q),
        R=arm.damping_force(qd),
        bias=arm.bias(q, qd),
        B=arm.input_matrix(q),
        T=arm.kinetic_energy(q, qd),
        P=arm.potential_energy(q),
        E=arm.energy(q, qd),
        # Lagrange's equations by autodiff of the energies (kinematics p_i(q), eq 1-6),
        # independent of the closed forms of D and the bias:
        D_T=jax.hessian(arm.kinetic_energy, argnums=1)(q, qd),
        bias_L=jax.jvp(lambda x: jax.grad(arm.kinetic_energy, 1)(x, qd), (q,), (qd,))[1]
        - jax.grad(arm.kinetic_energy, 0)(q, qd)
        + jax.grad(arm.dissipation)(qd)
        + jax.grad(arm.potential_energy)(q),
        G_P=jax.grad(arm.potential_energy)(q),
    )


@eqx.filter_jit
def input_det(arm, q):
    return jnp.linalg.det(arm.input_matrix(q))


@eqx.filter_jit
def acceleration(arm, q, qd, F):
    return arm.acceleration(q, qd, F)


@eqx.filter_jit
def equilibrium(arm, F):
    q = arm.equilibrium(F)
    return (
        q,
        arm.acceleration(q, jnp.zeros_like(q), F),
        arm.potential_gradient(q),
        arm.input_matrix(q),
    )


@eqx.filter_jit
def batched_acceleration(arm, q, qd, F):
    return jax.vmap(arm.acceleration)(q, qd, F)


def _accel_scalar(arm, q, qd, F):
    weights = jnp.array([1.0, -2.0, 0.5, 0.3, -0.7, 0.01])
    return weights @ arm.acceleration(q, qd, F)


accel_scalar = eqx.filter_jit(_accel_scalar)
accel_scalar_grad = eqx.filter_jit(eqx.filter_grad(_accel_scalar))

OMEGA = 20.0  # rad/s, frequency of the forcing in the power-balance tests


def _power_rhs(t, y, args):
    """The arm's own ODE, plus the supplied power q̇ᵀ(F_coeff F - ∂R/∂q̇) as a 13th state."""
    arm, F0, F1 = args
    q, qd = y[:6], y[6:12]
    F = F0 + F1 * jnp.sin(OMEGA * t)
    qdd = arm.acceleration(q, qd, F)
    power = qd @ (arm.input_matrix(q) @ F) - qd @ arm.damping_force(qd)
    return jnp.concatenate([qd, qdd, power[None]])


@eqx.filter_jit
def integrate(arm, q0, qd0, F0, F1, ts):
    y0 = jnp.concatenate([q0, qd0, jnp.zeros(1)])
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_power_rhs),
        diffrax.Tsit5(),
        t0=ts[0],
        t1=ts[-1],
        dt0=1e-4,
        y0=y0,
        args=(arm, F0, F1),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-12),
        max_steps=200_000,
    )
    ys = sol.ys
    E = jax.vmap(arm.energy)(ys[:, :6], ys[:, 6:12])
    T = jax.vmap(arm.kinetic_energy)(ys[:, :6], ys[:, 6:12])
    return E, T, ys[:, 12]


# --- hand-written model (numpy, independent of gdsmc) ----------------------------------------


def hand_jacobians(q):
    """d p_i / d q for the three masses, each (2, 6) with rows (n1, n3), from eq 1-3."""
    s1, s2, s3, t1, t2, _ = q
    c1, sn1 = math.cos(t1), math.sin(t1)
    c12, sn12 = math.cos(t1 + t2), math.sin(t1 + t2)
    J1 = np.array([[0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0]], dtype=float)
    J2 = np.array([[0, sn1, 0, s2 * c1, 0, 0], [1, c1, 0, -s2 * sn1, 0, 0]])
    J3 = np.array(
        [
            [0, sn1, sn12, s2 * c1 + s3 * c12, s3 * c12, 0],
            [1, c1, c12, -s2 * sn1 - s3 * sn12, -s3 * sn12, 0],
        ]
    )
    return J1, J2, J3


def hand_mass_matrix(p, q, rotation="as_printed"):
    m, I = np.asarray(p.m), np.asarray(p.I)
    D = sum(mi * J.T @ J for mi, J in zip(m, hand_jacobians(q), strict=True))
    if rotation == "as_printed":
        rot = np.diag([I[0] + I[1] + I[2], I[1] + I[2], I[2]])
    else:  # absolute angles: ω = A θ̇ with A lower-triangular ones
        A = np.tril(np.ones((3, 3)))
        rot = A.T @ np.diag(I) @ A
    D = D.copy()
    D[3:, 3:] += rot
    return D


def _ext(p, x):
    l = float(p.l)
    e1 = x[:3] + 0.5 * l * x[3:]
    e2 = x[:3] - 0.5 * l * x[3:]
    return e1, e2


def hand_potential(p, q):
    m, k, s0, g = np.asarray(p.m), np.asarray(p.k), np.asarray(p.s0), float(p.g)
    s1, s2, s3, t1, t2, _ = q
    z = np.array([s1, s1 + s2 * math.cos(t1), s1 + s2 * math.cos(t1) + s3 * math.cos(t1 + t2)])
    e1, e2 = _ext(p, q)
    e1, e2 = e1 - s0, e2 - s0
    return -g * m @ z + 0.5 * (k[:, 0] @ e1**2 + k[:, 1] @ e2**2)


def hand_potential_gradient(p, q):
    m, k, s0, g, l = (np.asarray(p.m), np.asarray(p.k), np.asarray(p.s0), float(p.g), float(p.l))
    s1, s2, s3, t1, t2, _ = q
    e1, e2 = _ext(p, q)
    e1, e2 = e1 - s0, e2 - s0
    sp = k[:, 0] * e1 + k[:, 1] * e2  # spring force on each length
    st_ = 0.5 * l * (k[:, 0] * e1 - k[:, 1] * e2)  # spring torque on each angle
    sn1, sn12 = math.sin(t1), math.sin(t1 + t2)
    return np.array(
        [
            -g * m.sum() + sp[0],
            -g * (m[1] + m[2]) * math.cos(t1) + sp[1],
            -g * m[2] * math.cos(t1 + t2) + sp[2],
            g * ((m[1] + m[2]) * s2 * sn1 + m[2] * s3 * sn12) + st_[0],
            g * m[2] * s3 * sn12 + st_[1],
            st_[2],
        ]
    )


def hand_damping_force(p, qd):
    c, l = np.asarray(p.c), float(p.l)
    e1, e2 = _ext(p, qd)
    return np.concatenate([c[:, 0] * e1 + c[:, 1] * e2, 0.5 * l * (c[:, 0] * e1 - c[:, 1] * e2)])


def hand_input_matrix(p, q):
    h = 0.5 * float(p.l)
    _, s2, _, t1, t2, _ = q
    c1, c2, c12, y = math.cos(t1), math.cos(t2), math.cos(t1 + t2), s2 * math.sin(t2)
    return np.array(
        [
            [1, 1, c1, c1, c12, c12],
            [0, 0, 1, 1, c2, c2],
            [0, 0, 0, 0, 1, 1],
            [h, -h, h, -h, h + y, -h + y],
            [0, 0, h, -h, h, -h],
            [0, 0, 0, 0, h, -h],
        ]
    )


# --- strategies ------------------------------------------------------------------------------


def _vec(shape, lo, hi):
    n = int(np.prod(shape))
    return st.lists(st.floats(lo, hi), min_size=n, max_size=n).map(
        lambda xs: np.reshape(np.array(xs, dtype=np.float64), shape)
    )


@st.composite
def arm_params(draw, symmetric=False):
    k = draw(_vec((3, 2), 10.0, 2000.0))
    if symmetric:
        k = np.repeat(k[:, :1], 2, axis=1)
    return ArmParams(
        m=draw(_vec((3,), 0.05, 5.0)),
        I=draw(_vec((3,), 1e-5, 1e-1)),
        k=k,
        c=draw(_vec((3, 2), 0.0, 20.0)),
        l=np.float64(draw(st.floats(0.01, 0.5))),
        s0=draw(_vec((3,), 0.05, 0.5)),
        g=np.float64(draw(st.floats(0.0, 20.0))),
    )


states = st.tuples(_vec((3,), 0.02, 0.6), _vec((3,), -math.pi, math.pi), _vec((6,), -3.0, 3.0)).map(
    lambda t: (np.concatenate(t[:2]), t[2])
)
rotations = st.sampled_from(["as_printed", "absolute"])


def _close(a, b, rtol=1e-10, atol=1e-12, err_msg=""):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=rtol, atol=atol, err_msg=err_msg)


# --- 1. D(q) symmetric positive definite ------------------------------------------------------


@SETTINGS
@given(p=arm_params(), state=states, rotation=rotations)
def test_mass_matrix_spd(p, state, rotation):
    q, _ = state
    D = np.asarray(mass_matrix(ContinuumArm(p, rotation), jnp.asarray(q)))
    _close(D, D.T, rtol=0, atol=1e-12 * np.abs(D).max())
    eig = np.linalg.eigvalsh(D)
    assert eig.min() > 0, eig
    np.linalg.cholesky(D)


# --- 2. readable entries of PAPER.md §1, and the whole D and G by hand --------------------------


@SETTINGS
@given(p=arm_params(), state=states, rotation=rotations)
def test_entries_against_hand_derivation(p, state, rotation):
    q, qd = state
    arm = ContinuumArm(p, rotation)
    r = terms(arm, jnp.asarray(q), jnp.asarray(qd))
    D, G = np.asarray(r["D"]), np.asarray(r["G"])
    m, I, k, s0 = np.asarray(p.m), np.asarray(p.I), np.asarray(p.k), np.asarray(p.s0)
    l, g = float(p.l), float(p.g)
    s1, t1, t2 = q[0], q[3], q[4]
    # The entries PAPER.md lists as readable.
    _close(D[0, 0], m.sum())
    _close(D[0, 1], (m[1] + m[2]) * math.cos(t1), atol=1e-12)
    _close(D[0, 2], m[2] * math.cos(t1 + t2), atol=1e-12)
    _close(D[5, 5], I[2])
    G1 = (
        -m.sum() * g + k[0, 0] * (s1 + 0.5 * l * t1 - s0[0]) + k[0, 1] * (s1 - 0.5 * l * t1 - s0[0])
    )
    _close(G[0], G1, atol=1e-9)
    # The whole of D, G, ∂R/∂q̇, F_coeff and P from the energies written out by hand.
    _close(D, hand_mass_matrix(p, q, rotation), atol=1e-12)
    _close(G, hand_potential_gradient(p, q), atol=1e-9)
    _close(r["R"], hand_damping_force(p, qd), atol=1e-12)
    _close(r["B"], hand_input_matrix(p, q), atol=1e-14)
    _close(r["P"], hand_potential(p, q), atol=1e-10)
    # Kinetic energy is the quadratic form of D.
    _close(r["T"], 0.5 * qd @ D @ qd)
    _close(r["E"], r["T"] + r["P"])


@SETTINGS
@given(p=arm_params(), state=states, rotation=rotations)
def test_closed_forms_against_autodiff_of_energies(p, state, rotation):
    """The closed-form D, bias and G are Lagrange's equations of T, P and R: D = ∂²T/∂q̇²,
    bias = d/dt(∂T/∂q̇) at q̈ = 0 - ∂T/∂q + ∂R/∂q̇ + ∂P/∂q, G = ∂P/∂q, all by autodiff
    of the kinematics and energies."""
    q, qd = state
    r = terms(ContinuumArm(p, rotation), jnp.asarray(q), jnp.asarray(qd))
    D = np.asarray(r["D"])
    _close(D, r["D_T"], rtol=1e-12, atol=1e-13 * np.abs(D).max())
    bias = np.asarray(r["bias"])
    _close(bias, r["bias_L"], rtol=1e-10, atol=1e-11 * (1 + np.abs(bias).max()))
    G = np.asarray(r["G"])
    _close(G, r["G_P"], rtol=1e-12, atol=1e-12 * (1 + np.abs(G).max()))


def test_rotation_absolute_vs_as_printed():
    p = ArmParams(I=(0.011, 0.013, 0.017))
    q = jnp.array([0.21, 0.19, 0.23, 0.3, -0.4, 0.5])
    qd = jnp.array([0.1, -0.2, 0.3, 1.0, -2.0, 1.5])
    a = terms(ContinuumArm(p, "as_printed"), q, qd)
    b = terms(ContinuumArm(p, "absolute"), q, qd)
    I1, I2, I3 = 0.011, 0.013, 0.017
    s2, s3, t2 = 0.19, 0.23, -0.4
    m2, m3 = float(p.m[1]), float(p.m[2])
    # D[3,3]: translation m2 s2² + m3 |s2 e(θ1) + s3 e(θ1+θ2)|², rotation I1 + I2 + I3 in both.
    D33 = m2 * s2**2 + m3 * (s2**2 + s3**2 + 2 * s2 * s3 * math.cos(t2)) + I1 + I2 + I3
    _close(a["D"][3, 3], D33)
    _close(b["D"][3, 3], D33)
    # D[3,4]: translation m3 (s3² + s2 s3 cosθ2); rotation 0 as printed, I2 + I3 absolute.
    _close(a["D"][3, 4], m3 * (s3**2 + s2 * s3 * math.cos(t2)))
    _close(b["D"][3, 4], m3 * (s3**2 + s2 * s3 * math.cos(t2)) + I2 + I3)
    expected = np.zeros((6, 6))
    expected[3, 4] = expected[4, 3] = I2 + I3
    expected[3, 5] = expected[5, 3] = expected[4, 5] = expected[5, 4] = I3
    _close(np.asarray(b["D"]) - np.asarray(a["D"]), expected, atol=1e-14)
    w1, w2, w3 = 1.0, -2.0, 1.5
    dT = 0.5 * (
        I2 * ((w1 + w2) ** 2 - w1**2 - w2**2) + I3 * ((w1 + w2 + w3) ** 2 - w1**2 - w2**2 - w3**2)
    )
    _close(b["T"] - a["T"], dT)
    _close(b["G"], a["G"])  # rotation touches only T


# --- 3. structure of C and of the bias --------------------------------------------------------


@SETTINGS
@given(p=arm_params(), state=states, rotation=rotations)
def test_skew_symmetry_and_bias(p, state, rotation):
    q, qd = state
    r = terms(ContinuumArm(p, rotation), jnp.asarray(q), jnp.asarray(qd))
    N = np.asarray(r["D_dot"]) - 2 * np.asarray(r["C"])
    scale = np.abs(N).max() + np.abs(np.asarray(r["D"])).max()
    _close(N, -N.T, rtol=0, atol=1e-12 * scale)
    C, R, G = (np.asarray(r[n]) for n in ("C", "R", "G"))
    bias = np.asarray(r["bias"])
    _close(C @ qd + R + G, bias, rtol=1e-10, atol=1e-10 * (1 + np.abs(bias).max()))


@pytest.mark.parametrize("rotation", ["as_printed", "absolute"])
def test_acceleration_satisfies_euler_lagrange_by_finite_differences(rotation):
    """d/dt ∂T/∂q̇ - ∂T/∂q + ∂R/∂q̇ + ∂P/∂q = F_coeff F, every term from the hand-written T, P,
    R (central differences), q̈ from the package."""
    p = ArmParams(I=(0.004, 0.003, 0.002))
    rng = np.random.default_rng(0)
    q = np.concatenate([rng.uniform(0.1, 0.4, 3), rng.uniform(-1, 1, 3)])
    qd = rng.uniform(-2, 2, 6)
    F = rng.uniform(-5, 5, 6)
    arm = ContinuumArm(p, rotation)
    qdd = np.asarray(acceleration(arm, jnp.asarray(q), jnp.asarray(qd), jnp.asarray(F)))

    def T(q, qd):
        return 0.5 * qd @ hand_mass_matrix(p, q, rotation) @ qd

    h = 1e-6
    # d/dt (D(q) q̇) along the motion: ∂(D q̇)/∂q · q̇ + D q̈.
    ddt = (
        hand_mass_matrix(p, q + h * qd, rotation) - hand_mass_matrix(p, q - h * qd, rotation)
    ) @ qd / (2 * h) + hand_mass_matrix(p, q, rotation) @ qdd
    dTdq = np.array([(T(q + h * e, qd) - T(q - h * e, qd)) / (2 * h) for e in np.eye(6)])
    lhs = ddt - dTdq + hand_damping_force(p, qd) + hand_potential_gradient(p, q)
    _close(lhs, hand_input_matrix(p, q) @ F, rtol=1e-6, atol=1e-6)


# --- 4. power balance along integrated trajectories ----------------------------------------


TS = jnp.linspace(0.0, 0.2, 41)


def _start(arm):
    q_eq, *_ = equilibrium(arm, jnp.zeros(6))
    q0 = q_eq + jnp.array([0.01, -0.008, 0.012, 0.2, -0.15, 0.3])
    qd0 = jnp.array([0.1, -0.2, 0.15, 1.0, -1.5, 2.0])
    return q0, qd0


@pytest.mark.parametrize(
    "F0, F1",
    [
        (np.zeros(6), np.zeros(6)),  # unforced, damped
        (np.array([3.0, 1.0, -2.0, 2.5, 1.5, -1.0]), np.array([1.0, -2.0, 0.5, 2.0, -1.0, 1.5])),
    ],
    ids=["unforced", "forced"],
)
def test_power_balance(F0, F1):
    arm = ContinuumArm()
    q0, qd0 = _start(arm)
    E, T, W = (np.asarray(x) for x in integrate(arm, q0, qd0, jnp.asarray(F0), jnp.asarray(F1), TS))
    dE = E - E[0]
    scale = max(np.abs(W).max(), T.max())
    assert np.abs(W).max() > 1e-2 * T.max()  # the check is not vacuous
    _close(dE, W, rtol=0, atol=1e-9 * scale)
    if not F0.any():
        assert np.all(np.diff(E) <= 1e-10 * scale)  # damping only removes energy


def test_energy_conserved_without_damping():
    arm = ContinuumArm(ArmParams(c=np.zeros((3, 2))))
    q0, qd0 = _start(arm)
    E, T, W = (np.asarray(x) for x in integrate(arm, q0, qd0, jnp.zeros(6), jnp.zeros(6), TS))
    np.testing.assert_array_equal(W, 0.0)
    assert np.ptp(T) > 0.1 * T.max()  # energy is really being exchanged
    _close(E, E[0], rtol=0, atol=1e-9 * T.max())


# --- 5. det F_coeff = l³ --------------------------------------------------------------------


@SETTINGS
@given(state=states, l=st.floats(0.005, 2.0))
def test_input_matrix_determinant(state, l):
    q, _ = state
    arm = ContinuumArm(ArmParams(l=np.float64(l)))
    _close(input_det(arm, jnp.asarray(q)), l**3, rtol=1e-8, atol=0)


# --- 6. static equilibrium ------------------------------------------------------------------


@SETTINGS
@given(p=arm_params(symmetric=True))
def test_hanging_equilibrium(p):
    arm = ContinuumArm(p)
    q, qdd, G, _ = (np.asarray(x) for x in equilibrium(arm, jnp.zeros(6)))
    m, k, s0, g = np.asarray(p.m), np.asarray(p.k), np.asarray(p.s0), float(p.g)
    expected = np.array(
        [
            s0[0] + m.sum() * g / (k[0, 0] + k[0, 1]),
            s0[1] + (m[1] + m[2]) * g / (k[1, 0] + k[1, 1]),
            s0[2] + m[2] * g / (k[2, 0] + k[2, 1]),
            0.0,
            0.0,
            0.0,
        ]
    )
    _close(q, expected, rtol=1e-10, atol=1e-12)
    _close(qdd, 0.0, rtol=0, atol=1e-9)
    _close(G, 0.0, rtol=0, atol=1e-9 * k.max())


def test_forced_equilibrium():
    arm = ContinuumArm(ArmParams(k=((800.0, 700.0), (600.0, 650.0), (400.0, 380.0))))
    F = jnp.array([2.0, -1.0, 1.5, 0.5, -0.7, 1.2])
    q, qdd, G, B = (np.asarray(x) for x in equilibrium(arm, F))
    _close(G, B @ np.asarray(F), rtol=1e-10, atol=1e-10)
    _close(qdd, 0.0, rtol=0, atol=1e-8)
    _close(G, hand_potential_gradient(arm.params, q), atol=1e-9)
    _close(B, hand_input_matrix(arm.params, q), atol=1e-14)
    assert np.abs(q[3:]).max() > 1e-3  # the force really bends it


# --- 7. bad input ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("m", (0.5, 0.0, 0.3), r"ArmParams\.m must be > 0, got \[0\.5, 0\.0, 0\.3\]"),
        ("m", (0.5, -0.4, 0.3), r"ArmParams\.m must be > 0, got \[0\.5, -0\.4, 0\.3\]"),
        ("I", (1e-3, -2e-3, 1e-3), r"ArmParams\.I must be > 0, got \[0\.001, -0\.002, 0\.001\]"),
        ("l", -0.1, r"ArmParams\.l must be > 0, got -0\.1"),
        ("s0", (0.2, 0.0, 0.2), r"ArmParams\.s0 must be > 0, got \[0\.2, 0\.0, 0\.2\]"),
        ("k", ((800, 800), (600, -1), (400, 400)), r"ArmParams\.k must be > 0, got .*-1\.0"),
        ("c", ((6, 6), (5, 5), (-0.5, 4)), r"ArmParams\.c must be >= 0, got .*-0\.5"),
        ("m", (0.5, math.nan, 0.3), r"ArmParams\.m must be finite, got \[0\.5, nan, 0\.3\]"),
        ("k", ((800, math.inf), (600, 600), (400, 400)), r"ArmParams\.k must be finite, got .*inf"),
        ("g", math.nan, r"ArmParams\.g must be finite, got nan"),
        ("c", ((6, 6), (5, 5), (4, -math.inf)), r"ArmParams\.c must be finite, got .*-inf"),
        # N is read from m: two masses make a 2-module arm, which the 3-module k refuses
        (
            "m",
            (0.5, 0.4),
            r"ArmParams\.k must have shape \(2, 2\) \(N = 2 modules, from ArmParams\.m with "
            r"shape \(2,\)\), got shape \(3, 2\)",
        ),
        (
            "k",
            np.ones((2, 3)),
            r"ArmParams\.k must have shape \(3, 2\) \(N = 3 .*, got shape \(2, 3\)",
        ),
        ("l", (0.1, 0.1), r"ArmParams\.l must have shape \(\), got shape \(2,\)"),
    ],
)
def test_bad_params(field, value, match):
    kwargs = {field: value}
    if field == "l":
        kwargs["I"] = (1e-3, 1e-3, 1e-3)  # explicit, so only l is wrong
    with pytest.raises(ValueError, match=match):
        ArmParams(**kwargs)


@pytest.mark.parametrize("l", [0.0, math.nan, math.inf])
def test_bad_l_with_default_I_names_l(l):
    with pytest.raises(ValueError, match=r"ArmParams\.l "):
        ArmParams(l=l)


def test_unknown_rotation():
    with pytest.raises(ValueError, match=r"ContinuumArm\.rotation .*'relative'"):
        ContinuumArm(rotation="relative")


def test_traced_values_skip_checks_but_not_shapes():
    @jax.jit
    def total_mass(m):
        return jnp.sum(ArmParams(m=m).m)

    # A negative mass is unknowable at trace time: no error.
    _close(total_mass(jnp.array([-1.0, 0.5, 0.3])), -0.2)
    with pytest.raises(ValueError, match=r"ArmParams\.k must have shape \(2, 2\) \(N = 2 mod"):
        total_mass(jnp.array([0.5, 0.3]))


@pytest.mark.parametrize("rel", [-0.1, 1.0, 1.5])
def test_perturbed_bad_rel(rel):
    with pytest.raises(ValueError, match=rf"rel must be in \[0, 1\), got {rel}"):
        ArmParams().perturbed(jax.random.key(0), rel)


# --- 8. jit / vmap / grad / dtypes ----------------------------------------------------------


def test_vmap_acceleration():
    arm = ContinuumArm()
    rng = np.random.default_rng(1)
    n = 8
    q = np.concatenate([rng.uniform(0.1, 0.4, (n, 3)), rng.uniform(-1, 1, (n, 3))], axis=1)
    qd, F = rng.uniform(-2, 2, (n, 6)), rng.uniform(-5, 5, (n, 6))
    batch = np.asarray(batched_acceleration(arm, jnp.asarray(q), jnp.asarray(qd), jnp.asarray(F)))
    assert batch.shape == (n, 6)
    for i in range(n):
        one = acceleration(arm, jnp.asarray(q[i]), jnp.asarray(qd[i]), jnp.asarray(F[i]))
        _close(batch[i], one, rtol=1e-12, atol=1e-12)


def test_grad_wrt_params_matches_finite_difference():
    arm = ContinuumArm()
    q = jnp.array([0.21, 0.19, 0.23, 0.3, -0.4, 0.5])
    qd = jnp.array([0.1, -0.2, 0.3, 1.0, -2.0, 1.5])
    F = jnp.array([2.0, -1.0, 1.5, 0.5, -0.7, 1.2])
    grad = accel_scalar_grad(arm, q, qd, F)
    leaves = jax.tree_util.tree_leaves(grad)
    assert leaves and all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)
    for field, index in [("m", 0), ("k", (1, 0)), ("c", (2, 1)), ("l", ())]:
        value = getattr(arm.params, field)
        h = 1e-6 * float(value[index])

        def shifted(d, field=field, index=index, value=value):
            return eqx.tree_at(lambda a: getattr(a.params, field), arm, value.at[index].add(d))

        fd = (accel_scalar(shifted(h), q, qd, F) - accel_scalar(shifted(-h), q, qd, F)) / (2 * h)
        got = getattr(grad.params, field)[index]
        assert abs(float(got)) > 1e-3, field  # not trivially zero
        _close(got, fd, rtol=1e-6, atol=0, err_msg=field)


def test_float32_arm():
    f32 = jnp.float32
    p = ArmParams(
        m=jnp.array([0.5, 0.4, 0.3], f32),
        I=jnp.array([4e-4, 3e-4, 2e-4], f32),
        k=jnp.full((3, 2), 600.0, f32),
        c=jnp.full((3, 2), 5.0, f32),
        l=jnp.asarray(0.1, f32),
        s0=jnp.full(3, 0.2, f32),
        g=jnp.asarray(9.81, f32),
    )
    arm = ContinuumArm(p)
    q = jnp.array([0.21, 0.19, 0.23, 0.3, -0.4, 0.5], f32)
    qd = jnp.array([0.1, -0.2, 0.3, 1.0, -2.0, 1.5], f32)
    F = jnp.array([2.0, -1.0, 1.5, 0.5, -0.7, 1.2], f32)
    r = terms(arm, q, qd)
    for name, x in r.items():
        assert x.dtype == f32, name
    qdd = acceleration(arm, q, qd, F)
    assert qdd.dtype == f32
    q_eq, *rest = equilibrium(arm, F)
    assert q_eq.dtype == f32 and all(x.dtype == f32 for x in rest)
    # and agrees with the same arm in float64
    arm64 = ContinuumArm(jax.tree_util.tree_map(lambda x: x.astype(jnp.float64), p))
    ref = acceleration(arm64, q.astype(jnp.float64), qd.astype(jnp.float64), F.astype(jnp.float64))
    _close(qdd, ref, rtol=1e-3, atol=1e-3 * float(jnp.abs(ref).max()))


# --- 9. ArmParams.perturbed -----------------------------------------------------------------


def test_perturbed():
    p = ArmParams()
    rel = 0.3
    a = p.perturbed(jax.random.key(1), rel)
    for name in ("m", "I", "k", "c"):
        ratio = np.asarray(getattr(a, name)) / np.asarray(getattr(p, name))
        assert ratio.shape == getattr(p, name).shape
        assert np.all((ratio >= 1 - rel) & (ratio <= 1 + rel)), (name, ratio)
        assert np.unique(ratio).size == ratio.size  # independent factors, entry by entry
    for name in ("l", "s0", "g"):
        np.testing.assert_array_equal(getattr(a, name), getattr(p, name))
    same = p.perturbed(jax.random.key(1), rel)
    other = p.perturbed(jax.random.key(2), rel)
    for name in ("m", "I", "k", "c"):
        np.testing.assert_array_equal(getattr(same, name), getattr(a, name))
        assert not np.array_equal(getattr(other, name), getattr(a, name))
    zero = p.perturbed(jax.random.key(3), 0.0)
    for name in ("m", "I", "k", "c"):
        np.testing.assert_array_equal(getattr(zero, name), getattr(p, name))


def test_admissible_set_boundaries():
    """Inside: the hanging equilibrium and anything with 0 < s_i < 3 s0_i, |θ_i| < π.
    Each face of the box, crossed on one coordinate, is outside; NaN is left to the
    finiteness check (neither in nor out of the box, so `admissible` stays True)."""
    arm = ContinuumArm(ArmParams(s0=(0.2, 0.25, 0.3)))
    s0 = np.asarray(arm.params.s0)
    q = np.concatenate([s0, np.zeros(3)])
    qd = jnp.zeros(6)
    assert bool(arm.admissible(jnp.asarray(q), qd))
    for i in range(3):
        for value, inside in (
            (1e-6, True),
            (0.0, False),
            (-0.1, False),
            (3 * s0[i] * (1 - 1e-9), True),
            (3 * s0[i], False),
        ):
            assert bool(arm.admissible(jnp.asarray(q).at[i].set(value), qd)) == inside
        for value, inside in ((3.1, True), (-3.1, True), (math.pi, False), (-4.0, False)):
            assert bool(arm.admissible(jnp.asarray(q).at[3 + i].set(value), qd)) == inside
    assert bool(arm.admissible(jnp.asarray(q).at[0].set(jnp.nan), qd))
