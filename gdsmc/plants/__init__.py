"""Plants from other libraries, behind optional extras.

- `SoRoMoX`: a SoRoMoX soft robot (`pip install -e ".[soromox]"`), see `gdsmc.plants.soromox`.

Each adapter is imported on first use, so `import gdsmc` (and `import gdsmc.plants`) works
without the extras; using an adapter whose library is missing raises an `ImportError`
saying what to install.
"""

from __future__ import annotations

import importlib

_ADAPTERS = {"SoRoMoX": "soromox"}

__all__ = sorted(_ADAPTERS)


def __getattr__(name: str):
    if name in _ADAPTERS:
        module = importlib.import_module(f".{_ADAPTERS[name]}", __name__)
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
