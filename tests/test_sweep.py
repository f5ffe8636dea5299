"""gdsmc.sweep: per-sample determinism, chunking, devices, failure masking, statistics."""

import functools
import importlib
import json
import pathlib
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gdsmc

ARM = gdsmc.ContinuumArm()
REF = gdsmc.default_step(ARM)
# Gains that hold most, not all, 30%-perturbed arms: θ3's K = 0.1 N m is below what the
# asymmetric springs of some samples demand (see tests/test_simulate.py), so the sweep has
# both outcomes to mask.
CTRL = gdsmc.SlidingModeController(lam=5.0, K=jnp.array([20.0, 20, 20, 0.5, 0.2, 0.1]), phi=0.2)
T1, N, SEED, REL = 1.0, 8, 3, 0.3
TS = np.linspace(0.0, T1, 51)


def run(chunk, workers=2, progress=False):
    return gdsmc.sweep(
        ARM,
        CTRL,
        REF,
        T1,
        n=N,
        key=jax.random.key(SEED),
        uncertainty=REL,
        chunk=chunk,
        ts=TS,
        workers=workers,
        progress=progress,
    )


@pytest.fixture(scope="module")
def result():
    return run(chunk=4)  # two chunks, side by side


@pytest.fixture
def chunks_at_once(monkeypatch):
    """The `workers` each sweep hands its chunk loop (after the batched-LAPACK guard)."""
    module = importlib.import_module("gdsmc.sweep")  # gdsmc.sweep is the function
    seen, thread_map = [], module.thread_map

    def spy(fn, items, workers):
        seen.append(workers)
        return thread_map(fn, items, workers)

    monkeypatch.setattr(module, "thread_map", spy)
    return seen


# The noisy sweeps' one shape: 0.3 s, 31 saved points, chunks of 4.
T1_NOISY = 0.3
NOISY = dict(n=N, key=jax.random.key(SEED), chunk=4, ts=np.linspace(0.0, T1_NOISY, 31))


def test_workers_change_nothing(chunks_at_once):
    """Noisy chunks (Tsit5: no LAPACK call, so they do run side by side) computed one
    after another give bit for bit what two at once gave, in the same order."""
    kw = dict(uncertainty=REL, noise_level=0.4, **NOISY)
    two = gdsmc.sweep(ARM, CTRL, REF, T1_NOISY, workers=2, **kw)
    one = gdsmc.sweep(ARM, CTRL, REF, T1_NOISY, workers=1, **kw)
    assert chunks_at_once == [2, 1]
    np.testing.assert_array_equal(one.ok, two.ok)
    for name, values in two.metrics.items():
        np.testing.assert_array_equal(one.metrics[name], values, err_msg=name)


def test_noise_free_chunks_run_side_by_side(chunks_at_once, result):
    """Rodas5P's chunks run side by side too (no batched LAPACK call: `linalg.inv`), and
    give bit for bit what one chunk after another gives."""
    two = run(chunk=4, workers=2)
    one = run(chunk=4, workers=1)
    assert chunks_at_once == [2, 1]
    np.testing.assert_array_equal(one.ok, two.ok)
    for name, values in two.metrics.items():
        np.testing.assert_array_equal(one.metrics[name], values, err_msg=name)


def test_progress_counts_the_chunks_in_order_and_chunks_change_only_rounding(result):
    """Chunks of 3 (the last padded) report in order, and give the samples of the chunk-4
    sweep to rounding: XLA rounds batches of 3 and 4 differently (~1e-14), which can flip
    an adaptive step and grow to the solver's tolerance (README: the bound stated)."""
    calls = []
    r3 = run(chunk=3, workers=2, progress=lambda done, n: calls.append((done, n)))
    assert calls == [(3, N), (6, N), (N, N)]
    np.testing.assert_array_equal(r3.ok, result.ok)
    worst = 0.0
    for name, values in result.metrics.items():
        ok = result.ok & np.isfinite(values)
        rel = np.abs(r3.metrics[name][ok] - values[ok]) / np.maximum(np.abs(values[ok]), 1e-300)
        worst = max(worst, float(rel.max(initial=0.0)))
    print(f"chunk 3 vs 4: max relative difference of the metrics {worst:.1e}")
    assert worst < 1e-6


