"""Physical parameters of an Octarm-style section of N modules (PAPER.md §1)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

# The defaults (in ArmParams' signature) are gdsmc's own choice, the paper gives no numbers:
# sized like one Octarm section, ~1 kg in all, 0.6 m long, springs that sag it ~1 cm under
# gravity, dampers at ~0.1 of critical on the length coordinates. Units: m in kg, l in m,
# k in N/m, c in N s/m, s0 in m (unloaded module lengths), g in m/s².

# Shapes per field, with N the number of modules (read from `m`); l and g are scalars.
_SHAPES = {"m": ("N",), "I": ("N",), "k": ("N", 2), "c": ("N", 2), "l": (), "s0": ("N",), "g": ()}


def is_traced(x) -> bool:
    """True when `x` is a JAX tracer (inside `jit`, `grad` or `vmap`): its value is unknown."""
    return isinstance(x, jax.core.Tracer)


def as_float_array(x) -> Array:
    """`x` as a JAX array of floating dtype (integers become the default float)."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.inexact):
        x = x.astype(jnp.result_type(float))
    return x


def check_values(owner: str, name: str, x, *, positive: bool = False, nonneg: bool = False):
    """Raise `ValueError` naming `owner.name` when `x` is NaN/inf or has the wrong sign.

    Skipped for tracers, whose values are unknown at trace time.
    """
    if is_traced(x):
        return
    v = np.asarray(x)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{owner}.{name} must be finite, got {v.tolist()}")
    if positive and not np.all(v > 0):
        raise ValueError(f"{owner}.{name} must be > 0, got {v.tolist()}")
    if nonneg and not np.all(v >= 0):
        raise ValueError(f"{owner}.{name} must be >= 0, got {v.tolist()}")


