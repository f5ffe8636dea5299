"""The step rules of gdsmc.descent and the derivatives they use: `TrackingCost.residuals`,
`Objective.evaluate_residuals` (forward mode and finite differences, nominal and batched),
Levenberg–Marquardt's step and damping, L-BFGS's direction, and the rules inside `tune`
(the batches they use, checkpoints resumed bit for bit, bad input).

Compile budget: a user's plant (two masses on cubic springs, fully actuated: cheap to
compile) on one short grid (`TS`), one controller structure (4 log-gains), so the module
compiles a few small programs; the rules' algebra is tested on numpy least-squares
problems without any solve. The default rule on the paper's arm is tested in
tests/test_tune.py (`test_default_tuner_converges_from_a_poor_start`).
"""

import importlib
import shutil

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.flatten_util import ravel_pytree

import gdsmc
from gdsmc.descent import Local, step_rule

T1 = 0.5
# Uneven on purpose: the trapezoid weights differ from interval to interval.
TS = np.concatenate([np.linspace(0.0, 0.2, 9), np.linspace(0.25, T1, 6)])
KW = dict(ts=TS, workers=2)


class Masses(eqx.Module):
    """m q̈ + k3 q³ = F per coordinate: a user plant outside gdsmc, with `perturbed`."""

    m: jax.Array
    k3: float = 30.0

    def mass_matrix(self, q):
        return jnp.diag(self.m)

    def bias(self, q, qd):
        return self.k3 * q**3

    def input_matrix(self, q):
        return jnp.eye(q.shape[0], dtype=q.dtype)

    def perturbed(self, key, rel):
        return Masses(self.m * jax.random.uniform(key, (2,), self.m.dtype, 1 - rel, 1 + rel))


PLANT = Masses(jnp.array([1.0, 2.0]))
REF = gdsmc.Step(jnp.zeros(2), jnp.array([0.1, -0.05]))
CTRL = gdsmc.SlidingModeController(lam=1.5, K=jnp.array([0.3, 0.2]), phi=0.3)
# Every term weighs in (the defaults' force weights are tuned for the arm's newtons).
COST = gdsmc.TrackingCost(w_effort=0.05, w_chatter=0.002)


def _traces():
    return importlib.import_module("gdsmc.objective")._TRACES[0]


# --- residuals ----------------------------------------------------------------------------


def test_tracking_cost_is_the_sum_of_its_squared_residuals():
    """On a simulated trajectory (uneven grid, every weight non-zero): r·r is the cost,
    and r has one entry per scaled error and force sample and per force rate interval."""
    traj = gdsmc.simulate(PLANT, CTRL, REF, T1, ts=TS)
    for cost in (COST, gdsmc.TrackingCost(), gdsmc.TrackingCost(w_chatter=0.0)):
        r = np.asarray(cost.residuals(traj, REF))
        assert r.shape == (2 * TS.size + 2 * TS.size + 2 * (TS.size - 1),)
        np.testing.assert_allclose(r @ r, float(cost(traj, REF)), rtol=1e-13)


@pytest.fixture(scope="module")
def objective():
    return gdsmc.Objective(PLANT, CTRL, REF, T1, cost=COST, **KW)


@pytest.fixture(scope="module")
def at_start(objective):
    return objective.evaluate_residuals(objective.params)


def test_residual_jacobian_matches_central_differences(objective, at_start):
    """Forward mode's ∂r/∂θ against central differences of r (h = 1e-4 in the log-gains;
    truncation ~h² ≈ 1e-8 against a Jacobian of order 0.1), in ravel_pytree order; and
    the cost is r·r."""
    c, r, jac, ok = at_start
    assert ok and jac.shape == (r.size, 4)
    np.testing.assert_allclose(r @ r, c, rtol=1e-13)
    flat, unravel = ravel_pytree(objective.params)
    h = 1e-4
    columns = []
    for i in range(flat.size):
        e = h * np.eye(flat.size)[i]
        plus = objective.evaluate_residuals(unravel(flat + e))[1]
        minus = objective.evaluate_residuals(unravel(flat - e))[1]
        columns.append((plus - minus) / (2 * h))
    fd = np.stack(columns, axis=1)
    print("max |J|", np.abs(jac).max(), "max |J - fd|", np.abs(jac - fd).max())
    assert np.abs(jac).max() > 1e-2
    np.testing.assert_allclose(jac, fd, atol=1e-6 * np.abs(jac).max(), rtol=0)


