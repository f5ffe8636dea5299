"""The N-module continuum arm: Lagrangian dynamics (PAPER.md §1, for any N ≥ 1).

The paper prints D, C and G term by term for three modules and its OCR garbles them; here
they follow, for N modules, from the kinematics p_i(q) (eq 1-3), the energies T, P and the
dissipation R:

    D(q) = ∂²T/∂q̇² = Σ m_i J_iᵀJ_i + I_rot,   C(q, q̇) q̇ = Ḋ q̇ - ∂T/∂q = Σ m_i J_iᵀ J̇_i q̇,
    G(q) = ∂P/∂q,   J_i = ∂p_i/∂q,

so the equations of motion (eq 13) read D q̈ + C q̇ + ∂R/∂q̇ + G = F_coeff(q) F.

The N-module model (the documented generalization of PAPER.md §1): module j points along
e(ψ_j), e(a) = sin a n1 + cos a n3, at the absolute angle ψ_j = θ_1 + ... + θ_{j-1}
(ψ_1 = 0), and p_i = Σ_{j≤i} s_j e(ψ_j). Every velocity product of T is then a tail mass
M_j = Σ_{i≥j} m_i times lengths times e_j·e_k = cos(ψ_j - ψ_k) or e_j·e'_k = sin(ψ_j - ψ_k)
(e' = de/da): D and the bias are N x N arrays of those, mapped from the absolute angles ψ
to the bend angles θ by suffix sums (ψ̇ = A θ̇, A strictly lower-triangular ones). They
are written as whole-array code, the way the closed loop evaluates them thousands of times
per solve: it fuses into a few XLA kernels, where autodiff of the kinematics left small
dots (the forward solve and the gradients were 2-3x slower; `benchmarks/README.md`), and
it grows as N², not as a loop over modules. N = 3 takes the former hand-written closed
form of the three-module terms instead, entry by entry (faster there, and the same to
1e-12; `ContinuumArm._closed_form`). The tests derive all of it again by autodiff
of T, P and R written from the kinematics module by module, and check it against
Euler-Lagrange by finite differences and the balance of energy.
"""

from __future__ import annotations