def test_some_samples_fail_and_are_masked(result):
    ok = result.ok
    assert ok.any() and (~ok).any(), ok
    assert result.n_failed == int((~ok).sum())
    for name, values in result.metrics.items():
        assert np.all(np.isnan(values[~ok])), name
        if name != "settling_time":
            assert np.all(np.isfinite(values[ok])), name


@eqx.filter_jit
def _sample_arm(i):
    kp, _ = jax.random.split(jax.random.fold_in(jax.random.key(SEED), i))
    return gdsmc.ContinuumArm(ARM.params.perturbed(kp, REL))


def sample_arm(i):
    """Sample i's arm rebuilt by hand: fold_in(key, i) -> split -> perturbed arm (i traced:
    one small program for every i, not each random op compiled on its own)."""
    return _sample_arm(jnp.asarray(i, dtype=jnp.int32))


@eqx.filter_jit
def rms_error(traj):
    """`gdsmc.metrics.summary(traj, REF)["rms_error"]`, as one program."""
    return gdsmc.metrics.summary(traj, REF)["rms_error"]


def test_a_failed_sample_really_diverges(result):
    """Sample i is (fold_in(key, i) -> split -> perturbed arm): rebuilt by hand, the failed
    one's closed loop fails on its own, the ok one's succeeds."""
    for i in (int(np.argmin(result.ok)), int(np.argmax(result.ok))):
        traj = gdsmc.simulate(sample_arm(i), CTRL, REF, T1, model=ARM, ts=TS, throw=False)
        assert bool(traj.ok) == bool(result.ok[i])
        if traj.ok:
            np.testing.assert_allclose(result.metrics["rms_error"][i], rms_error(traj), rtol=1e-6)


COMPILES = []  # the name of every program compiled
jax.monitoring.register_event_duration_secs_listener(
    lambda event, duration, **kw: (
        COMPILES.append(kw.get("fun_name", ""))
        if event == "/jax/core/compile/backend_compile_duration"
        else None
    )
)


def chunk_compiles(since: int) -> int:
    """How many times a sweep's chunk program was compiled since `len(COMPILES)` was
    `since`."""
    return sum("_run_chunk" in name for name in COMPILES[since:])


def perturbed_arm(key, rel):
    """ARM.perturbed(key, rel): as a sampler (partial in rel), a program with rel a
    compile-time constant, what every uncertainty level compiled before it was a leaf."""
    return ARM.perturbed(key, rel)


def test_noise_levels_and_uncertainties_share_one_program():
    """Sweeps at three noise levels, the last at another uncertainty too (array leaves of
    Conditions), run the program the first one compiled: no chunk program is compiled
    after the first sweep. The last gives the numbers of its own per-level program, one
    with the levels as compile-time constants (the uncertainty through a sampler, a
    static field, so it compiles its own program), to 1e-12: the shared program does not
    keep the first sweep's levels."""
    levels = [(REL, 0.4), (REL, 0.2), (0.1, 0.6)]
    compiled, shared = [], {}
    for u, level in levels:
        before = len(COMPILES)
        res = gdsmc.sweep(ARM, CTRL, REF, T1_NOISY, uncertainty=u, noise_level=level, **NOISY)
        compiled.append(chunk_compiles(before))
        shared[u, level] = res
    print(f"chunk programs compiled per sweep: {compiled}")
    assert compiled[0] <= 1 and compiled[1:] == [0, 0]
    u, level = levels[-1]
    cond = gdsmc.Conditions(sampler=functools.partial(perturbed_arm, rel=u), noise_level=level)
    before = len(COMPILES)
    own = gdsmc.sweep(ARM, CTRL, REF, T1_NOISY, conditions=cond, **NOISY)
    assert chunk_compiles(before) == 1  # its own program indeed
    np.testing.assert_array_equal(own.ok, shared[u, level].ok)
    for name, values in own.metrics.items():
        np.testing.assert_allclose(
            shared[u, level].metrics[name], values, rtol=1e-12, atol=0, err_msg=name
        )
    # the levels do act: other noise, other plants, other numbers
    rms = [shared[key].metrics["rms_error"] for key in levels]
    for a, b in zip(rms, rms[1:], strict=False):
        assert not np.allclose(a, b, equal_nan=True)


