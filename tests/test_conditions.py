"""gdsmc.Conditions (one rule for drawing Monte-Carlo conditions) on any plant, and the
public tuning pieces (`gdsmc.Objective`, checkpoints) apart from `tune`.

A user's own plant: two carts on nonlinear springs, fully actuated, with a `perturbed`
method; the same plant drawn by a user `sampler`. Both sweep (the perturbed plants under
the robust tuning's input noise: its sweeps' program); robust tuning with input noise
(gdsmc's one test of tune's batches against the sweep's samples) on the perturbed plants.
Short horizon (1 s, 51 saved points) and one controller structure, so the module
compiles a few small programs only.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy.integrate import solve_ivp

import gdsmc

T1 = 1.0
TS = np.linspace(0.0, T1, 51)
KW = dict(ts=TS)


class Carts(eqx.Module):
    """m q̈ + c q̇ + k q + k3 q³ = F per cart: a user plant outside gdsmc."""

    m: jax.Array
    k: jax.Array
    c: jax.Array
    k3: float = 50.0

    def mass_matrix(self, q):
        return jnp.diag(self.m)

    def bias(self, q, qd):
        return self.c * qd + self.k * q + self.k3 * q**3

    def input_matrix(self, q):
        return jnp.eye(q.shape[0], dtype=q.dtype)

    def perturbed(self, key, rel):
        km, kk, kc = jax.random.split(key, 3)

        def scale(k, x):
            return x * jax.random.uniform(k, x.shape, x.dtype, 1 - rel, 1 + rel)

        return Carts(scale(km, self.m), scale(kk, self.k), scale(kc, self.c), self.k3)


class NoPerturb(eqx.Module):
    """The same carts without a `perturbed` method."""

    carts: Carts

    def mass_matrix(self, q):
        return self.carts.mass_matrix(q)

    def bias(self, q, qd):
        return self.carts.bias(q, qd)

    def input_matrix(self, q):
        return self.carts.input_matrix(q)


CARTS = Carts(jnp.array([1.0, 2.0]), jnp.array([20.0, 30.0]), jnp.array([1.0, 1.5]))
REF = gdsmc.Step(jnp.zeros(2), jnp.array([0.1, -0.05]))
CTRL = gdsmc.SlidingModeController(lam=4.0, K=jnp.array([2.0, 2.0]), phi=0.05)


def sampler(key):
    """Carts with masses in [0.5, 1.5] x nominal, springs and dampers nominal."""
    f = jax.random.uniform(key, (2,), minval=0.5, maxval=1.5)
    return Carts(CARTS.m * f, CARTS.k, CARTS.c)


# --- the rule, without solves -------------------------------------------------------------


def test_draw_is_fold_in_of_the_key_and_keeps_the_nominal_model():
    key = jax.random.key(3)
    cond = gdsmc.Conditions(uncertainty=0.2)
    plant, model, dist, meas = cond.draw(CARTS, key, 5)
    # the perturbation comes from fold_in(key, 5) alone
    again = cond.draw(CARTS, jax.random.fold_in(key, 5), 0)[0]
    expected = CARTS.perturbed(jax.random.split(jax.random.fold_in(key, 5))[0], 0.2)
    np.testing.assert_array_equal(plant.m, expected.m)
    assert not np.array_equal(again.m, plant.m)  # a different sample
    ratio = np.asarray(plant.m / CARTS.m)
    assert np.all((ratio >= 0.8) & (ratio <= 1.2)) and not np.allclose(ratio, 1)
    # perturbed: the controller's model is the nominal plant; no noise, no disturbance
    assert model is CARTS and dist is None and meas is None
    # an explicit model wins; no perturbation: the certain case (None)
    assert cond.draw(CARTS, key, 0, model="given")[1] == "given"
    assert gdsmc.Conditions().draw(CARTS, key, 0) == (CARTS, None, None, None)
    # a sampler replaces the built-in perturbation, and the model is the nominal plant
    p, m, _, _ = gdsmc.Conditions(sampler=sampler).draw(CARTS, key, 1)
    np.testing.assert_array_equal(p.k, CARTS.k)
    assert not np.array_equal(p.m, CARTS.m) and m is CARTS


def test_noise_needs_calibration_then_differs_per_sample():
    cond = gdsmc.Conditions(noise_level=0.4)
    with pytest.raises(ValueError, match="not calibrated"):
        cond.draw(CARTS, jax.random.key(0), 0)
    cal = gdsmc.Conditions(noise_level=0.4, noise_std=jnp.array([0.3, 0.2]))
    d0 = cal.draw(CARTS, jax.random.key(0), 0)[2]
    d1 = cal.draw(CARTS, jax.random.key(0), 1)[2]
    np.testing.assert_array_equal(d0.std, [0.3, 0.2])
    assert not np.array_equal(d0(0.0123), d1(0.0123))
    with pytest.raises(ValueError, match="not both"):
        cal.draw(CARTS, jax.random.key(0), 0, disturbance=d0)


MEASUREMENT_STD = np.array([0.01, 0.002])


def test_measurement_noise_is_drawn_per_sample_with_its_std():
    """Sample i's measurement noise: band-limited white noise with the given absolute std
    per coordinate (4000 held samples: the std within 5%, the mean within 4 standard
    errors), held for `measurement_sample_time`, the same for the same key and sample,
    uncorrelated across samples, coordinates and with the input noise; adding it leaves
    the sample's plant and input noise as they were."""
    key, ts_m = jax.random.key(7), 1e-3
    base = gdsmc.Conditions(uncertainty=0.2, noise_level=0.4, noise_std=jnp.array([0.3, 0.2]))
    cond = gdsmc.Conditions(
        uncertainty=0.2, noise_level=0.4, noise_std=jnp.array([0.3, 0.2]),
        measurement_std=MEASUREMENT_STD, measurement_sample_time=ts_m,
    )  # fmt: skip
    assert cond.random and gdsmc.Conditions(measurement_std=0.1).random
    t = (np.arange(4000) + 0.5) * ts_m

    def values(noise):
        return np.asarray(jax.vmap(noise)(jnp.asarray(t)))

    p0, _, d0, m0 = cond.draw(CARTS, key, 0)
    np.testing.assert_array_equal(p0.m, base.draw(CARTS, key, 0)[0].m)
    np.testing.assert_array_equal(values(d0), values(base.draw(CARTS, key, 0)[2]))
    n0, n1 = values(m0), values(cond.draw(CARTS, key, 1)[3])
    np.testing.assert_array_equal(n0, values(cond.draw(CARTS, key, 0)[3]))  # same key
    np.testing.assert_allclose(n0.std(axis=0), MEASUREMENT_STD, rtol=0.05)
    assert np.all(np.abs(n0.mean(axis=0)) < 4 * MEASUREMENT_STD / np.sqrt(len(t)))
    held = np.asarray(jax.vmap(m0)(jnp.asarray(t + 0.45 * ts_m)))
    np.testing.assert_array_equal(held, n0)  # one value per measurement sample time
    white = [n0[:, 0], n0[:, 1], n1[:, 0], values(d0)[:, 0]]
    corr = np.corrcoef(white)
    assert np.all(np.abs(corr[np.triu_indices(4, 1)]) < 0.1), corr
    # a scalar std needs n; the sample time defaults to the input noise's
    scalar = gdsmc.Conditions(noise_sample_time=0.01, measurement_std=0.05)
    assert scalar.measurement_sample_time == 0.01
    with pytest.raises(ValueError, match="measurement_std is a scalar; pass n"):
        scalar.draw(CARTS, key, 0)
    m = scalar.draw(CARTS, key, 0, n=2)[3]
    assert m.sample_time == 0.01
    np.testing.assert_allclose(m.std, [0.05, 0.05])


