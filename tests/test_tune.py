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
import shutil

import equinox as eqx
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
    assert set(h) == {"cost", "grad_norm", "step_scale", "time", "lam", "K"}
    for key in ("cost", "grad_norm", "step_scale", "time"):
        assert h[key].shape == (STEPS + 1,), key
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
    """Sign-SGD moves every log-gain by exactly ±0.4 × step scale. From λ = 1 (the gradient
    raises most λ), with NaN above λ = e^0.3 and max_retries = 1:
    iteration 1: scale 1 (λ = e^0.4) NaN, rejected; scale 1/2 (λ = e^0.2) accepted;
    iteration 2: scale 1 (e^0.6) and 1/2 (e^0.4) both NaN: tuning stops with a warning and
    returns the best controller so far."""
    with pytest.warns(UserWarning, match=r"stopped at iteration 1: 2 tries"):
        r = gdsmc.tune(
            ARM,
            POOR,
            REF,
            T1,
            cost=NaNAboveLam(limit=float(np.exp(0.3))),
            optimizer=optax.sign_sgd(0.4),
            steps=5,
            max_retries=1,
            **TUNE_KW,
        )
    assert r.message.startswith("stopped at iteration 1")
    assert "best controller" in r.message
    h = r.history
    np.testing.assert_array_equal(h["step_scale"], [1.0, 0.5])
    assert np.all(np.isfinite(h["cost"])) and h["cost"][1] < h["cost"][0]
    # The accepted half step: every log λ moved by ±0.2, the largest up.
    np.testing.assert_allclose(np.abs(np.log(h["lam"][1])), np.full(6, 0.2), rtol=1e-12)
    np.testing.assert_allclose(np.log(h["lam"][1]).max(), 0.2, rtol=1e-12)
    for ctrl in (r.controller, r.best):
        assert np.all(np.isfinite(ctrl.lam)) and np.all(np.isfinite(ctrl.K))
        assert np.all(ctrl.lam < np.exp(0.3))
    np.testing.assert_array_equal(r.best.lam, h["lam"][1])
    assert r.best_cost == h["cost"][1]


# Robust (batched) tuning, its batches against the sweep's samples and the fixed-sample
# mode are tested on a user's plant in tests/test_conditions.py (the same code path for
# every plant; the arm's programs compile several times longer).


# --- the default step rule ----------------------------------------------------------------


def test_default_tuner_converges_from_a_poor_start():
    """Issue 15's poor start, with nothing but `steps` set (and the module's 101-point
    save grid, so the compiled gradient is `tuned`'s): λ = 0.8, K = 0.05 on every
    coordinate, φ = 0.5, the 2 s step test, `TrackingCost()`. The default (gradient
    descent with an Armijo line search) must reach half the initial cost in 25 steps
    (the old default sgd(0.5) reached 0.84x), and lower it at every accepted step."""
    poor = gdsmc.SlidingModeController(lam=0.8, K=jnp.full(6, 0.05), phi=0.5)
    ts = np.linspace(0.0, 2.0, TS.size)
    r = gdsmc.tune(ARM, poor, REF, 2.0, steps=25, ts=ts, progress=False, workers=2)
    cost = r.history["cost"]
    print(f"poor start: {cost[-1] / cost[0]:.3f} of the initial cost after 25 steps")
    assert r.message == "completed 25 iterations"
    assert cost[-1] <= 0.5 * cost[0]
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