def test_a_sweep_of_other_gains_reuses_the_program(result):
    """A second sweep of the same structure (other gains) compiles nothing, and it is the
    sweep of its own gains, not a stale one: its samples equal their own simulate runs."""
    other = gdsmc.SlidingModeController(lam=7.0, K=1.5 * CTRL.K, phi=0.3)
    before = len(COMPILES)
    res = gdsmc.sweep(
        ARM, other, REF, T1, n=N, key=jax.random.key(SEED), uncertainty=REL, chunk=4, ts=TS
    )
    assert len(COMPILES) == before
    assert not np.array_equal(res.metrics["cost"], result.metrics["cost"], equal_nan=True)
    for i in np.flatnonzero(res.ok)[:2]:
        traj = gdsmc.simulate(sample_arm(int(i)), other, REF, T1, model=ARM, ts=TS)
        np.testing.assert_allclose(res.metrics["rms_error"][i], rms_error(traj), rtol=1e-6)


def test_summary_equals_numpy_on_ok_samples(result):
    s = result.summary()
    assert s["n_failed"] == result.n_failed and s["n_ok"] == int(result.ok.sum())
    for name in ("rms_error", "cost", "control_rms"):
        v = result.metrics[name][result.ok]
        assert s[name]["count"] == v.size
        np.testing.assert_allclose(s[name]["mean"], np.mean(v), rtol=1e-14)
        np.testing.assert_allclose(s[name]["std"], np.std(v), rtol=1e-12)
        for p in (5, 50, 95):
            np.testing.assert_allclose(s[name][f"p{p}"], np.percentile(v, p), rtol=1e-14)
        assert np.isfinite(s[name]["mean"])


def not_reached_last(v, p):
    """The p-th percentile with NaN (not reached) ranked above every value: numpy's, on
    the values with NaN replaced by a sentinel above them all (a result at the sentinel's
    scale is inf)."""
    x = np.percentile(np.where(np.isnan(v), 1e300, v), p)
    return np.inf if x > 1e299 else x


def test_summary_counts_unreached_samples_above_every_value():
    """10 ok samples of which 8 never settle: not the statistics of the 2 that did (mean =
    p50 = p95 = 0.3 s, as when the unsettled were dropped) but p50 = p95 = inf, reached =
    0.2. With a failed sample (excluded) and 3 of 19 ok samples unsettled, every
    percentile is numpy's with the unsettled ranked last."""
    ok = np.ones(10, dtype=bool)
    settle = np.array([0.3, 0.3, *[np.nan] * 8])
    s = gdsmc.SweepResult({"settling_time": settle}, ok, keys=None).summary()["settling_time"]
    assert (s["count"], s["reached"]) == (10, 0.2)
    assert s["mean"] == s["p50"] == s["p95"] == np.inf
    assert s["p5"] == 0.3  # between the two settled samples

    rng = np.random.default_rng(0)
    settle = rng.uniform(0.1, 0.9, 20)
    settle[[2, 7, 11]] = np.nan
    ok = np.ones(20, dtype=bool)
    ok[5] = False
    rms = rng.uniform(1.0, 2.0, 20)
    res = gdsmc.SweepResult({"settling_time": settle, "rms_error": rms}, ok, keys=None)
    out = res.summary()
    s = out["settling_time"]
    assert (s["count"], s["reached"]) == (19, 16 / 19)
    for p in (5, 50, 95):
        np.testing.assert_allclose(s[f"p{p}"], not_reached_last(settle[ok], p), rtol=1e-14)
    assert s["p95"] == np.inf and np.isfinite(s["p50"])
    assert out["rms_error"]["reached"] == 1.0
    np.testing.assert_allclose(out["rms_error"]["mean"], np.mean(rms[ok]), rtol=1e-14)


