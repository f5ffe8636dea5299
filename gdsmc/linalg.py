"""Small dense linear algebra that XLA's CPU backend runs well: a fusable
matrix-vector product and an unrolled SPD solve with a factor-reusing derivative.

A 6-DOF model's matrices are a few dozen numbers. At that size XLA's CPU runtime costs
more than the arithmetic: every dot and LAPACK call is a kernel of its own, with fixed
overhead, that nothing fuses with. Written as unrolled elementwise code, the same
operations fuse into the kernels around them (`benchmarks/README.md` has the
measurements).
"""

from __future__ import annotations

import functools
import operator

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

# Up to this many coordinates the SPD solve is an unrolled Cholesky: on a CPU, for a 6x6
# system, about 2x faster than LAPACK's call overhead, and 5x under vmap (the Jacobian of
# the closed loop is 19 batched tangents); measured when it was written, not re-measured
# by benchmarks/. Above it the unrolled code would grow as n³.
_UNROLL_MAX = 8


def matvec(A: Float[Array, "n m"], x: Float[Array, " m"]) -> Float[Array, " n"]:
    """A x as m column-times-entry products added left to right, not a dot.

    XLA's CPU backend runs a dot of this size as a library call that nothing fuses with
    (and, batched over the 19 tangents of the closed loop's Jacobian, several times
    slower than the arithmetic); this is elementwise code that fuses with what is around
    it. Not `jnp.sum(A * x, -1)` either: a reduction's rounding depends on the batch
    size it is vectorised over, and a sweep's results must not depend on its chunk."""
    columns = [A[..., :, j] * x[..., None, j] for j in range(A.shape[-1])]
    return functools.reduce(operator.add, columns)


def _cholesky(A):
    """The lower Cholesky factor of a small SPD matrix, unrolled, as nested lists."""
    n = A.shape[0]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        L[j][j] = jnp.sqrt(A[j, j] - sum(L[j][k] ** 2 for k in range(j)))
        for i in range(j + 1, n):
            L[i][j] = (A[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    return L


def _cholesky_solve(L, b):
    """x = (L Lᵀ)⁻¹ b by forward and back substitution, unrolled."""
    n = len(L)
    y = []
    for i in range(n):
        y.append((b[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i])
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))) / L[i][i]
    return jnp.stack(x)


@jax.custom_jvp
def _unrolled_spd_solve(A, b):
    return _cholesky_solve(_cholesky(A), b)


@_unrolled_spd_solve.defjvp
def _unrolled_spd_solve_jvp(primals, tangents):
    # d(A⁻¹b) = A⁻¹(ḃ - Ȧ x): the tangents reuse the primal's factor instead of
    # differentiating the factorisation (the closed loop's Jacobian pushes 19 tangents
    # through here every solver step, a forward-mode gradient 12 more).
    A, b = primals
    A_dot, b_dot = tangents
    L = _cholesky(A)
    x = _cholesky_solve(L, b)
    return x, _cholesky_solve(L, b_dot - matvec(A_dot, x))


@jax.custom_jvp
def _lapack_spd_solve(A, b):
    return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(A), b)


@_lapack_spd_solve.defjvp
def _lapack_spd_solve_jvp(primals, tangents):
    # As for the unrolled solve: the tangents reuse the primal's factor. Batched over the
    # tangents (the Jacobian's jvp), the triangular solves take them as columns of one
    # right-hand side, where differentiating the factorisation ran batched LAPACK calls
    # (a 12 x 12 solve's Jacobian 162 -> 38 µs; benchmarks/README.md, n_modules).
    A, b = primals
    A_dot, b_dot = tangents
    factor = jax.scipy.linalg.cho_factor(A)
    x = jax.scipy.linalg.cho_solve(factor, b)
    return x, jax.scipy.linalg.cho_solve(factor, b_dot - matvec(A_dot, x))


def spd_solve(A: Float[Array, "n n"], b: Float[Array, " n"]) -> Float[Array, " n"]:
    """x = A⁻¹ b for symmetric positive definite A (a mass matrix)."""
    if A.shape[0] > _UNROLL_MAX:
        return _lapack_spd_solve(A, b)
    return _unrolled_spd_solve(A, b)
