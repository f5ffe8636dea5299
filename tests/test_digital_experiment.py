"""Smoke test of experiments/digital_controller.py on a tiny config: what it writes, that its
table is the metrics of the runs it made, that the chattering index counts every held
command of every loop, and the config refused before anything compiles.

Compile budget: a one-module arm (the protocol does not depend on the arm's size), 0.2 s,
one tuning step in each loop, a 2-arm sweep. Two rates, 500 and 250 Hz, so that the
slower loop is saved on the faster loop's grid (two points per hold) and the grid rule is
checked where it matters.
"""

import json

import digital_controller as dc
import numpy as np
import pytest

TINY = ["--arm.modules", "1", "--reference.t1", "0.2", "--hardware.rates", "500", "250",
        "--tuning.steps", "1", "--refine-steps", "1", "--sweep.n", "2", "--sweep.chunk", "2",
        "--output.no-cache"]  # fmt: skip
PLOTS = ("tracking.png", "control.png", "velocity.png", "sweep_rms_error.png")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "tiny"
    return dc.main([*TINY, "--out", str(out)]), out


def test_every_artifact_is_written(run):
    _, out = run
    for name in ("config.json", "metrics.json", "results.md", *PLOTS):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for name in PLOTS:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in out.parent.iterdir()] == ["tiny"]  # atomic


def test_every_held_command_is_on_the_grid(run):
    """A zero-order-held input is constant on each hold [t_k, t_k + T): its total variation
    is that of its values at the sample instants. So on a grid with a point in every hold,
    the index read on the whole grid equals the one read at the sample instants alone, and
    the 250 Hz loop's extra points (the 500 Hz grid) add nothing; and the table's index is
    that total variation per second."""
    out, _ = run
    t1 = 0.2
    for (name, lp, est, level), traj in out["trajs"].items():
        ts = np.asarray(traj.ts)
        assert ts.shape == (int(round(t1 * 500)) + 1,)
        if lp == "continuous":
            continue
        T = 1.0 / float(lp.split()[0])
        F = np.asarray(traj.F_applied)
        at_samples = np.isclose(np.mod(ts + 1e-12, T), 0.0, atol=1e-9)
        assert at_samples.sum() == int(round(t1 / T)) + 1
        tv_grid = np.abs(np.diff(F, axis=0)).sum()
        tv_samples = np.abs(np.diff(F[at_samples], axis=0)).sum()
        assert tv_grid > 0, (name, lp, est, level)
        np.testing.assert_allclose(tv_grid, tv_samples, rtol=1e-12, err_msg=str((name, lp)))
        (row,) = [r for r in out["rows"] if (r["controller"], r["loop"], r["estimator"],
                                              r["noise"]) == (name, lp, est, level)]  # fmt: skip
        np.testing.assert_allclose(row["chattering_index"], tv_samples / t1, rtol=1e-12)


def test_table_is_the_runs_metrics(run):
    out, path = run
    saved = json.loads((path / "metrics.json").read_text())
    table = (path / "results.md").read_text()
    rows = out["rows"]
    # noise 0 and 0.4; the 2 controllers on the continuous loop; on each rate's loop with each
    # estimator, those 2, the one tuned for that rate and the implicit SMC
    assert len(rows) == 2 * (2 + 2 * 2 * 4)
    for r in rows:
        assert 0.0 <= r["saturated_pct"] <= 100.0
        assert r["ok"], r
        assert f"{r['rms_error']:.3g}" in table
    assert saved["runs"] == json.loads(json.dumps(rows))  # what the table was written from
    assert "(101 points, so every held command is on it)" in table


def test_tuning_costs_are_the_loops(run):
    """On these short loops (under 1,000 samples) the default save grid is every sample, so
    the cost `tune` recorded at the start is the one a fresh simulate of those gains gives,
    and the refinement starts where the first stage ended; neither stage ends higher."""
    out, path = run
    assert set(out["tuned"]) == {500.0, 250.0}
    for rate, t in out["tuned"].items():
        assert t["tuning_grid_points"] == int(round(0.2 * rate)) + 1
        np.testing.assert_allclose(t["start_every_sample"], t["start"], rtol=1e-9)
        np.testing.assert_allclose(t["coarse_every_sample"], t["coarse"], rtol=1e-9)
        assert t["refined_every_sample"] <= t["coarse"] <= t["start"]
    assert "## Tuning in the loop" in (path / "results.md").read_text()


@pytest.mark.parametrize(
    "args, field",
    [
        (["--hardware.rates", "333"], "hardware.rates"),
        (["--hardware.delay", "1.5"], "hardware.delay"),
        (["--hardware.saturation", "0"], "hardware.saturation"),
        (["--sweep.uncertainty", "1"], "sweep.uncertainty"),
        (["--refine-steps", "-1"], "refine_steps"),
    ],
)
def test_bad_config_is_refused_before_compiling(args, field, tmp_path):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        dc.main([*TINY, *args, "--out", str(tmp_path / "bad")])
    assert not (tmp_path / "bad").exists()