class Cart(eqx.Module):
    """m q̈ = F: one cart, a second plant for the one test that needs a reaching phase."""

    m: jax.Array

    def mass_matrix(self, q):
        return jnp.diag(self.m)

    def bias(self, q, qd):
        return jnp.zeros_like(q)

    def input_matrix(self, q):
        return jnp.eye(q.shape[0], dtype=q.dtype)


def test_a_metric_not_reached_is_not_a_failed_sample():
    """A step at 0.1 s whose reaching phase ends at 0.39 s (tests/test_metrics.py), swept to
    0.3 s: every sample solves, and neither settles nor reaches the surface. They are ok
    samples with NaN there, counted as not reached, not failed solves."""
    ctrl = gdsmc.SlidingModeController(lam=5.0, K=2.0, phi=0.05)
    step = gdsmc.Step(jnp.zeros(1), jnp.array([0.1]), t0=0.1)
    res = gdsmc.sweep(
        Cart(jnp.array([1.0])), ctrl, step, 0.3, n=2, key=jax.random.key(0),
        metrics=("reaching_time", "settling_time"), ts=np.linspace(0.0, 0.3, 31), workers=1,
    )  # fmt: skip
    assert np.all(res.ok) and res.n_failed == 0
    for name in ("reaching_time", "settling_time"):
        assert np.all(np.isnan(res.metrics[name])), name
        s = res.summary()[name]
        assert (s["count"], s["reached"], s["p50"]) == (2, 0.0, np.inf), name
    assert np.all(np.isfinite(res.metrics["cost"]))


def test_keys_are_fold_in_of_the_sweep_key(result):
    want = jax.random.key_data(jax.random.fold_in(jax.random.key(SEED), 5))
    np.testing.assert_array_equal(jax.random.key_data(result.keys[5]), want)


CHILD = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_num_cpu_devices", 2)  # before the backend starts
sys.path.insert(0, {tests!r})
import test_sweep as t
assert len(jax.devices()) == 2, jax.devices()
r = t.run(chunk=4)
print(json.dumps({{"ok": r.ok.tolist(), **{{k: v.tolist() for k, v in r.metrics.items()}}}}))
"""


def test_two_host_devices_give_the_same_samples(result):
    # Two host devices to shard over, by JAX's own option (no XLA flag), as a user's
    # `robustness_sweep.py --devices 2` asks for.
    code = CHILD.format(tests=str(pathlib.Path(__file__).parent))
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    got = json.loads(out.stdout.strip().splitlines()[-1])
    np.testing.assert_array_equal(got.pop("ok"), result.ok)
    # The same samples to rounding: XLA compiles the 2-device program's reductions in a
    # different order (seen: 5e-11 relative in the chattering index, bit-equal elsewhere).
    for name, values in got.items():
        np.testing.assert_allclose(
            np.array(values, dtype=float), result.metrics[name], rtol=1e-9, atol=0, err_msg=name
        )


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n": 0}, "n must be"),
        ({"uncertainty": 1.2}, "uncertainty must be"),
        ({"metrics": ("nope",)}, "unknown metric"),
        ({"chunk": 0}, "chunk must be"),
        ({"workers": 0}, "workers must be"),
        ({"noise_level": -1.0}, "noise_level must be"),
    ],
)
def test_bad_input(kwargs, match):
    args = {"n": 4, **kwargs}
    with pytest.raises(ValueError, match=match):
        gdsmc.sweep(ARM, CTRL, REF, T1, key=jax.random.key(0), **args)
