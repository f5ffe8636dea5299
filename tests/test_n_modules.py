"""The N-module arm (gdsmc.dynamics for any N) against an independent derivation, its
convergence as N grows, and its bad input.

The reference model below is written from the kinematics module by module (Python loops
over the modules, positions accumulated one segment at a time), with no code shared with
gdsmc's vectorised terms: D, the bias and G come from it by autodiff of T, P and R, the
equations of motion are checked again by finite differences, F_coeff against the lever
arms of each module's force about every joint, and the energy balance along integrated
trajectories. One compilation per N and quantity (module-scoped; the reference model's
rotation is data, so both rotation models share its programs), so the cost is paid once.
"""

import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gdsmc
from gdsmc.dynamics import ContinuumArm
from gdsmc.params import ArmParams

MODULES = (1, 2, 4, 6)
ROTATIONS = ("as_printed", "absolute")


def _close(a, b, **kw):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), **kw)


def random_params(n, seed):
    """An asymmetric N-module arm: every module different, both actuators different."""
    rng = np.random.default_rng(seed)
    return ArmParams(
        m=rng.uniform(0.1, 0.6, n),
        I=rng.uniform(1e-3, 5e-3, n),
        k=rng.uniform(300.0, 900.0, (n, 2)),
        c=rng.uniform(1.0, 6.0, (n, 2)),
        l=0.1,
        s0=rng.uniform(0.1, 0.3, n),
    )


def random_state(n, rng):
    q = np.concatenate([rng.uniform(0.1, 0.4, n), rng.uniform(-1.2, 1.2, n)])
    return q, rng.uniform(-2, 2, 2 * n)


# --- the independent reference model --------------------------------------------------------


class Reference(eqx.Module):
    """T, P, R of PAPER.md §1 for N modules, written from the kinematics term by term.
    `absolute` (a boolean array, so both rotation models share one compiled program): the
    rotational energy ½ I_i (θ̇_1 + ... + θ̇_i)² if true, ½ I_i (θ̇_1² + ... + θ̇_i²) (as
    printed) if false."""

    p: ArmParams
    absolute: jax.Array

    def __init__(self, p, rotation):
        if rotation not in ROTATIONS:
            raise ValueError(f"Reference.rotation must be one of {ROTATIONS}, got {rotation!r}")
        self.p = p
        self.absolute = jnp.asarray(rotation == "absolute")

    @property
    def n(self):
        return self.p.m.shape[0]

    def positions(self, q):
        """p_1 = s_1 n3, p_{i+1} = p_i + s_{i+1} e(θ_1 + ... + θ_i), as (n1, n3) rows."""
        angle, x, z, out = 0.0, 0.0, 0.0, []
        for i in range(self.n):
            x = x + q[i] * jnp.sin(angle)
            z = z + q[i] * jnp.cos(angle)
            out.append(jnp.stack([x, z]))
            angle = angle + q[self.n + i]
        return jnp.stack(out)

    def T(self, q, qd):
        _, v = jax.jvp(self.positions, (q,), (qd,))
        T = 0.0
        for i in range(self.n):
            T = T + 0.5 * self.p.m[i] * (v[i, 0] ** 2 + v[i, 1] ** 2)
            w = qd[self.n : self.n + i + 1]
            spin = jnp.where(self.absolute, jnp.sum(w) ** 2, jnp.sum(w**2))
            T = T + 0.5 * self.p.I[i] * spin
        return T

    def P(self, q):
        p, h, P = self.p, 0.5 * self.p.l, 0.0
        z = self.positions(q)[:, 1]
        for i in range(self.n):
            s, t = q[i], q[self.n + i]
            P = P - p.g * p.m[i] * z[i]
            P = P + 0.5 * p.k[i, 0] * (s + h * t - p.s0[i]) ** 2
            P = P + 0.5 * p.k[i, 1] * (s - h * t - p.s0[i]) ** 2
        return P

    def R(self, qd):
        p, h, R = self.p, 0.5 * self.p.l, 0.0
        for i in range(self.n):
            v, w = qd[i], qd[self.n + i]
            R = R + 0.5 * p.c[i, 0] * (v + h * w) ** 2 + 0.5 * p.c[i, 1] * (v - h * w) ** 2
        return R

    def F_coeff(self, q):
        """Column (j, a): the generalized force of a unit axial force of actuator a of module
        j, by lever arms: on s_i, its component along module i (e_i·e_j, j ≥ i); on θ_i, its
        moment about joint i, the point p_i that θ_i turns everything beyond about, at the
        force's point p_j (lever p_j - p_i), plus the actuator pair's ±l/2 (j ≥ i)."""
        n, h = self.n, 0.5 * self.p.l
        pos = self.positions(q)
        angles = jnp.concatenate([jnp.zeros(1), jnp.cumsum(q[n:])])
        e = [jnp.stack([jnp.sin(a), jnp.cos(a)]) for a in angles[:n]]
        cols = []
        for j in range(n):
            for sign in (1.0, -1.0):
                col = [jnp.where(j >= i, e[i] @ e[j], 0.0) for i in range(n)]
                for i in range(n):
                    r = pos[j] - pos[i]
                    moment = r[1] * e[j][0] - r[0] * e[j][1]  # turning n3 towards n1
                    col.append(jnp.where(j >= i, sign * h + moment, 0.0))
                cols.append(jnp.stack(col))
        return jnp.stack(cols, axis=1)