def test_twice_jacobian_transpose_residuals_is_the_gradient(objective, at_start):
    """2 Jᵀr is `evaluate`'s forward-mode gradient, and both give the same cost."""
    c, r, jac, _ = at_start
    c2, g, ok = objective.evaluate(objective.params)
    assert ok
    g = ravel_pytree(g)[0]
    np.testing.assert_allclose(c, c2, rtol=1e-14)
    np.testing.assert_allclose(2 * jac.T @ r, g, rtol=1e-10, atol=1e-14 * np.abs(g).max())


def test_fd_mode_residual_jacobian_agrees(objective, at_start):
    """gradient="fd": the Jacobian by central differences of r at `fd_step` matches
    forward mode's to the adaptive solver's tolerance."""
    fd_obj = gdsmc.Objective(PLANT, CTRL, REF, T1, cost=COST, gradient="fd", **KW)
    c, r, jac, ok = fd_obj.evaluate_residuals(fd_obj.params)
    assert ok
    np.testing.assert_allclose(c, at_start[0], rtol=1e-12)
    np.testing.assert_allclose(r, at_start[1], rtol=0, atol=1e-12 * np.abs(r).max())
    np.testing.assert_allclose(jac, at_start[2], rtol=0, atol=1e-4 * np.abs(jac).max())


def test_batched_residuals_are_stacked_and_scaled():
    """With a batch of 2 perturbed plants: r·r is the mean cost (`evaluate`'s), and the
    first half of r is sample 0's residuals (a batch of 1 draws the same sample 0) over
    √2, its Jacobian likewise."""
    cond = gdsmc.Conditions(uncertainty=0.3)
    key = jax.random.key(3)
    two = gdsmc.Objective(PLANT, CTRL, REF, T1, cost=COST, conditions=cond, batch=2, **KW)
    one = gdsmc.Objective(PLANT, CTRL, REF, T1, cost=COST, conditions=cond, batch=1, **KW)
    c2, r2, j2, ok2 = two.evaluate_residuals(two.params, key)
    c1, r1, j1, ok1 = one.evaluate_residuals(one.params, key)
    assert ok1 and ok2 and r2.size == 2 * r1.size and j2.shape == (2 * r1.size, 4)
    np.testing.assert_allclose(r2 @ r2, c2, rtol=1e-13)
    np.testing.assert_allclose(c2, two.evaluate_value(two.params, key)[0], rtol=1e-12)
    np.testing.assert_allclose(np.sqrt(2) * r2[: r1.size], r1, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.sqrt(2) * j2[: r1.size], j1, rtol=1e-10, atol=1e-14)
    assert not np.allclose(r2[: r1.size], r2[r1.size :])  # two different plants


class SquaredError(eqx.Module):
    """A cost without residuals."""

    def __call__(self, traj, reference):
        return jnp.mean(traj.e**2)


def test_values_at_a_batch_equal_each_point_evaluated_alone(objective):
    """`Objective.values` at three points (two groups of the workers' size, the last
    padded) gives each point's `evaluate_value`."""
    flat, unravel = ravel_pytree(objective.params)
    X = flat[None] + np.array([[0.0] * flat.size, [0.3, -0.2, 0.1, 0.0], [-0.4, 0.5, 0.0, 0.2]])
    costs, oks = objective.values(jax.vmap(unravel)(X))
    assert costs.shape == oks.shape == (3,) and oks.all()
    alone = [objective.evaluate_value(unravel(x)) for x in X]
    np.testing.assert_allclose(costs, [c for c, _ in alone], rtol=1e-12)
    assert len(set(np.round(costs, 12))) == 3
    with pytest.raises(ValueError, match="Objective.values: params_batch must hold"):
        objective.values({p: v[None, :1] for p, v in objective.params.items()})


def test_residuals_of_a_cost_without_them_are_refused(objective):
    obj = gdsmc.Objective(PLANT, CTRL, REF, T1, cost=SquaredError(), **KW)
    traces = _traces()
    with pytest.raises(ValueError, match="cost must show its residuals.*got a SquaredError"):
        obj.evaluate_residuals(obj.params)
    assert _traces() == traces


# --- Levenberg–Marquardt's algebra, on linear least squares ------------------------------

RNG = np.random.default_rng(0)
A = RNG.standard_normal((9, 5)) * np.array([1.0, 10.0, 0.1, 3.0, 1.0])  # ill-scaled columns
B = RNG.standard_normal(9)
X0 = {"a": RNG.standard_normal(3), "b": RNG.standard_normal(2)}  # flattened: a, then b


