"""experiments/compare_controllers.py without running it: the config is refused before
anything compiles, and the tuning map keeps every parameter inside its declared range.
(A full run takes minutes: its numbers are in README.md and its own run directory.)"""

import pathlib
import sys

import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
import compare_controllers as cc  # noqa: E402


@pytest.mark.parametrize(
    "argv, field",
    [
        (["--steps", "-1"], "steps"),
        (["--noise-level", "-0.1"], "noise_level"),
        (["--uncertainty", "1.0"], "uncertainty"),
        (["--sweep", "0"], "sweep"),
        (["--save-dt", "0"], "save_dt"),
        (["--reference.t1", "-1"], "reference.t1"),
    ],
)
def test_bad_config_is_refused_naming_the_field(argv, field):
    cfg = cc.common.load_config(cc.Config, argv)
    with pytest.raises(ValueError, match=rf"invalid config: {field} = "):
        cc.resolve(cfg)


def test_quick_shrinks_the_protocol():
    cfg = cc.resolve(cc.common.load_config(cc.Config, ["--quick"]))
    assert cfg.reference.t1 == 2.0 and cfg.steps == 4 and cfg.sweep == 6


def test_every_tuned_parameter_maps_into_its_range():
    """Log for positive parameters, a scaled logit for bounded ones: any unconstrained
    value maps back inside, and the map inverts."""
    for name, (ctrl, paths) in cc.families().items():
        for path, (to, back) in zip(paths, cc._maps(ctrl, paths), strict=True):
            owner = cc._owner(ctrl, path)
            lo, hi = owner.intervals.get(path.rpartition(".")[2], (0.0, np.inf))
            x = cc._leaf(ctrl, path)
            np.testing.assert_allclose(back(to(x)), x, rtol=1e-12, err_msg=f"{name} {path}")
            for u in (-30.0, -1.0, 0.0, 1.0, 30.0):
                y = np.asarray(back(jnp.asarray(u)))
                assert lo <= y <= hi and np.isfinite(y), (name, path, u, y)
