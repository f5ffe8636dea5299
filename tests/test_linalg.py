"""Tests of `gdsmc.linalg` against numpy's and JAX's dense linear algebra: values, first
derivatives in both modes, and the second derivatives a forward-mode gradient through the
Rosenbrock solver's Jacobian takes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gdsmc.linalg import matvec, spd_solve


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