def _linear(theta):
    """f = ‖A x - b‖² at theta, as a `Local` with its residuals and Jacobian."""
    x = np.concatenate([theta["a"], theta["b"]])
    r = A @ x - B
    g = 2 * A.T @ r
    return Local(theta, float(r @ r), {"a": g[:3], "b": g[3:]}, r, A)


def _x(theta):
    return np.concatenate([theta["a"], theta["b"]])


def test_lm_tiny_damping_is_the_gauss_newton_step():
    """On linear residuals the Gauss–Newton step lands on the least-squares solution."""
    rule = gdsmc.LevenbergMarquardt(damping=1e-14)
    cand, _ = rule.propose(rule.init(X0), _linear(X0), 1.0, {})
    np.testing.assert_allclose(_x(cand), np.linalg.lstsq(A, B, rcond=None)[0], rtol=1e-8)


@pytest.mark.parametrize("scale, factor", [(1.0, 1), (0.5, 2), (0.25, 8), (0.125, 64)])
def test_lm_step_solves_the_damped_normal_equations(scale, factor):
    """The step at tune's retry k (scale 2^-k) solves (AᵀA + μ 2^(k(k+1)/2) I) δ = -Aᵀr
    (Nielsen's factors 2, 4, 8 compounded), and stays inside `bounds`."""
    rule = gdsmc.LevenbergMarquardt(damping=0.3)
    here = _linear(X0)
    cand, state = rule.propose(rule.init(X0), here, scale, {})
    delta = np.linalg.solve(A.T @ A + 0.3 * factor * np.eye(5), -A.T @ here.r)
    np.testing.assert_allclose(_x(cand) - _x(X0), delta, rtol=1e-10)
    assert state == {"mu": 0.3}
    b = X0["b"] + delta[3:]  # the unclipped step, both of its coordinates clipped below
    lo, hi = b.min() + 0.25 * np.ptp(b), b.max() - 0.25 * np.ptp(b)
    cand, _ = rule.propose(rule.init(X0), here, scale, {"b": (lo, hi)})
    np.testing.assert_array_equal(np.sort(cand["b"]), [lo, hi])
    np.testing.assert_allclose(cand["a"], X0["a"] + delta[:3], rtol=1e-10)


def test_lm_gain_ratio_accepts_and_adapts_the_damping():
    """On linear residuals the model is exact (ρ = 1): accepted, μ divided by 3; a trial
    that halves the predicted reduction (ρ = 1/2) keeps μ; one that lowers nothing is
    rejected; after rejected trials (scale 1/4) μ carries their factor 8."""
    rule = gdsmc.LevenbergMarquardt(damping=0.1)
    here = _linear(X0)
    state = rule.init(X0)
    cand, state = rule.propose(state, here, 1.0, {})
    trial = _linear(cand)
    predicted = here.f - trial.f  # exact model
    assert predicted > 0 and rule.accepts(here, trial)
    np.testing.assert_allclose(rule.accepted(state, 1.0, here, trial)["mu"], 0.1 / 3, rtol=1e-6)
    half = Local(cand, here.f - 0.5 * predicted)
    assert rule.accepts(here, half)
    np.testing.assert_allclose(rule.accepted(state, 1.0, here, half)["mu"], 0.1, rtol=1e-6)
    np.testing.assert_allclose(rule.accepted(state, 0.25, here, half)["mu"], 0.8, rtol=1e-6)
    assert not rule.accepts(here, Local(cand, here.f))


# --- L-BFGS's direction ---------------------------------------------------------------------


def _bfgs_inverse(S, Y):
    """The dense BFGS inverse Hessian after the pairs (oldest first), H0 = γI with γ from
    the newest pair (Nocedal & Wright eq 6.17 and 7.20)."""
    n = S[0].size
    H = (S[-1] @ Y[-1]) / (Y[-1] @ Y[-1]) * np.eye(n)
    for s, y in zip(S, Y, strict=True):
        rho = 1.0 / (y @ s)
        V = np.eye(n) - rho * np.outer(y, s)
        H = V.T @ H @ V + rho * np.outer(s, s)
    return H


