"""The three-module continuum arm: Lagrangian dynamics (PAPER.md §1).

The paper prints D, C and G term by term and its OCR garbles them; here they follow from
the kinematics p_i(q) (eq 1-3), the energies T, P and the dissipation R:

    D(q) = ∂²T/∂q̇² = Σ m_i J_iᵀJ_i + I_rot,   C(q, q̇) q̇ = Ḋ q̇ - ∂T/∂q = Σ m_i J_iᵀ J̇_i q̇,
    G(q) = ∂P/∂q,   J_i = ∂p_i/∂q,

so the equations of motion (eq 13) read D q̈ + C q̇ + ∂R/∂q̇ + G = F_coeff(q) F.

D and the bias C q̇ + ∂R/∂q̇ + G are written out in closed form, the way the closed loop
evaluates them thousands of times per solve: as elementwise code they fuse into a few
XLA kernels, where autodiff of the kinematics left small dots (the forward solve and the
gradients were 2-3x slower; `benchmarks/README.md`). The tests derive all three again by
autodiff of T, P and R written from the kinematics, and check them against each other,
against a hand derivation and against Euler-Lagrange by finite differences.
"""

from __future__ import annotations

from typing import Literal, Protocol, runtime_checkable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .linalg import matvec, spd_solve
from .params import ArmParams

ROTATIONS = ("as_printed", "absolute")


@runtime_checkable
class Plant(Protocol):
    """What a controller needs of a model, and `simulate` of a plant: any mechanical system
    D(q) q̈ + bias(q, q̇) = B(q) F with n coordinates (a `ContinuumArm`, or a user's
    pendulum or two-link arm).

    Optionally, a plant may define `admissible(q, q̇) -> bool`, the states where its model
    is physical; `simulate` stops and fails a run that leaves it (`ContinuumArm` does).
    """

    def mass_matrix(self, q: Float[Array, " n"]) -> Float[Array, "n n"]: ...

    def bias(self, q: Float[Array, " n"], qd: Float[Array, " n"]) -> Float[Array, " n"]: ...

    def input_matrix(self, q: Float[Array, " n"]) -> Float[Array, "n m"]: ...


def forward_dynamics(plant: Plant, q, qd, Q) -> Float[Array, " n"]:
    """q̈ solving D(q) q̈ + bias(q, q̇) = Q, for generalized forces Q, on any `Plant`."""
    return spd_solve(plant.mass_matrix(q), Q - plant.bias(q, qd))


