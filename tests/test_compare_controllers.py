"""experiments/compare_controllers.py without running it: the config is refused before
anything compiles, and every family's tuned parameters are valid `gdsmc.tune` paths.
(A full run takes minutes: its numbers are in README.md and its own run directory.)"""

import pathlib
import sys

import pytest

import gdsmc

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
import compare_controllers as cc  # noqa: E402


@pytest.mark.parametrize(
    "argv, field",
    [
        (["--tuning.steps", "-1"], "tuning.steps"),
        (["--noise.level", "-0.1"], "noise.level"),
        (["--sweep.uncertainty", "1.0"], "sweep.uncertainty"),
        (["--sweep.n", "0"], "sweep.n"),
        (["--save-dt", "0"], "save_dt"),
        (["--reference.t1", "-1"], "reference.t1"),
        (["--workers", "-1"], "workers"),
        (["--families", "paper SMC", "bang-bang"], "families"),
        (["--output.dpi", "72"], "output.dpi"),
    ],
)
def test_bad_config_is_refused_naming_the_field(argv, field):
    with pytest.raises(ValueError, match=rf"invalid config: {field} = "):
        cc.resolve(cc.common.load_config(cc.Config, argv))


def test_quick_shrinks_the_protocol():
    cfg = cc.resolve(cc.common.load_config(cc.Config, ["--quick"]))
    assert cfg.reference.t1 == 2.0 and cfg.tuning.steps == 4 and cfg.sweep.n == 6


def test_families_choose_which_to_run():
    cfg = cc.resolve(cc.common.load_config(cc.Config, ["--families", "PID-SMC", "paper SMC"]))
    assert cfg.families == ("PID-SMC", "paper SMC")


def test_every_family_is_tunable_at_its_hand_picked_gains():
    """Each tuned path exists, is a floating array and lies inside its domain (what
    `gdsmc.tune` checks before compiling), and bounded ones declare their interval."""
    for name, (ctrl, paths) in cc.families().items():
        assert gdsmc.objective.check_tunable(name, ctrl, paths) == paths
        for path in paths:
            if path.endswith(("gamma", "rho")):
                assert gdsmc.objective.interval(ctrl, path) is not None, (name, path)