@eqx.filter_jit
def reference_terms(ref, q, qd):
    """D = ∂²T/∂q̇², bias = d/dt ∂T/∂q̇ (at q̈ = 0) - ∂T/∂q + ∂R/∂q̇ + ∂P/∂q, G = ∂P/∂q."""
    D = jax.hessian(ref.T, argnums=1)(q, qd)
    dTdqd = jax.jvp(lambda x: jax.grad(ref.T, 1)(x, qd), (q,), (qd,))[1]
    G = jax.grad(ref.P)(q)
    bias = dTdqd - jax.grad(ref.T, 0)(q, qd) + jax.grad(ref.R)(qd) + G
    return dict(D=D, bias=bias, G=G, B=ref.F_coeff(q), T=ref.T(q, qd), P=ref.P(q))


@eqx.filter_jit
def package_terms(arm, q, qd, u):
    D = arm.mass_matrix(q)
    _, D_dot = jax.jvp(arm.mass_matrix, (q,), (qd,))
    B = arm.input_matrix(q)
    return dict(
        D=D,
        D_dot=D_dot,
        C=arm.coriolis_matrix(q, qd),
        bias=arm.bias(q, qd),
        G=arm.potential_gradient(q),
        R=arm.damping_force(qd),
        B=B,
        F=arm.actuator_forces(q, u),
        det=jnp.linalg.det(B),
        T=arm.kinetic_energy(q, qd),
        P=arm.potential_energy(q),
        pos=arm.positions(q),
    )


CASES = [(n, rot) for n in MODULES for rot in ROTATIONS]


@pytest.fixture(scope="module", params=CASES, ids=[f"N{n}-{r}" for n, r in CASES])
def case(request):
    """(N, arm, reference model, [(q, q̇, u, package terms, reference terms)]) on 4 states."""
    n, rotation = request.param
    p = random_params(n, seed=n)
    arm, ref = ContinuumArm(p, rotation), Reference(p, rotation)
    rng = np.random.default_rng(100 + n)
    states = []
    for _ in range(4):
        q, qd = random_state(n, rng)
        u = rng.uniform(-5, 5, 2 * n)
        q, qd, u = jnp.asarray(q), jnp.asarray(qd), jnp.asarray(u)
        states.append((q, qd, u, package_terms(arm, q, qd, u), reference_terms(ref, q, qd)))
    return n, arm, ref, states


def test_terms_against_autodiff_of_the_reference_energies(case):
    """D, bias, G, F_coeff, T, P and the positions equal the reference model's."""
    n, _, ref, states = case
    for q, _, _, got, want in states:
        scale = np.abs(np.asarray(want["D"])).max()
        _close(got["D"], want["D"], rtol=1e-12, atol=1e-13 * scale)
        b = np.abs(np.asarray(want["bias"])).max()
        _close(got["bias"], want["bias"], rtol=1e-10, atol=1e-11 * (1 + b))
        _close(got["G"], want["G"], rtol=1e-11, atol=1e-11 * (1 + np.abs(want["G"]).max()))
        _close(got["B"], want["B"], rtol=1e-12, atol=1e-14)
        _close(got["T"], want["T"], rtol=1e-12)
        _close(got["P"], want["P"], rtol=1e-12, atol=1e-12)
        _close(got["pos"], ref.positions(q), rtol=1e-12, atol=1e-14)


