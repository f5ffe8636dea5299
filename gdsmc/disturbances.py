"""Disturbances: Simulink's band-limited white noise, added at the plant input (PAPER.md §4)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from .params import as_float_array, check_values


class BandLimitedWhiteNoise(eqx.Module):
    """Simulink's Band-Limited White Noise block, exactly: per channel, independent
    Gaussian samples held for `sample_time`, with standard deviation
    sqrt(power / sample_time).

    Sample k (for t in [k Ts, (k+1) Ts)) is drawn from `fold_in(key, k)`, so `d(t)` needs
    no stored table and is defined for every t ≥ 0. d is right-continuous: the step
    controller ends a step just before each jump time and starts the next just after it,
    and floor(t / Ts) gives each the sample of its own side.

    **Arguments:**

    - `power`: the block's "noise power" (PSD height), scalar or (n,).
    - `sample_time`: Ts, seconds.
    - `key`: a JAX PRNG key; the same key gives the same noise.
    - `n`: the number of channels.
    """

    power: Float[Array, "*n"] = eqx.field(converter=as_float_array)
    sample_time: float = eqx.field(static=True)
    key: PRNGKeyArray
    n: int = eqx.field(static=True)

    def __check_init__(self):
        check_values("BandLimitedWhiteNoise", "power", self.power, nonneg=True)
        if not self.sample_time > 0:
            raise ValueError(
                f"BandLimitedWhiteNoise.sample_time must be > 0, got {self.sample_time}"
            )

    @property
    def std(self) -> Float[Array, " n"]:
        """Per-channel standard deviation sqrt(power / Ts)."""
        return jnp.broadcast_to(jnp.sqrt(self.power / self.sample_time), (self.n,))

    def sample_index(self, t):
        """k with k Ts ≤ t < (k+1) Ts, the products computed exactly as `jump_ts` does.

        floor(t / Ts) alone can be off by one next to a jump (the compiler may turn the
        division into a multiplication by 1/Ts), so it is corrected against the products.
        """
        Ts = self.sample_time
        k = jnp.floor(t / Ts)
        k = jnp.where(t < k * Ts, k - 1, k)
        k = jnp.where(t >= (k + 1) * Ts, k + 1, k)
        return k.astype(jnp.int32)

    def __call__(self, t) -> Float[Array, " n"]:
        """d(t): the sample held at time t."""
        k = jax.random.fold_in(self.key, self.sample_index(t))
        return self.std * jax.random.normal(k, (self.n,), self.std.dtype)

    def jump_ts(self, t1: float) -> np.ndarray:
        """The sample times k Ts in (0, t1): where d(t) jumps (right-continuous: the step
        that ends just before k Ts sees sample k - 1, the one that starts there sample k)."""
        k = np.arange(1, int(np.ceil(t1 / self.sample_time)) + 1)
        t = k * self.sample_time
        return t[t < t1]


def noise_for_std(std, sample_time: float, key: PRNGKeyArray) -> BandLimitedWhiteNoise:
    """The `BandLimitedWhiteNoise` whose per-channel standard deviation is `std` (n,)."""
    std = as_float_array(std)
    return BandLimitedWhiteNoise(std**2 * sample_time, sample_time, key, std.shape[0])
