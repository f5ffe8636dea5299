"""Every public name the package declares can be imported: each module's `__all__` and
`from <module> import *` (no compilation here)."""

import importlib
import pkgutil

import pytest

import gdsmc


def _modules():
    names = ["gdsmc"]
    for info in pkgutil.walk_packages(gdsmc.__path__, prefix="gdsmc."):
        names.append(info.name)
    return names


MODULES = _modules()


def test_the_walk_finds_the_subpackages():
    assert {"gdsmc.plants", "gdsmc.plants.soromox", "gdsmc.simulate"} <= set(MODULES)


@pytest.mark.parametrize("name", MODULES)
def test_every_name_in_all_is_importable(name):
    module = importlib.import_module(name)
    declared = getattr(module, "__all__", None)
    if declared is None:
        return
    assert len(set(declared)) == len(declared), f"{name}.__all__ repeats a name"
    missing = [n for n in declared if not hasattr(module, n)]
    assert not missing, f"{name}.__all__ lists names it does not have: {missing}"
    namespace = {}
    exec(f"from {name} import *", namespace)
    assert set(declared) <= set(namespace)


def test_the_package_declares_its_public_names():
    """`gdsmc.__all__` covers every public class and function exported at the top level."""
    public = {
        n
        for n, v in vars(gdsmc).items()
        if not n.startswith("_") and (isinstance(v, type) or callable(v))
    }
    assert public <= set(gdsmc.__all__), sorted(public - set(gdsmc.__all__))