def test_skew_symmetry_and_bias_decomposition(case):
    """Ḋ - 2C is skew-symmetric (eq 44) and C q̇ + ∂R/∂q̇ + G is the bias."""
    _, _, _, states = case
    for _, qd, _, got, _ in states:
        N = np.asarray(got["D_dot"]) - 2 * np.asarray(got["C"])
        scale = np.abs(N).max() + np.abs(np.asarray(got["D"])).max()
        _close(N, -N.T, rtol=0, atol=1e-12 * scale)
        bias = np.asarray(got["bias"])
        rebuilt = np.asarray(got["C"]) @ np.asarray(qd) + got["R"] + got["G"]
        _close(rebuilt, bias, rtol=1e-10, atol=1e-10 * (1 + np.abs(bias).max()))


def test_input_matrix_inverse_and_determinant(case):
    """actuator_forces inverts F_coeff (the closed-form O(N²) inverse); det F_coeff =
    ±lᴺ, the sign that of the rows' order (s_1..s_N, θ_1..θ_N): (-1)^(N(N+1)/2), + for 3."""
    n, arm, _, states = case
    l = float(arm.params.l)
    for _, _, u, got, _ in states:
        _close(np.asarray(got["B"]) @ np.asarray(got["F"]), u, rtol=1e-11, atol=1e-11)
        _close(got["det"], (-1) ** (n * (n + 1) // 2) * l**n, rtol=1e-9)


@eqx.filter_jit
def reference_energies(ref, qs, qds, q):
    """T(q_k, q̇_k), P(q_k) and R(q̇_k) of the reference model at a batch of points, and its
    F_coeff(q)."""
    return jax.vmap(ref.T)(qs, qds), jax.vmap(ref.P)(qs), jax.vmap(ref.R)(qds), ref.F_coeff(q)


_acceleration = eqx.filter_jit(lambda arm, q, qd, F: arm.acceleration(q, qd, F))


@pytest.mark.parametrize("n", MODULES)
def test_euler_lagrange_by_finite_differences(n):
    """d/dt ∂T/∂q̇ - ∂T/∂q + ∂R/∂q̇ + ∂P/∂q = F_coeff F, every term central differences of
    the reference T, P, R (∂T/∂q̇ by differences too), q̈ from the package; the points of
    all the differences evaluated in one batch."""
    p = random_params(n, seed=10 + n)
    ref = Reference(p, "absolute")
    arm = ContinuumArm(p, "absolute")
    rng = np.random.default_rng(n)
    q, qd = random_state(n, rng)
    F = rng.uniform(-5, 5, 2 * n)
    qdd = np.asarray(_acceleration(arm, *(jnp.asarray(x) for x in (q, qd, F))))
    h, dt, m = 1e-5, 1e-5, 2 * n
    pm = np.concatenate([h * np.eye(m), -h * np.eye(m)])  # rows +h e_i, then -h e_i
    at = lambda x: np.broadcast_to(x, pm.shape)  # noqa: E731
    # four blocks of 2m points (q, q̇): ∂T/∂q̇ at q ± q̇ dt, q̇ ± q̈ dt (along the motion),
    # then ∂T/∂q and ∂P/∂q at (q, q̇), then ∂R/∂q̇ at q̇
    qs = [at(q + dt * qd), at(q - dt * qd), q + pm, at(q)]
    qds = [qd + dt * qdd + pm, qd - dt * qdd + pm, at(qd), qd + pm]
    batch = (jnp.asarray(np.concatenate(x)) for x in (qs, qds))
    T, P, R, B = (np.asarray(x) for x in reference_energies(ref, *batch, jnp.asarray(q)))
    T, P, R = (x.reshape(4, 2, m) for x in (T, P, R))  # [block, +h or -h, i]

    def central(values):
        return (values[0] - values[1]) / (2 * h)

    ddt = (central(T[0]) - central(T[1])) / (2 * dt)
    lhs = ddt - central(T[2]) + central(R[3]) + central(P[2])
    rhs = B @ F
    _close(lhs, rhs, rtol=1e-5, atol=1e-5 * (1 + np.abs(rhs).max()))


OMEGA = 20.0  # rad/s, the forcing's frequency in the energy balance


def _power_rhs(t, y, args):
    """The arm's ODE plus the power (F_coeff F)ᵀq̇ - 2R as an extra state (2R = q̇ᵀ∂R/∂q̇)."""
    arm, ref, F0, F1 = args
    n2 = F0.shape[0]
    q, qd = y[:n2], y[n2 : 2 * n2]
    F = F0 + F1 * jnp.sin(OMEGA * t)
    power = qd @ (ref.F_coeff(q) @ F) - 2 * ref.R(qd)
    return jnp.concatenate([qd, arm.acceleration(q, qd, F), power[None]])


@eqx.filter_jit
def energy_balance(arm, ref, q0, qd0, F0, F1, ts):
    """(E - E(0), ∫ power) along a trajectory of the package's arm, E = T + P of the
    reference model."""
    n2 = q0.shape[0]
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_power_rhs),
        diffrax.Tsit5(),
        t0=ts[0],
        t1=ts[-1],
        dt0=1e-4,
        y0=jnp.concatenate([q0, qd0, jnp.zeros(1)]),
        args=(arm, ref, F0, F1),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-12),
        max_steps=100_000,
    )
    q, qd = sol.ys[:, :n2], sol.ys[:, n2 : 2 * n2]
    E = jax.vmap(ref.T)(q, qd) + jax.vmap(ref.P)(q)
    return E - E[0], sol.ys[:, -1], jax.vmap(ref.T)(q, qd)


