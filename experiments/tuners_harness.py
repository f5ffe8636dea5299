"""The tuner showdown's harness: every tuner on the same problem, start, parameters, budget
and seeds, every evaluation of the cost recorded with its wall-clock time.

A problem (`Problem`) is a `gdsmc.Objective`'s arguments: the plant, the controller at the
start, the step test, the tuned paths, the cost and the Monte-Carlo conditions. Every
tuner searches the same space, the Objective's unbounded parameters (`Objective.params`:
log of a positive gain, logit inside a declared interval), flattened in
`jax.flatten_util.ravel_pytree` order, from the same start.

What is counted (`Trace`), for every tuner alike:

- an evaluation is one point at which J was computed: `value` counts 1; a value with its
  exact gradient (forward or reverse mode) counts 1; a central finite-difference gradient
  counts its 2P + 1 points (P parameters); a population of P points counts P;
- its time is the wall clock from the start of the tuner's run (before its `Objective` is
  built: the noise calibration, every compilation and each library's own overhead count)
  to the end of the call that computed it; a batch's points share its end time;
- a tuner stops at the first evaluation it asks for past its budget (`Budget`: seconds
  and evaluations, whichever comes first); the evaluation in flight then still counts.

`gdsmc.tune` builds its Objective itself and reports accepted iterates only
(`TuneResult.history`; `callback` runs after accepted steps), so it cannot tell how many
trials it evaluated: the harness counts them by running `tune` with a counting subclass of
`Objective` in `gdsmc.tune`'s namespace (`_counting_tune`), which records each call of
`evaluate` (value and gradient), `evaluate_residuals` (value, residuals and their
Jacobian, for Levenberg–Marquardt: one evaluation with derivatives, as the gradient) and
`evaluate_value` (value alone: line-search trials on resampled batches), and raises
`BudgetSpent` when the budget is spent.

A population is one vmapped batch through the Objective (`batch_values`), split into one
group per worker side by side, as `Objective`'s finite differences are. The robust
problem's conditions are one fixed batch (`tune(resample=False)`, the sample-average
approximation): the same function of the parameters for every tuner and evaluation, so
costs compare across tuners; the tuned controllers then meet fresh conditions in a sweep.

Tuners (`TUNERS`, one entry each; `available` says which run here):

- gdsmc's step rules through `gdsmc.tune` with exact gradients: `default` (tune's default
  step rule for the cost), `adam` (`optax.adam(0.1)`), and one slot per gdsmc step rule
  class (`RULE_SLOTS`: `armijo`, `lm`, `lbfgs`, `adam-schedule`), built with its defaults,
  run when gdsmc has the class and it is not the default already;
- estimated gradients: `fd`, `gdsmc.ArmijoDescent` on central finite differences
  (`gradient="fd"`: the paper's descent), and `spsa` (Spall's simultaneous perturbation
  with his standard gain sequences, `spsa`);
- derivative-free: `cma-es` and `pso` from evosax, `tpe` (and `gp`, Bayesian optimisation,
  when torch is installed: optuna's GPSampler needs it) from optuna.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import importlib.util
import math
import time
from collections.abc import Callable

import numpy as np

# The poor start of tests/test_tune.py (issue 15's): λ = 0.8, K = 0.05 on every coordinate,
# φ = 0.5.
POOR = {"lam": 0.8, "K": 0.05, "phi": 0.5}
PROBLEMS = ("arm", "robust", "fast-terminal", "n12")
STARTS = ("poor", "trial")
PROBLEM_LABELS = {
    "arm": "(a) paper's arm, 12 gains",
    "robust": "(b) robust: 4 perturbed noisy arms",
    "fast-terminal": "(c) fast-terminal + exponential, 30",
    "n12": "(d) N = 12 arm, 48 gains",
}
# gdsmc's step rules by class name: tuner name -> (the gdsmc class the slot runs with its
# defaults, once gdsmc has it; label). A new rule is one line here.
RULE_SLOTS = {
    "armijo": ("ArmijoDescent", "ArmijoDescent (gdsmc)"),
    "lm": ("LevenbergMarquardt", "Levenberg–Marquardt (gdsmc)"),
    "lbfgs": ("LBFGS", "L-BFGS (gdsmc)"),
    "adam-schedule": ("ScheduledAdam", "adam with a schedule (gdsmc)"),
}


class BudgetSpent(Exception):
    """Raised at a tuner's first evaluation past its budget."""