class ArmParams(eqx.Module):
    """Physical parameters of an N-module arm (PAPER.md §1, eq 1-6, for any N ≥ 1).

    **Arguments** (SI units; every one has a documented default, gdsmc's own choice since
    the paper gives none; the defaults are the paper's three modules):

    - `m`: (N,) module masses, at each rod's centre. Default (0.5, 0.4, 0.3) kg.
    - `I`: (N,) rod inertias. Default m_i l²/12 (a thin rod).
    - `k`: (N, 2) springs, `k[i, a]` along actuator a+1 of module i+1. Default
      ((800, 800), (600, 600), (400, 400)) N/m.
    - `c`: (N, 2) dampers, likewise. Default ((6, 6), (5, 5), (4, 4)) N s/m.
    - `l`: () rod length, the spacing of the two actuators. Default 0.1 m.
    - `s0`: (N,) unloaded module lengths. Default (0.2, 0.2, 0.2) m.
    - `g`: () gravity, along n3 (the arm hangs). Default 9.81 m/s².

    N is read from `m` (at least 1); the other per-module fields must agree with it.
    `ArmParams.uniform(N)` discretises one continuum into N equal modules.

    Refuses (`ValueError` naming the field and value, or the fields and shapes) N = 0,
    shapes that disagree, non-positive m, I, k, l, s0, negative c, NaN or inf. Value checks
    are skipped for JAX tracers; shape checks never are.
    """

    m: Float[Array, " N"]
    I: Float[Array, " N"]
    k: Float[Array, "N 2"]
    c: Float[Array, "N 2"]
    l: Float[Array, ""]
    s0: Float[Array, " N"]
    g: Float[Array, ""]

    def __init__(
        self,
        m=(0.5, 0.4, 0.3),
        I=None,
        k=((800.0, 800.0), (600.0, 600.0), (400.0, 400.0)),
        c=((6.0, 6.0), (5.0, 5.0), (4.0, 4.0)),
        l=0.1,
        s0=(0.2, 0.2, 0.2),
        g=9.81,
    ):
        self.m = as_float_array(m)
        self.l = as_float_array(l)
        self.I = as_float_array(self.m * self.l**2 / 12 if I is None else I)
        self.k = as_float_array(k)
        self.c = as_float_array(c)
        self.s0 = as_float_array(s0)
        self.g = as_float_array(g)

    def __check_init__(self):
        m_shape = self.m.shape
        if len(m_shape) != 1:
            raise ValueError(f"ArmParams.m must have shape (N,), got shape {m_shape}")
        if m_shape[0] < 1:
            raise ValueError(
                f"ArmParams.m must have at least one module (N >= 1), got shape {m_shape}"
            )
        n = m_shape[0]
        for name, spec in _SHAPES.items():
            shape = tuple(n if d == "N" else d for d in spec)
            got = getattr(self, name).shape
            if got != shape:
                per_module = " (N = {n} modules, from ArmParams.m with shape {m})"
                where = per_module.format(n=n, m=m_shape) if "N" in spec else ""
                raise ValueError(
                    f"ArmParams.{name} must have shape {shape}{where}, got shape {got}"
                )
        # l before I: the default I = m l²/12 inherits a bad l, and the message must name l.
        for name in ("m", "l", "I", "k", "s0"):
            check_values("ArmParams", name, getattr(self, name), positive=True)
        check_values("ArmParams", "c", self.c, nonneg=True)
        check_values("ArmParams", "g", self.g)

    @property
    def n_modules(self) -> int:
        """N, the number of modules (static: read from the shapes)."""
        return self.m.shape[0]

    @classmethod
    def uniform(
        cls,
        n_modules: int,
        mass=1.2,
        length=0.6,
        stiffness=200.0,
        damping=5.0 / 3.0,
        l=0.1,
        g=9.81,
    ) -> ArmParams:
        """One continuum of fixed total mass, rest length, stiffness and damping, cut into
        `n_modules` equal modules, so that arms with different N describe the same body:

            m_i = M/N,  s0_i = L0/N,  k_i = N k̄,  c_i = N c̄,  I_i = m_i l²/12.

        N springs of N k̄ in series stretch like one of k̄, so the total axial stiffness is
        k̄ per actuator (2 k̄ for the pair) whatever N. In bending, module i resists its angle
        with (k_i1 + k_i2) l²/4 = N k̄ l²/2 N m/rad; N such joints in series bend under a
        moment τ by N τ/(N k̄ l²/2) in all: the total bending stiffness k̄ l²/2 is fixed too.
        The dampers scale the same way (a series of N dampers of N c̄ is one of c̄), the
        masses and lengths are shared out, and each rod's inertia is a thin rod's.

        **Arguments:**

        - `n_modules`: N ≥ 1.
        - `mass`: M, the total mass [kg]. Default 1.2 (the default arm's).
        - `length`: L0, the total rest length [m]. Default 0.6 (the default arm's).
        - `stiffness`: k̄, the whole continuum's stiffness per actuator [N/m], scalar or
          (2,) for the two actuators. Default 200, so that N = 3 gives k_i = 600, the
          default arm's middle module.
        - `damping`: c̄, likewise [N s/m]. Default 5/3 (c_i = 5 at N = 3).
        - `l`, `g`: as in `ArmParams`.
        """
        if isinstance(n_modules, bool) or int(n_modules) != n_modules or n_modules < 1:
            raise ValueError(
                f"ArmParams.uniform: n_modules must be an integer >= 1, got {n_modules!r}"
            )
        n = int(n_modules)
        for name, value in (("mass", mass), ("length", length), ("stiffness", stiffness)):
            check_values("ArmParams.uniform", name, value, positive=True)
        check_values("ArmParams.uniform", "damping", damping, nonneg=True)

        def per_module(x, shape):
            return jnp.broadcast_to(as_float_array(x), shape)

        return cls(
            m=per_module(mass, (n,)) / n,
            k=per_module(stiffness, (n, 2)) * n,
            c=per_module(damping, (n, 2)) * n,
            l=l,
            s0=per_module(length, (n,)) / n,
            g=g,
        )

    def perturbed(self, key: PRNGKeyArray, rel: float) -> ArmParams:
        """The "partly uncertain" arm: m, I, k and c each multiplied, entry by entry, by an
        independent factor uniform in [1 - rel, 1 + rel]; l, s0 and g unchanged.

        **Arguments:**

        - `key`: a JAX PRNG key; the same key gives the same arm.
        - `rel`: relative half-width, in [0, 1).
        """
        if not is_traced(rel) and not 0 <= float(rel) < 1:
            raise ValueError(f"ArmParams.perturbed: rel must be in [0, 1), got {rel}")
        km, ki, kk, kc = jax.random.split(key, 4)

        def scale(k, x):
            return x * jax.random.uniform(k, x.shape, x.dtype, 1 - rel, 1 + rel)

        return ArmParams(
            m=scale(km, self.m),
            I=scale(ki, self.I),
            k=scale(kk, self.k),
            c=scale(kc, self.c),
            l=self.l,
            s0=self.s0,
            g=self.g,
        )
