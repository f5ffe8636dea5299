"""Monte-Carlo conditions: the one place a robustness sample is drawn.

A `Conditions` says what varies from sample to sample: the plant (perturbed by
`uncertainty`, or drawn by a user's `sampler`), the input noise (`noise_level`, relative
to the input like the paper's "40%") and the measurement noise (`measurement_std`,
absolute). `Conditions.draw(plant, key, i)` gives sample i from `jax.random.fold_in(key,
i)` alone. `gdsmc.sweep` and `gdsmc.tune` (through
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
from .params import as_float_array, is_traced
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
    - `measurement_std`: None (no measurement noise) or ≥ 0, scalar or one per coordinate:
      sample i gets band-limited white noise n(t) added to the q the controller measures
      (`simulate`'s `measurement`), with this absolute std per coordinate (m or rad), its own
      realisation per sample (a key of its own, independent of the input noise's).
    - `measurement_sample_time`: the measurement noise's Ts > 0, seconds (default: the
      input noise's `noise_sample_time`).

    `uncertainty`, `noise_level` and `measurement_std` are array leaves, so conditions that
    differ only in their values run the same compiled programs (a sweep over noise levels
    compiles its chunk program once). What selects code stays static: whether there is
    noise at all (`noise_level` or `measurement_std` None or not), whether the plant is
    perturbed (`perturbs_plant`: a sampler, or an uncertainty other than 0, fixed at
    construction; a traced uncertainty counts as perturbed), the sample times and the
    sampler.

    Refuses (`ValueError` naming the field and value) an uncertainty outside [0, 1), a
    negative or non-finite noise level or measurement std, a non-positive sample time and a
    sampler that is not callable.
    """

    uncertainty: Float[Array, ""]
    noise_level: Float[Array, ""] | None
    noise_sample_time: float = eqx.field(static=True)
    sampler: Callable[[PRNGKeyArray], Plant] | None = eqx.field(static=True)
    noise_std: Array | None
    measurement_std: Array | None
    measurement_sample_time: float = eqx.field(static=True)
    perturbs_plant: bool = eqx.field(static=True, repr=False)

    def __init__(
        self,
        uncertainty=0.0,
        noise_level=None,
        noise_sample_time: float = DEFAULT_NOISE_SAMPLE_TIME,
        sampler: Callable[[PRNGKeyArray], Plant] | None = None,
        noise_std: Array | None = None,
        measurement_std=None,
        measurement_sample_time: float | None = None,
    ):
        _check_level("uncertainty", uncertainty, "be in [0, 1)", lambda u: 0 <= u < 1)
        if noise_level is not None:
            _check_level("noise_level", noise_level, "be None or >= 0", lambda x: x >= 0)
        _check_std("measurement_std", measurement_std)
        ts = _check_time("noise_sample_time", noise_sample_time)
        if measurement_sample_time is not None:
            ts_measure = _check_time("measurement_sample_time", measurement_sample_time)
        else:
            ts_measure = ts
        if sampler is not None and not callable(sampler):
            raise ValueError(f"Conditions.sampler must be a callable key -> plant, got {sampler!r}")
        self.uncertainty = _as_level(uncertainty)
        self.noise_level = None if noise_level is None else _as_level(noise_level)
        self.noise_sample_time = ts
        self.sampler = sampler
        self.noise_std = noise_std
        self.measurement_std = None if measurement_std is None else _as_std(measurement_std)
        self.measurement_sample_time = ts_measure
        traced = is_traced(uncertainty)
        self.perturbs_plant = sampler is not None or traced or float(uncertainty) != 0

    @property
    def random(self) -> bool:
        """Whether samples differ at all (perturbed plants, input or measurement noise)."""
        noisy = self.noise_level is not None or self.measurement_std is not None
        return self.perturbs_plant or noisy

    def check(self, plant: Plant, q0) -> None:
        """Refuse, before any compilation, a plant that cannot be perturbed, a sampler
        whose plants have another state dimension than `plant` (shapes only, by
        `jax.eval_shape`: nothing is compiled) and a `measurement_std` that is neither
        scalar nor one per coordinate of `q0`."""
        n = np.shape(q0)[0]
        if self.measurement_std is not None and self.measurement_std.shape not in ((), (n,)):
            raise ValueError(
                f"Conditions.measurement_std must be a scalar or one std per coordinate "
                f"(shape ({n},)), got shape {self.measurement_std.shape}"
            )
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
        kwargs = dict(simulate_kwargs)  # the loop's sample_time, named apart from the noise's
        noise = relative_noise(
            plant,
            controller,
            reference,
            t1,
            level=self.noise_level,
            sample_time=self.noise_sample_time,
            model=model,
            loop_sample_time=kwargs.pop("sample_time", None),
            **kwargs,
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
        measurement: eqx.Module | None = None,
        n: int | None = None,
    ) -> tuple[Plant, Plant | None, eqx.Module | None, eqx.Module | None]:
        """Sample i: `(plant_i, model, disturbance_i, measurement_i)` from `fold_in(key, i)`
        alone.

        `plant_i` is the perturbed (or sampled) plant, else `plant`; `model` the
        controller's model: the caller's, else the nominal `plant` when `plant_i` is
        perturbed, else None (the certain case); `disturbance_i` the sample's input noise,
        else the caller's `disturbance`; `measurement_i` the sample's measurement noise
        (a `BandLimitedWhiteNoise` of std `measurement_std` on n coordinates: `n` is needed
        only for a scalar std), else the caller's `measurement`. Traceable: `i` may be a
        traced index under `vmap`.
        """
        check_noise_or_disturbance("Conditions.draw", self.noise_level, disturbance)
        check_noise_or_measurement("Conditions.draw", self.measurement_std, measurement)
        k_sample = jax.random.fold_in(key, i)
        k_plant, k_noise = jax.random.split(k_sample)
        # a third stream; the plant's and the input noise's keys stay split(k_sample)'s
        k_measure = jax.random.split(k_sample, 3)[2]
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
        if self.measurement_std is not None:
            measurement = self._measurement_noise(k_measure, n)
        return plant_i, model, disturbance, measurement

    def _measurement_noise(self, key: PRNGKeyArray, n: int | None) -> eqx.Module:
        """The band-limited measurement noise of std `measurement_std` (broadcast to n
        coordinates when it is a scalar) drawn from `key`."""
        std = self.measurement_std
        if std.ndim == 0:
            if n is None:
                raise ValueError(
                    "Conditions.draw: measurement_std is a scalar; pass n, the number of "
                    "coordinates"
                )
            std = jnp.broadcast_to(std, (int(n),))
        return noise_for_std(std, self.measurement_sample_time, key)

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
        measurement: eqx.Module | None = None,
        **simulate_kwargs,
    ):
        """Sample i's closed loop: `simulate` on `draw(plant, key, i, ...)`'s plant, model,
        disturbance and measurement noise, with `throw=False` (a failed sample comes back
        with `ok` False). What `sweep` runs per sample and `Objective` per batch element."""
        plant_i, model_i, dist_i, meas_i = self.draw(
            plant, key, i, model=model, disturbance=disturbance, measurement=measurement,
            n=reference.q0.shape[0],
        )  # fmt: skip
        return simulate(
            plant_i,
            controller,
            reference,
            t1,
            model=model_i,
            disturbance=dist_i,
            measurement=meas_i,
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


def _check_time(name: str, value) -> float:
    """`Conditions.<name>` as a float, or a `ValueError` if it is not a finite time > 0."""
    try:
        ok = not isinstance(value, bool | str) and np.isfinite(float(value)) and float(value) > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"Conditions.{name} must be > 0, got {value!r}")
    return float(value)


