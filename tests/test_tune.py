"""gdsmc.tune itself (PAPER.md §3): it lowers the cost, FD mode agrees with autodiff,
rejected steps, checkpoints, no retrace, bad input. Robust tuning is tested in
tests/test_conditions.py, the gradients tune descends in tests/test_gradients.py.

Compile budget. Every closed-loop solve compiles for tens of seconds on a CPU (`tune`
compiles its objective once per problem structure, across calls), so this module keeps
few configurations: one grid `TS` (101 points on [0, T1 = 0.5 s]) everywhere and one
`tune` run (`tuned`, module-scoped) that serves the cost-reduction,
history, trace-count, bounds, FD-comparison and checkpoint tests at once.
"""

import importlib
import os
import re
import shutil

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import gdsmc

ARM = gdsmc.ContinuumArm()
REF = gdsmc.default_step(ARM)
T1 = 0.5
TS = np.linspace(0.0, T1, 101)
K_WORKING = np.array([20.0, 20, 20, 0.5, 0.2, 0.1])
WORKING = gdsmc.SlidingModeController(lam=5.0, K=jnp.asarray(K_WORKING), phi=0.2)
# Ten times too soft everywhere: tuning has a lot to gain.
POOR = gdsmc.SlidingModeController(lam=1.0, K=jnp.asarray(K_WORKING / 10), phi=0.2)


# --- tune ------------------------------------------------------------------------------------

# Two workers: the gradient's tangents in two groups side by side (the default on 2 cores).
TUNE_KW = dict(ts=TS, progress=False, workers=2)
# Plain gradient descent on J/J0 in log-gains, with a step large enough to make progress in
# a few iterations on the short horizon (the default 0.5 is tuned for the 10 s test).
LR = 5.0
STEPS = 15
LAM_BOUNDS = (0.5, 4.0)
CHECKPOINT_EVERY = 4
RESUME_FROM = 5  # the callback at iteration 5 copies the checkpoint of iteration 4


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """One run from the poor start, shared by several tests: bounds on λ, a checkpoint
    every 4 iterations, and a copy of the checkpoint taken mid-run by the callback."""
    folder = tmp_path_factory.mktemp("tune")
    path, mid = folder / "run.ckpt", folder / "mid.ckpt"
    seen = []

    def callback(it, cost, ctrl):
        seen.append((it, cost, ctrl))
        if it == RESUME_FROM:
            shutil.copy(path, mid)

    result = gdsmc.tune(
        ARM,
        POOR,
        REF,
        T1,
        optimizer=optax.sgd(LR),
        steps=STEPS,
        bounds={"lam": LAM_BOUNDS},
        checkpoint=path,
        checkpoint_every=CHECKPOINT_EVERY,
        callback=callback,
        **TUNE_KW,
    )
    return dict(result=result, folder=folder, path=path, mid=mid, seen=seen)


def test_tune_lowers_the_cost(tuned):
    r = tuned["result"]
    cost = r.history["cost"]
    print("tune: cost", cost[0], "->", cost[-1], f"({cost[-1] / cost[0]:.3f} of the start)")
    assert r.message == f"completed {STEPS} iterations"
    assert r.initial_cost == cost[0]
    assert cost[-1] < 0.5 * cost[0]
    assert r.best_cost == cost.min() <= cost[-1]
    # Gradient descent with no rejected step: the cost falls at every iteration.
    assert np.all(np.diff(cost) < 0)
    np.testing.assert_array_equal(r.history["step_scale"], np.ones(STEPS + 1))


