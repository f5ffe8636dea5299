"""RKC: a second-order Runge-Kutta-Chebyshev method (a stabilised explicit solver), for
diffrax at fixed steps (`RKC`) and with error control and the stages chosen per step from
a spectral-radius estimate (`AdaptiveRKC`).

Sommeijer, Shampine and Verwer (1998), "RKC: an explicit solver for parabolic PDEs",
J. Comput. Appl. Math. 88: `stages` right-hand sides a step whose stability interval on the
negative real axis grows like the square of the stages (β ≈ 0.65 s² at the standard
damping), through the Chebyshev three-term recursion

    Y0 = y,  Y1 = y + μ̃1 h f(Y0),
    Yj = (1 - μj - νj) y + μj Y(j-1) + νj Y(j-2) + μ̃j h f(Y(j-1)) + γ̃j h f(Y0),
    y_next = Ys.

It is explicit: each stage evaluates the true right-hand side, with no Jacobian, so a
nonlinearity such as the SMC's tanh boundary layer is not linearised. It is stable for a
step h only while h ρ < β, with ρ the spectral radius of the vector field's Jacobian along
the path: outside that interval it diverges or, bounded by a saturation, gives a wrong
answer without failing. Choose the stages for your loop's ρ (`stages_for`).

`damping` is the ε of w0 = 1 + ε/s². The standard 2/13 keeps the stability polynomial's
modulus near 1 inside the interval, so a stiff mode kicked by a jump (a noise sample)
decays slowly; through the tanh, that slow oscillation biased the SMC loop's mean control
by 5-190% (`benchmarks/README.md`, "What was tried"). Stronger damping (the default, 3)
shortens β a little and removes the bias.
"""

from __future__ import annotations

import functools
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np


@functools.lru_cache(maxsize=64)
def coefficients(stages: int, damping: float):
    """(μ, ν, μ̃, γ̃, c, β) of the recursion (numpy arrays indexed by the stage j = 0..s;
    c the stage times as fractions of the step; β the real stability bound)."""
    s = stages
    w0 = 1.0 + damping / s**2
    T, dT, ddT = np.zeros(s + 1), np.zeros(s + 1), np.zeros(s + 1)
    T[0], T[1], dT[1] = 1.0, w0, 1.0
    for j in range(2, s + 1):
        T[j] = 2 * w0 * T[j - 1] - T[j - 2]
        dT[j] = 2 * T[j - 1] + 2 * w0 * dT[j - 1] - dT[j - 2]
        ddT[j] = 4 * dT[j - 1] + 2 * w0 * ddT[j - 1] - ddT[j - 2]
    w1 = dT[s] / ddT[s]
    b = np.zeros(s + 1)
    b[2:] = ddT[2:] / dT[2:] ** 2
    b[0] = b[1] = b[2]
    a = 1.0 - b * T
    mu, nu, mu_t, gamma_t = (np.zeros(s + 1) for _ in range(4))
    mu_t[1] = b[1] * w1
    for j in range(2, s + 1):
        mu[j] = 2 * b[j] * w0 / b[j - 1]
        nu[j] = -b[j] / b[j - 2]
        mu_t[j] = 2 * b[j] * w1 / b[j - 1]
        gamma_t[j] = -a[j - 1] * mu_t[j]
    c = np.zeros(s + 1)
    c[2:] = w1 * ddT[2:] / dT[2:]
    c[1] = c[2] / dT[2]
    beta = (w0 + 1.0) * ddT[s] / dT[s]
    return mu, nu, mu_t, gamma_t, c, float(beta)


def _stage(m, n, mt, g, y, a, b, k, k0):
    """Y_j from y, Y_(j-1) = a, Y_(j-2) = b, h f(Y_(j-1)) = k and h f(y) = k0."""
    return (1 - m - n) * y + m * a + n * b + mt * k + g * k0