def test_measurement_noise_and_an_explicit_measurement_are_not_both_given():
    """Conditions' measurement noise with an explicit `measurement` is refused by
    Conditions.draw, sweep and Objective (before compiling), and a std of the wrong shape
    by sweep."""
    cond = gdsmc.Conditions(measurement_std=MEASUREMENT_STD)
    noise = gdsmc.noise_for_std(jnp.array([0.01, 0.01]), 0.01, jax.random.key(1))
    words = "a measurement_std and an explicit measurement were both given: pass one, not both"
    with pytest.raises(ValueError, match=f"^Conditions.draw: {words}$"):
        cond.draw(CARTS, jax.random.key(0), 0, measurement=noise)
    with pytest.raises(ValueError, match=f"^sweep: {words}$"):
        gdsmc.sweep(
            CARTS, CTRL, REF, T1, n=2, key=jax.random.key(0), conditions=cond, measurement=noise
        )
    with pytest.raises(ValueError, match=f"^Objective: {words}$"):
        gdsmc.Objective(CARTS, CTRL, REF, T1, conditions=cond, measurement=noise)
    three = gdsmc.Conditions(measurement_std=np.array([0.1, 0.1, 0.1]))
    with pytest.raises(ValueError, match=r"measurement_std must be a scalar or one std per"):
        gdsmc.sweep(CARTS, CTRL, REF, T1, n=2, key=jax.random.key(0), conditions=three)


