"""gdsmc.save / gdsmc.load (gdsmc/serialize.py): exact round trips with no template, no
overwrite unless asked, and refusals of what is not gdsmc's. Nothing here compiles a
closed loop; the round trip of controllers after `tune` is in tests/test_tune.py."""

import json
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gdsmc

TWISTING = gdsmc.SlidingModeController(
    surface=gdsmc.FastTerminalSurface(lam=jnp.arange(1.0, 7.0), beta=2.0, gamma=0.5),
    reaching=gdsmc.SuperTwisting(k1=1.5, k2=jnp.full(6, 3.0), phi=0.1, switching="sat"),
)


def _same_module(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)  # classes and static fields
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert type(x) is type(y) and x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize(
    "module",
    [
        TWISTING,
        gdsmc.SlidingModeController(lam=1.0 / 3.0, K=jnp.asarray([np.pi, 1e-300]), phi=0.2),
        gdsmc.LinearPID(kp=2.0, ki=0.5, kd=jnp.arange(1.0, 4.0)),
        gdsmc.ContinuumArm(),
        gdsmc.Step(jnp.zeros(2), jnp.array([0.1, -0.2]), t0=0.25),
        gdsmc.FixedStep(1e-3),
    ],
    ids=lambda m: type(m).__name__,
)
def test_round_trip(tmp_path, module):
    """Saved and loaded with no template: the same classes, static fields, dtypes, shapes
    and bits (1/3, π, 1e-300 included)."""
    gdsmc.save(tmp_path / "m.json", module)
    _same_module(gdsmc.load(tmp_path / "m.json"), module)


def test_no_overwrite_unless_asked(tmp_path):
    path = tmp_path / "ctrl.json"
    gdsmc.save(path, TWISTING)
    other = gdsmc.SlidingModeController(lam=2.0, K=1.0, phi=0.1)
    with pytest.raises(FileExistsError, match="overwrite=True"):
        gdsmc.save(path, other)
    _same_module(gdsmc.load(path), TWISTING)  # untouched
    gdsmc.save(path, other, overwrite=True)
    _same_module(gdsmc.load(path), other)
    assert sorted(os.listdir(tmp_path)) == ["ctrl.json"]  # no temporary file left


class UserPlant(eqx.Module):
    m: jax.Array


def test_save_refuses_what_is_not_gdsmc(tmp_path):
    with pytest.raises(ValueError, match="instance of a gdsmc module class"):
        gdsmc.save(tmp_path / "a.json", UserPlant(jnp.ones(2)))
    inside = gdsmc.TrackingCost(scale=UserPlant(jnp.ones(2)))  # a foreign class inside
    with pytest.raises(ValueError, match=r"TrackingCost.scale is a .*UserPlant"):
        gdsmc.save(tmp_path / "b.json", inside)
    assert os.listdir(tmp_path) == []


def _edited(tmp_path, edit):
    path = tmp_path / "ctrl.json"
    gdsmc.save(path, TWISTING, overwrite=True)
    data = json.loads(path.read_text())
    edit(data["module"])
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda m: m.update(module="os", **{"class": "system"}), "os.system, not a gdsmc class"),
        (lambda m: m.update(module="gdsmc.simulate", **{"class": "simulate"}), "not a concrete"),
        (lambda m: m.update(module="gdsmc.reaching", **{"class": "AbstractReaching"}), "concrete"),
        (lambda m: m["fields"].pop("reaching"), "has fields"),
        (lambda m: m["fields"]["reaching"]["fields"]["k1"].update(data=[-1.0]), "k1 must be >= 0"),
        (lambda m: m["fields"]["surface"]["fields"]["gamma"].update(data=[1.0]), "gamma must be"),
    ],
)
def test_load_refuses_an_edited_file(tmp_path, edit, match):
    """A file naming a class outside gdsmc (nothing is imported), a function or abstract
    class, other fields, or values the class refuses: a ValueError naming the file."""
    path = _edited(tmp_path, edit)
    with pytest.raises(ValueError, match=match) as err:
        gdsmc.load(path)
    assert str(path) in str(err.value)


def test_load_refuses_other_files(tmp_path):
    path = tmp_path / "x.json"
    path.write_text('{"weights": [1, 2]}')
    with pytest.raises(ValueError, match="not a gdsmc module file"):
        gdsmc.load(path)
    path.write_bytes(b"\x80\x04not json")
    with pytest.raises(ValueError, match="cannot load"):
        gdsmc.load(path)