def test_lbfgs_direction_is_the_bfgs_inverse_hessian_times_the_gradient():
    """Three accepted steps with positive curvature (y = M s, M SPD): the next trial is
    x - H g, H the dense BFGS inverse over the pairs kept (all three with memory 10, the
    last two with memory 2); scale t gives x - t H g."""
    rng = np.random.default_rng(1)
    Q = rng.standard_normal((5, 5))
    M = Q @ Q.T + np.eye(5)
    S = [rng.standard_normal(5) for _ in range(3)]
    Y = [M @ s for s in S]
    g = rng.standard_normal(5)
    here = Local(X0, 1.0, {"a": g[:3], "b": g[3:]})
    for memory, kept in ((10, 3), (2, 2)):
        rule = gdsmc.LBFGS(memory=memory)
        state = rule.init(X0)
        for s, y in zip(S, Y, strict=True):
            zero = {"a": np.zeros(3), "b": np.zeros(2)}
            old = Local(zero, 1.0, zero)
            new = Local({"a": s[:3], "b": s[3:]}, 0.5, {"a": y[:3], "b": y[3:]})
            state = rule.accepted(state, 1.0, old, new)
        assert len(state["s"]) == kept
        H = _bfgs_inverse(S[-kept:], Y[-kept:])
        for t in (1.0, 0.25):
            cand, _ = rule.propose(state, here, t, {})
            np.testing.assert_allclose(_x(cand), _x(X0) - t * H @ g, rtol=1e-10)


def test_lbfgs_skips_pairs_without_curvature_and_grows_its_first_step():
    """No pair yet: the trial is x - 0.5 g; a step with sᵀy < 0 adds no pair and doubles
    that step (as ArmijoDescent grows its step); one with sᵀy > 0 is kept."""
    rule = gdsmc.LBFGS()
    g = np.array([1.0, -2.0, 0.5, 0.0, 1.0])
    here = Local(X0, 1.0, {"a": g[:3], "b": g[3:]})
    state = rule.init(X0)
    cand, _ = rule.propose(state, here, 1.0, {})
    np.testing.assert_allclose(_x(cand), _x(X0) - 0.5 * g, rtol=1e-15)
    concave = Local(cand, 0.9, {"a": 2 * g[:3], "b": 2 * g[3:]})  # y = g, s = -0.5 g
    state = rule.accepted(state, 1.0, here, concave)
    assert state["s"] == [] and state["t"] == 1.0
    cand, _ = rule.propose(state, here, 0.5, {})
    np.testing.assert_allclose(_x(cand), _x(X0) - 0.5 * g, rtol=1e-15)
    convex = Local(cand, 0.9, {"a": 0 * g[:3], "b": 0 * g[3:]})  # y = -g: sᵀy > 0
    state = rule.accepted(state, 0.5, here, convex)
    assert len(state["s"]) == 1
    np.testing.assert_allclose(state["y"][0], -g)


def test_lbfgs_turns_to_steepest_descent_after_three_rejected_trials():
    """With pairs in memory, trials 1-3 (scales 1, 1/2, 1/4) go along -H g, the further
    ones along -g from the rule's steepest-descent step t, halving; an accepted one of
    those restarts the memory from its own pair and doubles t."""
    rule = gdsmc.LBFGS()
    s0, y0 = np.array([1.0, 0, 0, 0, 0]), np.array([2.0, 0, 0, 0, 0])
    state = {"t": 0.8, "s": [s0], "y": [y0]}
    g = np.array([1.0, -2.0, 0.5, 0.0, 1.0])
    here = Local(X0, 1.0, {"a": g[:3], "b": g[3:]})
    H = _bfgs_inverse([s0], [y0])
    for scale, step in ((0.25, 0.25 * H @ g), (0.125, 0.8 * g), (0.0625, 0.4 * g)):
        cand, _ = rule.propose(state, here, scale, {})
        np.testing.assert_allclose(_x(cand), _x(X0) - step, rtol=1e-15)
    cand, _ = rule.propose(state, here, 0.125, {})
    y = np.array([0.0, 1.0, 0, 0, 0])  # sᵀy = 1.6 > 0
    new = rule.accepted(
        state, 0.125, here, Local(cand, 0.9, {"a": g[:3] + y[:3], "b": y[3:] + g[3:]})
    )
    assert new["t"] == 1.6 and len(new["s"]) == 1
    np.testing.assert_allclose(new["s"][0], -0.8 * g)
    np.testing.assert_allclose(new["y"][0], y)


# --- the rules inside tune --------------------------------------------------------------------


def _copy_at(path, mid, iteration):
    def callback(it, cost, ctrl):
        if it == iteration:
            shutil.copy(path, mid)

    return callback