def test_levels_are_array_leaves_and_only_kinds_are_static():
    """Conditions that differ only in their uncertainty or noise level have one pytree
    structure (hence one program: tests/test_sweep.py counts the compilations), the levels
    leaves; noise or none and perturbed or not stay static. Bad levels are still refused
    at construction, and a traced uncertainty counts as perturbing."""
    structure = jax.tree.structure
    assert structure(gdsmc.Conditions(0.1, 0.2)) == structure(gdsmc.Conditions(0.3, 0.6))
    assert structure(gdsmc.Conditions(0.1, 0.2)) != structure(gdsmc.Conditions(0.0, 0.2))
    assert structure(gdsmc.Conditions(0.1, 0.2)) != structure(gdsmc.Conditions(0.1, None))
    leaves = jax.tree.leaves(gdsmc.Conditions(0.3, 0.6, noise_std=jnp.array([0.1, 0.2])))
    np.testing.assert_array_equal(leaves[0], 0.3)
    np.testing.assert_array_equal(leaves[1], 0.6)
    assert gdsmc.Conditions(0.2).perturbs_plant and not gdsmc.Conditions(0.0).perturbs_plant
    assert gdsmc.Conditions(sampler=sampler).perturbs_plant
    assert jax.jit(lambda u: gdsmc.Conditions(uncertainty=u).perturbs_plant)(0.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(uncertainty=1.0), r"Conditions.uncertainty must be in \[0, 1\), got 1.0"),
        (dict(uncertainty=jnp.array([0.1, 0.2])), r"Conditions.uncertainty must be in \[0, 1\)"),
        (dict(uncertainty=True), r"Conditions.uncertainty must be in \[0, 1\), got True"),
        (dict(noise_level=jnp.array(-1.0)), "Conditions.noise_level must be None or >= 0"),
        (dict(noise_level="0.4"), "Conditions.noise_level must be None or >= 0, got '0.4'"),
        (dict(uncertainty=-0.1), r"Conditions.uncertainty must be in \[0, 1\), got -0.1"),
        (dict(noise_level=-0.5), "Conditions.noise_level must be None or >= 0, got -0.5"),
        (dict(noise_level=float("nan")), "Conditions.noise_level must be None or >= 0, got nan"),
        (dict(noise_sample_time=0.0), "Conditions.noise_sample_time must be > 0, got 0.0"),
        (dict(sampler=3), "Conditions.sampler must be a callable key -> plant, got 3"),
        (dict(measurement_std=-0.1), r"Conditions.measurement_std must be None or >= 0 .*-0.1"),
        (dict(measurement_std=[0.1, np.nan]), r"Conditions.measurement_std must be None or"),
        (dict(measurement_std="0.1"), r"Conditions.measurement_std must be None or .*'0.1'"),
        (dict(measurement_std=[[0.1]]), r"Conditions.measurement_std must be None or >= 0"),
        (dict(measurement_sample_time=0.0), "Conditions.measurement_sample_time must be > 0"),
        (dict(measurement_sample_time="1"), "Conditions.measurement_sample_time must be > 0"),
    ],
)
def test_conditions_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gdsmc.Conditions(**kwargs)


