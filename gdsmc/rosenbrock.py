"""Linearly-implicit Rosenbrock solvers (Rodas4, Rodas5P) for diffrax.

The closed loop without noise is stiff (an eigenvalue near -20000/s at the target) and
smooth. diffrax's implicit Runge-Kutta solvers (`Kvaerno3/5`) spend most of a step in
their Newton iterations (nested while loops, one linear solve each). A Rosenbrock method
linearises once per step instead: one Jacobian (a batched `jvp` of the vector field, which
also gives f(t0, y0) and ∂f/∂t), one inversion of W = I - h γ J, then `s` stages of one
vector field evaluation and one product with W⁻¹ each, with no loop and no convergence
test.
The `Rodas` methods are L-stable and stiffly accurate and have an embedded error
estimate and their own dense output, so `SaveAt(ts=...)` costs no extra evaluation.

Stages, in Hairer-Wanner's transformed form (Solving ODEs II, §IV.7, eq. 7.4'), with the
state flattened to a vector:

    (I - h γ J) k_i = h γ [f(t0 + c_i h, y0 + Σ_j a_ij k_j) + Σ_j (C_ij / h) k_j + h d_i f_t]
    y1 = y0 + Σ_j m_j k_j,   error = Σ_j e_j k_j

Only for ODEs (`diffrax.ODETerm`): the step's control is taken to be h = t1 - t0.
"""

from __future__ import annotations

from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from diffrax import AbstractLocalInterpolation

try:
    from jax.extend.core import Literal
except ImportError:  # pragma: no cover (older JAX: the same class, public in jax.core)
    from jax.core import Literal

from .linalg import inv, matvec


class RosenbrockTableau(eqx.Module):
    """The coefficients of a stiffly accurate Rosenbrock method in transformed form.

    **Arguments:**

    - `gamma`: the diagonal γ.
    - `a`: (s, s) strictly lower: stage i is evaluated at y0 + Σ_j a_ij k_j.
    - `C`: (s, s) strictly lower: the couplings C_ij / h k_j added to stage i's right side.
    - `c`: (s,) the stage times, t0 + c_i h.
    - `d`: (s,) the coefficients of h f_t (γ_i = Σ_j γ_ij in Hairer-Wanner).
    - `m`: (s,) the solution weights; `e`: (s,) the error weights (y1 minus the embedded
      solution).
    - `H`: (p, s): the dense output's k-combinations (see `RosenbrockInterpolation`).
    """

    gamma: float
    a: np.ndarray
    C: np.ndarray
    c: np.ndarray
    d: np.ndarray
    m: np.ndarray
    e: np.ndarray
    H: np.ndarray


def _lower(rows):
    """A strictly lower (s, s) matrix from its rows below the diagonal."""
    s = len(rows) + 1
    M = np.zeros((s, s))
    for i, row in enumerate(rows, start=1):
        M[i, : len(row)] = row
    return M


def _rodas(gamma, a_rows, C_rows, c_inner, d_inner, H):
    """A Rodas-type tableau: the last two stages are at t1 and each adds the previous
    stage's k (stiffly accurate: y1 is the last stage's argument plus its k, and that k
    is the error estimate)."""
    s = len(C_rows) + 1
    a_last = a_rows[-1]  # the first stage at c = 1
    a_rows = list(a_rows)
    while len(a_rows) < s - 1:  # each later stage: the previous argument + its k
        a_rows.append(list(a_rows[-1]) + [1.0])
    m = np.array(list(a_rows[-1]) + [1.0])
    e = np.zeros(s)
    e[-1] = 1.0
    n_inner = len(a_last)  # the stages before the first one at c = 1
    c = np.concatenate([[0.0], c_inner, np.ones(s - n_inner)])
    d = np.concatenate([d_inner, np.zeros(s - len(d_inner))])
    return RosenbrockTableau(
        gamma, _lower(a_rows), _lower(C_rows), c, d, m, e, np.asarray(H, dtype=float)
    )


