"""Smoke test of experiments/robustness_sweep.py on a tiny config: what it writes, that its
tables are the statistics of the samples it saved, and what bad input gets."""

import json
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
import robustness_sweep  # noqa: E402

# 3 samples in chunks of 2: the last chunk is padded, the padding must not leak out. No
# tuning step (tune's loop and gradients are tests/test_tune.py's and test_gradients.py's):
# the three controllers are then the same gains, through three paths of the experiment.
# A one-module arm: what is written and how it is summarised does not depend on the arm,
# whose three modules (tests/test_reproduce_paper.py runs them) compile several times longer.
TINY = ["--sweep.n", "3", "--sweep.chunk", "2", "--sweep.levels", "0", "0.4",
        "--reference.t1", "0.3", "--tuning.steps", "0", "--robust.batch", "1",
        "--arm.modules", "1", "--output.no-cache"]  # fmt: skip
PLOTS = ("box_rms_error.png", "box_overshoot.png")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "tiny"
    return robustness_sweep.main([*TINY, "--out", str(out)]), out


def test_every_artifact_is_written(run):
    _, out = run
    for name in ("config.json", "summary.json", "results.md", "metrics.npz", *PLOTS):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for name in PLOTS:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in out.parent.iterdir()] == ["tiny"]  # atomic


def test_summary_is_numpy_statistics_of_the_saved_samples(run):
    _, out = run
    summary = json.loads((out / "summary.json").read_text())["results"]
    with np.load(out / "metrics.npz") as npz:
        arrays = dict(npz)
    table = (out / "results.md").read_text()
    compared = 0
    for name in robustness_sweep.CONTROLLERS:
        assert set(summary[name]) == {"0", "0.4"}
        for level, s in summary[name].items():
            ok = arrays[f"{name}/{level}/ok"]
            assert ok.shape == (3,) and s["n_ok"] + s["n_failed"] == 3
            assert s["n_failed"] == int((~ok).sum())
            for metric in ("rms_error", "overshoot_pct", "cost"):
                v = arrays[f"{name}/{level}/{metric}"]
                assert v.shape == (3,)
                assert np.all(np.isnan(v[~ok]))  # failed samples are NaN, never numbers
                good = v[ok & np.isfinite(v)]
                assert s[metric]["count"] == good.size
                if good.size:
                    p5, p50, p95 = np.percentile(good, [5, 50, 95])
                    np.testing.assert_allclose(
                        [s[metric]["mean"], s[metric]["p5"], s[metric]["p50"], s[metric]["p95"]],
                        [good.mean(), p5, p50, p95],
                        rtol=1e-12,
                    )
                    compared += 1
                else:  # no ok sample: no statistic may pretend otherwise
                    assert np.isnan(s[metric]["mean"]), (name, level, metric)
            # An ok sample that has not settled by t1 counts, as not reached: ranked above
            # every settled one (numpy's percentile with a sentinel there; the JSON has
            # null for inf), with the fraction reached beside it.
            settle = arrays[f"{name}/{level}/settling_time"][ok]
            st = s["settling_time"]
            assert st["count"] == settle.size
            if settle.size:
                assert st["reached"] == np.mean(np.isfinite(settle))
                for p in (5, 50, 95):
                    x = np.percentile(np.where(np.isnan(settle), 1e300, settle), p)
                    if x > 1e299:
                        assert st[f"p{p}"] is None, (name, level, p)
                    else:
                        np.testing.assert_allclose(st[f"p{p}"], x, rtol=1e-14, err_msg=name)
            r = s["rms_error"]
            row = f"| {robustness_sweep.LABELS[name]} | {level} | {s['n_failed']} / 3 | "
            assert row + f"{r['p50']:.3g} [{r['p5']:.3g}, {r['p95']:.3g}]" in table
    # the trial-and-error SMC holds every tiny-config arm: the statistics were compared
    assert compared >= 3 * len(summary["smc"]), compared


def test_existing_out_is_refused_unless_overwrite(run):
    _, out = run
    before = (out / "summary.json").read_text()
    with pytest.raises(FileExistsError, match="--overwrite"):
        robustness_sweep.main([*TINY, "--out", str(out)])
    assert (out / "summary.json").read_text() == before


@pytest.mark.parametrize(
    "args, field",
    [
        (["--sweep.n", "0"], "sweep.n"),
        (["--sweep.levels", "0", "-0.2"], "sweep.levels"),
        (["--sweep.uncertainty", "1.0"], "sweep.uncertainty"),
        (["--robust.batch", "0"], "robust.batch"),
        (["--controller.phi", "0"], "controller.phi"),
        (["--workers", "-1"], "workers"),
    ],
)
def test_bad_config_values_fail_before_compiling(args, field, tmp_path):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        robustness_sweep.main([*args, "--out", str(tmp_path / "x")])
    assert not (tmp_path / "x").exists()
