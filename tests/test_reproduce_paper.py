"""Smoke test of experiments/reproduce_paper.py: the quick protocol on a tiny config."""

import json
import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
import reproduce_paper  # noqa: E402

FIGURES = ("fig3_gd_trajectories.png", "fig4_gd_errors.png", "fig5_tracking.png",
           "fig6_tracking_disturbed.png", "fig7_forces.png", "fig8_forces_disturbed.png",
           "convergence.png")  # fmt: skip
TINY = ["--quick", "--reference.t1", "0.6", "--tuning.steps", "3", "--snapshots", "2",
        "--noise.sample-time", "0.01", "--output.no-cache",
        "--output.format", "png", "pdf"]  # fmt: skip


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "tiny"
    return reproduce_paper.main([*TINY, "--out", str(out)]), out


def test_every_artifact_is_written(run):
    _, out = run
    for name in ("config.json", "metrics.json", "results.md", *FIGURES):
        path = out / name
        assert path.is_file() and path.stat().st_size > 0, name
    for name in FIGURES:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (out / name).with_suffix(".pdf").read_bytes()[:5] == b"%PDF-"  # every format
    # results.md names the command that made it, --quick included
    made = (out / "results.md").read_text().splitlines()[2]
    command = "python experiments/reproduce_paper.py " + " ".join(TINY)
    assert made.startswith(f"Made by `{command} --out {out}` (`--quick`)"), made
    # atomic: nothing but the run directory is left in its parent
    assert [p.name for p in out.parent.iterdir()] == ["tiny"]


def test_metrics_json_keys_and_gdsmc_beats_smc(run):
    _, out = run
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) >= {"controllers", "results", "paper", "tuning"}
    assert set(metrics["controllers"]) == {"smc", "gdsmc"}
    for ctrl in ("smc", "gdsmc"):
        assert set(metrics["results"][ctrl]) == {"nominal", "disturbed", "uncertain"}
        for cond in ("nominal", "disturbed", "uncertain"):
            row = metrics["results"][ctrl][cond]
            for key in ("rms_error", "overshoot_pct", "settling_time", "control_rms",
                        "chattering", "cost"):  # fmt: skip
                assert key in row
    nominal = metrics["results"]
    assert nominal["gdsmc"]["nominal"]["cost"] < nominal["smc"]["nominal"]["cost"]
    assert len(metrics["tuning"]["history"]["cost"]) == 4
    table = (out / "results.md").read_text()
    assert "| overshoot | disturbed |" in table and "1.2 %" in table and "0.5 %" in table


def test_config_round_trip_reproduces_metrics(run, tmp_path):
    _, out = run
    again = tmp_path / "again"
    reproduce_paper.main(["--config", str(out / "config.json"), "--out", str(again)])
    first = json.loads((out / "metrics.json").read_text())
    second = json.loads((again / "metrics.json").read_text())
    assert first["results"] == second["results"]
    assert first["controllers"] == second["controllers"]


def test_existing_out_is_refused_unless_overwrite(run):
    _, out = run
    before = (out / "metrics.json").read_text()
    with pytest.raises(FileExistsError, match="--overwrite"):
        reproduce_paper.main([*TINY, "--out", str(out)])
    assert (out / "metrics.json").read_text() == before


@pytest.mark.parametrize(
    "args, field",
    [
        (["--controller.K", "-1", "50", "50", "1", "1", "1"], "controller.K"),
        (["--controller.lam", "0", "5", "5", "5", "5", "5"], "controller.lam"),
        (["--noise.level", "-0.1"], "noise.level"),
        (["--arm.m", "0.5", "nan", "0.3"], "arm.m"),
        (["--uncertainty.rel", "1.5"], "uncertainty.rel"),
    ],
)
def test_bad_config_values_fail_before_compiling(args, field, tmp_path):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        reproduce_paper.main([*args, "--out", str(tmp_path / "x")])
    assert not (tmp_path / "x").exists()


def test_unknown_field_and_wrong_type_are_refused(tmp_path):
    for args in (["--tuning.stepz", "3"], ["--tuning.steps", "many"]):
        with pytest.raises(SystemExit) as err:
            reproduce_paper.main([*args, "--out", str(tmp_path / "x")])
        assert err.value.code != 0