def test_plant_without_perturbed_or_wrong_sampler_is_refused_before_compiling():
    plain = NoPerturb(CARTS)
    with pytest.raises(ValueError, match="NoPerturb has no perturbed"):
        gdsmc.sweep(plain, CTRL, REF, T1, n=2, key=jax.random.key(0), uncertainty=0.1)
    with pytest.raises(ValueError, match="NoPerturb has no perturbed"):
        gdsmc.tune(plain, CTRL, REF, T1, steps=1, uncertainty=0.1, batch=2)

    def three_carts(key):
        return Carts(jnp.ones(3), jnp.ones(3), jnp.ones(3))

    wrong = gdsmc.Conditions(sampler=three_carts)
    with pytest.raises(ValueError, match=r"\(3, 3\) mass matrix, the nominal plant has \(2, 2\)"):
        gdsmc.sweep(CARTS, CTRL, REF, T1, n=2, key=jax.random.key(0), conditions=wrong)
    with pytest.raises(ValueError, match="state dimension differs"):
        gdsmc.Objective(CARTS, CTRL, REF, T1, conditions=wrong, batch=2)
    with pytest.raises(ValueError, match="not both"):
        gdsmc.sweep(
            CARTS, CTRL, REF, T1, n=2, key=jax.random.key(0), conditions=wrong, uncertainty=0.1
        )


def test_shorthand_with_conditions_and_noise_with_disturbance_are_refused():
    """A shorthand passed with conditions= is refused, the default sample time included when
    it is given; without conditions= the shorthands' sample time is Conditions' default. A
    noise_level with an explicit disturbance is refused by Objective (before the noise's
    calibration compiles anything) and by Conditions.draw, in the same words."""
    cond = gdsmc.Conditions(uncertainty=0.1)
    for ts in (0.005, 0.01):
        with pytest.raises(ValueError, match="sweep: pass either conditions= or"):
            gdsmc.sweep(
                CARTS, CTRL, REF, T1, n=2, key=jax.random.key(0), conditions=cond,
                noise_sample_time=ts,
            )  # fmt: skip
    shorthand = gdsmc.conditions.as_conditions("sweep", None, noise_level=0.4)
    assert shorthand.noise_sample_time == gdsmc.Conditions().noise_sample_time
    noise = gdsmc.noise_for_std(jnp.array([0.3, 0.2]), 0.01, jax.random.key(1))
    noisy = gdsmc.Conditions(noise_level=0.4)
    words = "a noise_level and an explicit disturbance were both given: pass one, not both"
    with pytest.raises(ValueError, match=f"^Objective: {words}$"):
        gdsmc.Objective(CARTS, CTRL, REF, T1, conditions=noisy, disturbance=noise)
    with pytest.raises(ValueError, match=f"^Conditions.draw: {words}$"):
        noisy.draw(CARTS, jax.random.key(0), 0, disturbance=noise)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(tunable=("lam", "Kp")), "tunable field 'Kp' is not an array field"),
        (dict(tunable=("lam.x",)), "tunable field 'lam.x' is not an array field"),
        (dict(gradient="adjoint"), "gradient must be one of .*, got 'adjoint'"),
        (dict(batch=0), "batch must be >= 1, got 0"),
        (dict(fd_step=-1e-5), "fd_step must be > 0"),
        (dict(conditions="noisy"), "conditions must be a gdsmc.Conditions"),
    ],
)
def test_objective_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gdsmc.Objective(CARTS, CTRL, REF, T1, **kwargs)


def test_objective_refuses_a_non_positive_gain():
    zero_k = gdsmc.SlidingModeController(lam=4.0, K=jnp.array([2.0, 0.0]), phi=0.05)
    with pytest.raises(ValueError, match=r"'K' must be > 0 to tune in log space, got \[2.0, 0.0\]"):
        gdsmc.Objective(CARTS, zero_k, REF, T1)


@pytest.fixture(scope="module")
def measured_sweep():
    """Two samples that differ only by their measurement noise; two samples with one
    explicit measurement noise (sample 1's) shared by both; sample 1 run by hand."""
    key = jax.random.key(5)
    cond = gdsmc.Conditions(measurement_std=MEASUREMENT_STD)
    drawn = gdsmc.sweep(CARTS, CTRL, REF, T1, n=2, key=key, conditions=cond, workers=1, **KW)
    noise = cond.draw(CARTS, key, 1)[3]
    shared = gdsmc.sweep(CARTS, CTRL, REF, T1, n=2, key=key, measurement=noise, workers=1, **KW)
    by_hand = gdsmc.simulate(CARTS, CTRL, REF, T1, measurement=noise, **KW)
    return noise, drawn, shared, by_hand