# fmt: off
# Hairer-Wanner's RODAS (rodas.f, METH=1), as in OrdinaryDiffEq.jl's Rodas4Tableau.
_RODAS4 = _rodas(
    0.25,
    [
        [1.544000000000000],
        [0.9466785280815826, 0.2557011698983284],
        [3.314825187068521, 2.896124015972201, 0.9986419139977817],
        [1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950],
    ],
    [
        [-5.668800000000000],
        [-2.430093356833875, -0.2063599157091915],
        [-0.1073529058151375, -9.594562251023355, -20.47028614809616],
        [7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160],
        [8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136,
         -6.058818238834054],
    ],
    [0.386, 0.21, 0.63],
    [0.25, -0.1043, 0.1035, -0.03620000000000023],
    [
        [10.12623508344586, -7.487995877610167, -34.80091861555747, -7.992771707568823,
         1.025137723295662, 0.0],
        [-0.6762803392801253, 6.087714651680015, 16.43084320892478, 24.76722511418386,
         -6.594389125716872, 0.0],
    ],
)

# Steinebach's Rodas5P (2023), as in OrdinaryDiffEq.jl's Rodas5PTableau.
_RODAS5P = _rodas(
    0.21193756319429014,
    [
        [3.0],
        [2.849394379747939, 0.45842242204463923],
        [-6.954028509809101, 2.489845061869568, -10.358996098473584],
        [2.8029986275628964, 0.5072464736228206, -0.3988312541770524,
         -0.04721187230404641],
        [-7.502846399306121, 2.561846144803919, -11.627539656261098,
         -0.18268767659942256, 0.030198172008377946],
    ],
    [
        [-14.155112264123755],
        [-17.97296035885952, -2.859693295451294],
        [147.12150275711716, -1.41221402718213, 71.68940251302358],
        [165.43517024871676, -0.4592823456491126, 42.90938336958603, -5.961986721573306],
        [24.854864614690072, -3.0009227002832186, 47.4931110020768, 5.5814197821558125,
         -0.6610691825249471],
        [30.91273214028599, -3.1208243349937974, 77.79954646070892, 34.28646028294783,
         -19.097331116725623, -28.087943162872662],
        [37.80277123390563, -3.2571969029072276, 112.26918849496327, 66.9347231244047,
         -40.06618937091002, -54.66780262877968, -9.48861652309627],
    ],
    [0.6358126895828704, 0.4095798393397535, 0.9769306725060716, 0.4288403609558664],
    [0.21193756319429014, -0.42387512638858027, -0.3384627126235924, 1.8046452872882734,
     2.325825639765069],
    [
        [25.948786856663858, -2.5579724845846235, 10.433815404888879, -2.3679251022685204,
         0.524948541321073, 1.1241088310450404, 0.4272876194431874, -0.17202221070155493],
        [-9.91568850695171, -0.9689944594115154, 3.0438037242978453, -24.495224566215796,
         20.176138334709044, 15.98066361424651, -6.789040303419874, -6.710236069923372],
        [11.419903575922262, 2.8879645146136994, 72.92137995996029, 80.12511834622643,
         -52.072871366152654, -59.78993625266729, -0.15582684282751913, 4.883087185713722],
    ],
)

# fmt: on


class RosenbrockInterpolation(AbstractLocalInterpolation):
    """The Rodas dense output on [t0, t1]: with θ = (t - t0) / (t1 - t0),

        y(θ) = (1 - θ) y0 + θ (y1 + (1 - θ) (K_1 + θ (K_2 + θ K_3 ...))),

    where K_r = Σ_j H_rj k_j (3rd order for Rodas4, 4th for Rodas5P).

    **Arguments:**

    - `t0`, `t1`: the step's ends; `y0`, `y1`: the solution there.
    - `K`: the PyTree of y's structure with a leading axis of length p, the K_r.
    """

    t0: jax.Array
    t1: jax.Array
    y0: object
    y1: object
    K: object

    def evaluate(self, t0, t1=None, left=True):
        del left
        if t1 is not None:
            return jtu.tree_map(jnp.subtract, self.evaluate(t1), self.evaluate(t0))
        same = self.t0 == self.t1  # a zero-length step (diffrax's edge case)
        theta = jnp.where(same, 0.0, t0 - self.t0) / jnp.where(same, 1.0, self.t1 - self.t0)

        def _eval(y0, y1, K):
            poly = K[-1]
            for Kr in K[-2::-1]:  # Horner in θ
                poly = Kr + theta * poly
            return (1 - theta) * y0 + theta * (y1 + (1 - theta) * poly)

        return jtu.tree_map(_eval, self.y0, self.y1, self.K)


