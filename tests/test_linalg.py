"""Tests of `gdsmc.linalg` against numpy's and JAX's dense linear algebra: values, first
derivatives in both modes, and the second derivatives a forward-mode gradient through the
Rosenbrock solver's Jacobian takes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gdsmc.linalg import gauss_jordan_inv, inv, matvec, spd_solve


def _spd(n, seed):
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((n, n))
    return M @ M.T + n * np.eye(n), rng.standard_normal(n)


def test_matvec_is_a_matrix_vector_product():
    rng = np.random.default_rng(0)
    A, x = rng.standard_normal((5, 7)), rng.standard_normal(7)
    np.testing.assert_allclose(matvec(jnp.asarray(A), jnp.asarray(x)), A @ x, rtol=1e-14)
    # batched by vmap, as in the closed loop's Jacobian: each row is its own product
    Ab, xb = rng.standard_normal((3, 5, 7)), rng.standard_normal((3, 7))
    got = jax.vmap(matvec)(jnp.asarray(Ab), jnp.asarray(xb))
    np.testing.assert_allclose(got, np.einsum("bij,bj->bi", Ab, xb), rtol=1e-13)


def test_matvec_rounding_does_not_depend_on_the_batch():
    """Bit for bit the same products in batches of any size (a sweep's chunks). At 18 x 18
    a reduction, `jnp.sum(A * x, -1)`, fails this for some of these sizes."""
    rng = np.random.default_rng(1)
    A, x = (
        jnp.asarray(rng.standard_normal((16, 18, 18))),
        jnp.asarray(rng.standard_normal((16, 18))),
    )
    f = jax.jit(jax.vmap(matvec))
    full = f(A, x)
    for b in (1, 2, 3, 5, 7):
        np.testing.assert_array_equal(f(A[:b], x[:b]), full[:b], err_msg=f"batch {b}")


@pytest.mark.parametrize("n", [6, 12], ids=["unrolled", "lapack"])
def test_spd_solve_and_its_derivatives(n):
    A, b = _spd(n, n)
    A, b = jnp.asarray(A), jnp.asarray(b)
    np.testing.assert_allclose(spd_solve(A, b), np.linalg.solve(A, b), rtol=1e-12)
    rng = np.random.default_rng(2)
    S = rng.standard_normal((n, n))
    A_dot, b_dot = jnp.asarray(S + S.T), jnp.asarray(rng.standard_normal(n))
    w = jnp.asarray(rng.standard_normal(n))

    def ours(A, b):
        return w @ spd_solve(A, b)

    def reference(A, b):
        return w @ jnp.linalg.solve(A, b)

    # forward mode, reverse mode, and the Hessian along (Ȧ, ḃ) (forward over forward)
    t_ours = jax.jvp(ours, (A, b), (A_dot, b_dot))[1]
    t_ref = jax.jvp(reference, (A, b), (A_dot, b_dot))[1]
    np.testing.assert_allclose(t_ours, t_ref, rtol=1e-12)
    (gA, gb), (gA_ref, gb_ref) = jax.grad(ours, (0, 1))(A, b), jax.grad(reference, (0, 1))(A, b)
    np.testing.assert_allclose(gb, gb_ref, rtol=1e-10)
    # on symmetric directions, the only ones an SPD argument has (LAPACK's path reads one
    # triangle, so its gradient in A is not symmetric itself)
    np.testing.assert_allclose(gA + gA.T, gA_ref + gA_ref.T, rtol=1e-10, atol=1e-14)

    def second(f):
        def along(s):
            return jax.jvp(f, (A + s * A_dot, b + s * b_dot), (A_dot, b_dot))[1]

        return jax.jvp(along, (0.0,), (1.0,))[1]

    np.testing.assert_allclose(second(ours), second(reference), rtol=1e-10)
    # and the first derivative against central differences of the values
    eps = 1e-6
    fd = (ours(A + eps * A_dot, b + eps * b_dot) - ours(A - eps * A_dot, b - eps * b_dot)) / (
        2 * eps
    )
    np.testing.assert_allclose(t_ours, fd, rtol=1e-7)


def _needs_pivoting(n, seed):
    """n x n matrices whose leading entry is 0 (elimination without row swaps divides by
    it), some ill-scaled, and a permutation: what partial pivoting is for."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((5, n, n))
    A[:, 0, 0] = 0.0
    A[1] *= np.logspace(-6, 6, n)[:, None]  # rows 12 orders of magnitude apart
    A[2] = np.eye(n)[rng.permutation(n)]
    A[3, :, 0] *= 1e-12  # a tiny first column: every first pivot is small
    return A


def test_gauss_jordan_inverse_against_numpy():
    A = _needs_pivoting(18, 0)
    got = np.asarray(jax.jit(jax.vmap(gauss_jordan_inv))(jnp.asarray(A)))
    for Ai, Xi in zip(A, got, strict=True):
        # backward stable, as LAPACK's: residual and error within a few ulps times the
        # condition number (up to ~1e12 here)
        cond, ref = np.linalg.cond(Ai), np.linalg.inv(Ai)
        assert np.linalg.norm(Xi @ Ai - np.eye(18)) < 1e-14 * cond
        assert np.linalg.norm(Xi - ref) < 1e-14 * cond * np.linalg.norm(ref)


def test_inv_never_lowers_a_batched_lapack_call():
    """One matrix: LAPACK (inline, and what the unbatched solver used before); under vmap,
    nested vmaps and vmap of a jvp, the Gauss-Jordan loop: no LAPACK custom call at all in
    the lowered program (the batched LU is what deadlocked side-by-side programs)."""
    A = jnp.asarray(_needs_pivoting(6, 1))
    single = jax.jit(inv).lower(A[0]).as_text()
    assert "lapack" in single
    np.testing.assert_allclose(inv(A[0]), np.linalg.inv(A[0]), rtol=1e-12)

    def through_stop_gradient(s, M):  # how rosenbrock calls it: a constant to AD
        return jnp.sum(inv(jax.lax.stop_gradient(M + s * jnp.eye(6))) * s)

    programs = {
        "vmap": (jax.vmap(inv), (A,)),
        "vmap of vmap": (jax.vmap(jax.vmap(inv)), (jnp.stack([A, A[::-1]]),)),
        "vmap of jvp": (
            jax.vmap(lambda s, M: jax.jvp(lambda s: through_stop_gradient(s, M), (s,), (1.0,))),
            (jnp.arange(5.0), A),
        ),
    }
    for name, (fn, args) in programs.items():
        assert "lapack" not in jax.jit(fn).lower(*args).as_text(), name
    np.testing.assert_allclose(programs["vmap"][0](A), np.linalg.inv(A), rtol=1e-10)
    both = programs["vmap of vmap"][0](*programs["vmap of vmap"][1])
    np.testing.assert_allclose(both[1], np.linalg.inv(A[::-1]), rtol=1e-10)
    # the derivative through a stop_gradient is the product rule's other term only
    _, tangent = programs["vmap of jvp"][0](*programs["vmap of jvp"][1])
    ref = [np.linalg.inv(A[i] + i * np.eye(6)).sum() for i in range(5)]
    np.testing.assert_allclose(tangent, ref, rtol=1e-10)


def test_batched_inverse_rounding_does_not_depend_on_the_batch():
    """Bit for bit the same inverses in batches of any size (a sweep's chunks)."""
    A = jnp.asarray(np.eye(18) + 0.3 * np.random.default_rng(3).standard_normal((16, 18, 18)))
    f = jax.jit(jax.vmap(inv))
    full = f(A)
    for b in (2, 3, 7):
        np.testing.assert_array_equal(f(A[:b]), full[:b], err_msg=f"batch {b}")