def test_sweep_draws_each_samples_measurement_noise(measured_sweep):
    """Nothing but the measurement noise varies, and the samples differ: sample 1 is
    `simulate` under the noise `Conditions.draw` gives it, run by hand (whose measured
    error is e + n(t) at the saved times)."""
    noise, drawn, _, traj = measured_sweep
    assert np.all(drawn.ok)
    cost = drawn.metrics["cost"]
    assert abs(cost[0] - cost[1]) > 1e-3 * cost[0]
    np.testing.assert_allclose(traj.e_measured - traj.e, jax.vmap(noise)(TS), atol=1e-14)
    np.testing.assert_allclose(cost[1], float(gdsmc.TrackingCost()(traj, REF)), rtol=1e-9)


def test_sweep_with_an_explicit_measurement_shares_it(measured_sweep):
    """An explicit `measurement=` is one realisation that every sample sees: both samples
    are the run by hand under it."""
    _, _, shared, traj = measured_sweep
    assert np.all(shared.ok)
    np.testing.assert_allclose(
        shared.metrics["cost"], float(gdsmc.TrackingCost()(traj, REF)), rtol=1e-9
    )


# --- the noise calibration, whatever the save grid ------------------------------------------


def test_calibration_is_the_time_rms_of_u_whatever_the_save_grid():
    """noise std = 0.4 × sqrt((1/t1) ∫ u² dt) over [0, t1], however unevenly the caller
    saves: with 40 points in [0, 0.05) and 12 in [0.05, 1], a mean over the saved
    samples weighted the first 50 ms 63 times as much as the rest (+19% and +51% here).
    The truth: the carts' loop written out by hand, ∫ u² dt as an extra state, integrated
    by scipy (DOP853, rtol 1e-12). (The module's t1: the robust tests' calibration
    program.)"""
    t1 = T1
    ts = np.concatenate([np.linspace(0.0, 0.05, 40, endpoint=False), np.linspace(0.05, t1, 12)])
    m, k, c, k3 = (np.asarray(x) for x in (CARTS.m, CARTS.k, CARTS.c, CARTS.k3))
    lam, K, phi, qf = 4.0, np.array([2.0, 2.0]), 0.05, np.asarray(REF.qf)

    def rhs(t, y):  # the certain case: u = D(-λ q̇) + bias - K tanh(S/φ), S = q̇ + λ(q - qf)
        q, qd = y[:2], y[2:4]
        bias = c * qd + k * q + k3 * q**3
        u = m * (-lam * qd) + bias - K * np.tanh((qd + lam * (q - qf)) / phi)
        return np.concatenate([qd, (u - bias) / m, u**2])

    sol = solve_ivp(rhs, (0.0, t1), np.zeros(6), "DOP853", rtol=1e-12, atol=1e-14)
    truth = 0.4 * np.sqrt(sol.y[4:, -1] / t1)
    cal = gdsmc.Conditions(noise_level=0.4).calibrated(CARTS, CTRL, REF, t1, ts=ts)
    noise = gdsmc.relative_noise(CARTS, CTRL, REF, t1, level=0.4, ts=ts)
    print(f"calibrated {np.asarray(cal.noise_std)}, scipy {truth}")
    np.testing.assert_allclose(cal.noise_std, truth, rtol=1e-5)
    np.testing.assert_allclose(noise.std, truth, rtol=1e-5)


# --- sweeps and robust tuning on the user's plant -------------------------------------------


ROBUST = dict(batch=3, steps=2, key=jax.random.key(11), progress=False, workers=1, **KW)
ROBUST_CONDITIONS = gdsmc.Conditions(uncertainty=0.3, noise_level=0.4)


def at_gains(lam, K):
    """CTRL at gains (lam, K), arrays as tune's iterates hold them (one program for all)."""
    return eqx.tree_at(lambda c: (c.lam, c.K), CTRL, (jnp.asarray(lam), jnp.asarray(K)))


@pytest.fixture(scope="module", params=["perturbed", "sampler"])
def plant_sweep(request):
    """The user's plant swept: perturbed, under the robust tests' input noise at CTRL's
    gains as tune's iterates hold them (the robust tests' sweeps' program), or drawn by
    `sampler` under CTRL."""
    ctrl = CTRL
    if request.param == "perturbed":
        cond = ROBUST_CONDITIONS.calibrated(CARTS, CTRL, REF, T1, **KW)
        ctrl = at_gains(np.full(2, 4.0), np.asarray(CTRL.K))
    else:
        cond = gdsmc.Conditions(sampler=sampler)
    key = jax.random.key(11)
    n = ROBUST["batch"]
    res = gdsmc.sweep(CARTS, ctrl, REF, T1, n=n, key=key, conditions=cond, workers=1, **KW)
    return request.param, ctrl, cond, key, res