def test_tune_history_and_gains(tuned):
    r = tuned["result"]
    h = r.history
    assert set(h) == {"cost", "grad_norm", "step_scale", "time", "evaluations", "lam", "K"}
    for key in ("cost", "grad_norm", "step_scale", "time", "evaluations"):
        assert h[key].shape == (STEPS + 1,), key
    # sgd: one evaluation (cost and gradient) per iteration, the start's first
    np.testing.assert_array_equal(h["evaluations"], np.arange(1, STEPS + 2))
    assert h["lam"].shape == h["K"].shape == (STEPS + 1, 6)
    assert np.all(np.diff(h["time"]) >= 0) and h["time"][0] == 0.0
    assert np.all(h["grad_norm"] > 0) and np.all(np.isfinite(h["grad_norm"]))
    # Start: the poor gains, broadcast; end: the returned controller.
    np.testing.assert_allclose(h["lam"][0], np.ones(6), rtol=1e-15)
    np.testing.assert_allclose(h["K"][0], K_WORKING / 10, rtol=1e-15)
    np.testing.assert_array_equal(np.asarray(r.controller.lam), h["lam"][-1])
    np.testing.assert_array_equal(np.asarray(r.controller.K), h["K"][-1])
    assert type(r.controller.surface) is type(POOR.surface)
    assert r.controller.switching == POOR.switching
    np.testing.assert_array_equal(r.controller.phi, POOR.phi)
    for name in ("lam", "K"):
        assert np.all(np.isfinite(h[name])) and np.all(h[name] > 0)
    # The callback saw every accepted iterate.
    assert [s[0] for s in tuned["seen"]] == list(range(1, STEPS + 1))
    np.testing.assert_array_equal([s[1] for s in tuned["seen"]], h["cost"][1:])
    np.testing.assert_array_equal(tuned["seen"][-1][2].K, h["K"][-1])


def test_tune_respects_bounds(tuned):
    lam = tuned["result"].history["lam"]
    lo, hi = LAM_BOUNDS
    assert np.all(lam >= lo * (1 - 1e-12)) and np.all(lam <= hi * (1 + 1e-12))
    # The bound was active (the unconstrained descent takes λ above 4), so it was tested.
    np.testing.assert_allclose(lam.max(), hi, rtol=1e-12)


def test_tune_traces_once(tuned):
    """Fifteen iterations, one trace of the objective (none if an earlier test in the
    session compiled the same problem structure)."""
    assert tuned["result"].traces <= 1


def two_steps(**kwargs):
    """The first two iterations of the `tuned` run, with `kwargs` changed."""
    kw = {**TUNE_KW, **kwargs}
    return gdsmc.tune(
        ARM, POOR, REF, T1, optimizer=optax.sgd(LR), steps=2, bounds={"lam": LAM_BOUNDS}, **kw
    )


def test_fd_mode_agrees_with_autodiff(tuned):
    """Two iterations with central differences land where autodiff's did.

    With sgd the step is LR * g / J0, so the gain difference measures the gradient
    difference directly: FD at the default rtol = 1e-6 and h = 1e-5 in log-gain is
    accurate to ~1e-6 relative (measured: 3e-7 in log-gain after two steps of ~0.5)."""
    r_ad = tuned["result"]
    r_fd = two_steps(gradient="fd")
    assert r_fd.traces <= 1
    # an FD gradient is 2P + 1 costs (P tuned values), an exact one counts one evaluation
    P = sum(r_fd.history[name][0].size for name in ("lam", "K"))
    np.testing.assert_array_equal(r_fd.history["evaluations"], (2 * P + 1) * np.arange(1, 4))
    np.testing.assert_array_equal(two_steps().history["evaluations"], [1, 2, 3])
    np.testing.assert_allclose(r_fd.history["cost"], r_ad.history["cost"][:3], rtol=1e-6)
    for name in ("lam", "K"):
        step = np.log(r_ad.history[name][2]) - np.log(r_ad.history[name][0])
        diff = np.log(r_fd.history[name][1:3]) - np.log(r_ad.history[name][1:3])
        print(
            f"fd vs autodiff, {name}: max |Δ log gain| {np.abs(diff).max():.2e} "
            f"after steps up to {np.abs(step).max():.2f}"
        )
        assert np.abs(diff).max() < 1e-4 * np.abs(step).max(), name


def _same_history(a, b):
    for key in a:
        if key != "time":
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