from typing import Literal, Protocol, runtime_checkable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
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
    And it may define `mass_matrix_and_bias(q, q̇) -> (D, bias)`, both from one pass
    through a model that computes them together (as SoRoMoX's `dynamics_terms` does):
    the controllers and `forward_dynamics` then call it instead of the two methods, so
    the closed loop traces and compiles the model once per evaluation, not twice.
    """

    def mass_matrix(self, q: Float[Array, " n"]) -> Float[Array, "n n"]: ...

    def bias(self, q: Float[Array, " n"], qd: Float[Array, " n"]) -> Float[Array, " n"]: ...

    def input_matrix(self, q: Float[Array, " n"]) -> Float[Array, "n m"]: ...


def mass_matrix_and_bias(plant: Plant, q, qd) -> tuple[Array, Array]:
    """(D(q), bias(q, q̇)) of any `Plant`: its own `mass_matrix_and_bias` where it
    defines one, else `mass_matrix` and `bias`."""
    if hasattr(plant, "mass_matrix_and_bias"):
        return plant.mass_matrix_and_bias(q, qd)
    return plant.mass_matrix(q), plant.bias(q, qd)


def forward_dynamics(plant: Plant, q, qd, Q) -> Float[Array, " n"]:
    """q̈ solving D(q) q̈ + bias(q, q̇) = Q, for generalized forces Q, on any `Plant`."""
    D, bias = mass_matrix_and_bias(plant, q, qd)
    return spd_solve(D, Q - bias)


def _prefix(x: Float[Array, "... N"]) -> Float[Array, "... N"]:
    """Σ_{k<j} x_k along the last axis (exclusive prefix sums): ψ̇ = A θ̇."""
    zero = jnp.zeros_like(x[..., :1])
    return jnp.concatenate([zero, jnp.cumsum(x[..., :-1], axis=-1)], axis=-1)


def _suffix(x: Float[Array, "... N"], axis: int = -1) -> Float[Array, "... N"]:
    """Σ_{k>j} x_k along `axis` (exclusive suffix sums): Aᵀ y, which maps generalized forces
    on the absolute angles ψ to the bend angles θ."""
    x = jnp.moveaxis(x, axis, -1)
    tail = jnp.cumsum(x[..., :0:-1], axis=-1)[..., ::-1]  # Σ_{k≥j+1} for j = 0..N-2
    out = jnp.concatenate([tail, jnp.zeros_like(x[..., :1])], axis=-1)
    return jnp.moveaxis(out, -1, axis)


class _Geometry(eqx.Module):
    """The trigonometry of one configuration, shared by every term: sin ψ_j, cos ψ_j (N,)
    and the pairwise C_jk = e_j·e_k = cos(ψ_j - ψ_k), S_jk = e_j·e'_k = sin(ψ_j - ψ_k)."""

    sin: Array
    cos: Array
    C: Array
    S: Array


class ContinuumArm(eqx.Module):
    """One Octarm-like section: N mass-spring-damper modules in series (PAPER.md §1; the
    paper's three by default).

    Coordinates q = (s_1..s_N, θ_1..θ_N): module lengths (m) and bend angles (rad).
    Inputs F = (F_11, F_21, ..., F_1N, F_2N): actuator forces (N), `F_ai` actuator a of
    module i. N is the params' (`ArmParams.n_modules`).

    **Arguments:**

    - `params`: an `ArmParams` (default `ArmParams()`, three modules).
    - `rotation`: the rotational kinetic energy. `"as_printed"` (default) is eq 4 exactly
      as the paper prints it, ½ Σ_i I_i Σ_{j≤i} θ̇_j²; `"absolute"` uses the rods'
      absolute angles, ½ Σ_i I_i (Σ_{j≤i} θ̇_j)², which is what a rigid-body derivation
      gives.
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

    @property
    def n_modules(self) -> int:
        """N, the number of modules; the arm has 2N coordinates and 2N actuators."""
        return self.params.n_modules

    def _split(self, x: Float[Array, " q"]) -> tuple[Array, Array]:
        """(length part, angle part) of a coordinate vector, N each."""
        n = self.n_modules
        if x.shape != (2 * n,):
            raise ValueError(
                f"ContinuumArm: a state of the {n}-module arm has shape ({2 * n},), "
                f"got shape {x.shape}"
            )
        return x[:n], x[n:]

    # --- kinematics and energies (eq 1-6) -------------------------------------------------

    def positions(self, q: Float[Array, " q"]) -> Float[Array, "N 2"]:
        """Mass positions p_i = Σ_{j≤i} s_j e(ψ_j) as (n1, n3) components (eq 1-3)."""
        s, _ = self._split(q)
        geo = self._geometry(q)
        return jnp.stack([jnp.cumsum(s * geo.sin), jnp.cumsum(s * geo.cos)], axis=-1)

    def kinetic_energy(self, q: Float[Array, " q"], qd: Float[Array, " q"]) -> Float[Array, ""]:
        """T, eq 4, with the rotational part chosen by `rotation`."""
        p = self.params
        _, v = jax.jvp(self.positions, (q,), (qd,))
        translation = 0.5 * jnp.sum(p.m * jnp.sum(v**2, axis=-1))
        _, w = self._split(qd)
        spins = jnp.cumsum(w**2) if self.rotation == "as_printed" else jnp.cumsum(w) ** 2
        return translation + 0.5 * jnp.sum(p.I * spins)

    def _actuator_extensions(self, x: Float[Array, " q"]) -> Float[Array, "N 2"]:
        """Per module, x_s ± (l/2) x_θ: actuator 1 at +l/2, actuator 2 at -l/2."""
        xs, xt = self._split(x)
        half = 0.5 * self.params.l * xt
        return jnp.stack([xs + half, xs - half], axis=-1)

    def potential_energy(self, q: Float[Array, " q"]) -> Float[Array, ""]:
        """P, eq 5: gravity along n3 (the arm hangs) plus the 2N springs."""
        p = self.params
        height = self.positions(q)[:, 1]
        stretch = self._actuator_extensions(q) - p.s0[:, None]
        return -p.g * jnp.sum(p.m * height) + 0.5 * jnp.sum(p.k * stretch**2)

    def dissipation(self, qd: Float[Array, " q"]) -> Float[Array, ""]:
        """Rayleigh dissipation R, eq 6."""
        return 0.5 * jnp.sum(self.params.c * self._actuator_extensions(qd) ** 2)

    def energy(self, q: Float[Array, " q"], qd: Float[Array, " q"]) -> Float[Array, ""]:
        """Total mechanical energy T + P, exactly as PAPER.md writes them (no constants)."""
        return self.kinetic_energy(q, qd) + self.potential_energy(q)

    def admissible(self, q: Float[Array, " q"], qd: Float[Array, " q"]) -> Array:
        """Where the model is a physical arm: every module length in (0, 3 s0) and every
        bend angle in (-π, π) (a module cannot pass through zero length, stretch to
        three times its rest length on its springs, or fold back on itself). `simulate`
        stops and fails a run that leaves it: a diverging run gets there long before
        |q| or |q̇| reaches the generic `divergence` bound. NaN is not judged here (it
        compares False both ways): `simulate` reports it as a non-finite state."""
        s, theta = self._split(q)
        outside = (s <= 0) | (s >= 3 * self.params.s0) | (jnp.abs(theta) >= jnp.pi)
        return ~jnp.any(outside)

    def perturbed(self, key, rel: float) -> ContinuumArm:
        """The same arm with m, I, k and c each scaled by independent U[1 - rel, 1 + rel]
        factors (`ArmParams.perturbed`): what `gdsmc.Conditions` draws for `uncertainty`."""
        return ContinuumArm(self.params.perturbed(key, rel), self.rotation)

    # --- the terms of the equations of motion (eq 13) -------------------------------------

    def _rotational_inertia(self, dtype) -> Float[Array, "N N"]:
        """The constant matrix of the rotational part of T in θ̇ (eq 4)."""
        I = self.params.I
        tail = jnp.cumsum(I[::-1])[::-1]  # Σ_{i≥a} I_i
        if self.rotation == "as_printed":  # ½ Σ_i I_i Σ_{j≤i} θ̇_j²
            return jnp.diag(tail).astype(dtype)
        # ½ Σ_i I_i (Σ_{j≤i} θ̇_j)²: entry (a, b) collects I_i for i ≥ max(a, b)
        return tail[_later(self.n_modules)].astype(dtype)

    def _tail_mass(self) -> Float[Array, " N"]:
        """M_j = Σ_{i≥j} m_i: the mass that module j carries (its own and all below)."""
        m = self.params.m
        return jnp.cumsum(m[::-1])[::-1]

    def _tail_masses(self) -> Float[Array, "N N"]:
        """W_jk = M_max(j,k): the mass that moves with both modules j and k, the weight of
        every velocity product v_j·v_k in T."""
        return self._tail_mass()[_later(self.n_modules)]

    def _geometry(self, q: Float[Array, " q"]) -> _Geometry:
        """All the model's transcendentals: sin and cos of the N - 1 absolute angles
        ψ_2..ψ_N, from 2(N - 1) library calls; every other angle is a difference of these,
        taken by its formula.

        The `dot` with the identity is there for XLA's CPU backend: it fuses a sine into
        every kernel that reads it (for N = 3, 35 libm calls per closed-loop evaluation,
        where 6 differ: half of a sweep's run time), and it splits kernels with
        transcendentals across threads, which on a small machine costs more than it saves.
        A dot is a library call that nothing fuses with, so the values are computed once
        and read. Measured (benchmarks/README.md): the forward solve 2x faster unpinned, a
        sweep 30%."""
        n = self.n_modules
        _, theta = self._split(q)
        zero, one = jnp.zeros_like(theta[:1]), jnp.ones_like(theta[:1])
        if n == 1:
            sin, cos = zero, one
        else:
            psi = jnp.cumsum(theta[:-1])
            raw = jnp.concatenate([jnp.sin(psi), jnp.cos(psi)])
            raw = jnp.dot(raw, jnp.eye(2 * (n - 1), dtype=raw.dtype))
            sin = jnp.concatenate([zero, raw[: n - 1]])
            cos = jnp.concatenate([one, raw[n - 1 :]])
        diag = np.eye(n, dtype=bool)  # exactly 1 and 0, not cos² + sin²
        C = jnp.where(diag, 1.0, cos[:, None] * cos[None, :] + sin[:, None] * sin[None, :])
        S = jnp.where(diag, 0.0, sin[:, None] * cos[None, :] - cos[:, None] * sin[None, :])
        return _Geometry(sin, cos, C.astype(theta.dtype), S.astype(theta.dtype))

    @property
    def _closed_form(self) -> bool:
        """Whether the terms take the 3-module closed form (below) over the general code."""
        return self.n_modules == 3

    def mass_matrix(self, q: Float[Array, " q"]) -> Float[Array, "q q"]:
        """D(q) = ∂²T/∂q̇² (eq 4, 13): `_mass_matrix_n`, or its closed form for N = 3."""
        return self._mass_matrix_3(q) if self._closed_form else self._mass_matrix_n(q)

    def bias(self, q: Float[Array, " q"], qd: Float[Array, " q"]) -> Float[Array, " q"]:
        """C(q, q̇) q̇ + ∂R/∂q̇ + ∂P/∂q (eq 13): `_bias_n`, or its closed form for N = 3."""
        return self._bias_3(q, qd) if self._closed_form else self._bias_n(q, qd)

    def input_matrix(self, q: Float[Array, " q"]) -> Float[Array, "q q"]:
        """F_coeff(q) (eq 7-12, 14): `_input_matrix_n`, or its closed form for N = 3."""
        return self._input_matrix_3(q) if self._closed_form else self._input_matrix_n(q)

    def actuator_forces(self, q: Float[Array, " q"], u: Float[Array, " q"]) -> Float[Array, " q"]:
        """F with F_coeff(q) F = u: `_actuator_forces_n`, or its closed form for N = 3."""
        if self._closed_form:
            return self._actuator_forces_3(q, u)
        return self._actuator_forces_n(q, u)

    def _mass_matrix_n(self, q: Float[Array, " q"]) -> Float[Array, "q q"]:
        """D(q) = ∂²T/∂q̇² = Σ_i m_i J_iᵀ J_i + the rotational block (eq 4), J_i = ∂p_i/∂q.

        With v_j = ṡ_j e_j + s_j ψ̇_j e'_j the velocity module j adds, T's translational
        part is ½ Σ_jk W_jk v_j·v_k (W: `_tail_masses`), so in (ṡ, ψ̇)

            D_ss = W∘C,   D_sψ = W∘S∘(1 sᵀ),   D_ψψ = W∘C∘(s sᵀ),

        and in (ṡ, θ̇), with ψ̇ = A θ̇: D_sθ = D_sψ A, D_θθ = Aᵀ D_ψψ A + I_rot (the products
        with A are suffix sums). Tests: against ∂²T/∂q̇² by autodiff of T written module by
        module, and against the hand-written 3-module D.
        """
        s, _ = self._split(q)
        geo = self._geometry(q)
        W = self._tail_masses().astype(s.dtype)
        D_ss = W * geo.C
        D_sth = _suffix(W * geo.S * s[None, :], axis=1)
        D_psi = W * geo.C * s[:, None] * s[None, :]
        D_thth = _suffix(_suffix(D_psi, axis=0), axis=1) + self._rotational_inertia(s.dtype)
        return jnp.concatenate(
            [jnp.concatenate([D_ss, D_sth], axis=1), jnp.concatenate([D_sth.T, D_thth], axis=1)]
        )

    def coriolis_matrix(self, q: Float[Array, " q"], qd: Float[Array, " q"]) -> Float[Array, "q q"]:
        """C(q, q̇) in Christoffel form, C_kj = Σ_i Γ_kji q̇_i, so that Ḋ - 2C is
        skew-symmetric (eq 44)."""
        dD = jax.jacfwd(self.mass_matrix)(q)  # dD[k, j, i] = ∂D_kj/∂q_i
        return 0.5 * (
            jnp.einsum("kji,i->kj", dD, qd)
            + jnp.einsum("kij,i->kj", dD, qd)
            - jnp.einsum("ijk,i->kj", dD, qd)
        )

    def _actuator_generalized(self, f: Float[Array, "N 2"]) -> Float[Array, " q"]:
        """The generalized forces of actuator forces f (N modules, 2 actuators) acting
        along the extensions of `_actuator_extensions` (its transpose)."""
        h = 0.5 * self.params.l
        return jnp.concatenate([f[:, 0] + f[:, 1], h * (f[:, 0] - f[:, 1])])

    def potential_gradient(self, q: Float[Array, " q"]) -> Float[Array, " q"]:
        """G(q) = ∂P/∂q: gravity and springs (the q̇ = 0 part of `bias`)."""
        return self.bias(q, jnp.zeros_like(q))

    def damping_force(self, qd: Float[Array, " q"]) -> Float[Array, " q"]:
        """∂R/∂q̇."""
        return self._actuator_generalized(self.params.c * self._actuator_extensions(qd))

    def _bias_n(self, q: Float[Array, " q"], qd: Float[Array, " q"]) -> Float[Array, " q"]:
        """C(q, q̇) q̇ + ∂R/∂q̇ + ∂P/∂q: all of eq 13 but D q̈ and the input.

        For T = ½ Σ m_i |J_i q̇|² + ½ θ̇ᵀ I_rot θ̇ (I_rot constant), Lagrange's velocity
        products reduce to C q̇ = Σ_i m_i J_iᵀ a_i with a_i = J̇_i q̇ = Σ_{k≤i} α_k, the
        mass's acceleration at q̈ = 0, α_k = β_k e'_k - γ_k e_k with β = 2 ṡ ψ̇ and
        γ = s ψ̇². Projected on the columns of J_i (e_j and s_j e'_j) and summed over the
        masses: on s, (W∘S) β - (W∘C) γ; on ψ, s ∘ ((W∘C) β + (W∘S) γ). Gravity,
        P_g = -g Σ_j M_j s_j cos ψ_j, adds -g M cos ψ on s and g M s sin ψ on ψ; the ψ
        parts go to θ by Aᵀ (suffix sums). The tests check the whole against Lagrange's
        equations by autodiff of T, P and R, against Ḋ q̇ - ∂T/∂q from the Christoffel
        symbols of autodiff's ∂D/∂q, and against Euler-Lagrange by finite differences.
        """
        p = self.params
        s, _ = self._split(q)
        sd, wd = self._split(qd)
        geo = self._geometry(q)
        W = self._tail_masses().astype(s.dtype)
        WC, WS = W * geo.C, W * geo.S
        psid = _prefix(wd)
        beta, gamma = 2 * sd * psid, s * psid**2
        M = self._tail_mass().astype(s.dtype)
        on_s = matvec(WS, beta) - matvec(WC, gamma) - p.g * M * geo.cos
        on_psi = s * (matvec(WC, beta) + matvec(WS, gamma) + p.g * M * geo.sin)
        springs = p.k * (self._actuator_extensions(q) - p.s0[:, None])
        dampers = p.c * self._actuator_extensions(qd)
        inertial_gravity = jnp.concatenate([on_s, _suffix(on_psi)])
        return inertial_gravity + self._actuator_generalized(springs + dampers)

    def _force_map(self, q: Float[Array, " q"]):
        """(h, U, Λ) of F_coeff in per-module sums σ_j = F_1j + F_2j and differences
        δ_j = F_1j - F_2j: Q_s = U σ, Q_θ = h T δ + Λ σ, T upper-triangular ones, with
        U_ij = cos(ψ_j - ψ_i) and Λ_ij = Σ_{i<m<j} s_m sin(ψ_j - ψ_m) for j ≥ i, 0 below."""
        s, _ = self._split(q)
        geo = self._geometry(q)
        n = self.n_modules
        U = jnp.where(np.triu(np.ones((n, n), bool)), geo.C, 0.0)
        below = np.tril(np.ones((n, n), bool), -1)
        lever = jnp.where(below, geo.S * s[None, :], 0.0)  # [j, m] = s_m sin(ψ_j - ψ_m), m < j
        Lam = _suffix(lever, axis=1).T  # [i, j] = Σ_{m>i} lever[j, m]
        return 0.5 * self.params.l, U.astype(s.dtype), Lam

    def _input_matrix_n(self, q: Float[Array, " q"]) -> Float[Array, "q q"]:
        """F_coeff(q), eq 7-12 and 14 for N modules: generalized forces Q = F_coeff(q) F.

        For module j ≥ i (zero for j < i), both actuators: row s_i, cos(θ_i + ... + θ_{j-1})
        (1 for j = i); row θ_i, ±l/2 (+ actuator 1, - actuator 2) plus the lever arm of
        module j's axial force about joint i, Σ_{m=i+1}^{j-1} s_m sin(θ_m + ... + θ_{j-1}).
        For N = 3 it is PAPER.md's matrix; |det| = lᴺ.
        """
        h, U, Lam = self._force_map(q)
        n = self.n_modules
        T = jnp.asarray(np.triu(np.ones((n, n))), Lam.dtype)
        rows_s = jnp.stack([U, U], axis=-1).reshape(n, 2 * n)
        rows_t = jnp.stack([h * T + Lam, -h * T + Lam], axis=-1).reshape(n, 2 * n)
        return jnp.concatenate([rows_s, rows_t])

    def _actuator_forces_n(
        self, q: Float[Array, " q"], u: Float[Array, " q"]
    ) -> Float[Array, " q"]:
        """F with F_coeff(q) F = u, in closed form, O(N²): F_coeff is block-triangular in
        the per-module sums σ and differences δ (|det| = lᴺ ≠ 0).

        U σ = u_s has the explicit inverse V (Φ_i = Σ_{j≥i} σ_j e_j, the force carried
        through module i, obeys u_i = e_i·Φ_i and Φ_i = u_i e_i + (e'_i·Φ_{i+1}) e'_i):
        V_ii = 1, V_i,i+1 = -cos θ_i and, for k ≥ i + 2,
        V_ik = sin θ_i sin θ_{k-1} Π_{l=i+1}^{k-2} cos θ_l. Then h Σ_{j≥i} δ_j = u_θi - (Λσ)_i
        gives δ by differences."""
        n = self.n_modules
        us, ut = self._split(u)
        h, U, Lam = self._force_map(q)
        sigma = matvec(self._force_sum_inverse(self._geometry(q)), us)
        r = (ut - matvec(Lam, sigma)) / h
        delta = r - jnp.concatenate([r[1:], jnp.zeros_like(r[:1])])
        return jnp.stack([sigma + delta, sigma - delta], axis=-1).reshape(2 * n) / 2

    def _force_sum_inverse(self, geo: _Geometry) -> Float[Array, "N N"]:
        """V = U⁻¹ (see `actuator_forces`), from the bends' cos θ_i = C_i+1,i and
        sin θ_i = S_i+1,i (no new transcendentals): the products of cosines are cumulative
        products along each row, O(N²)."""
        n = self.n_modules
        if n == 1:
            return jnp.ones((1, 1), geo.C.dtype)
        c, sn = jnp.diagonal(geo.C, -1), jnp.diagonal(geo.S, -1)  # cos θ_i, sin θ_i, i < N-1
        i, l = np.arange(n)[:, None], np.arange(n - 1)[None, :]
        # [i, l] = Π_{l'=i+1}^{l} cos θ_l' (1 where the range is empty)
        products = jnp.cumprod(jnp.where(l >= i + 1, c[None, :], 1.0), axis=1)
        ones = jnp.ones((n, 2), c.dtype)
        products = jnp.concatenate([ones, products[:, : n - 2]], axis=1)  # column k: l = k-2
        pad = jnp.zeros_like(c[:1])
        s_row, s_col = jnp.concatenate([sn, pad]), jnp.concatenate([pad, sn])  # θ_i, θ_k-1
        c_row = jnp.concatenate([c, pad])
        k = np.arange(n)[None, :]
        far = jnp.where(k >= i + 2, s_row[:, None] * s_col[None, :] * products, 0.0)
        near = jnp.where(k == i + 1, -c_row[:, None], 0.0)
        return jnp.where(k == i, 1.0, near + far).astype(geo.C.dtype)

    # --- N = 3: the closed form, entry by entry ----------------------------------------------
    # The three-module arm's terms as gdsmc wrote them before the N-module arm, kept as its
    # fast path: the general code's Jacobians cost 2-7x theirs at N = 3 (the forward solve of
    # the step test 1.9x; benchmarks/n_modules.py), and they agree with it to 1e-12
    # (tests/test_n_modules.py).

    def _trig3(self, q: Float[Array, "6"]):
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

    def _mass_matrix_3(self, q: Float[Array, "6"]) -> Float[Array, "6 6"]:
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
        S1, C1, S2, C2, Sb, Cb = self._trig3(q)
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

    def _bias_3(self, q: Float[Array, "6"], qd: Float[Array, "6"]) -> Float[Array, "6"]:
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
        S1, C1, S2, C2, Sb, Cb = self._trig3(q)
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

    def _input_matrix_3(self, q: Float[Array, "6"]) -> Float[Array, "6 6"]:
        """F_coeff(q), eq 7-12 and 14: generalized forces Q = F_coeff(q) F."""
        h = 0.5 * self.params.l
        s2 = q[1]
        _, c1, S2, c2, _, c12 = self._trig3(q)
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

    def _actuator_forces_3(self, q: Float[Array, "6"], u: Float[Array, "6"]) -> Float[Array, "6"]:
        """F with F_coeff(q) F = u, in closed form: F_coeff is block-triangular in the
        per-module sums F_1i + F_2i and differences F_1i - F_2i (det = l³ ≠ 0)."""
        h = 0.5 * self.params.l
        s2 = q[1]
        _, C1, S2, C2, _, Cb = self._trig3(q)
        y = s2 * S2
        sum3, diff3 = u[2], u[5] / h
        sum2, diff2 = u[1] - C2 * sum3, u[4] / h - diff3
        sum1 = u[0] - C1 * sum2 - Cb * sum3
        diff1 = (u[3] - y * sum3) / h - diff2 - diff3
        sums, diffs = jnp.stack([sum1, sum2, sum3]), jnp.stack([diff1, diff2, diff3])
        return jnp.stack([sums + diffs, sums - diffs], axis=-1).reshape(6) / 2

    def acceleration(self, q: Float[Array, " q"], qd: Float[Array, " q"], F: Float[Array, " q"]):
        """q̈ from D q̈ + bias = F_coeff F (eq 13)."""
        return forward_dynamics(self, q, qd, matvec(self.input_matrix(q), F))

    def equilibrium(self, F: Float[Array, " q"] | None = None, iters: int = 20):
        """The static equilibrium q* with G(q*) = F_coeff(q*) F (default F = 0: the arm
        hanging under gravity), by Newton's method from (s0, 0)."""
        p = self.params
        F = jnp.zeros(2 * self.n_modules, p.m.dtype) if F is None else F

        def residual(q):
            return self.potential_gradient(q) - self.input_matrix(q) @ F

        def newton(_, q):
            return q - jnp.linalg.solve(jax.jacfwd(residual)(q), residual(q))

        q0 = jnp.concatenate([p.s0, jnp.zeros_like(p.s0)])
        return jax.lax.fori_loop(0, iters, newton, q0)


def _later(n: int) -> np.ndarray:
    """The constant index max(j, k) of an n x n array."""
    idx = np.arange(n)
    return np.maximum(idx[:, None], idx[None, :])


def solve_input(plant: Plant, q, u) -> Float[Array, " m"]:
    """Actuator inputs F with B(q) F = u. A `ContinuumArm` inverts its F_coeff in closed
    form; any other plant (square, invertible B) by an LU solve."""
    if isinstance(plant, ContinuumArm):
        return plant.actuator_forces(q, u)
    return jnp.linalg.solve(plant.input_matrix(q), u)