def test_user_plant_sweeps(plant_sweep):
    """Every sample solves; samples differ; sample 2 is the closed loop on the drawn
    plant (under its drawn input noise, if any) with the nominal model, run by hand."""
    name, ctrl, cond, key, res = plant_sweep
    assert np.all(res.ok), name
    rms = res.metrics["rms_error"]
    assert np.all(np.isfinite(rms)) and np.ptp(rms) > 1e-6 * np.max(rms)
    plant, model, noise, _ = cond.draw(CARTS, key, 2)
    assert model is CARTS and (noise is None) == (name == "sampler")
    traj = gdsmc.simulate(plant, ctrl, REF, T1, model=CARTS, disturbance=noise, **KW)
    by_hand = gdsmc.TrackingCost()(traj, REF)
    np.testing.assert_allclose(res.metrics["cost"][2], float(by_hand), rtol=1e-9)


@pytest.fixture(scope="module")
def resampled():
    rule = gdsmc.ArmijoDescent()  # its gradient program is the fixed-sample run's
    return gdsmc.tune(CARTS, CTRL, REF, T1, conditions=ROBUST_CONDITIONS, optimizer=rule, **ROBUST)


def test_user_plant_robust_tunes(resampled):
    """Two steps of robust tuning on the user's perturbed plants with 40% input noise: the
    iterate moves, and iteration k's batch is exactly `sweep(n=batch, key=fold_in(key,
    k))`'s samples at iteration k's gains, with the noise calibrated once at the initial
    gains: checked at the start (k = 0) and after the first accepted step (k = 1: the
    Armijo rule compares its trial on batch 0, then evaluates batch 1). With
    `test_user_plant_sweeps` (a sweep's sample is the drawn plant under the nominal model,
    run by hand) this pins tune's controller model to the nominal plant. (One condition
    model: tune and sweep draw through the same `Conditions.draw`, whose `sampler` path
    `test_user_plant_sweeps` checks.)"""
    r = resampled
    assert r.message == "completed 2 iterations", r.message
    assert np.all(np.isfinite(r.history["cost"]))
    for name in ("lam", "K"):
        g = r.history[name]
        assert np.all(np.isfinite(g)) and np.all(g > 0), name
        assert not np.array_equal(g[-1], g[0]), name  # it moved
    calibrated = ROBUST_CONDITIONS.calibrated(CARTS, CTRL, REF, T1, **KW)
    for k in (0, 1):
        ctrl = at_gains(r.history["lam"][k], r.history["K"][k])
        res = gdsmc.sweep(
            CARTS, ctrl, REF, T1, n=ROBUST["batch"], key=jax.random.fold_in(ROBUST["key"], k),
            conditions=calibrated, workers=1, **KW,
        )  # fmt: skip
        assert np.all(res.ok)
        mean = float(np.mean(res.metrics["cost"]))
        print(f"iteration {k}: tune {r.history['cost'][k]:.12g}, sweep {mean:.12g}")
        np.testing.assert_allclose(r.history["cost"][k], mean, rtol=1e-6)


def test_robust_tuning_fixed_sample_is_deterministic(resampled):
    """resample=False keeps one sample: with the gains held (learning rate 0), every
    iteration evaluates exactly the same objective, whose first sample is the resampled
    run's first one; `resample` and the optimizer live outside the compiled objective, so
    nothing is retraced (the resampled run traced the gradient and the line search's
    cost-only program)."""
    r = gdsmc.tune(
        CARTS, CTRL, REF, T1, conditions=ROBUST_CONDITIONS, resample=False,
        optimizer=optax.sgd(0.0), **ROBUST,
    )  # fmt: skip
    assert np.all(np.isfinite(r.history["cost"]))
    np.testing.assert_array_equal(r.history["cost"], np.full(3, r.initial_cost))
    assert resampled.traces <= 2 and r.traces == 0
    np.testing.assert_allclose(r.initial_cost, resampled.initial_cost, rtol=1e-12)