class ContinuumArm(eqx.Module):
    """One Octarm-like section: three mass-spring-damper modules in series (PAPER.md §1).

    Coordinates q = (s1, s2, s3, θ1, θ2, θ3): module lengths (m) and bend angles (rad).
    Inputs F = (F11, F21, F12, F22, F13, F23): actuator forces (N), `F_ai` actuator a of
    module i.

    **Arguments:**
    - `params`: an `ArmParams` (default `ArmParams()`).
    - `rotation`: the rotational kinetic energy. `"as_printed"` (default) is eq 4 exactly
      as the paper prints it, ½I1θ̇1² + ½I2(θ̇1² + θ̇2²) + ½I3(θ̇1² + θ̇2² + θ̇3²);
      `"absolute"` uses the rods' absolute angles, ½I1θ̇1² + ½I2(θ̇1 + θ̇2)² +
      ½I3(θ̇1 + θ̇2 + θ̇3)², which is what a rigid-body derivation gives.
    """

    params: ArmParams = eqx.field(default_factory=ArmParams)
    rotation: Literal["as_printed", "absolute"] = eqx.field(static=True, default="as_printed")

    def __check_init__(self):
        if self.rotation not in ROTATIONS:
            raise ValueError(
                f"ContinuumArm.rotation must be one of {ROTATIONS}, got {self.rotation!r}"
            )
        if not isinstance(self.params, ArmParams):
            raise ValueError(f"ContinuumArm.params must be an ArmParams, got {self.params!r}")

    # --- kinematics and energies (eq 1-6) -------------------------------------------------

    def positions(self, q: Float[Array, "6"]) -> Float[Array, "3 2"]:
        """Mass positions p_i as (n1, n3) components, eq 1-3."""
        s1, s2, s3, t1, t2, _ = q
        x2, z2 = s2 * jnp.sin(t1), s1 + s2 * jnp.cos(t1)
        x3, z3 = x2 + s3 * jnp.sin(t1 + t2), z2 + s3 * jnp.cos(t1 + t2)
        return jnp.stack(
            [jnp.stack([jnp.zeros_like(s1), s1]), jnp.stack([x2, z2]), jnp.stack([x3, z3])]
        )

    def kinetic_energy(self, q: Float[Array, "6"], qd: Float[Array, "6"]) -> Float[Array, ""]:
        """T, eq 4, with the rotational part chosen by `rotation`."""
        p = self.params
        _, v = jax.jvp(self.positions, (q,), (qd,))
        translation = 0.5 * jnp.sum(p.m * jnp.sum(v**2, axis=-1))
        w = qd[3:]
        if self.rotation == "as_printed":
            spins = jnp.stack([w[0] ** 2, w[0] ** 2 + w[1] ** 2, jnp.sum(w**2)])
        else:
            spins = jnp.cumsum(w) ** 2
        return translation + 0.5 * jnp.sum(p.I * spins)

    def _actuator_extensions(self, x: Float[Array, "6"]) -> Float[Array, "3 2"]:
        """Per module, x_s ± (l/2) x_θ: actuator 1 at +l/2, actuator 2 at -l/2."""
        half = 0.5 * self.params.l * x[3:]
        return jnp.stack([x[:3] + half, x[:3] - half], axis=-1)

    def potential_energy(self, q: Float[Array, "6"]) -> Float[Array, ""]:
        """P, eq 5: gravity along n3 (the arm hangs) plus the six springs."""
        p = self.params
        height = self.positions(q)[:, 1]
        stretch = self._actuator_extensions(q) - p.s0[:, None]
        return -p.g * jnp.sum(p.m * height) + 0.5 * jnp.sum(p.k * stretch**2)

    def dissipation(self, qd: Float[Array, "6"]) -> Float[Array, ""]:
        """Rayleigh dissipation R, eq 6."""
        return 0.5 * jnp.sum(self.params.c * self._actuator_extensions(qd) ** 2)

    def energy(self, q: Float[Array, "6"], qd: Float[Array, "6"]) -> Float[Array, ""]:
        """Total mechanical energy T + P, exactly as PAPER.md writes them (no constants)."""
        return self.kinetic_energy(q, qd) + self.potential_energy(q)

    def admissible(self, q: Float[Array, "6"], qd: Float[Array, "6"]) -> Array:
        """Where the model is a physical arm: every module length in (0, 3 s0) and every
        bend angle in (-π, π) (a module cannot pass through zero length, stretch to
        three times its rest length on its springs, or fold back on itself). `simulate`
        stops and fails a run that leaves it: a diverging run gets there long before
        |q| or |q̇| reaches the generic `divergence` bound. NaN is not judged here (it
        compares False both ways): `simulate` reports it as a non-finite state."""
        s, theta = q[:3], q[3:]
        outside = (s <= 0) | (s >= 3 * self.params.s0) | (jnp.abs(theta) >= jnp.pi)
        return ~jnp.any(outside)

    def perturbed(self, key, rel: float) -> ContinuumArm:
        """The same arm with m, I, k and c each scaled by independent U[1 - rel, 1 + rel]
        factors (`ArmParams.perturbed`): what `gdsmc.Conditions` draws for `uncertainty`."""
        return ContinuumArm(self.params.perturbed(key, rel), self.rotation)

    # --- the terms of the equations of motion (eq 13) -------------------------------------

    def _rotational_inertia(self, dtype) -> Float[Array, "3 3"]:
        """The constant matrix of the rotational part of T in θ̇ (eq 4)."""
        I = self.params.I
        if self.rotation == "as_printed":  # ½ Σ_i I_i Σ_{j≤i} θ̇_j²
            return jnp.diag(jnp.stack([I[0] + I[1] + I[2], I[1] + I[2], I[2]])).astype(dtype)
        # ½ Σ_i I_i (Σ_{j≤i} θ̇_j)²: entry (a, b) collects I_i for i ≥ max(a, b)
        tail = jnp.cumsum(I[::-1])[::-1]
        idx = jnp.arange(3)
        return tail[jnp.maximum(idx[:, None], idx[None, :])].astype(dtype)

    def _trig(self, q: Float[Array, "6"]):
        """(sin θ1, cos θ1, sin θ2, cos θ2, sin(θ1+θ2), cos(θ1+θ2)): all the model's
        transcendentals, from four library calls (the angle sums by their formulas).

        The `dot` with the identity is there for XLA's CPU backend: it fuses a sine into
        every kernel that reads it (35 libm calls per closed-loop evaluation, where 6
        differ: half of a sweep's run time), and it splits kernels with transcendentals
        across threads, which on a small machine costs more than it saves. A dot is a
        library call that nothing fuses with, so the four values are computed once and
        read. Measured (benchmarks/README.md): the forward solve 2x faster unpinned, a
        sweep 30%."""
        t1, t2 = q[3], q[4]
        raw = jnp.stack([jnp.sin(t1), jnp.cos(t1), jnp.sin(t2), jnp.cos(t2)])
        S1, C1, S2, C2 = jnp.dot(raw, jnp.eye(4, dtype=raw.dtype))
        return S1, C1, S2, C2, S1 * C2 + C1 * S2, C1 * C2 - S1 * S2

    def mass_matrix(self, q: Float[Array, "6"]) -> Float[Array, "6 6"]:
        """D(q) = ∂²T/∂q̇² = Σ_i m_i J_iᵀ J_i + the rotational block (eq 4), J_i = ∂p_i/∂q.

        In closed form, entry by entry: with e(φ) = (sin φ, cos φ), its derivative e'(φ)
        and p_3 = s1 n3 + s2 e(θ1) + s3 e(θ1 + θ2), the columns of J_i are unit vectors
        and lengths times their perpendiculars, so every entry is masses times lengths
        times the cosine of an angle between two columns (M2 = m2 + m3, M3 = m3).
        Elementwise code fuses where autodiff of the kinematics leaves small dots (tests:
        against ∂²T/∂q̇² written out by hand and by autodiff).
        """
        p = self.params
        s2, s3 = q[1], q[2]
        m1, m2, m3 = p.m[0], p.m[1], p.m[2]
        M1, M2, M3 = m1 + m2 + m3, m2 + m3, m3
        S1, C1, S2, C2, Sb, Cb = self._trig(q)
        R = self._rotational_inertia(s2.dtype)
        zero = jnp.zeros_like(s2)
        d03 = -(M2 * s2 * S1 + M3 * s3 * Sb)
        d04, d13, d23 = -M3 * s3 * Sb, -M3 * s3 * S2, M3 * s2 * S2
        d33 = M2 * s2**2 + M3 * (s3**2 + 2 * s2 * s3 * C2) + R[0, 0]
        d34 = M3 * (s3**2 + s2 * s3 * C2) + R[0, 1]
        d44 = M3 * s3**2 + R[1, 1]
        rows = [
            [M1 + zero, M2 * C1, M3 * Cb, d03, d04, zero],
            [M2 * C1, M2 + zero, M3 * C2, d13, d13, zero],
            [M3 * Cb, M3 * C2, M3 + zero, d23, zero, zero],
            [d03, d13, d23, d33, d34, R[0, 2] + zero],
            [d04, d13, zero, d34, d44, R[1, 2] + zero],
            [zero, zero, zero, R[2, 0] + zero, R[2, 1] + zero, R[2, 2] + zero],
        ]
        return jnp.stack([jnp.stack(r) for r in rows])

    def coriolis_matrix(self, q: Float[Array, "6"], qd: Float[Array, "6"]) -> Float[Array, "6 6"]:
        """C(q, q̇) in Christoffel form, C_kj = Σ_i Γ_kji q̇_i, so that Ḋ - 2C is
        skew-symmetric (eq 44)."""
        dD = jax.jacfwd(self.mass_matrix)(q)  # dD[k, j, i] = ∂D_kj/∂q_i
        return 0.5 * (
            jnp.einsum("kji,i->kj", dD, qd)
            + jnp.einsum("kij,i->kj", dD, qd)
            - jnp.einsum("ijk,i->kj", dD, qd)
        )

    def _actuator_generalized(self, f: Float[Array, "3 2"]) -> Float[Array, "6"]:
        """The generalized forces of actuator forces f (3 modules, 2 actuators) acting
        along the extensions of `_actuator_extensions` (its transpose)."""
        h = 0.5 * self.params.l
        return jnp.concatenate([f[:, 0] + f[:, 1], h * (f[:, 0] - f[:, 1])])

    def potential_gradient(self, q: Float[Array, "6"]) -> Float[Array, "6"]:
        """G(q) = ∂P/∂q: gravity and springs (the q̇ = 0 part of `bias`)."""
        return self.bias(q, jnp.zeros_like(q))

    def damping_force(self, qd: Float[Array, "6"]) -> Float[Array, "6"]:
        """∂R/∂q̇."""
        return self._actuator_generalized(self.params.c * self._actuator_extensions(qd))

    def bias(self, q: Float[Array, "6"], qd: Float[Array, "6"]) -> Float[Array, "6"]:
        """C(q, q̇) q̇ + ∂R/∂q̇ + ∂P/∂q: all of eq 13 but D q̈ and the input, in closed form.

        For T = ½ Σ m_i |J_i q̇|² + ½ θ̇ᵀ I_rot θ̇ (I_rot constant), Lagrange's velocity
        products reduce to C q̇ = Σ_i m_i J_iᵀ a_i with a_i = J̇_i q̇, the mass's
        acceleration at q̈ = 0: a_2 = 2 ṡ2 θ̇1 e'(θ1) - s2 θ̇1² e(θ1) and a_3 = a_2 + b_3,
        b_3 = 2 ṡ3 ω e'(θ1 + θ2) - s3 ω² e(θ1 + θ2), ω = θ̇1 + θ̇2 (e and e' as in
        `mass_matrix`); below, their projections on the columns of J_i. The tests check
        the whole against Ḋ q̇ - ∂T/∂q from the Christoffel symbols of autodiff's ∂D/∂q,
        against Lagrange's equations by autodiff of T, P and R, and against
        Euler-Lagrange by finite differences.
        """
        p = self.params
        s2, s3 = q[1], q[2]
        _, v2, v3, w1, w2, _ = qd
        M2, M3 = p.m[1] + p.m[2], p.m[2]
        S1, C1, S2, C2, Sb, Cb = self._trig(q)
        wb = w1 + w2
        # a_2, b_3 on the directions they meet: n3, e(θ1), e'(θ1), e(θ1+θ2), e'(θ1+θ2)
        a2_z = -2 * v2 * w1 * S1 - s2 * w1**2 * C1
        b3_z = -2 * v3 * wb * Sb - s3 * wb**2 * Cb
        a2_ea, a2_na = -s2 * w1**2, 2 * v2 * w1
        b3_ea = -2 * v3 * wb * S2 - s3 * wb**2 * C2
        b3_na = 2 * v3 * wb * C2 - s3 * wb**2 * S2
        a3_eb = 2 * v2 * w1 * S2 - s2 * w1**2 * C2 - s3 * wb**2
        a3_nb = 2 * v2 * w1 * C2 + s2 * w1**2 * S2 + 2 * v3 * wb
        zero = jnp.zeros_like(s2)
        coriolis = jnp.stack(
            [
                M2 * a2_z + M3 * b3_z,
                M2 * a2_ea + M3 * b3_ea,
                M3 * a3_eb,
                s2 * (M2 * a2_na + M3 * b3_na) + s3 * M3 * a3_nb,
                s3 * M3 * a3_nb,
                zero,
            ]
        )
        gravity = p.g * jnp.stack(
            [
                -(p.m[0] + M2) + zero,
                -M2 * C1,
                -M3 * Cb,
                M2 * s2 * S1 + M3 * s3 * Sb,
                M3 * s3 * Sb,
                zero,
            ]
        )
        springs = p.k * (self._actuator_extensions(q) - p.s0[:, None])
        dampers = p.c * self._actuator_extensions(qd)
        return coriolis + gravity + self._actuator_generalized(springs + dampers)

    def input_matrix(self, q: Float[Array, "6"]) -> Float[Array, "6 6"]:
        """F_coeff(q), eq 7-12 and 14: generalized forces Q = F_coeff(q) F."""
        h = 0.5 * self.params.l
        s2 = q[1]
        _, c1, S2, c2, _, c12 = self._trig(q)
        y = s2 * S2
        one, zero = jnp.ones_like(c1), jnp.zeros_like(c1)
        hh = h * one
        rows = [
            [one, one, c1, c1, c12, c12],
            [zero, zero, one, one, c2, c2],
            [zero, zero, zero, zero, one, one],
            [hh, -hh, hh, -hh, h + y, -h + y],
            [zero, zero, hh, -hh, hh, -hh],
            [zero, zero, zero, zero, hh, -hh],
        ]
        return jnp.stack([jnp.stack(r) for r in rows])

    def actuator_forces(self, q: Float[Array, "6"], u: Float[Array, "6"]) -> Float[Array, "6"]:
        """F with F_coeff(q) F = u, in closed form: F_coeff is block-triangular in the
        per-module sums F_1i + F_2i and differences F_1i - F_2i (det = l³ ≠ 0)."""
        h = 0.5 * self.params.l
        s2 = q[1]
        _, C1, S2, C2, _, Cb = self._trig(q)
        y = s2 * S2
        sum3, diff3 = u[2], u[5] / h
        sum2, diff2 = u[1] - C2 * sum3, u[4] / h - diff3
        sum1 = u[0] - C1 * sum2 - Cb * sum3
        diff1 = (u[3] - y * sum3) / h - diff2 - diff3
        sums, diffs = jnp.stack([sum1, sum2, sum3]), jnp.stack([diff1, diff2, diff3])
        return jnp.stack([sums + diffs, sums - diffs], axis=-1).reshape(6) / 2

    def acceleration(self, q: Float[Array, "6"], qd: Float[Array, "6"], F: Float[Array, "6"]):
        """q̈ from D q̈ + bias = F_coeff F (eq 13)."""
        return forward_dynamics(self, q, qd, matvec(self.input_matrix(q), F))

    def equilibrium(self, F: Float[Array, "6"] | None = None, iters: int = 20):
        """The static equilibrium q* with G(q*) = F_coeff(q*) F (default F = 0: the arm
        hanging under gravity), by Newton's method from (s0, 0)."""
        p = self.params
        F = jnp.zeros(6, p.m.dtype) if F is None else F

        def residual(q):
            return self.potential_gradient(q) - self.input_matrix(q) @ F

        def newton(_, q):
            return q - jnp.linalg.solve(jax.jacfwd(residual)(q), residual(q))

        q0 = jnp.concatenate([p.s0, jnp.zeros_like(p.s0)])
        return jax.lax.fori_loop(0, iters, newton, q0)


def solve_input(plant: Plant, q, u) -> Float[Array, " m"]:
    """Actuator inputs F with B(q) F = u. A `ContinuumArm` inverts its F_coeff in closed
    form; any other plant (square, invertible B) by an LU solve."""
    if isinstance(plant, ContinuumArm):
        return plant.actuator_forces(q, u)
    return jnp.linalg.solve(plant.input_matrix(q), u)