@pytest.mark.parametrize(
    "rule", [gdsmc.LevenbergMarquardt(), gdsmc.LBFGS()], ids=lambda r: type(r).__name__
)
def test_rules_resume_exactly(rule, tmp_path):
    """Six steps straight through, and the same run resumed from its iteration-3
    checkpoint (LM's μ, scaling and the residuals' Jacobian; L-BFGS's pairs and step):
    the same iterates, costs and controllers, bit for bit."""
    path, mid = tmp_path / "run.ckpt", tmp_path / "mid.ckpt"
    kw = dict(cost=COST, optimizer=rule, steps=6, checkpoint_every=3, progress=False, **KW)
    straight = gdsmc.tune(
        PLANT, CTRL, REF, T1, checkpoint=path, callback=_copy_at(path, mid, 4), **kw
    )
    assert straight.message == "completed 6 iterations"
    assert straight.history["cost"][-1] < 0.9 * straight.history["cost"][0]
    header = gdsmc.checkpoint.read_header(mid)
    assert header["iteration"] == 3 and header["rule"] == type(rule).__name__
    resumed = gdsmc.tune(PLANT, CTRL, REF, T1, checkpoint=mid, resume=True, **kw)
    for key in straight.history:
        if key != "time":
            np.testing.assert_array_equal(resumed.history[key], straight.history[key], key)
    for a, b in ((resumed.controller, straight.controller), (resumed.best, straight.best)):
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            np.testing.assert_array_equal(x, y)
    assert resumed.traces == 0


@pytest.fixture
def calls(monkeypatch):
    """(method, iteration of the batch's key) of each of the Objective's evaluations."""
    seen = []
    module = importlib.import_module("gdsmc.objective")
    keys = {_data(jax.random.fold_in(KEY, k)): k for k in range(8)}
    for name in ("evaluate", "evaluate_value", "evaluate_residuals"):
        method = getattr(module.Objective, name)

        def spy(self, params, key, _method=method, _name=name):
            seen.append((_name, keys[_data(key)]))
            return _method(self, params, key)

        monkeypatch.setattr(module.Objective, name, spy)
    return seen


KEY = jax.random.key(7)


def _data(key):
    return tuple(np.asarray(jax.random.key_data(key)).tolist())


@pytest.mark.parametrize(
    "rule, derivatives, trials",
    [
        # LM: trials by their cost on batch k, r and J at the accepted step on batch k + 1.
        (gdsmc.LevenbergMarquardt(), "evaluate_residuals", "evaluate_value"),
        # L-BFGS: trials with their gradient on batch k (the pair's), then on batch k + 1.
        (gdsmc.LBFGS(), "evaluate", "evaluate"),
    ],
    ids=["LevenbergMarquardt", "LBFGS"],
)
def test_rules_on_resampled_batches(calls, rule, derivatives, trials):
    """Robust tuning with a fresh batch per iteration: each rule compares costs on the
    iteration's batch, and evaluates what it documents where it documents it."""
    r = gdsmc.tune(
        PLANT, CTRL, REF, T1, cost=COST, optimizer=rule, uncertainty=0.3, batch=2, key=KEY,
        steps=3, progress=False, **KW,
    )  # fmt: skip
    assert r.message == "completed 3 iterations"
    assert calls[0] == (derivatives, 0)
    rest = calls[1:]
    for k in range(3):
        tried = [c for c in rest if c[1] == k]
        assert tried and all(c == (trials, k) for c in tried), (k, calls)
        # ... then the accepted step's derivatives on the next batch
        rest = rest[len(tried) :]
        assert rest[0] == (derivatives, k + 1), (k, calls)
        rest = rest[1:]
    assert rest == []
    # the history counts every evaluation, trials and re-evaluations included
    evals = r.history["evaluations"]
    assert evals.shape == r.history["cost"].shape and evals[-1] == len(calls), (evals, calls)
    assert np.all(np.diff(evals) >= 2)  # each iteration: >= 1 trial, then the next batch


# --- the default and bad input ----------------------------------------------------------------


def test_default_rule_is_levenberg_marquardt_with_residuals_else_lbfgs():
    assert step_rule(None) == gdsmc.LevenbergMarquardt()
    assert step_rule(None, COST) == gdsmc.LevenbergMarquardt()
    assert step_rule(None, SquaredError()) == gdsmc.LBFGS()


# --- rejected steps ---------------------------------------------------------------------


class NaNAboveLam(eqx.Module):
    """TrackingCost, but NaN when the largest λ exceeds `limit`: a stand-in for a cost that
    blows up when a step goes too far. λ is read off the trajectory: the run starts at rest
    on the step, so S(0) = λ e(0) exactly."""

    limit: float

    def __call__(self, traj, reference):
        lam = traj.S[0] / traj.e[0]
        c = gdsmc.TrackingCost()(traj, reference)
        return jnp.where(jnp.max(lam) > self.limit, jnp.nan, c)


