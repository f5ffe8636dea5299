"""Small dense linear algebra that XLA's CPU backend runs well: a fusable
matrix-vector product, an unrolled SPD solve with a factor-reusing derivative, and an
inverse that never makes a batched LAPACK call.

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
from jax.custom_batching import custom_vmap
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


def gauss_jordan_inv(A: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """A⁻¹ by Gauss-Jordan elimination with partial pivoting: pure XLA, no LAPACK call.

    A `fori_loop` over the n columns, each an argmax, two row gathers and elementwise
    updates of [A | I] (unrolled, the same code compiled 8-12x longer, 6-11 s, for a
    batched run ~20% faster). Nothing is a reduction whose rounding could depend on a
    batch size. Not differentiable (the pivot choice): `inv` below is what callers use."""
    n = A.shape[-1]
    M = jnp.concatenate([A, jnp.eye(n, dtype=A.dtype)], axis=-1)  # [A | I] -> [I | A⁻¹]
    rows = jnp.arange(n)

    def column(k, M):
        below = jnp.where(rows >= k, jnp.abs(jax.lax.dynamic_index_in_dim(M, k, 1, False)), -1)
        p = jnp.argmax(below)  # the largest pivot in column k, on or below row k
        pivot = jax.lax.dynamic_index_in_dim(M, p, 0, False)
        M = jnp.where((rows == p)[:, None], jax.lax.dynamic_index_in_dim(M, k, 0, False), M)
        r = pivot / jax.lax.dynamic_index_in_dim(pivot, k, 0, False)
        factor = jnp.where(rows == k, 0, jax.lax.dynamic_index_in_dim(M, k, 1, False))
        M = M - factor[:, None] * r[None]
        return jnp.where((rows == k)[:, None], r[None], M)  # row k <- the scaled pivot row

    return jax.lax.fori_loop(0, n, column, M)[:, n:]


@custom_vmap
def inv(A: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """A⁻¹ for a small dense A: LAPACK (`jnp.linalg.inv`) for one matrix, the pure-XLA
    `gauss_jordan_inv` under `vmap`.

    Batched, `jnp.linalg.inv` is jaxlib's batched LU, which splits its batch over XLA's
    CPU thread pool and waits for it from inside a pool thread: two such programs side
    by side can hold every pool thread waiting for work no thread is left to run (two
    128-sample sweep chunks of Rodas5P solves deadlocked so on 2 cores). One matrix's LU
    runs inline, and is 2.5x faster than the elimination loop at 18 x 18; batched, the
    loop is as fast as the batched LU (`benchmarks/README.md`). Callers treat the result
    as a constant to AD (`stop_gradient` on A): its derivative is not defined here."""
    return jnp.linalg.inv(A)


@inv.def_vmap
def _inv_vmap(axis_size, in_batched, A):
    del axis_size
    if not in_batched[0]:
        return inv(A), False
    return jax.vmap(gauss_jordan_inv)(A), True
