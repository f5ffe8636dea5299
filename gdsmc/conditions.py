"""Monte-Carlo conditions: the one place a robustness sample is drawn.

A `Conditions` says what varies from sample to sample: the plant (perturbed by
`uncertainty`, or drawn by a user's `sampler`) and the input noise (`noise_level`, relative
to the input like the paper's "40%"). `Conditions.draw(plant, key, i)` gives sample i from
`jax.random.fold_in(key, i)` alone. `gdsmc.sweep` and `gdsmc.tune` (through
`gdsmc.Objective`) both draw here, so a robust-tuning batch at iteration k is exactly the
sweep `sweep(..., n=batch, key=fold_in(key, k))`.

The rule for the controller's model: whenever the plant is perturbed (by `uncertainty` or
replaced by `sampler`), the controller keeps the **nominal** plant as its model (the
paper's "partly uncertain" arm: the controller does not know the perturbation), unless the
caller passes `model=` explicitly. Without a perturbation, the model stays the caller's
(`None`: the plant itself, the certain case).
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from .disturbances import noise_for_std
from .dynamics import Plant
from .params import is_traced
from .simulate import relative_noise, simulate

DEFAULT_NOISE_SAMPLE_TIME = 0.005  # s: the noise sample time Ts when none is given


class Conditions(eqx.Module):
    """What varies between Monte-Carlo samples, and how.

    **Arguments:**
    - `uncertainty`: relative half-width in [0, 1): sample i's plant is
      `plant.perturbed(key_i, uncertainty)` (a plant must define `perturbed(key, rel)`, as
      `ContinuumArm` does: m, I, k, c each scaled by U[1 - rel, 1 + rel]), unless `sampler`
      is given.
    - `noise_level`: None (no noise) or ≥ 0: sample i gets band-limited white noise on the
      generalized forces with per-channel std = level × RMS of u in the nominal
      undisturbed loop (`relative_noise`), held for `noise_sample_time` seconds, with its
      own key. The RMS is computed once (`calibrated`).
    - `noise_sample_time`: Ts > 0 of the noise, seconds (default 0.005).
    - `sampler`: optional `key -> plant`, a traceable function (it runs under `vmap`) that
      replaces the built-in perturbation: any distribution of plants a user wants.
    - `noise_std`: the calibrated per-channel noise std; set by `calibrated`, not by hand.

    `uncertainty` and `noise_level` are array leaves (0-d), so conditions that differ only
    in their values run the same compiled programs (a sweep over noise levels compiles its
    chunk program once). What selects code stays static: whether there is noise at all
    (`noise_level` None or not), whether the plant is perturbed (`perturbs_plant`: a
    sampler, or an uncertainty other than 0, fixed at construction; a traced uncertainty
    counts as perturbed), the sample time and the sampler.

    Refuses (`ValueError` naming the field and value) an uncertainty outside [0, 1), a
    negative or non-finite noise level, a non-positive sample time and a sampler that is not
    callable.
    """

    uncertainty: Float[Array, ""]
    noise_level: Float[Array, ""] | None
    noise_sample_time: float = eqx.field(static=True)
    sampler: Callable[[PRNGKeyArray], Plant] | None = eqx.field(static=True)
    noise_std: Array | None
    perturbs_plant: bool = eqx.field(static=True, repr=False)

    def __init__(
        self,
        uncertainty=0.0,
        noise_level=None,
        noise_sample_time: float = DEFAULT_NOISE_SAMPLE_TIME,
        sampler: Callable[[PRNGKeyArray], Plant] | None = None,
        noise_std: Array | None = None,
    ):
        _check_level("uncertainty", uncertainty, "be in [0, 1)", lambda u: 0 <= u < 1)
        if noise_level is not None:
            _check_level("noise_level", noise_level, "be None or >= 0", lambda x: x >= 0)
        ts = noise_sample_time
        if isinstance(ts, bool) or not (np.isfinite(float(ts)) and float(ts) > 0):
            raise ValueError(f"Conditions.noise_sample_time must be > 0, got {ts!r}")
        if sampler is not None and not callable(sampler):
            raise ValueError(f"Conditions.sampler must be a callable key -> plant, got {sampler!r}")
        self.uncertainty = _as_level(uncertainty)
        self.noise_level = None if noise_level is None else _as_level(noise_level)
        self.noise_sample_time = float(ts)
        self.sampler = sampler
        self.noise_std = noise_std
        traced = is_traced(uncertainty)
        self.perturbs_plant = sampler is not None or traced or float(uncertainty) != 0

    @property
    def random(self) -> bool:
        """Whether samples differ at all (perturbed plants or noise)."""
        return self.perturbs_plant or self.noise_level is not None

    def check(self, plant: Plant, q0) -> None:
        """Refuse, before any compilation, a plant that cannot be perturbed and a sampler
        whose plants have another state dimension than `plant` (shapes only, by
        `jax.eval_shape`: nothing is compiled)."""
        if self.sampler is None and self.perturbs_plant:
            if not callable(getattr(plant, "perturbed", None)):
                raise ValueError(
                    f"Conditions.uncertainty={float(self.uncertainty)!r} needs a plant that "
                    f"can be perturbed: {type(plant).__name__} has no perturbed(key, rel) "
                    "method; define one, or pass Conditions(sampler=key -> plant)"
                )
        if self.sampler is not None:
            q0 = jnp.asarray(q0)
            nominal = jax.eval_shape(plant.mass_matrix, q0).shape
            try:
                drawn = jax.eval_shape(lambda k: self.sampler(k).mass_matrix(q0), _KEY).shape
            except Exception as err:
                raise ValueError(
                    f"Conditions.sampler={self.sampler!r} must return a plant with "
                    f"mass_matrix(q) for q of shape {q0.shape}: {err}"
                ) from err
            if drawn != nominal:
                raise ValueError(
                    f"Conditions.sampler={self.sampler!r} returns plants with a {drawn} mass "
                    f"matrix, the nominal plant has {nominal}: the state dimension differs"
                )

    def calibrated(
        self,
        plant: Plant,
        controller,
        reference,
        t1: float,
        *,
        model: Plant | None = None,
        **simulate_kwargs,
    ) -> Conditions:
        """These conditions with `noise_std` computed (once) from the nominal undisturbed
        loop: `plant` under `controller` with `model` (None: the certain case), as
        `relative_noise` does: level × the time RMS of u over [0, t1], on a grid of its own
        (a `ts` among `simulate_kwargs`, the caller's save grid, does not change it).
        Without noise, or already calibrated: unchanged."""
        if self.noise_level is None or self.noise_std is not None:
            return self
        noise = relative_noise(
            plant,
            controller,
            reference,
            t1,
            level=self.noise_level,
            sample_time=self.noise_sample_time,
            model=model,
            **simulate_kwargs,
        )
        return eqx.tree_at(lambda c: c.noise_std, self, noise.std, is_leaf=lambda x: x is None)

    def draw(
        self,
        plant: Plant,
        key: PRNGKeyArray,
        i,
        *,
        model: Plant | None = None,
        disturbance: eqx.Module | None = None,
    ) -> tuple[Plant, Plant | None, eqx.Module | None]:
        """Sample i: `(plant_i, model, disturbance_i)` from `fold_in(key, i)` alone.

        `plant_i` is the perturbed (or sampled) plant, else `plant`; `model` the
        controller's model: the caller's, else the nominal `plant` when `plant_i` is
        perturbed, else None (the certain case); `disturbance_i` the sample's noise, else
        the caller's `disturbance`. Traceable: `i` may be a traced index under `vmap`.
        """
        check_noise_or_disturbance("Conditions.draw", self.noise_level, disturbance)
        k_plant, k_noise = jax.random.split(jax.random.fold_in(key, i))
        if self.sampler is not None:
            plant_i = self.sampler(k_plant)
        elif self.perturbs_plant:
            plant_i = plant.perturbed(k_plant, self.uncertainty)
        else:
            plant_i = plant
        if model is None and self.perturbs_plant:
            model = plant
        if self.noise_level is not None:
            if self.noise_std is None:
                raise ValueError(
                    "Conditions.draw: noise_level is set but the noise is not calibrated; "
                    "call conditions.calibrated(plant, controller, reference, t1) first"
                )
            disturbance = noise_for_std(self.noise_std, self.noise_sample_time, k_noise)
        return plant_i, model, disturbance

    def run(
        self,
        plant: Plant,
        controller,
        reference,
        t1: float,
        key: PRNGKeyArray,
        i,
        *,
        model: Plant | None = None,
        disturbance: eqx.Module | None = None,
        **simulate_kwargs,
    ):
        """Sample i's closed loop: `simulate` on `draw(plant, key, i, ...)`'s plant, model
        and disturbance, with `throw=False` (a failed sample comes back with `ok` False).
        What `sweep` runs per sample and `Objective` per batch element."""
        plant_i, model_i, dist_i = self.draw(plant, key, i, model=model, disturbance=disturbance)
        return simulate(
            plant_i,
            controller,
            reference,
            t1,
            model=model_i,
            disturbance=dist_i,
            throw=False,
            **simulate_kwargs,
        )


_KEY = jax.random.key(0)


def _check_level(name: str, value, rule: str, inside: Callable[[float], bool]) -> None:
    """Refuse a `value` of `Conditions.<name>` that is not a finite real scalar `inside`
    its range (a bool and a string are refused too); a traced value cannot be checked."""
    if is_traced(value):
        return
    scalar = not isinstance(value, (bool, str)) and np.ndim(value) == 0
    try:
        x = float(value) if scalar else np.nan
    except (TypeError, ValueError):
        x = np.nan
    if not (np.isfinite(x) and inside(x)):
        raise ValueError(f"Conditions.{name} must {rule}, got {value!r}")


def _as_level(value) -> Array:
    """A level as a 0-d array leaf: a concrete value as a weakly typed float (the dtype a
    Python float gets), so every value gives the same program."""
    return jnp.asarray(value) if is_traced(value) else jnp.asarray(float(value))


def as_conditions(
    where: str,
    conditions: Conditions | None,
    uncertainty: float = 0.0,
    noise_level: float | None = None,
    noise_sample_time: float | None = None,
) -> Conditions:
    """`conditions`, or the `Conditions` the shorthand keywords describe (an error naming
    `where` if both are given); `noise_sample_time` None: the default 0.005 s."""
    if conditions is None:
        ts = DEFAULT_NOISE_SAMPLE_TIME if noise_sample_time is None else noise_sample_time
        return Conditions(float(uncertainty), noise_level, float(ts))
    if not isinstance(conditions, Conditions):
        raise ValueError(f"{where}: conditions must be a gdsmc.Conditions, got {conditions!r}")
    if uncertainty or noise_level is not None or noise_sample_time is not None:
        raise ValueError(
            f"{where}: pass either conditions= or the uncertainty/noise_level/"
            "noise_sample_time shorthands, not both"
        )
    return conditions


def check_noise_or_disturbance(where: str, noise_level: float | None, disturbance) -> None:
    """Refuse a `noise_level` together with an explicit `disturbance` (each sample's noise
    would replace it): the one rule `Objective` checks early and `Conditions.draw` again."""
    if noise_level is not None and disturbance is not None:
        raise ValueError(
            f"{where}: a noise_level and an explicit disturbance were both given: "
            "pass one, not both"
        )