# --- the objective in a user's own loop -------------------------------------------------------


def test_objective_in_an_optax_loop_matches_finite_differences():
    """The README's ten-line loop: `Objective.value_and_grad` inside optax.adam lowers the
    cost; the gradient agrees with central differences of the cost; and
    `controller(params)` puts the gains where the params say (log space). (Every cost is
    value_and_grad's: one program, which the checkpoint test's tune runs too.)"""
    obj = gdsmc.Objective(CARTS, CTRL, REF, T1, gradient="reverse", **KW)
    params = obj.params
    np.testing.assert_allclose(np.exp(params["K"]), [2.0, 2.0])
    c0, g = obj.value_and_grad(params)
    d = {"lam": np.array([0.3, -0.2]), "K": np.array([0.5, 0.1])}
    h = 1e-4
    plus = obj.value_and_grad({p: params[p] + h * d[p] for p in params})[0]
    minus = obj.value_and_grad({p: params[p] - h * d[p] for p in params})[0]
    directional = sum(float(np.vdot(g[p], d[p])) for p in params)
    assert abs(directional - (plus - minus) / (2 * h)) < 1e-5 * abs(directional)

    opt = optax.adam(0.1)
    state = opt.init(params)
    for k in range(8):  # the promotion rule is part of a program's key: only optax's steps
        c, g = obj.value_and_grad(params, jax.random.key(k))
        with jax.numpy_dtype_promotion("standard"):  # optax's adam mixes int32 and float
            updates, state = opt.update(g, state, params)
            params = optax.apply_updates(params, updates)
    assert obj.value_and_grad(params)[0] < 0.8 * c0
    np.testing.assert_allclose(obj.controller(params).K, np.exp(params["K"]), rtol=1e-15)


def test_bounded_parameters_are_tuned_through_a_logit():
    """A module that declares `intervals` has that parameter tuned inside the interval:
    the unbounded value is the logit, and any value maps back inside."""

    class Bounded(gdsmc.SlidingModeController):
        intervals = {"phi": (0.01, 0.1)}

    ctrl = Bounded(lam=4.0, K=jnp.array([2.0, 2.0]), phi=0.05)
    obj = gdsmc.Objective(CARTS, ctrl, REF, T1, tunable=("phi",))
    x = obj.params["phi"]
    np.testing.assert_allclose(x, np.log((0.05 - 0.01) / (0.1 - 0.05)) * np.ones(2), rtol=1e-12)
    for v in (-50.0, 0.0, 50.0):
        phi = np.asarray(obj.controller({"phi": jnp.full(2, v)}).phi)
        assert np.all((phi >= 0.01) & (phi <= 0.1))
    with pytest.raises(ValueError, match=r"inside \(0.01, 0.1\), got \[0.5\]"):
        gdsmc.Objective(
            CARTS, Bounded(lam=4.0, K=2.0, phi=jnp.array([0.5])), REF, T1, tunable=("phi",)
        )


def test_corrupt_and_foreign_checkpoints_are_refused(tmp_path):
    """(optax's sgd as the rule: its steps run the optax loop's gradient program.)"""
    path = tmp_path / "run.ckpt"
    run = dict(steps=1, progress=False, workers=1, checkpoint=path, optimizer=optax.sgd(0.01))
    run.update(KW)
    gdsmc.tune(CARTS, CTRL, REF, T1, gradient="reverse", **run)
    header = gdsmc.checkpoint.read_header(path)
    assert header["iteration"] == 1 and header["tunable"] == ["lam", "K"]
    with pytest.raises(ValueError, match=r"run.ckpt is for another problem: it tunes"):
        gdsmc.tune(CARTS, CTRL, REF, T1, tunable=("K",), resume=True, gradient="reverse", **run)
    path.write_bytes(path.read_bytes()[:-20])  # truncated
    with pytest.raises(ValueError, match=r"run.ckpt is not a readable gdsmc tune checkpoint"):
        gdsmc.tune(CARTS, CTRL, REF, T1, resume=True, gradient="reverse", **run)
    path.write_bytes(b"\x80\x04pickle")
    with pytest.raises(ValueError, match=r"does not start with the gdsmc tune checkpoint"):
        gdsmc.tune(CARTS, CTRL, REF, T1, resume=True, gradient="reverse", **run)