@pytest.fixture
def groups_at_once(monkeypatch):
    """(groups, workers) of each gradient's `thread_map` in `tune`."""
    module = importlib.import_module("gdsmc.objective")
    seen, thread_map = [], module.thread_map

    def spy(fn, items, workers):
        items = list(items)
        seen.append((len(items), workers))
        return thread_map(fn, items, workers)

    monkeypatch.setattr(module, "thread_map", spy)
    return seen


def test_tangent_groups_and_fd_points_side_by_side(groups_at_once):
    """The default gradient's two tangent groups run side by side, and so do FD's points in
    two groups (its vmapped solves make no batched LAPACK call: `linalg.inv`). One call
    per evaluation: the start and two steps."""
    two_steps()
    assert groups_at_once == [(2, 2)] * 3
    groups_at_once.clear()
    two_steps(gradient="fd")
    assert groups_at_once == [(2, 2)] * 3


def test_checkpoints_resume_exactly(tuned):
    r, folder = tuned["result"], tuned["folder"]
    # Atomic writes: nothing but the checkpoint (and the test's copy) in the folder.
    assert sorted(os.listdir(folder)) == ["mid.ckpt", "run.ckpt"]
    # The mid-run copy holds iteration RESUME_FROM - 1 (a multiple of checkpoint_every).
    assert gdsmc.checkpoint.read_header(tuned["mid"])["iteration"] == RESUME_FROM - 1
    resumed = gdsmc.tune(
        ARM,
        POOR,
        REF,
        T1,
        optimizer=optax.sgd(LR),
        steps=STEPS,
        bounds={"lam": LAM_BOUNDS},
        checkpoint=tuned["mid"],
        checkpoint_every=CHECKPOINT_EVERY,
        resume=True,
        **TUNE_KW,
    )
    _same_history(resumed.history, r.history)
    np.testing.assert_array_equal(resumed.controller.lam, r.controller.lam)
    np.testing.assert_array_equal(resumed.controller.K, r.controller.K)
    np.testing.assert_array_equal(resumed.best.K, r.best.K)
    assert resumed.best_cost == r.best_cost and resumed.initial_cost == r.initial_cost
    # Same problem structure as `tuned`: the compiled objective is reused, not retraced.
    assert resumed.traces == 0
    assert sorted(os.listdir(folder)) == ["mid.ckpt", "run.ckpt"]
    # The last iteration (15, not a multiple of checkpoint_every) was written too: resuming
    # the finished run does nothing and returns the same result.
    done = gdsmc.tune(
        ARM,
        POOR,
        REF,
        T1,
        optimizer=optax.sgd(LR),
        steps=STEPS,
        checkpoint=tuned["path"],
        resume=True,
        **TUNE_KW,
    )
    assert done.traces == 0
    _same_history(done.history, r.history)
    np.testing.assert_array_equal(done.controller.K, r.controller.K)


def test_progress_bar_says_it_is_compiling_until_the_first_iteration(tuned, capsys):
    """The bar shows what the first wait is (compiling), then each iteration's cost. (The
    program is `tuned`'s, compiled already: the note is there whether or not it compiles.)"""
    kw = {**TUNE_KW, "progress": True}
    gdsmc.tune(ARM, POOR, REF, T1, optimizer=optax.sgd(LR), steps=2, **kw)
    err = capsys.readouterr().err
    note = err.find("compiling the closed loop")
    assert note >= 0, err
    assert err.find("cost=", note) > note and "2/2" in err, err