class RKC(diffrax.AbstractSolver):
    """Second-order Runge-Kutta-Chebyshev with `stages` (≥ 2) stages and `damping` ε > 0;
    fixed steps only (`diffrax.ConstantStepSize`, or `gdsmc.FixedStep(dt, method=RKC())`).

    `stability_bound` is β: the step h is stable for every Jacobian eigenvalue λ on the
    negative real axis with h |λ| < β.
    """

    stages: int = eqx.field(static=True, default=6)
    damping: float = eqx.field(static=True, default=3.0)

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.LocalLinearInterpolation

    def __check_init__(self):
        if isinstance(self.stages, bool) or int(self.stages) != self.stages or self.stages < 2:
            raise ValueError(f"RKC.stages must be an integer >= 2, got {self.stages!r}")
        if not (np.isfinite(self.damping) and self.damping > 0):
            raise ValueError(f"RKC.damping must be finite and > 0, got {self.damping!r}")

    @property
    def stability_bound(self) -> float:
        return coefficients(int(self.stages), float(self.damping))[-1]

    @staticmethod
    def stages_for(spectral_radius: float, dt: float, damping: float = 3.0, margin=1.25) -> int:
        """The fewest stages whose stability bound covers `margin` × dt × spectral_radius."""
        if not (spectral_radius > 0 and dt > 0):
            raise ValueError(
                f"RKC.stages_for: spectral_radius and dt must be > 0, got {spectral_radius}, {dt}"
            )
        s = 2
        while coefficients(s, float(damping))[-1] < margin * dt * spectral_radius:
            s += 1
        return s

    def order(self, terms):
        return 2

    def init(self, terms, t0, t1, y0, args):
        return None

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        mu, nu, mu_t, gamma_t, c, _ = coefficients(int(self.stages), float(self.damping))
        h = t1 - t0

        def hf(t, y):  # h f(t, y)
            return terms.vf_prod(t, y, args, terms.contr(t0, t1))

        k0 = hf(t0, y0)
        first = jax.tree.map(lambda y, k: y + mu_t[1] * k, y0, k0)
        # stages 2..s in a scan, so that the right-hand side is compiled once (unrolled,
        # each stage cost ~3x an RK4 stage)
        coef = jnp.asarray(np.stack([mu, nu, mu_t, gamma_t, c], axis=1)[2:], dtype=h.dtype)
        c_prev = jnp.asarray(c[1 : self.stages], dtype=h.dtype)

        def stage(carry, xs):
            prev2, prev = carry
            (m, n, mt, g, _), cj = xs
            kj = hf(t0 + cj * h, prev)
            nxt = jax.tree.map(functools.partial(_stage, m, n, mt, g), y0, prev, prev2, kj, k0)
            return (prev, nxt), None

        (_, prev), _ = jax.lax.scan(stage, (y0, first), (tuple(coef.T), c_prev))
        dense_info = dict(y0=y0, y1=prev)
        return prev, None, dense_info, None, diffrax.RESULTS.successful

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)


# Power iterations at the first step, from a fixed start vector; each later step warm-starts
# from the previous step's vector with `AdaptiveRKC.power_iterations` more. With a gap
# |λ2/λ1| ≤ 0.5 twenty iterations bring the estimate within 1e-6 of ρ.
INITIAL_POWER_ITERATIONS = 20


@functools.lru_cache(maxsize=16)
def coefficient_tables(max_stages: int, damping: float):
    """The recursion's coefficients for every stage count s = 2..`max_stages`, as numpy
    arrays indexed [s, j] (rows 0 and 1 and the entries j > s zero): (μ, ν, μ̃, γ̃, c), and
    β (max_stages + 1,) the real stability bounds (β[0] = β[1] = 0)."""
    size = max_stages + 1
    tables = np.zeros((5, size, size))
    beta = np.zeros(size)
    for s in range(2, size):
        *coef, beta[s] = coefficients(s, float(damping))
        tables[:, s, : s + 1] = coef
    return tuple(tables), beta


def _no_gradient(tree):
    """`tree` with its inexact arrays behind `stop_gradient`: the spectral radius only
    chooses the stages (an integer), so its estimate is not differentiated."""
    return jax.tree.map(lambda x: jax.lax.stop_gradient(x) if eqx.is_inexact_array(x) else x, tree)


def _scaled(h, tree):
    return jax.tree.map(lambda a: h * a, tree)


def _start_vector(size: int, dtype):
    """A fixed unit start vector for the power iteration with no zero entry, so that it
    is not orthogonal to an eigenvector aligned with a coordinate."""
    v = 1.0 + 0.5 * jnp.sin(jnp.arange(1.0, size + 1.0, dtype=dtype))
    return v / jnp.linalg.norm(v)