def _linear_solve(W):
    """x ↦ W⁻¹ x from one inversion of W, differentiable as a linear solve.

    W⁻¹ is formed once a step and each of the s stage solves is then a fused
    matrix-vector product (`linalg.matvec`): on a CPU, at n = 18, this is half the cost
    of s pairs of LAPACK triangular solves, and W = I - hγJ is well conditioned for the
    steps an error-controlled solver takes (its eigenvalues are 1 - hγλ, Re λ ≤ 0 for a
    stable loop), so forming the inverse loses nothing measurable (the tests check the
    orders and the closed loop against tight Tsit5, in float64 and float32).
    W⁻¹ is a constant to AD: `custom_linear_solve` differentiates through W's
    matvec (the tangent is one more solve). Differentiating the factorisation instead
    (JAX's JVP of `lu_factor`) was ~300x a step (16 ms for 6 tangents of an 18 x 18 W)."""
    Winv = inv(jax.lax.stop_gradient(W))

    def solve(b):
        return jax.lax.custom_linear_solve(
            lambda x: matvec(W, x),
            b,
            solve=lambda _, x: matvec(Winv, x),
            transpose_solve=lambda _, x: matvec(Winv.T, x),
        )

    return solve


# Calls whose inner jaxpr takes the equation's inputs and gives its outputs one for one,
# and whose value is that jaxpr's (a nested jit): the liveness pass looks inside them. Any
# other equation with a sub-jaxpr (loops, conds, custom derivatives: a custom_jvp rule may
# read what its primal does not) counts as reading all of its inputs.
_TRANSPARENT = frozenset({"pjit", "jit", "closed_call", "core_call"})


def _live_inputs(jaxpr, live_out) -> list[bool]:
    """Which of `jaxpr.invars` the outputs flagged in `live_out` depend on: one backward
    pass over the equations (public jaxpr attributes only), through nested jits."""
    live = {v for v, keep in zip(jaxpr.outvars, live_out, strict=True) if keep}
    live.discard(None)
    live = {v for v in live if not isinstance(v, Literal)}
    for eqn in reversed(jaxpr.eqns):
        wanted = [not isinstance(v, Literal) and v in live for v in eqn.outvars]
        if not any(wanted) and not eqn.effects:
            continue
        inner = eqn.params.get("jaxpr")
        inner = getattr(inner, "jaxpr", inner)
        if (
            eqn.primitive.name in _TRANSPARENT
            and inner is not None
            and len(inner.invars) == len(eqn.invars)
            and len(inner.outvars) == len(eqn.outvars)
        ):
            reads = _live_inputs(inner, wanted)
        else:
            reads = [True] * len(eqn.invars)
        live.update(
            v for v, r in zip(eqn.invars, reads, strict=True) if r and not isinstance(v, Literal)
        )
    return [v in live for v in jaxpr.invars]


def _read_components(terms, t0, y0, args) -> np.ndarray:
    """(n,) bool: which components of the flattened state the vector field reads, by a
    liveness pass over its jaxpr at trace time (`_live_inputs`; all of them if that
    fails: slower, never wrong). A state it ignores, such as the integral of the error
    under a PD sliding surface, has a zero column in J: leaving it out of the Jacobian's
    jvp saves its share of every step's linearisation, and of each second derivative that
    forward mode then takes through it (6 of the default loop's 19 tangents: a forward
    solve 6.5 -> 5.4 ms and a gradient 31 -> 28 ms, benchmarks/README.md)."""
    leaves, treedef = jtu.tree_flatten(y0)
    sizes = [np.size(x) for x in leaves]

    def vf(*y):
        return terms.vf(t0, jtu.tree_unflatten(treedef, y), args)

    try:
        jaxpr = jax.make_jaxpr(vf)(*leaves).jaxpr
        read = np.asarray(_live_inputs(jaxpr, [True] * len(jaxpr.outvars)), bool)
        if read.shape != (len(leaves),):
            raise ValueError(f"liveness: {read.shape} inputs for {len(leaves)}")
    except Exception:  # a jaxpr this pass does not know: every component read is right
        read = np.ones(len(leaves), bool)
    return np.repeat(read, sizes)


