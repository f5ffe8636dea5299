"""Every public name the package declares can be imported: each module's `__all__` and
`from <module> import *` (no compilation here); `import gdsmc` loads no JAX; one version."""

import importlib
import importlib.metadata
import pathlib
import pkgutil
import re
import subprocess
import sys
import tomllib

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
    for n in gdsmc.__all__:  # the top-level names load on first use
        getattr(gdsmc, n)
    for n in MODULES:
        importlib.import_module(n)
    public = {
        n
        for n, v in vars(gdsmc).items()
        if not n.startswith("_") and (isinstance(v, type) or callable(v))
    }
    assert public <= set(gdsmc.__all__), sorted(public - set(gdsmc.__all__))


ROOT = pathlib.Path(__file__).resolve().parents[1]

LAZY_CHILD = """
import sys
import gdsmc
assert not any(m == "jax" or m.startswith("jax.") for m in sys.modules), "import gdsmc loaded jax"
# every submodule is an attribute on first use, as when the package imported them eagerly
assert "gdsmc.descent" not in sys.modules
assert gdsmc.descent is sys.modules["gdsmc.descent"] and gdsmc.objective.check_tunable
import gdsmc.simulate, gdsmc.sweep, gdsmc.tune  # modules named as the functions they export
from gdsmc.simulate import Trajectory
for name in ("simulate", "sweep", "tune"):
    assert getattr(gdsmc, name) is getattr(sys.modules["gdsmc." + name], name), name
assert gdsmc.Trajectory is Trajectory and gdsmc.metrics is sys.modules["gdsmc.metrics"]
assert set(gdsmc.__all__) <= set(dir(gdsmc))
"""


def test_import_loads_no_jax_and_the_functions_keep_their_names():
    """`import gdsmc` imports no JAX (its names load on first use); importing the modules
    `gdsmc.simulate`, `gdsmc.sweep`, `gdsmc.tune` leaves the package's names the functions."""
    run = subprocess.run([sys.executable, "-c", LAZY_CHILD], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no_such_name"):
        gdsmc.no_such_name  # noqa: B018


def test_one_version_everywhere():
    """pyproject reads gdsmc.__version__; the installed metadata and CITATION.cff agree."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    dynamic = project["tool"]["setuptools"]["dynamic"]["version"]
    assert "version" in project["project"]["dynamic"] and dynamic == {"attr": "gdsmc.__version__"}
    assert re.fullmatch(r"\d+\.\d+\.\d+", gdsmc.__version__)
    assert importlib.metadata.version("gdsmc") == gdsmc.__version__
    cff = re.search(r"^version: (\S+)$", (ROOT / "CITATION.cff").read_text(), re.M)
    assert cff and cff.group(1) == gdsmc.__version__