class AdaptiveRKC(diffrax.AbstractAdaptiveSolver):
    """Second-order Runge-Kutta-Chebyshev with error control and the stages chosen per
    step: RKC as Sommeijer, Shampine and Verwer (1998) run it, for diffrax's
    `PIDController` (or any adaptive step-size controller).

    Each step from (t0, y0) over h:

    - estimates ρ, the spectral radius of the Jacobian ∂f/∂y at (t0, y0): by power
      iteration on Jacobian-vector products (`jax.linearize` of the vector field),
      `power_iterations` per step warm-started from the previous step's vector (carried in
      the solver state; `INITIAL_POWER_ITERATIONS` at the first step), or by the user's
      `spectral_radius(t, y, args)`;
    - takes s = the fewest stages in [2, `max_stages`] whose stability bound covers it,
      β(s) ≥ `safety` h ρ (β ≈ 0.65 s² at ε = 2/13, ≈ 0.5 s² at the default ε = 3:
      `coefficients`);
    - runs the recursion of `RKC` with s stages and returns, as `y_error`, RKC's
      embedded estimate of the local error, 0.8 (y0 - y1) + 0.4 h (f(t0, y0) + f(t1, y1))
      (the Fortran rkc.f's), with diffrax's order 2 (error order 3). f(t1, y1) is reused
      as the next step's f(t0, y0) unless the step lands on a jump.

    A step too long for `max_stages` (`safety` h ρ > β(max_stages)) is refused: it returns
    an infinite error and a NaN candidate, so that the controller rejects it and shrinks
    the step (by its `factormin`, 0.2 for `PIDController`) until it fits; under
    `ConstantStepSize`, which accepts every step, the solution turns NaN rather than
    silently unstable. The right-hand sides of a refused step are not evaluated.

    How the stage loop compiles and differentiates: a `lax.scan` over j = 2..max_stages
    whose body is a `lax.cond` on j ≤ s, the coefficients looked up in tables indexed
    [s, j] (`coefficient_tables`), so that the right-hand side is compiled once, the
    stages past s cost no evaluation, and the loop is differentiable in forward and
    reverse mode (a `while_loop` with a trip count known only at run time is not
    reverse-differentiable). Under `vmap` (a sweep) the `cond` becomes a select and every
    trajectory evaluates all `max_stages` stages each step. The spectral radius only
    chooses s, so its estimate is not differentiated (`stop_gradient`): the gradient is
    that of the steps taken.

    The stability interval lies on the negative real axis (a thin strip around it): a
    Jacobian with large imaginary eigenvalues (oscillatory stiffness) is outside it at any
    s. A user `spectral_radius` that returns a non-finite or negative value makes the solve
    raise when it runs (`eqx.error_if`: the value is known only then); `check` refuses it
    with a `ValueError` before compiling, at a state you give it.

    **Arguments:**

    - `max_stages`: the most stages a step may take (an integer ≥ 2, static).
    - `safety`: the factor on h ρ the stability bound must cover (> 0; RKC's 1.2).
    - `damping`: ε of the recursion (> 0), as for `RKC`; the default 3 (not the standard
      2/13) keeps a stiff mode kicked by a noise jump from biasing the mean control
      through the SMC's tanh (`gdsmc.rkc`'s module docstring).
    - `spectral_radius`: None (power iteration), or a function (t, y, args) -> ρ ≥ 0.
    - `power_iterations`: power iterations per step (an integer ≥ 1).
    """

    max_stages: int = eqx.field(static=True, default=16)
    safety: float = eqx.field(static=True, default=1.2)
    damping: float = eqx.field(static=True, default=3.0)
    spectral_radius: object = None
    power_iterations: int = eqx.field(static=True, default=1)

    term_structure: ClassVar = diffrax.ODETerm
    interpolation_cls: ClassVar = diffrax.ThirdOrderHermitePolynomialInterpolation

    def __check_init__(self):
        for name, low in (("max_stages", 2), ("power_iterations", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"AdaptiveRKC.{name} must be an integer >= {low}, got {value!r}")
        for name in ("safety", "damping"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (np.isfinite(value) and value > 0):
                raise ValueError(f"AdaptiveRKC.{name} must be finite and > 0, got {value!r}")
        if self.spectral_radius is not None and not callable(self.spectral_radius):
            raise ValueError(
                "AdaptiveRKC.spectral_radius must be None or a function (t, y, args) -> "
                f"rho, got {self.spectral_radius!r}"
            )

    def check(self, t0, y0, args=None) -> None:
        """Refuse, with a `ValueError`, a `spectral_radius` whose value at (t0, y0, args)
        is not a finite number ≥ 0 (called eagerly: nothing is compiled)."""
        if self.spectral_radius is None:
            return
        rho = np.asarray(self.spectral_radius(t0, y0, args))
        if rho.shape != () or not (np.isfinite(rho) and rho >= 0):
            raise ValueError(
                "AdaptiveRKC.spectral_radius must return a finite scalar >= 0, got "
                f"{rho.tolist()!r} at t={t0}"
            )

    def order(self, terms):
        return 2

    def estimate(self, terms, t, y, args, v=None, iterations=INITIAL_POWER_ITERATIONS):
        """(ρ, v): the power iteration's estimate of the spectral radius of ∂f/∂y at
        (t, y), and its unit vector (flat, the size of y's leaves together), after
        `iterations` Jacobian-vector products from `v` (default: a fixed start)."""
        terms, y, args = _no_gradient((terms, y, args))
        flat, unravel = jax.flatten_util.ravel_pytree(y)
        v = _start_vector(flat.size, flat.dtype) if v is None else v
        _, jvp = jax.linearize(lambda z: terms.vf(t, unravel(z), args), flat)
        jvp_flat = lambda u: jax.flatten_util.ravel_pytree(jvp(u))[0]  # noqa: E731

        def power(_, carry):
            u, _ = carry
            w = jvp_flat(u)
            norm = jnp.linalg.norm(w)
            usable = (norm > 0) & jnp.isfinite(norm)  # else keep u: ρ = 0 or a bad state
            return jnp.where(usable, w / jnp.where(usable, norm, 1.0), u), norm

        v, rho = jax.lax.fori_loop(0, iterations, power, (v, jnp.zeros((), flat.dtype)))
        return rho, v

    def _rho(self, terms, t, y, args, v):
        """(ρ, v) for the step from (t, y): the user's spectral radius (v unchanged) or the
        warm-started power iteration."""
        if self.spectral_radius is None:
            return self.estimate(terms, t, y, args, v, self.power_iterations)
        rho = jnp.asarray(self.spectral_radius(t, *_no_gradient((y, args))))
        rho = eqx.error_if(
            rho,
            ~(jnp.isfinite(rho) & (rho >= 0)),
            "AdaptiveRKC.spectral_radius returned a non-finite or negative value",
        )
        return rho, v

    def init(self, terms, t0, t1, y0, args):
        f0 = terms.vf(t0, y0, args)
        flat, _ = jax.flatten_util.ravel_pytree(y0)
        v = _start_vector(flat.size, flat.dtype)
        if self.spectral_radius is None:
            _, v = self.estimate(terms, t0, y0, args, v)
        return f0, v

    def stages(self, h, rho):
        """s, the fewest stages in [2, max_stages] with β(s) ≥ safety h ρ, and whether
        β(max_stages) covers it at all."""
        beta = coefficient_tables(self.max_stages, float(self.damping))[1]
        need = self.safety * h * rho
        s = 2 + jnp.sum(jnp.asarray(beta[2:], dtype=need.dtype) < need)
        return jnp.minimum(s, self.max_stages), need <= beta[-1]

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        f0, v = solver_state
        h = t1 - t0
        # after a jump the carried f(t0, y0) is the left limit: evaluate it again
        f0 = jax.lax.cond(made_jump, lambda: terms.vf(t0, y0, args), lambda: f0)
        rho, v = self._rho(terms, t0, y0, args, v)
        s, fits = self.stages(h, rho)
        s = jnp.where(fits, s, 1)  # a refused step evaluates no stage
        y1 = self._chebyshev(terms, t0, h, y0, args, f0, s)
        f1 = jax.lax.cond(fits, lambda: terms.vf(t1, y1, args), lambda: f0)
        err = jax.tree.map(lambda a, b, c, d: 0.8 * (a - b) + 0.4 * h * (c + d), y0, y1, f0, f1)
        y1 = jax.tree.map(lambda y: jnp.where(fits, y, jnp.nan), y1)
        err = jax.tree.map(lambda e: jnp.where(fits, e, jnp.inf), err)
        dense_info = dict(y0=y0, y1=y1, k0=_scaled(h, f0), k1=_scaled(h, f1))
        return y1, err, dense_info, (f1, v), diffrax.RESULTS.successful

    def _chebyshev(self, terms, t0, h, y0, args, f0, s):
        """Y_s of the recursion with s stages (a traced integer; s = 1: Y_1 = y0)."""
        tables = coefficient_tables(self.max_stages, float(self.damping))[0]
        mu, nu, mu_t, gamma_t, c = (jnp.asarray(a, dtype=h.dtype) for a in tables)
        k0 = _scaled(h, f0)
        first = jax.tree.map(lambda y, k: y + mu_t[s, 1] * k, y0, k0)

        def stage(carry, j):
            def advance():
                prev2, prev = carry
                kj = _scaled(h, terms.vf(t0 + c[s, j - 1] * h, prev, args))
                coef = (mu[s, j], nu[s, j], mu_t[s, j], gamma_t[s, j])
                step = functools.partial(_stage, *coef)
                return prev, jax.tree.map(step, y0, prev, prev2, kj, k0)

            return jax.lax.cond(j <= s, advance, lambda: carry), None

        js = jnp.arange(2, self.max_stages + 1)
        (_, last), _ = jax.lax.scan(stage, (y0, first), js)
        return last

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)