@pytest.mark.parametrize("n", MODULES)
def test_energy_balance(n):
    """d/dt (T + P) = Qᵀq̇ - 2R with Q = F_coeff F, along a forced, damped trajectory."""
    p = random_params(n, seed=20 + n)
    arm, ref = ContinuumArm(p), Reference(p, "as_printed")
    rng = np.random.default_rng(30 + n)
    q0 = jnp.asarray(np.concatenate([np.asarray(p.s0) * 1.1, rng.uniform(-0.3, 0.3, n)]))
    qd0 = jnp.asarray(rng.uniform(-1, 1, 2 * n))
    F0, F1 = (jnp.asarray(rng.uniform(-3, 3, 2 * n)) for _ in range(2))
    ts = jnp.linspace(0.0, 0.1, 21)
    dE, W, T = (np.asarray(x) for x in energy_balance(arm, ref, q0, qd0, F0, F1, ts))
    scale = max(np.abs(W).max(), T.max())
    assert np.abs(W).max() > 1e-2 * T.max()  # the check is not vacuous
    _close(dE, W, rtol=0, atol=1e-8 * scale)


def test_three_modules_are_the_paper_arm():
    """N = 3 is PAPER.md's F_coeff entry by entry (the matrix printed there)."""
    arm = ContinuumArm()
    q = np.array([0.21, 0.19, 0.23, 0.3, -0.4, 0.5])
    B = np.asarray(arm.input_matrix(jnp.asarray(q)))
    s2, t1, t2 = q[1], q[3], q[4]
    h = 0.05
    c1, c2, c12, y = math.cos(t1), math.cos(t2), math.cos(t1 + t2), s2 * math.sin(t2)
    want = np.array(
        [
            [1, 1, c1, c1, c12, c12],
            [0, 0, 1, 1, c2, c2],
            [0, 0, 0, 0, 1, 1],
            [h, -h, h, -h, h + y, -h + y],
            [0, 0, h, -h, h, -h],
            [0, 0, 0, 0, h, -h],
        ]
    )
    _close(B, want, rtol=1e-14, atol=1e-15)


@eqx.filter_jit
def both_forms(arm, q, qd, u):
    """The N = 3 fast path (closed form) and the general N-module code, side by side."""
    closed = (arm.mass_matrix(q), arm.bias(q, qd), arm.input_matrix(q), arm.actuator_forces(q, u))
    general = (
        arm._mass_matrix_n(q),
        arm._bias_n(q, qd),
        arm._input_matrix_n(q),
        arm._actuator_forces_n(q, u),
    )
    return closed, general


@pytest.mark.parametrize("rotation", ROTATIONS)
def test_three_module_closed_form_agrees_with_the_general_code(rotation):
    """N = 3 runs the former closed form (its fast path); the general code gives the same
    D, bias, F_coeff and F_coeff⁻¹ u to 1e-12, over bent and moving states."""
    arm = ContinuumArm(random_params(3, seed=3), rotation)
    assert arm._closed_form
    rng = np.random.default_rng(7)
    for _ in range(5):
        q, qd = random_state(3, rng)
        q[3:] = rng.uniform(-3, 3, 3)  # far from straight
        u = rng.uniform(-5, 5, 6)
        closed, general = both_forms(arm, *(jnp.asarray(x) for x in (q, qd, u)))
        for name, a, b in zip(("D", "bias", "F_coeff", "F"), closed, general, strict=True):
            scale = 1 + np.abs(np.asarray(a)).max()
            _close(b, a, rtol=0, atol=1e-12 * scale, err_msg=name)