class AbstractRosenbrock(diffrax.AbstractAdaptiveSolver):
    """A stiffly accurate, L-stable Rosenbrock method with an embedded error estimate and
    its own dense output (subclasses set `tableau` and `order`)."""

    tableau: ClassVar[RosenbrockTableau]
    term_structure: ClassVar = diffrax.ODETerm
    interpolation_cls: ClassVar = RosenbrockInterpolation

    def init(self, terms, t0, t1, y0, args):
        return None

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        # No state carried between steps (f(t0, y0) comes with the Jacobian), so a jump
        # at t0 needs no special care.
        del solver_state, made_jump
        tab = self.tableau
        s = len(tab.c)
        y0_flat, unravel = jax.flatten_util.ravel_pytree(y0)
        dtype = y0_flat.dtype
        n = y0_flat.size
        t0 = jnp.asarray(t0, dtype)
        h = jnp.asarray(t1, dtype) - t0

        def f(t, y_flat):
            return jax.flatten_util.ravel_pytree(terms.vf(t, unravel(y_flat), args))[0]

        # J and f_t together: one vmapped jvp, its tangents the unit vectors of the state
        # components f reads (the other columns of J are zero), then 1 in t; its primal
        # output is f(t0, y0), the first stage's evaluation.
        cols = np.flatnonzero(_read_components(terms, t0, y0, args))
        m = cols.size
        t_dot = jnp.zeros(m + 1, dtype).at[m].set(1)
        y_dot = jnp.zeros((m + 1, n), dtype).at[np.arange(m), cols].set(1)

        def _jvp(tt, yt):
            return jax.jvp(f, (t0, y0_flat), (tt, yt))

        f0, JT = jax.vmap(_jvp, out_axes=(None, 0))(t_dot, y_dot)
        J = JT[:n].T if m == n else jnp.zeros((n, n), dtype).at[:, cols].set(JT[:m].T)
        f_t = JT[m]
        hg = h * tab.gamma
        solve = _linear_solve(jnp.eye(n, dtype=dtype) - hg * J)

        # The stages in a scan, not unrolled: the vector field is then traced and compiled
        # once, not s - 1 times (the strictly lower a and C rows make the zero-filled k
        # rows of later stages drop out).
        a, C = jnp.asarray(tab.a, dtype), jnp.asarray(tab.C, dtype)
        c, d = jnp.asarray(tab.c, dtype), jnp.asarray(tab.d, dtype)

        def combine(w, k):  # Σ_j w_j k_j, fused (see `linalg.matvec`)
            return matvec(k.T, w)

        def stage(k, i):
            fi = f(t0 + c[i] * h, y0_flat + combine(a[i], k))
            ki = solve(hg * (fi + combine(C[i], k) / h + (d[i] * h) * f_t))
            return k.at[i].set(ki), None

        k0 = jnp.zeros((s, n), dtype).at[0].set(solve(hg * (f0 + (d[0] * h) * f_t)))
        k, _ = jax.lax.scan(stage, k0, jnp.arange(1, s))
        y1_flat = y0_flat + combine(jnp.asarray(tab.m, dtype), k)
        err_flat = combine(jnp.asarray(tab.e, dtype), k)
        K = jax.vmap(unravel)(jnp.asarray(tab.H, dtype) @ k)
        y1 = unravel(y1_flat)
        dense_info = dict(y0=y0, y1=y1, K=K)
        return y1, unravel(err_flat), dense_info, None, diffrax.RESULTS.successful


class Rodas4(AbstractRosenbrock):
    """Hairer-Wanner's RODAS: 4th order, 6 stages, L-stable, stiffly accurate, a 3rd-order
    embedded estimate and 3rd-order dense output."""

    tableau: ClassVar[RosenbrockTableau] = _RODAS4

    def order(self, terms):
        return 4


class Rodas5P(AbstractRosenbrock):
    """Steinebach's Rodas5P: 5th order, 8 stages, L-stable, stiffly accurate, a 4th-order
    embedded estimate and 4th-order dense output."""

    tableau: ClassVar[RosenbrockTableau] = _RODAS5P

    def order(self, terms):
        return 5