@pytest.mark.parametrize(
    "change, field",
    [
        (dict(cost=gdsmc.TrackingCost(w_error=100.0)), "its 'cost' differs"),
        (dict(t1=0.4, ts=np.linspace(0.0, 0.4, TS.size)), "its 't1' is 0.5, this run's 0.4"),
        (dict(plant=gdsmc.ContinuumArm(gdsmc.ArmParams(g=9.8))), "its 'plant' differs"),
        (dict(batch=2), "its 'batch' is None, this run's 2"),
        (dict(uncertainty=0.1), "its 'conditions' differs"),
    ],
)
def test_resume_refuses_another_problem(tuned, change, field):
    """The finished run's checkpoint, resumed with one piece of the problem changed: a
    `ValueError` naming the file and that piece (today's code resumed the old J0 and best
    cost under the new problem)."""
    kw = {"plant": ARM, "t1": T1, **TUNE_KW, **change}
    plant, t1 = kw.pop("plant"), kw.pop("t1")
    path = re.escape(str(tuned["path"]))
    with pytest.raises(ValueError, match=f"checkpoint {path} is for another problem: {field}"):
        gdsmc.tune(
            plant, POOR, REF, t1, optimizer=optax.sgd(LR), steps=STEPS, checkpoint=tuned["path"],
            resume=True, **kw,
        )  # fmt: skip


ADAM_STEPS, ADAM_EVERY = 6, 3


def test_adam_resumes_exactly(tmp_path):
    """An optax.adam run (its state: a step count and two moment arrays, written with the
    checkpoint's arrays) resumed from its iteration-3 checkpoint ends bit for bit where
    the run straight through does, the problem given again by equal objects built
    afresh."""
    path, mid = tmp_path / "adam.ckpt", tmp_path / "mid.ckpt"

    def copy_mid(it, cost, ctrl):
        if it == ADAM_EVERY + 1:
            shutil.copy(path, mid)

    kw = dict(optimizer=optax.adam(0.05), steps=ADAM_STEPS, checkpoint_every=ADAM_EVERY, **TUNE_KW)
    straight = gdsmc.tune(ARM, POOR, REF, T1, checkpoint=path, callback=copy_mid, **kw)
    assert gdsmc.checkpoint.read_header(mid)["iteration"] == ADAM_EVERY
    # The same problem from objects built afresh: equal values, not the same objects.
    arm = gdsmc.ContinuumArm()
    poor = gdsmc.SlidingModeController(lam=1.0, K=jnp.asarray(K_WORKING / 10), phi=0.2)
    kw.update(cost=gdsmc.TrackingCost(), ts=TS.copy())
    resumed = gdsmc.tune(arm, poor, gdsmc.default_step(arm), T1, checkpoint=mid, resume=True, **kw)
    assert resumed.message == straight.message == f"completed {ADAM_STEPS} iterations"
    assert len(resumed.history["cost"]) == ADAM_STEPS + 1
    _same_history(resumed.history, straight.history)
    for a, b in ((resumed.controller, straight.controller), (resumed.best, straight.best)):
        assert jax.tree.structure(a) == jax.tree.structure(b)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            np.testing.assert_array_equal(x, y)
    assert resumed.best_cost == straight.best_cost


# --- the parametrisation, bounds and tunable paths -----------------------------------------


@pytest.mark.parametrize(
    "P, workers, rows",
    [
        # 12 tangents on 5 workers: size 3, so 4 groups (a fifth would be padding alone).
        (12, 5, [[0, 1, 2], [3, 4, 5], [6, 7, 8], [9, 10, 11]]),
        (13, 5, [[0, 1, 2], [3, 4, 5], [6, 7, 8], [9, 10, 11], [12, 12, 12]]),
        (7, 3, [[0, 1, 2], [3, 4, 5], [6, 6, 6]]),
        (12, 2, [list(range(6)), list(range(6, 12))]),
        (4, 4, [[0], [1], [2], [3]]),
        (25, 2, [list(range(13)), list(range(13, 25)) + [24]]),
    ],
)
def test_tangent_groups(P, workers, rows):
    """The rows of X in groups of one size ceil(P / workers), ceil(P / size) of them,
    the last padded with X's last row: no group is all padding."""
    X = np.arange(P * 2.0).reshape(P, 2)
    groups = importlib.import_module("gdsmc.objective")._groups(X, workers)
    assert [g.shape for g in groups] == [(len(rows[0]), 2)] * len(rows)
    for g, r in zip(groups, rows, strict=True):
        np.testing.assert_array_equal(g, X[r])