# --- convergence: the same body, finer and finer -------------------------------------------

CONVERGENCE = (3, 6, 12, 24)
MOMENT, PULL = 0.3, 2.0  # N m and N at the tip: a bend of ~0.3 rad under gravity


@eqx.filter_jit
def loaded_and_hanging(arm, F):
    """The equilibria under the tip load F and hanging (F = 0), in one batch: the loaded
    one's q, tip position and residual, and (D, ∂G/∂q) at the hanging one."""
    loads = jnp.stack([F, jnp.zeros_like(F)])
    q, hanging = jax.vmap(lambda F: arm.equilibrium(F, iters=30))(loads)
    residual = arm.potential_gradient(q) - arm.input_matrix(q) @ F
    D, K = arm.mass_matrix(hanging), jax.jacfwd(arm.potential_gradient)(hanging)
    return q, arm.positions(q)[-1], residual, D, K


def tip_load(n, l):
    """A moment MOMENT and a pull PULL along the last module, on its two actuators:
    F_1N + F_2N = PULL, (F_1N - F_2N) l/2 = MOMENT. The same load on every discretization."""
    F = np.zeros(2 * n)
    F[-2] = PULL / 2 + MOMENT / l
    F[-1] = PULL / 2 - MOMENT / l
    return jnp.asarray(F)


@pytest.fixture(scope="module")
def convergence():
    tips, freqs = {}, {}
    for n in CONVERGENCE:
        arm = ContinuumArm(ArmParams.uniform(n))
        q, tip, residual, D, K = loaded_and_hanging(arm, tip_load(n, 0.1))
        assert np.abs(np.asarray(residual)).max() < 1e-9, n  # a real equilibrium
        assert bool(arm.admissible(q, jnp.zeros_like(q))), n
        tips[n] = np.asarray(tip)
        D, K = np.asarray(D), np.asarray(K)
        w2 = np.sort(np.linalg.eigvals(np.linalg.solve(D, K)).real)
        assert w2[0] > 0, n  # hanging at rest is stable
        freqs[n] = np.sqrt(w2[:3]) / (2 * np.pi)
    return tips, freqs


def _orders(values):
    """Successive differences |x_2N - x_N| and the observed orders log2(d_k / d_k+1)."""
    ns = sorted(values)
    d = [np.abs(values[b] - values[a]).max() for a, b in zip(ns, ns[1:], strict=False)]
    return np.array(d), np.log2(np.array(d[:-1]) / np.array(d[1:]))


def test_loaded_tip_converges(convergence):
    tips, _ = convergence
    assert tips[24][0] > 0.05  # the load really bends the arm sideways (metres along n1)
    d, orders = _orders(tips)
    assert np.all(np.diff(d) < 0), d  # successive differences shrink
    # first order in 1/N (the masses are lumped at the modules' ends), approached from below
    # (measured: 0.74 from N = 3, 6, 12 and 0.87 from N = 6, 12, 24)
    assert np.all(orders > 0.6) and orders[-1] > 0.8 and orders[-1] < 1.3, orders


def test_natural_frequencies_converge(convergence):
    _, freqs = convergence
    d, orders = _orders(freqs)
    assert np.all(np.diff(d) < 0), d
    assert np.all(orders > 0.6) and orders[-1] > 0.8, orders
    f = freqs[24]
    assert 0.1 < f[0] < 50.0, f  # a physical pendulum-and-bending mode


# --- ArmParams for N: shapes, uniform, bad input ---------------------------------------------


