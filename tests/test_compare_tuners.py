"""experiments/compare_tuners.py and its harness (experiments/tuners_harness.py) on tiny
budgets: what the harness counts (evaluations and wall time, against counters of its own),
that every tuner improves on the start of a tiny problem, the reading of a trace, and the
config refused before anything compiles. Not the numbers: a full run takes hours.

Compile budget: one tiny closed loop (q̈ = F on two coordinates, 0.3 s, 7 saved points,
4 gains), whose value, forward-mode gradient, residual Jacobian and one batch shape serve
every tuner: the populations are 10, so CMA-ES, PSO and the finite-difference gradient
(9 points) all run groups of 5 rows on 2 workers. The counting checks use a numpy
objective (no closed loop to compile).
"""

import importlib
import time

import compare_tuners as ct
import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
import tuners_harness as H

import gdsmc


class UnitMasses(eqx.Module):
    """q̈ = F on two coordinates."""

    def mass_matrix(self, q):
        return jnp.eye(2, dtype=q.dtype)

    def bias(self, q, qd):
        return jnp.zeros_like(q)

    def input_matrix(self, q):
        return jnp.eye(2, dtype=q.dtype)


T1 = 0.3
TINY = H.Problem(
    "tiny",
    UnitMasses(),
    gdsmc.SlidingModeController(lam=0.8, K=jnp.full(2, 0.05), phi=0.5),
    gdsmc.Step(jnp.zeros(2), jnp.array([0.1, -0.05])),
    T1,
    ("lam", "K"),
    gdsmc.TrackingCost(),
    simulate={"ts": np.linspace(0.0, T1, 7)},
)
SETTINGS = H.Settings(population=10)
EVALS = 45


# --- a numpy objective, counted independently of the harness --------------------------------


class Quadratic:
    """J(x) = 1 + |x - x0 - 1|² on 5 unbounded parameters, with the methods the harness
    calls, counting the points it computes. Building it takes `BUILD_S`."""

    BUILD_S = 0.05
    workers = 2

    def __init__(self, counter):
        time.sleep(self.BUILD_S)
        self.counter = counter
        self.params = {"a": jnp.zeros(5)}

    def _j(self, X):
        return 1.0 + np.sum((np.atleast_2d(X) - 1.0) ** 2, axis=1)

    def values(self, batch, key):
        X = np.asarray(batch["a"])
        self.counter.append(len(X))
        return self._j(X), np.ones(len(X), bool)

    def evaluate_value(self, params, key=None):
        self.counter.append(1)
        return float(self._j(np.asarray(params["a"]))[0]), True


class QuadraticProblem(H.Problem):
    def objective(self, **kwargs):
        return Quadratic(self.simulate["counter"])


def _quadratic_run(name, evaluations=50):
    counter = []
    prob = QuadraticProblem("quadratic", None, None, None, 1.0, ("a",), None,
                            simulate={"counter": counter})  # fmt: skip
    res = H.run_tuner(prob, name, 0, H.Budget(60.0, evaluations), SETTINGS, fresh_compile=False)
    return res, counter


@pytest.mark.parametrize("name", ["spsa", "cma-es", "pso", "tpe"])
def test_harness_counts_every_point_and_time_of_a_counted_objective(name):
    """The evaluations the harness reports are the points the objective computed, each
    call's points at one time that never decreases; the clock starts before the objective
    is built; the run stops at the first call past its budget of 50, and its wall time
    covers every record."""
    if name != "spsa":
        pytest.importorskip("evosax" if name in ("cma-es", "pso") else "optuna")
    res, counter = _quadratic_run(name)
    t, evals = res.trace["t"], res.trace["evals"]
    assert res.message == "budget spent"
    assert evals[-1] == sum(counter) and t.size == sum(counter)
    assert np.all(np.diff(evals) == 1) and np.all(np.diff(t) >= 0)
    # the last call started below the budget and ended at or past it
    assert evals[-1] - counter[-1] < 50 <= evals[-1]
    assert len(np.unique(t)) == len(counter)  # a call's points share its end time
    assert t[0] >= Quadratic.BUILD_S and res.wall >= t[-1]
    j = 1.0 + np.sum((res.best_x - 1.0) ** 2)
    assert res.best_cost == pytest.approx(j) and res.best_cost < 6.0  # J at the start: 6