@pytest.mark.parametrize("bounds", [(0.0, 1.0), (1.0, 2.0), (-3.0, 0.0), None])
def test_from_unbounded_stays_inside(bounds):
    """For every finite x the parameter is strictly inside its open domain (an interval,
    or (0, inf) for a positive one), eagerly and compiled, where exp and the sigmoid
    saturate (sigmoid(40) rounds to 1) or underflow; and it is the plain map elsewhere."""
    from gdsmc.objective import from_unbounded

    lo, hi = (0.0, np.inf) if bounds is None else bounds
    x = np.array([-1e3, -40.0, 40.0, 1e3])
    for v in (from_unbounded(x, bounds), jax.jit(lambda x: from_unbounded(x, bounds))(x)):
        v = np.asarray(v)
        assert np.all(np.isfinite(v)) and np.all((v > lo) & (v < hi)), v.tolist()
    plain = np.exp(0.3) if bounds is None else lo + (hi - lo) / (1 + np.exp(-0.3))
    np.testing.assert_allclose(from_unbounded(0.3, bounds), plain, rtol=1e-15)


TERMINAL = gdsmc.SlidingModeController(
    surface=gdsmc.FastTerminalSurface(lam=5.0, beta=1.0, gamma=0.5),
    reaching=gdsmc.ConstantRate(K=jnp.asarray(K_WORKING), phi=0.2),
)


def test_bounds_outside_the_declared_interval_are_refused():
    """γ lives in (0, 1): bounds (0.2, 1.5) are a ValueError naming the path, the bounds
    and the interval, before anything is traced (today: a NaN bound, every trial a
    "failed solve")."""
    traces = importlib.import_module("gdsmc.objective")._TRACES[0]
    match = r"bounds\['surface.gamma'\] must be 0 < low < high < 1.*\(0, 1\).*\(0.2, 1.5\)"
    with pytest.raises(ValueError, match=match):  # steps=0: refused before the start's solve
        gdsmc.tune(
            ARM, TERMINAL, REF, T1, tunable=("surface.lam", "surface.gamma"),
            bounds={"surface.gamma": (0.2, 1.5)}, steps=0, **TUNE_KW,
        )  # fmt: skip
    assert importlib.import_module("gdsmc.objective")._TRACES[0] == traces


TWISTING = gdsmc.SlidingModeController(
    surface=gdsmc.LinearSurface(lam=5.0),
    reaching=gdsmc.SuperTwisting(k1=2.0, k2=4.0, phi=0.05),
)


def test_default_tunable_without_K_lists_the_paths():
    """Super-twisting has no K: the default tunable=("lam", "K") is refused with the
    controller's tunable paths."""
    with pytest.raises(ValueError) as err:
        gdsmc.tune(ARM, TWISTING, REF, T1, steps=1, **TUNE_KW)
    msg = str(err.value)
    assert msg.startswith("tune: tunable field 'K' is not an array field"), msg
    paths = msg.split("its tunable paths are ")[1].split(", ")
    expected = ["surface.lam", "reaching.k1", "reaching.k2", "reaching.phi", "reaching.eps"]
    assert paths == ["lam", "phi", *expected]


# --- saving a tuned controller -----------------------------------------------------------


class UnitMasses(eqx.Module):
    """q̈ = F on two coordinates: a cheap plant for a short super-twisting tune."""

    def mass_matrix(self, q):
        return jnp.eye(2, dtype=q.dtype)

    def bias(self, q, qd):
        return jnp.zeros_like(q)

    def input_matrix(self, q):
        return jnp.eye(2, dtype=q.dtype)


def _same_module(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)  # classes and static fields
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert type(x) is type(y) and x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