def test_nan_steps_are_rejected_then_tuning_stops():
    """Sign-SGD moves every log-gain by exactly ±0.4 × step scale. From λ = 1 on both
    coordinates (the gradient raises λ), with NaN above λ = e^0.3 and max_retries = 1:
    iteration 1: scale 1 (λ = e^0.4) NaN, rejected; scale 1/2 (λ = e^0.2) accepted;
    iteration 2: scale 1 (e^0.6) and 1/2 (e^0.4) both NaN: tuning stops with a warning and
    returns the best controller so far."""
    start = gdsmc.SlidingModeController(lam=jnp.ones(2), K=CTRL.K, phi=0.3)
    with pytest.warns(UserWarning, match=r"stopped at iteration 1: 2 tries"):
        r = gdsmc.tune(
            PLANT, start, REF, T1, cost=NaNAboveLam(limit=float(np.exp(0.3))),
            optimizer=optax.sign_sgd(0.4), steps=5, max_retries=1, progress=False, **KW,
        )  # fmt: skip
    assert r.message.startswith("stopped at iteration 1")
    assert "best controller" in r.message
    h = r.history
    np.testing.assert_array_equal(h["step_scale"], [1.0, 0.5])
    assert np.all(np.isfinite(h["cost"])) and h["cost"][1] < h["cost"][0]
    # The accepted half step: every log λ moved by ±0.2, the largest up.
    np.testing.assert_allclose(np.abs(np.log(h["lam"][1])), np.full(2, 0.2), rtol=1e-12)
    np.testing.assert_allclose(np.log(h["lam"][1]).max(), 0.2, rtol=1e-12)
    for ctrl in (r.controller, r.best):
        assert np.all(np.isfinite(ctrl.lam)) and np.all(np.isfinite(ctrl.K))
        assert np.all(ctrl.lam < np.exp(0.3))
    np.testing.assert_array_equal(r.best.lam, h["lam"][1])
    assert r.best_cost == h["cost"][1]


@pytest.mark.parametrize(
    "make, match",
    [
        (
            lambda: gdsmc.LevenbergMarquardt(damping=0.0),
            "LevenbergMarquardt.damping must be > 0, got 0.0",
        ),
        (lambda: gdsmc.LevenbergMarquardt(damping=-1.0), "damping must be > 0, got -1.0"),
        (lambda: gdsmc.LevenbergMarquardt(damping=float("nan")), "damping must be > 0, got nan"),
        (
            lambda: gdsmc.LevenbergMarquardt(accept=0.0),
            "LevenbergMarquardt.accept must be > 0, got 0.0",
        ),
        (
            lambda: gdsmc.LevenbergMarquardt(accept=1.0),
            "LevenbergMarquardt.accept must be < 1, got 1.0",
        ),
        (lambda: gdsmc.LBFGS(memory=0), "LBFGS.memory must be an integer >= 1, got 0"),
        (lambda: gdsmc.LBFGS(memory=2.5), "LBFGS.memory must be an integer >= 1, got 2.5"),
        (lambda: gdsmc.LBFGS(memory=True), "LBFGS.memory must be an integer >= 1, got True"),
        (lambda: gdsmc.LBFGS(step=0.0), "LBFGS.step must be > 0, got 0.0"),
        (lambda: gdsmc.ScheduledAdam(learning_rate=-0.1), "learning_rate must be > 0, got -0.1"),
        (lambda: gdsmc.ScheduledAdam(half_life=0), "ScheduledAdam.half_life must be > 0, got 0"),
    ],
)
def test_bad_rule_settings(make, match):
    with pytest.raises(ValueError, match=match):
        make()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(optimizer="lm"), r"optimizer must be None, an optax .* step rule .*, got 'lm'"),
        (
            dict(optimizer=gdsmc.LevenbergMarquardt(), cost=SquaredError()),
            "LevenbergMarquardt needs a cost that shows its residuals.*cost is a SquaredError",
        ),
    ],
)
def test_bad_rule_in_tune_is_refused_before_compiling(kwargs, match):
    traces = _traces()
    with pytest.raises(ValueError, match=match):
        gdsmc.tune(PLANT, CTRL, REF, T1, steps=1, progress=False, **KW, **kwargs)
    assert _traces() == traces