def test_uniform_is_the_same_body():
    """Total mass and rest length, and the series axial and bending stiffness and damping,
    do not depend on N."""
    l = 0.1
    for n in (1, 3, 7):
        p = ArmParams.uniform(n, mass=1.5, length=0.8, stiffness=(150.0, 250.0), damping=2.0)
        assert p.n_modules == n and ContinuumArm(p).n_modules == n
        _close(np.sum(p.m), 1.5, rtol=1e-14)
        _close(np.sum(p.s0), 0.8, rtol=1e-14)
        k = np.asarray(p.k)
        _close(1 / np.sum(1 / k, axis=0), [150.0, 250.0], rtol=1e-12)  # each actuator line
        bending = k.sum(axis=1) * l**2 / 4  # N m/rad per joint
        _close(1 / np.sum(1 / bending), (150.0 + 250.0) * l**2 / 4, rtol=1e-12)
        _close(1 / np.sum(1 / np.asarray(p.c), axis=0), [2.0, 2.0], rtol=1e-12)
        _close(p.I, np.asarray(p.m) * l**2 / 12, rtol=1e-14)
    three = ArmParams.uniform(3)  # the defaults: the default arm's middle module, three times
    _close(three.m, [0.4] * 3, rtol=1e-15)
    _close(three.k, [[600.0, 600.0]] * 3, rtol=1e-14)
    _close(three.c, [[5.0, 5.0]] * 3, rtol=1e-14)


def test_default_step_and_perturbed_for_n():
    arm = ContinuumArm(ArmParams.uniform(5))
    ref = gdsmc.default_step(arm)
    _close(ref.qf - ref.q0, [0.02] * 5 + [0.2] * 5, rtol=1e-12)
    q0 = np.asarray(ref.q0)
    _close(q0[5:], 0.0, atol=1e-12)  # hanging straight
    other = arm.perturbed(jax.random.key(0), 0.2)
    assert other.n_modules == 5 and other.params.k.shape == (5, 2)
    ratio = np.asarray(other.params.k) / np.asarray(arm.params.k)
    assert np.all((ratio >= 0.8) & (ratio <= 1.2)) and np.unique(ratio).size == 10


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (
            dict(m=(0.5, 0.4), k=((1, 1), (1, 1), (1, 1)), c=((1, 1),) * 2, s0=(0.2, 0.2)),
            r"ArmParams\.k must have shape \(2, 2\) \(N = 2 modules, from ArmParams\.m with "
            r"shape \(2,\)\), got shape \(3, 2\)",
        ),
        (
            dict(m=(0.5, 0.4, 0.3, 0.2), k=((1, 1),) * 4, c=((1, 1),) * 4),
            r"ArmParams\.s0 must have shape \(4,\) \(N = 4 modules, .*got shape \(3,\)",
        ),
        (dict(I=(1e-3, 1e-3)), r"ArmParams\.I must have shape \(3,\) .*got shape \(2,\)"),
        (dict(k=np.ones((3, 3))), r"ArmParams\.k must have shape \(3, 2\) .*got shape \(3, 3\)"),
        (dict(m=(), k=np.ones((0, 2))), r"ArmParams\.m must have at least one module.*\(0,\)"),
        (dict(m=np.ones((3, 1))), r"ArmParams\.m must have shape \(N,\), got shape \(3, 1\)"),
        (dict(s0=(0.2, -0.1, 0.2)), r"ArmParams\.s0 must be > 0, got \[0\.2, -0\.1, 0\.2\]"),
        (dict(I=(1e-3, math.inf, 1e-3)), r"ArmParams\.I must be finite, got \[0\.001, inf"),
    ],
)
def test_bad_shapes_and_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ArmParams(**kwargs)


@pytest.mark.parametrize(
    "args, kwargs, match",
    [
        ((0,), {}, r"ArmParams\.uniform: n_modules must be an integer >= 1, got 0"),
        ((2.5,), {}, r"n_modules must be an integer >= 1, got 2\.5"),
        ((True,), {}, r"n_modules must be an integer >= 1, got True"),
        ((3,), dict(mass=-1.0), r"ArmParams\.uniform\.mass must be > 0, got -1\.0"),
        ((3,), dict(length=math.nan), r"ArmParams\.uniform\.length must be finite, got nan"),
        ((3,), dict(stiffness=(200.0, 0.0)), r"ArmParams\.uniform\.stiffness must be > 0"),
        ((3,), dict(damping=-0.1), r"ArmParams\.uniform\.damping must be >= 0, got -0\.1"),
    ],
)
def test_bad_uniform(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        ArmParams.uniform(*args, **kwargs)


def test_state_of_the_wrong_size_is_refused():
    arm = ContinuumArm(ArmParams.uniform(4))
    with pytest.raises(ValueError, match=r"4-module arm has shape \(8,\), got shape \(6,\)"):
        arm.mass_matrix(jnp.zeros(6))
