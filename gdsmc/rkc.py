"""RKC: a second-order Runge-Kutta-Chebyshev method (a stabilised explicit solver), for
diffrax at fixed steps.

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
