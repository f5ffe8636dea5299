"""experiments/more_modules.py refuses bad configs before anything compiles, and the
experiments' ArmConfig builds N-module arms (the protocol itself is run by hand: its
--quick takes minutes of compilation, too long for the suite)."""

import pathlib
import re
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
import common  # noqa: E402
import more_modules  # noqa: E402


@pytest.mark.parametrize(
    "args, field",
    [
        (["--modules", "3", "0"], "modules"),
        (["--t1", "-1"], "t1"),
        (["--body.stiffness", "nan"], "body.stiffness"),
        (["--body.damping", "-1"], "body.damping"),
        (["--gains.K-angle", "0"], "gains.K_angle"),
        (["--convergence-max", "3"], "convergence_max"),
    ],
)
def test_bad_config_fails_before_compiling(args, field, tmp_path):
    with pytest.raises(ValueError, match="invalid config: " + re.escape(field) + " = "):
        more_modules.main([*args, "--out", str(tmp_path / "x")])
    assert not (tmp_path / "x").exists()


def test_quick_is_smaller():
    cfg = more_modules.resolve(more_modules.Config(quick=True))
    assert cfg.modules == (3, 6) and cfg.t1 == 1.0 and cfg.tuning.steps == 2


def test_arm_config_for_n_modules():
    arm = common.ArmConfig(modules=5).build()
    assert arm.n_modules == 5 and arm.params.k.shape == (5, 2)
    two = common.ArmConfig(m=(0.5, 0.4), k=((800, 800), (600, 600)), c=((6, 6), (5, 5)),
                           s0=(0.2, 0.2)).build()  # fmt: skip
    assert two.n_modules == 2
    assert common.ArmConfig().build().n_modules == 3


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(m=(0.5, 0.4)), "arm.k"),
        (dict(modules=0), "arm.modules"),
        (dict(m=(0.5, float("nan"), 0.3)), "arm.m"),
        (dict(c=((6, 6), (5, -1), (4, 4))), "arm.c"),
    ],
)
def test_bad_arm_config(kwargs, field):
    with pytest.raises(ValueError, match="invalid config: " + re.escape(field) + " = "):
        common.ArmConfig(**kwargs).build()
