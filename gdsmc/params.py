"""Physical parameters of one Octarm-style section (PAPER.md §1)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

# The paper gives no numbers; these are gdsmc's own choice, sized like one Octarm section:
# ~1 kg in all, 0.6 m long, springs that sag it ~1 cm under gravity, dampers at ~0.1 of
# critical on the length coordinates.
_DEFAULT_M = (0.5, 0.4, 0.3)  # kg
_DEFAULT_L = 0.1  # m, rod length (actuator spacing)
_DEFAULT_K = ((800.0, 800.0), (600.0, 600.0), (400.0, 400.0))  # N/m
_DEFAULT_C = ((6.0, 6.0), (5.0, 5.0), (4.0, 4.0))  # N s/m
_DEFAULT_S0 = (0.2, 0.2, 0.2)  # m, unloaded module lengths
_DEFAULT_G = 9.81  # m/s^2

_SHAPES = {"m": (3,), "I": (3,), "k": (3, 2), "c": (3, 2), "l": (), "s0": (3,), "g": ()}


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
    """Physical parameters of the three-module arm (PAPER.md §1, eq 1-6).

    **Arguments** (SI units; every one has a documented default, gdsmc's own choice since
    the paper gives none):

    - `m`: (3,) module masses, at each rod's centre. Default (0.5, 0.4, 0.3) kg.
    - `I`: (3,) rod inertias. Default m_i l²/12 (a thin rod).
    - `k`: (3, 2) springs, `k[i, a]` along actuator a+1 of module i+1. Default
      ((800, 800), (600, 600), (400, 400)) N/m.
    - `c`: (3, 2) dampers, likewise. Default ((6, 6), (5, 5), (4, 4)) N s/m.
    - `l`: () rod length, the spacing of the two actuators. Default 0.1 m.
    - `s0`: (3,) unloaded module lengths. Default (0.2, 0.2, 0.2) m.
    - `g`: () gravity, along n3 (the arm hangs). Default 9.81 m/s².

    Refuses (`ValueError` naming the field and value) non-positive m, I, k, l, s0, negative c,
    NaN or inf, and wrong shapes. Value checks are skipped for JAX tracers; shape checks
    never are.
    """

    m: Float[Array, "3"]
    I: Float[Array, "3"]
    k: Float[Array, "3 2"]
    c: Float[Array, "3 2"]
    l: Float[Array, ""]
    s0: Float[Array, "3"]
    g: Float[Array, ""]

    def __init__(
        self,
        m=_DEFAULT_M,
        I=None,
        k=_DEFAULT_K,
        c=_DEFAULT_C,
        l=_DEFAULT_L,
        s0=_DEFAULT_S0,
        g=_DEFAULT_G,
    ):
        self.m = as_float_array(m)
        self.l = as_float_array(l)
        self.I = as_float_array(self.m * self.l**2 / 12 if I is None else I)
        self.k = as_float_array(k)
        self.c = as_float_array(c)
        self.s0 = as_float_array(s0)
        self.g = as_float_array(g)

    def __check_init__(self):
        for name, shape in _SHAPES.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"ArmParams.{name} must have shape {shape}, got shape {got}")
        # l before I: the default I = m l²/12 inherits a bad l, and the message must name l.
        for name in ("m", "l", "I", "k", "s0"):
            check_values("ArmParams", name, getattr(self, name), positive=True)
        check_values("ArmParams", "c", self.c, nonneg=True)
        check_values("ArmParams", "g", self.g)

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