def test_tuned_controllers_save_and_load(tuned, tmp_path):
    """The paper's SMC and a super-twisting SMC after `tune` (their tuned gains broadcast
    to one per coordinate, the others scalars) load from the file alone, equal leaf for
    leaf, bit for bit; the untuned controller is no template for them (equinox's leaf
    serialisation refuses the shapes)."""
    ref = gdsmc.Step(jnp.zeros(2), jnp.array([0.1, -0.05]))
    twisted = gdsmc.tune(
        UnitMasses(), TWISTING, ref, 0.3, tunable=("surface.lam", "reaching.k1", "reaching.k2"),
        steps=1, ts=np.linspace(0.0, 0.3, 7), progress=False, workers=2,
    )  # fmt: skip
    assert twisted.history["cost"].shape == (2,)
    assert twisted.controller.reaching.k1.shape == (2,) and TWISTING.reaching.k1.shape == ()
    paper = tuned["result"].controller
    for name, ctrl in (("paper", paper), ("twisting", twisted.controller)):
        gdsmc.save(tmp_path / f"{name}.json", ctrl)
        _same_module(gdsmc.load(tmp_path / f"{name}.json"), ctrl)
    with pytest.raises(Exception, match="shape"):
        eqx.tree_deserialise_leaves(_leaf_file(tmp_path, twisted.controller), TWISTING)


def _leaf_file(folder, module):
    path = folder / "leaves.eqx"
    eqx.tree_serialise_leaves(path, module)
    return path


# Rejected (NaN) steps are tested on a user's plant in tests/test_step_rules.py (tune's
# own logic, the same for every plant; the arm's programs compile several times longer).


# Robust (batched) tuning, its batches against the sweep's samples and the fixed-sample
# mode are tested on a user's plant in tests/test_conditions.py (the same code path for
# every plant; the arm's programs compile several times longer).


# --- the default step rule ----------------------------------------------------------------


def test_default_tuner_converges_from_a_poor_start():
    """Issue 15's poor start, with nothing but `steps` set (and the module's 101-point
    save grid): λ = 0.8, K = 0.05 on every coordinate, φ = 0.5, the 2 s step test,
    `TrackingCost()`. The default (Levenberg–Marquardt on the cost's residuals) must reach
    a tenth of the initial cost in 25 steps (the old defaults: sgd(0.5) reached 0.84x,
    `ArmijoDescent()` 0.34x; benchmarks/step_rules.py), and lower it at every accepted
    step."""
    poor = gdsmc.SlidingModeController(lam=0.8, K=jnp.full(6, 0.05), phi=0.5)
    ts = np.linspace(0.0, 2.0, TS.size)
    r = gdsmc.tune(ARM, poor, REF, 2.0, steps=25, ts=ts, progress=False, workers=2)
    cost = r.history["cost"]
    print(f"poor start: {cost[-1] / cost[0]:.3f} of the initial cost after 25 steps")
    assert r.message == "completed 25 iterations"
    assert cost[-1] <= 0.1 * cost[0]
    assert np.all(np.diff(cost) < 0)


# --- bad input ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(gradient="adjoint"), "'adjoint'"),
        (dict(steps=-1), "steps must be >= 0, got -1"),
        (dict(tunable=("lam", "Kp")), "'Kp'"),
        (dict(tunable="lam"), "tunable must be a non-empty tuple"),
        (dict(tunable=()), "tunable must be a non-empty tuple"),
        (dict(bounds={"phi": (0.1, 1.0)}), "'phi'"),
        (dict(batch=0), "batch must be >= 1"),
        (dict(workers=0), "workers must be an integer >= 1, got 0"),
        (dict(workers=1.5), "workers must be an integer >= 1, got 1.5"),
        (dict(uncertainty=1.0), r"Conditions.uncertainty must be in \[0, 1\), got 1.0"),
        (dict(noise_level=-0.1), "Conditions.noise_level must be None or >= 0, got -0.1"),
        (dict(noise_sample_time=0.0), "Conditions.noise_sample_time must be > 0, got 0.0"),
        (dict(optimizer="adam"), "optimizer must be None, an optax"),
        (dict(bounds={"lam": (2.0, 1.0)}), "0 < low < high"),
        (dict(max_retries=-1), "max_retries must be >= 0"),
    ],
)
def test_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gdsmc.tune(ARM, WORKING, REF, T1, **{**TUNE_KW, **kwargs})