def _check_std(name: str, value) -> None:
    """Refuse a `Conditions.<name>` that is neither None nor a finite real std ≥ 0, scalar
    or one per coordinate; a traced value cannot be checked."""
    if value is None or is_traced(value):
        return
    try:
        v = np.asarray(value, dtype=float) if not isinstance(value, bool | str) else None
    except (TypeError, ValueError):
        v = None
    if v is None or v.ndim > 1 or not np.all(np.isfinite(v) & (v >= 0)):
        shown = value.tolist() if isinstance(value, np.ndarray | jax.Array) else value
        raise ValueError(
            f"Conditions.{name} must be None or >= 0 (a scalar or one per coordinate), "
            f"got {shown!r}"
        )


def _as_std(value) -> Array:
    """A std as an array leaf: a concrete scalar weakly typed, as `_as_level` does."""
    if is_traced(value) or np.ndim(value) > 0:
        return as_float_array(value)
    return _as_level(value)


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


def check_noise_or_measurement(where: str, measurement_std, measurement) -> None:
    """Refuse a `measurement_std` together with an explicit `measurement` noise (each
    sample's would replace it)."""
    if measurement_std is not None and measurement is not None:
        raise ValueError(
            f"{where}: a measurement_std and an explicit measurement were both given: "
            "pass one, not both"
        )


def check_noise_or_disturbance(where: str, noise_level: float | None, disturbance) -> None:
    """Refuse a `noise_level` together with an explicit `disturbance` (each sample's noise
    would replace it): the one rule `Objective` checks early and `Conditions.draw` again."""
    if noise_level is not None and disturbance is not None:
        raise ValueError(
            f"{where}: a noise_level and an explicit disturbance were both given: "
            "pass one, not both"
        )