def test_budget_in_seconds_stops_the_run():
    """A 0.2 s budget: the last call started before 0.2 s (after the one before it ended),
    the check that stopped the run came at or after 0.2 s."""
    counter = []
    prob = QuadraticProblem("quadratic", None, None, None, 1.0, ("a",), None,
                            simulate={"counter": counter})  # fmt: skip
    res = H.run_tuner(prob, "spsa", 0, H.Budget(0.2, 10**9), SETTINGS, fresh_compile=False)
    ends = np.unique(res.trace["t"])
    assert res.message == "budget spent" and len(ends) == len(counter) >= 2
    assert ends[-2] < 0.2 <= res.wall
    assert sum(counter) == res.trace["evals"][-1]


# --- the tiny closed loop ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny():
    """Every tuner that runs here on `TINY`, EVALS evaluations each, with Objective's
    evaluations counted below the harness (the points: 1 per value, 1 per exact gradient
    or residual Jacobian, 2P + 1 per finite-difference one)."""
    names, _ = H.available(list(H.TUNERS))
    base = gdsmc.objective.Objective
    counts = []

    def counting(method, derivatives):
        def counted(self, params, key=None):
            p = sum(np.size(v) for v in params.values())
            counts.append(2 * p + 1 if derivatives and self.mode == "fd" else 1)
            return method(self, params, key)

        return counted

    def counted_batch(self, params_batch, key=None):
        counts.append(len(next(iter(params_batch.values()))))
        return base_values(self, params_batch, key)

    base_values = base.values
    obj = TINY.objective(gradient="fd")
    j0 = obj.value(obj.params, TINY.eval_key)
    budget = H.Budget(600.0, EVALS)
    results, counted_points = {}, {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(base, "evaluate", counting(base.evaluate, True))
        mp.setattr(base, "evaluate_residuals", counting(base.evaluate_residuals, True))
        mp.setattr(base, "evaluate_value", counting(base.evaluate_value, False))
        mp.setattr(base, "values", counted_batch)
        for name in names:
            counts.clear()
            results[name] = H.run_tuner(TINY, name, 0, budget, SETTINGS, fresh_compile=False)
            counted_points[name] = sum(counts)
    return {"j0": j0, "results": results, "counted": counted_points}


def test_every_tuner_improves_on_the_start_of_a_tiny_problem(tiny):
    """Each tuner's best cost, within EVALS evaluations, is below the start's, and is the
    cost of its best point (the controller the sweep gets)."""
    obj = TINY.objective(gradient="fd")
    assert {"default", "adam", "fd", "spsa"} <= set(tiny["results"])
    for name, res in tiny["results"].items():
        assert res.best_cost < tiny["j0"], (name, res.best_cost, tiny["j0"], res.message)
        again = obj.value(H.unflatten(obj, res.best_x), TINY.eval_key)
        assert again == pytest.approx(res.best_cost, rel=1e-9), name


def test_evaluations_are_counted_as_objective_saw_them(tiny):
    """Every tuner's count, `gdsmc.tune`'s rejected trials included, is what Objective
    computed (each finite-difference gradient 2P + 1 = 9 points), in records whose times
    never decrease, populations and optuna's trials (`Objective.values`) included; tune's
    Objective is gdsmc's again afterwards."""
    for name, res in tiny["results"].items():
        assert res.trace["evals"][-1] == tiny["counted"][name], name
        assert np.all(np.diff(res.trace["t"]) >= 0), name
    assert np.all(np.diff(tiny["results"]["fd"].trace["evals"]) == 9)
    assert importlib.import_module("gdsmc.tune").Objective is gdsmc.Objective


def test_a_population_is_one_batch(tiny):
    """CMA-ES and PSO: every generation's 10 points end at one time (one batch call)."""
    for name in {"cma-es", "pso"} & set(tiny["results"]):
        t = tiny["results"][name].trace["t"]
        sizes = np.unique(t, return_counts=True)[1]
        assert np.all(sizes == SETTINGS.population), (name, sizes)


# --- reading a trace ---------------------------------------------------------------------------

TRACE = {
    "t": np.array([1.0, 1.0, 2.0, 3.0, 5.0]),
    "evals": np.array([1, 2, 3, 12, 13]),
    "cost": np.array([4.0, np.nan, 3.0, 5.0, 1.0]),
}


def test_reach_and_curves_read_the_best_cost_so_far():
    """By hand: best so far 4, 4, 3, 3, 1 (a failed evaluation changes nothing)."""
    np.testing.assert_array_equal(H.best_so_far(TRACE["cost"]), [4, 4, 3, 3, 1])
    assert H.reach(TRACE, 3.5) == (2.0, 3.0)
    assert H.reach(TRACE, 1.0) == (5.0, 13.0)
    assert H.reach(TRACE, 0.5) == (np.inf, np.inf)
    grid = [0.5, 1.0, 2.5, 5.0, 6.0]
    np.testing.assert_array_equal(H.on_grid(TRACE, "t", grid), [np.nan, 4, 3, 1, np.nan])
    np.testing.assert_array_equal(H.on_grid(TRACE, "evals", [2, 11, 12]), [4, 3, 3])
    np.testing.assert_array_equal(H.on_grid(TRACE, "t", [6.0, 8.0], until=7.0), [1, np.nan])


def test_band_holds_the_start_before_a_run_and_its_best_after():
    """J0 = 8; TRACE and a run of evaluations at 1.5 s (cost 6) and 2.5 s (best 4): before
    1.5 s the second holds the start (J/J0 = 1), from 2.5 s to TRACE's end its 4; past both
    ends, nothing."""
    late = {"t": np.array([1.5, 2.5]), "evals": np.array([1, 2]), "cost": np.array([6.0, 4.0])}
    runs = [H.Result("x", 0, TRACE, None, 1.0, "", 5.0), H.Result("x", 1, late, None, 4.0, "", 2.5)]
    med, lo, hi = H.band(runs, "t", [1.0, 2.0, 4.0, 5.0, 6.0], j0=8.0)
    np.testing.assert_array_equal(med * 8, [6.0, 4.5, 3.5, 2.5, np.nan])
    np.testing.assert_array_equal(lo * 8, [4.0, 3.0, 3.0, 1.0, np.nan])
    np.testing.assert_array_equal(hi * 8, [8.0, 6.0, 4.0, 4.0, np.nan])


def test_time_to_a_mark_is_the_median_over_seeds():
    """Three seeds reaching cost 3 at 2, 4 and 8 s: the median 4 s; two of three never
    reaching cost 1: not reached."""
    runs = [
        H.Result("x", s, {**TRACE, "t": TRACE["t"] * f}, None, 1.0, "", 5.0)
        for s, f in enumerate((1, 2, 4))
    ]
    assert ct._median_time(runs, 3.0) == "4 s (3)"
    runs[1] = H.Result("x", 1, {**TRACE, "cost": TRACE["cost"] + 5}, None, 6.0, "", 5.0)
    runs[2] = runs[1]
    assert ct._median_time(runs, 1.0) == "— (1/3)"


# --- the registry and the config ---------------------------------------------------------------


class _Rule:
    pass


def test_a_step_rule_slot_runs_once_gdsmc_has_the_class(monkeypatch):
    cls_name = H.RULE_SLOTS["lm"][0]
    monkeypatch.delattr(gdsmc, cls_name, raising=False)
    names, skipped = H.available(["lm", "adam"])
    assert names == ["adam"] and cls_name in skipped["lm"]
    monkeypatch.setattr(gdsmc, cls_name, _Rule, raising=False)
    assert H.available(["lm", "adam"]) == (["lm", "adam"], {})


@pytest.mark.parametrize(
    "argv, field",
    [
        (["--seeds", "0"], "seeds"),
        (["--t1", "0"], "t1"),
        (["--saves", "1"], "saves"),
        (["--max-steps", "0"], "max_steps"),
        (["--budget.seconds", "-1"], "budget.seconds"),
        (["--budget.evaluations", "0"], "budget.evaluations"),
        (["--settings.sigma0", "0"], "settings.sigma0"),
        (["--settings.population", "1"], "settings.population"),
        (["--sweep.uncertainty", "1"], "sweep.uncertainty"),
        (["--tuners", "default", "nelder-mead"], "tuners"),
    ],
)
def test_bad_config_is_refused_naming_the_field(argv, field):
    cfg = ct.common.load_config(ct.Config, argv)
    with pytest.raises(ValueError, match=rf"invalid config: {field} = "):
        ct.resolve(cfg)


def test_quick_shrinks_the_protocol():
    cfg = ct.resolve(ct.common.load_config(ct.Config, ["--quick"]))
    assert (cfg.problems, cfg.starts, cfg.seeds, cfg.t1) == (("arm",), ("poor",), 1, 1.0)
    assert cfg.budget.evaluations == 40 and cfg.max_steps == 5_000 and not cfg.fresh_compile