class StartFails(Exception):
    """The problem's closed loop fails at the start (no tuner can start there): the poor
    start of the robust problem, whose gains hold no ±20% perturbed arm."""


@dataclasses.dataclass(frozen=True)
class Budget:
    """A tuner run's budget: it stops at the first evaluation asked for once `seconds` of
    wall time have passed or `evaluations` have been made."""

    seconds: float
    evaluations: int


@dataclasses.dataclass(frozen=True)
class Settings:
    """The tuners' own settings (the libraries' recommended ones where they have them)."""

    sigma0: float = 0.5
    """CMA-ES's initial step and PSO's first spread, in log-gain units"""
    box: float = 4.0
    """optuna's search box: start ± box on each unbounded coordinate (e⁴ ≈ 55x a gain)"""
    spsa_c: float = 0.1
    """SPSA's perturbation c, log-gain units"""
    spsa_step: float = 0.5
    """SPSA's first (and largest) step on a coordinate, log-gain units"""
    population: int | None = None
    """CMA-ES's and PSO's population (None: each one's recommended size)"""
    steps: int = 100_000
    """iteration cap of every tuner (the budget stops them first)"""


# --- problems ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """A tuning problem, given to every tuner alike: `objective()` builds its
    `gdsmc.Objective`, `tune(...)` runs `gdsmc.tune` on the same arguments; the conditions'
    batch is the one of `key` at iteration 0 (`eval_key`)."""

    name: str
    plant: object
    controller: object
    reference: object
    t1: float
    tunable: tuple[str, ...]
    cost: object
    conditions: object = None
    batch: int | None = None
    key: object = None
    simulate: dict = dataclasses.field(default_factory=dict)

    @property
    def eval_key(self):
        import jax

        key = jax.random.key(0) if self.key is None else self.key
        return jax.random.fold_in(key, 0)  # tune's batch with resample=False

    def objective(self, **kwargs):
        import gdsmc

        return gdsmc.Objective(
            self.plant, self.controller, self.reference, self.t1, cost=self.cost,
            tunable=self.tunable, conditions=self.conditions, batch=self.batch,
            **self.simulate, **kwargs,
        )  # fmt: skip

    def tune(self, **kwargs):
        import gdsmc

        return gdsmc.tune(
            self.plant, self.controller, self.reference, self.t1, cost=self.cost,
            tunable=self.tunable, conditions=self.conditions, batch=self.batch, key=self.key,
            resample=False, progress=False, **self.simulate, **kwargs,
        )  # fmt: skip


def start_controller(family: str, start: str, n: int):
    """The controller at `start` ("poor": `POOR`; "trial": the experiments' trial-and-error
    gains) for the paper's SMC (`family="paper"`, n coordinates) or the fast-terminal +
    exponential family of experiments/compare_controllers.py (its β, γ and k = K/φ/5 rule
    kept at the poor start)."""
    import jax.numpy as jnp

    import gdsmc

    if start not in STARTS:
        raise ValueError(f"invalid start {start!r}: one of {STARTS}")
    half = n // 2
    if start == "poor":
        lam, K, phi = POOR["lam"], jnp.full(n, POOR["K"]), POOR["phi"]
    else:
        lam, K, phi = 5.0, jnp.asarray([50.0] * half + [1.0] * half), 0.2
    if family == "paper":
        return gdsmc.SlidingModeController(lam, K, phi)
    return gdsmc.SlidingModeController(
        surface=gdsmc.FastTerminalSurface(lam, 2.0, 0.6),
        reaching=gdsmc.ExponentialRate(K, K / phi / 5, phi),
    )


def problem(
    name: str, start: str, t1: float = 3.0, saves: int = 101, max_steps: int = 20_000
) -> Problem:
    """Problem `name` (`PROBLEMS`) from `start` (`STARTS`): the step test over [0, t1]
    saved at `saves` points, `TrackingCost()` (the robust problem without its chattering
    term: under 40% noise it measures the noise, as in experiments/robustness_sweep.py).
    A solve past `max_steps` steps (10x that with the robust problem's noise) fails: a
    trial at wild gains makes the loop stiff, and at simulate's default budget (500,000
    steps) one such solve took minutes of a tuner's budget; the nominal 3 s step takes a
    few hundred, the noisy one ~30,000 (benchmarks/README.md's 10 s run: 100,181).

    (a) "arm": the paper's arm (gdsmc's default 3 modules), λ and K: 12 gains, nominal.
    (b) "robust": the same on 4 conditions per evaluation, each a ±20% perturbed arm
        with 40% input noise (`gdsmc.Conditions(uncertainty=0.2, noise_level=0.4)`), the
        controller on the nominal model.
    (c) "fast-terminal": fast-terminal surface + exponential reaching law, λ, β, γ, K, k:
        30 parameters (experiments/compare_controllers.py's paths).
    (d) "n12": the same continuum in 12 modules (`gdsmc.ArmParams.uniform(12)`, the step of
        experiments/more_modules.py: the same tip target), λ and K: 48 gains.
    """
    import jax
    import more_modules

    import gdsmc

    if name not in PROBLEMS:
        raise ValueError(f"invalid problem {name!r}: one of {PROBLEMS}")
    steps = max_steps * (10 if name == "robust" else 1)
    sim = {"ts": np.linspace(0.0, t1, saves), "max_steps": steps}
    arm = gdsmc.ContinuumArm(gdsmc.ArmParams.uniform(12)) if name == "n12" else gdsmc.ContinuumArm()
    ref = more_modules.body_step(arm) if name == "n12" else gdsmc.default_step(arm)
    n = ref.q0.shape[0]
    family = "fast" if name == "fast-terminal" else "paper"
    ctrl = start_controller(family, start, n)
    tunable = ("lam", "K")
    if family == "fast":
        tunable = ("surface.lam", "surface.beta", "surface.gamma", "reaching.K", "reaching.k")
    if name != "robust":
        return Problem(name, arm, ctrl, ref, t1, tunable, gdsmc.TrackingCost(), simulate=sim)
    return Problem(
        name, arm, ctrl, ref, t1, tunable, gdsmc.TrackingCost(w_chatter=0.0),
        conditions=gdsmc.Conditions(uncertainty=0.2, noise_level=0.4), batch=4,
        key=jax.random.key(5), simulate=sim,
    )  # fmt: skip


# --- counting -----------------------------------------------------------------------------------


class Trace:
    """Every evaluation of one tuner run: per call, its end time `t` (s since `start()`),
    the points it computed `n`, and the lowest cost among them `cost` (NaN: failed); the
    best point so far `best_x` (flat) and its cost `best_cost`."""

    def __init__(self, budget: Budget):
        self.budget = budget
        self.t, self.n, self.cost = [], [], []
        self.best_cost, self.best_x = math.inf, None
        self.count = 0
        self.start()

    def start(self):
        self.t0 = time.perf_counter()

    def check(self):
        """`BudgetSpent` once the budget is spent: called before each evaluation."""
        if self.count >= self.budget.evaluations or self.elapsed() >= self.budget.seconds:
            raise BudgetSpent

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def add(self, costs, xs, points: int = 1):
        """Record a call's costs (NaN where failed) at the points `xs` (flat rows), each
        cost standing for `points` evaluations (a finite-difference gradient's 2P + 1)."""
        t = self.elapsed()
        for c, x in zip(np.asarray(costs, float), np.asarray(xs, float), strict=True):
            self.t.append(t)
            self.n.append(points)
            self.cost.append(c)
            self.count += points
            if np.isfinite(c) and c < self.best_cost:
                self.best_cost, self.best_x = float(c), x.copy()

    def arrays(self) -> dict:
        return {
            "t": np.asarray(self.t),
            "evals": np.cumsum(np.asarray(self.n, dtype=np.int64)),
            "cost": np.asarray(self.cost),
        }


def flat(params) -> np.ndarray:
    """The unbounded parameters as one vector, in `ravel_pytree` order."""
    from jax.flatten_util import ravel_pytree

    return np.asarray(ravel_pytree({p: np.asarray(v) for p, v in params.items()})[0])


def unflatten(obj, x) -> dict:
    """The flat vector `x` as `obj.params`' dict."""
    from jax.flatten_util import ravel_pytree

    return ravel_pytree(obj.params)[1](np.asarray(x))


def batch_values(obj, X, key) -> np.ndarray:
    """J at the rows of X (flat unbounded parameters), NaN where a solve failed:
    `Objective.values` (vmapped batches, one group per worker side by side)."""
    import jax
    from jax.flatten_util import ravel_pytree

    X = np.atleast_2d(np.asarray(X, dtype=float))
    costs, _ = obj.values(jax.vmap(ravel_pytree(obj.params)[1])(X), key)
    return np.asarray(costs, float)


class Evaluator:
    """What a harness-driven tuner calls: J at flat points, each call counted in `trace`
    (and refused with `BudgetSpent` past the budget)."""

    def __init__(self, obj, key, trace: Trace):
        self.obj, self.key, self.trace = obj, key, trace
        self.x0 = flat(obj.params)

    def values(self, X) -> np.ndarray:
        self.trace.check()
        costs = batch_values(self.obj, X, self.key)
        self.trace.add(costs, np.atleast_2d(X))
        return costs

    def value(self, x) -> float:
        return float(self.values(np.asarray(x)[None])[0])


# Objective's evaluations, as `tune` calls them: method -> whether it takes derivatives
# (then 2P + 1 points in finite-difference mode, else one).
COUNTED = {"evaluate": True, "evaluate_residuals": True, "evaluate_value": False}


def _counted(method, trace: Trace, derivatives: bool):
    def counted(self, params, key=None):
        trace.check()
        out = method(self, params, key)
        x = flat(params)
        points = 2 * x.size + 1 if derivatives and self.mode == "fd" else 1
        trace.add([out[0] if out[-1] else np.nan], [x], points)
        return out

    return counted


@contextlib.contextmanager
def _counting_tune(trace: Trace):
    """`gdsmc.tune` building a counting `Objective` (see the module docstring): each of
    `COUNTED` that Objective has records its point (cost first, ok last in what it
    returns) and refuses to run past the budget."""
    module = importlib.import_module("gdsmc.tune")
    base = module.Objective
    methods = {
        name: _counted(getattr(base, name), trace, derivatives)
        for name, derivatives in COUNTED.items()
        if hasattr(base, name)
    }
    module.Objective = type("Counting", (base,), methods)
    try:
        yield
    finally:
        module.Objective = base


# --- the tuners ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Run:
    """One tuner run: the problem, the trace it is counted in, its seed and settings."""

    problem: Problem
    trace: Trace
    seed: int
    settings: Settings

    def evaluator(self) -> Evaluator:
        """The problem's Objective, built now (inside the timed run), counted. It is asked
        for values alone: built with gradient="fd" (never used), its programs are the
        finite-difference descent's (`Objective`'s programs are per gradient mode)."""
        obj = self.problem.objective(gradient="fd")
        return Evaluator(obj, self.problem.eval_key, self.trace)


@contextlib.contextmanager
def _library_promotion():
    """evosax's code is written for JAX's standard dtype and rank promotion (the tests run
    strict): standard around its calls only, so gdsmc's programs keep the caller's."""
    import jax

    with jax.numpy_dtype_promotion("standard"), jax.numpy_rank_promotion("allow"):
        yield


def _tune(make_optimizer: Callable, gradient: str = "autodiff") -> Callable[[Run], str]:
    def run(r: Run) -> str:
        with _counting_tune(r.trace):
            result = r.problem.tune(
                optimizer=make_optimizer(), gradient=gradient, steps=r.settings.steps
            )
        return result.message

    return run


def spsa(r: Run) -> str:
    """Simultaneous perturbation stochastic approximation (Spall 1998, "Implementation of
    the simultaneous perturbation algorithm for stochastic optimization"): the gradient
    estimate from J(x ± c_k Δ), Δ of random signs, both points one batch; gains
    a_k = a / (k + 1 + A)^0.602, c_k = c / (k + 1)^0.101 (his standard exponents), A = 10,
    and a set from the first estimate so that the first step moves the largest coordinate
    by `spsa_step`. A step that would move a coordinate further than `spsa_step` is scaled
    back to that (Spall's advice to block wild steps: a later estimate can be far larger
    than the first, and gains e^10 off make the solves stiff and slow). A pair with a
    failed solve gives no step."""
    ev, s = r.evaluator(), r.settings
    x, a, big_a = ev.x0.copy(), None, 10.0
    rng = np.random.default_rng(r.seed)
    k = 0
    for _ in range(s.steps):
        ck = s.spsa_c / (k + 1) ** 0.101
        delta = rng.choice([-1.0, 1.0], size=x.size)
        f_plus, f_minus = ev.values(np.stack([x + ck * delta, x - ck * delta]))
        g = (f_plus - f_minus) / (2 * ck) * delta
        if np.all(np.isfinite(g)) and np.any(g != 0):
            if a is None:
                a = s.spsa_step * (big_a + 1) ** 0.602 / np.max(np.abs(g))
            step = a / (k + 1 + big_a) ** 0.602 * g
            x = x - step * min(1.0, s.spsa_step / np.max(np.abs(step)))
            k += 1
    return f"completed {s.steps} iterations"


def cma_es(r: Run) -> str:
    """evosax's CMA-ES from the start, σ0 = `sigma0`, population 4 + ⌊3 ln n⌋ (Hansen's
    default for n parameters), evosax's default weights and learning rates."""
    import jax
    import jax.numpy as jnp
    from evosax.algorithms import CMA_ES

    ev = r.evaluator()
    x0 = jnp.asarray(ev.x0)
    with _library_promotion():
        size = r.settings.population or 4 + int(3 * math.log(x0.size))
        es = CMA_ES(population_size=size, solution=x0)
        params = es.default_params.replace(std_init=jnp.asarray(r.settings.sigma0))
        key = jax.random.key(r.seed)
        state = es.init(key, x0, params)
    return _generations(r, ev, es, state, params, key)


def _generations(r: Run, ev, es, state, params, key) -> str:
    """evosax's ask/tell loop for `r.settings.steps` generations, each population
    evaluated as one batch (`ev.values`)."""
    import jax
    import jax.numpy as jnp

    for gen in range(r.settings.steps):
        k_ask, k_tell = jax.random.split(jax.random.fold_in(key, gen))
        with _library_promotion():
            X, state = es.ask(k_ask, state, params)
        f = ev.values(np.asarray(X))
        with _library_promotion():
            state, _ = es.tell(k_tell, X, jnp.asarray(f), state, params)
    return f"completed {r.settings.steps} generations"


def pso(r: Run) -> str:
    """evosax's PSO (its defaults: inertia 0.75, cognitive 1.5, social 2.0), a swarm of
    10 + ⌊2√n⌋ particles (SPSO 2006's size for n parameters), the start and the others
    N(start, sigma0²) to begin."""
    import jax
    import jax.numpy as jnp
    from evosax.algorithms import PSO

    ev = r.evaluator()
    n = ev.x0.size
    size = r.settings.population or 10 + int(2 * math.sqrt(n))
    rng = np.random.default_rng(r.seed)
    X = ev.x0 + r.settings.sigma0 * rng.standard_normal((size, n))
    X[0] = ev.x0
    f = ev.values(X)
    key = jax.random.key(r.seed)
    with _library_promotion():
        es = PSO(population_size=size, solution=jnp.asarray(ev.x0))
        params = es.default_params
        state = es.init(key, jnp.asarray(X), jnp.asarray(f), params)
    return _generations(r, ev, es, state, params, key)


def _optuna(make_sampler: Callable[[int], object]) -> Callable[[Run], str]:
    """An optuna sampler over the box start ± `box`, one trial per evaluation, the start
    enqueued as the first trial; a failed solve is a failed trial."""

    def run(r: Run) -> str:
        import optuna

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        ev, box = r.evaluator(), r.settings.box
        names = [f"x{i}" for i in range(ev.x0.size)]
        study = optuna.create_study(sampler=make_sampler(r.seed))
        study.enqueue_trial(dict(zip(names, map(float, ev.x0), strict=True)))
        for _ in range(r.settings.steps):
            trial = study.ask()
            x = [
                trial.suggest_float(n, v - box, v + box) for n, v in zip(names, ev.x0, strict=True)
            ]
            c = ev.value(np.asarray(x))
            if np.isfinite(c):
                study.tell(trial, c)
            else:
                study.tell(trial, state=optuna.trial.TrialState.FAIL)
        return f"completed {r.settings.steps} trials"

    return run


def _tpe(seed):
    import optuna

    return optuna.samplers.TPESampler(seed=seed)


def _gp(seed):
    import optuna

    return optuna.samplers.GPSampler(seed=seed)


@dataclasses.dataclass(frozen=True)
class Tuner:
    """A registry entry: its label, family, `run(Run) -> message` (or `BudgetSpent`),
    its settings in words (or a function giving them), and `missing()`: why it cannot run
    here (None: it can)."""

    label: str
    family: str
    run: Callable[[Run], str]
    settings: str | Callable[[], str]
    missing: Callable[[], str | None] = lambda: None

    def describe(self) -> str:
        """The settings in words."""
        return self.settings() if callable(self.settings) else self.settings


def default_rule() -> str:
    """tune's default step rule for the problems' cost (`TrackingCost`), in words."""
    from gdsmc.descent import step_rule

    return repr(step_rule(None))


def _module_missing(*modules: str) -> Callable[[], str | None]:
    def missing():
        absent = [m for m in modules if importlib.util.find_spec(m) is None]
        return f"needs {', '.join(absent)} (not installed)" if absent else None

    return missing


def _rule_slot(name: str) -> Tuner:
    """A gdsmc step rule by its class name (`RULE_SLOTS`), built with its defaults: runs
    when gdsmc has the class and it is not tune's default (that runs as "default")."""
    cls_name, label = RULE_SLOTS[name]

    def make():
        import gdsmc

        return getattr(gdsmc, cls_name)()

    def missing():
        import gdsmc
        from gdsmc.descent import step_rule

        if not hasattr(gdsmc, cls_name):
            return f"gdsmc.{cls_name} does not exist yet"
        if make() == step_rule(None):
            return f"{cls_name}() is tune's default: it runs as 'default'"
        return None

    return Tuner(label, EXACT, _tune(make), f"gdsmc.{cls_name}() defaults", missing)


def _armijo():
    import gdsmc

    return gdsmc.ArmijoDescent()


def _adam():
    import optax

    return optax.adam(0.1)


EXACT, ESTIMATED, FREE = "exact gradient", "estimated gradient", "derivative-free"
TUNERS: dict[str, Tuner] = {
    "default": Tuner("gdsmc tune() default", EXACT, _tune(lambda: None), default_rule),
    "adam": Tuner("adam(0.1)", EXACT, _tune(_adam), "optax.adam(0.1)"),
    **{name: _rule_slot(name) for name in RULE_SLOTS},
    "fd": Tuner(
        "FD descent (paper)",
        ESTIMATED,
        _tune(_armijo, gradient="fd"),
        "gdsmc.ArmijoDescent() on central differences (gdsmc's fd_step)",
    ),
    "spsa": Tuner("SPSA", ESTIMATED, spsa, "Spall's gain sequences, A = 10"),
    "cma-es": Tuner(
        "CMA-ES (evosax)",
        FREE,
        cma_es,
        "population 4 + ⌊3 ln n⌋, σ0 = sigma0",
        _module_missing("evosax"),
    ),
    "pso": Tuner(
        "PSO (evosax)",
        FREE,
        pso,
        "swarm 10 + ⌊2√n⌋, evosax's coefficients",
        _module_missing("evosax"),
    ),
    "tpe": Tuner(
        "TPE (optuna)",
        FREE,
        _optuna(_tpe),
        "TPESampler defaults (multivariate, 10 startup)",
        _module_missing("optuna"),
    ),
    "gp": Tuner(
        "GP-BO (optuna)",
        FREE,
        _optuna(_gp),
        "GPSampler defaults",
        _module_missing("optuna", "torch"),
    ),
}


def available(names) -> tuple[list[str], dict[str, str]]:
    """(the tuners of `names` that run here, {skipped name: why}); an unknown name is a
    ValueError naming it."""
    unknown = [n for n in names if n not in TUNERS]
    if unknown:
        raise ValueError(f"invalid config: tuners = {list(names)}: unknown {unknown}; "
                         f"the tuners are {list(TUNERS)}")  # fmt: skip
    skipped = {n: why for n in names if (why := TUNERS[n].missing()) is not None}
    return [n for n in names if n not in skipped], skipped


# --- running ------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Result:
    """One tuner run: its trace (`Trace.arrays()`), best point and cost, why it stopped,
    and its wall time."""

    tuner: str
    seed: int
    trace: dict
    best_x: np.ndarray | None
    best_cost: float
    message: str
    wall: float


def run_tuner(
    problem: Problem, name: str, seed: int, budget: Budget, settings: Settings = Settings(),
    fresh_compile: bool = True,
) -> Result:  # fmt: skip
    """One run of tuner `name`. `fresh_compile`: JAX's in-memory caches are cleared first, so
    the run compiles every program it uses (a new user's first run; with the persistent
    caches off); else it reuses what earlier runs compiled."""
    import jax

    if fresh_compile:
        jax.clear_caches()
    trace = Trace(budget)
    try:
        message = TUNERS[name].run(Run(problem, trace, seed, settings))
    except BudgetSpent:
        message = "budget spent"
    except RuntimeError as err:  # a solve that failed where the tuner cannot go on
        message = f"stopped: {err}"
    return Result(name, seed, trace.arrays(), trace.best_x, trace.best_cost, message,
                  trace.elapsed())  # fmt: skip


def showdown(problem, names, seeds, budget, settings=Settings(), fresh_compile=True, log=print):
    """Every tuner of `names` on `problem`, for each seed of `seeds`, with `budget` (a
    `Budget`, or a dict tuner name -> `Budget`); `StartFails` if the start's loop fails,
    before any tuner runs. Returns
    `{"j0": J at the start, "results": {name: [Result per seed]}, "objective": an
    Objective of the problem (for controllers at the results' points)}`."""
    obj = problem.objective(gradient="fd")  # values alone, as `Run.evaluator`'s
    j0, ok = obj.evaluate_value(obj.params, problem.eval_key)
    if not ok:
        raise StartFails(f"the closed loop fails at the start of {problem.name!r} (J = {j0})")
    results = {}
    for name in names:
        results[name] = []
        for seed in seeds:
            b = budget[name] if isinstance(budget, dict) else budget
            res = run_tuner(problem, name, seed, b, settings, fresh_compile)
            results[name].append(res)
            log(f"  {name:14s} seed {seed}: J/J0 {res.best_cost / j0:.4g} after "
                f"{res.trace['evals'][-1] if res.trace['t'].size else 0} evaluations, "
                f"{res.wall:.1f} s ({res.message})")  # fmt: skip
    return {"j0": j0, "results": results, "objective": obj}


# --- what the traces say --------------------------------------------------------------------------


def best_so_far(cost) -> np.ndarray:
    """The lowest finite cost up to each record (inf before the first)."""
    c = np.asarray(cost, float)
    return np.minimum.accumulate(np.where(np.isfinite(c), c, np.inf)) if c.size else c


REACH_RTOL = 1e-3
"""How close to CMA-ES's best cost counts as reaching it: two tuners that found the same
minimum differ in its last digits (on the arm, LM's 0.032121 and CMA-ES's 0.032120 J0)."""


def target(results: dict) -> float:
    """The cost every tuner is timed to: CMA-ES's best (the median over its seeds) plus
    `REACH_RTOL` of it."""
    return (1 + REACH_RTOL) * float(np.median([r.best_cost for r in results["cma-es"]]))


def reach(trace: dict, threshold: float) -> tuple[float, float]:
    """(seconds, evaluations) at which the trace's best cost first reached ≤ threshold;
    (inf, inf) if it never did."""
    hit = np.flatnonzero(best_so_far(trace["cost"]) <= threshold)
    if hit.size == 0:
        return math.inf, math.inf
    return float(trace["t"][hit[0]]), float(trace["evals"][hit[0]])


def on_grid(trace: dict, axis: str, grid, until: float | None = None) -> np.ndarray:
    """The best cost so far at each value of `grid` along `axis` ("t" or "evals"): a step
    function, NaN before the first evaluation and past `until` (default: the last)."""
    x = np.asarray(trace[axis], float)
    grid = np.asarray(grid, float)
    best = best_so_far(trace["cost"])
    i = np.searchsorted(x, grid, side="right")
    out = np.full(len(i), np.nan)
    last = (x[-1] if x.size else -np.inf) if until is None else until
    ok = (i > 0) & (grid <= last)
    out[ok] = best[i[ok] - 1]
    return np.where(np.isinf(out), np.nan, out)


def band(results, axis: str, grid, j0: float):
    """(median, min, max) over the runs `results` of best-so-far J/J0 on `grid`: before
    its first evaluation a run holds the start (J/J0 = 1), and a run that ended holds its
    best until the last of them ends (NaN after)."""
    until = max((float(r.trace[axis][-1]) for r in results if r.trace["t"].size), default=None)
    curves = np.stack([on_grid(r.trace, axis, grid, until) for r in results]) / j0
    if until is not None:
        curves = np.where(np.isnan(curves) & (np.asarray(grid) <= until), 1.0, curves)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.nanmedian(curves, 0), np.nanmin(curves, 0), np.nanmax(curves, 0)
