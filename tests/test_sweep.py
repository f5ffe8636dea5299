"""gdsmc.sweep: per-sample determinism, chunking, devices, failure masking, statistics."""

import importlib
import json
import os
import pathlib
import subprocess
import sys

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


def test_workers_change_nothing(chunks_at_once):
    """Noisy chunks (Tsit5: no LAPACK call, so they do run side by side) computed one
    after another give bit for bit what two at once gave, in the same order."""
    ts = np.linspace(0.0, 0.3, 31)
    kw = dict(n=N, key=jax.random.key(SEED), uncertainty=REL, noise_level=0.4, chunk=4, ts=ts)
    two = gdsmc.sweep(ARM, CTRL, REF, 0.3, workers=2, **kw)
    one = gdsmc.sweep(ARM, CTRL, REF, 0.3, workers=1, **kw)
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


def test_a_failed_sample_really_diverges(result):
    """Sample i is (fold_in(key, i) -> split -> perturbed arm): rebuilt by hand, the failed
    one's closed loop fails on its own, the ok one's succeeds."""
    for i in (int(np.argmin(result.ok)), int(np.argmax(result.ok))):
        kp, _ = jax.random.split(jax.random.fold_in(jax.random.key(SEED), i))
        plant = gdsmc.ContinuumArm(ARM.params.perturbed(kp, REL))
        traj = gdsmc.simulate(plant, CTRL, REF, T1, model=ARM, ts=TS, throw=False)
        assert bool(traj.ok) == bool(result.ok[i])
        if traj.ok:
            m = gdsmc.metrics.summary(traj, REF)
            np.testing.assert_allclose(result.metrics["rms_error"][i], m["rms_error"], rtol=1e-6)


COMPILES = []
jax.monitoring.register_event_duration_secs_listener(
    lambda event, duration, **kw: (
        COMPILES.append(event) if event == "/jax/core/compile/backend_compile_duration" else None
    )
)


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
        kp, _ = jax.random.split(jax.random.fold_in(jax.random.key(SEED), int(i)))
        plant = gdsmc.ContinuumArm(ARM.params.perturbed(kp, REL))
        traj = gdsmc.simulate(plant, other, REF, T1, model=ARM, ts=TS)
        m = gdsmc.metrics.summary(traj, REF)
        np.testing.assert_allclose(res.metrics["rms_error"][i], m["rms_error"], rtol=1e-6)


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


def test_keys_are_fold_in_of_the_sweep_key(result):
    want = jax.random.key_data(jax.random.fold_in(jax.random.key(SEED), 5))
    np.testing.assert_array_equal(jax.random.key_data(result.keys[5]), want)


CHILD = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, {tests!r})
import test_sweep as t
assert len(jax.devices()) == 2, jax.devices()
r = t.run(chunk=4)
print(json.dumps({{"ok": r.ok.tolist(), **{{k: v.tolist() for k, v in r.metrics.items()}}}}))
"""


def test_two_host_devices_give_the_same_samples(result):
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
    env = dict(os.environ, XLA_FLAGS=flags.strip())
    code = CHILD.format(tests=str(pathlib.Path(__file__).parent))
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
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
