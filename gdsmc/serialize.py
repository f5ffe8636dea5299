"""Saving and loading gdsmc's modules (a tuned controller, a plant, a reference) with no
template.

`save(path, module)` writes the whole module as JSON: each gdsmc class by its import path,
each field by name (static or not), each array by kind (JAX or numpy), dtype, shape and
values (floats as the shortest decimal that reads back to the same bits, so a round trip
is exact). `load(path)` rebuilds the module from the file alone, so a controller that
`tune` returned, its gains broadcast to one per coordinate, loads as it was saved (with
`equinox.tree_deserialise_leaves` the untuned controller is no template for it).

Only gdsmc's own classes are written or read: a module of another package (a user's plant
or cost) is refused by `save`, a file naming one by `load`, which imports nothing outside
gdsmc and executes nothing from the file (no pickle). A loaded module is built field by
field, as equinox unflattens one, and its classes' `__check_init__` checks run on it, so a
file with out-of-domain values is refused like a constructor call with them.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import json
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .checkpoint import write_atomic

FORMAT = "gdsmc-module"
VERSION = 1


class _Unsaveable(ValueError):
    pass


def save(path: str | os.PathLike, module: eqx.Module, *, overwrite: bool = False) -> None:
    """Write `module` (a gdsmc module: controller, plant, reference, ...) to `path` as
    JSON, atomically (a temporary file in the same folder, then moved into place).

    **Arguments:**

    - `path`: the file to write.
    - `module`: an instance of a gdsmc `equinox.Module` class whose fields are gdsmc
      modules, arrays of booleans, integers or floats, Python numbers, strings, None, or
      tuples and lists of those.
    - `overwrite`: replace an existing file. Default False: an existing `path` is left as
      it is and `FileExistsError` raised.

    Raises `ValueError` naming the field when something in `module` is not one of the
    above (a user's class, a function, a dict).
    """
    if not _is_gdsmc_module(module):
        raise ValueError(
            f"gdsmc.save: can save an instance of a gdsmc module class, got {type(module)}"
        )
    tree = _encode(module, type(module).__name__)
    blob = json.dumps({"format": FORMAT, "version": VERSION, "module": tree}, indent=1)
    write_atomic(path, blob.encode() + b"\n", overwrite=overwrite)


def load(path: str | os.PathLike) -> eqx.Module:
    """The module `save` wrote to `path`.

    Raises `ValueError` naming the file when it is not a gdsmc module file, names a class
    outside gdsmc or one whose fields differ from the file's (another gdsmc version), or
    holds values the class refuses.
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
        if not (isinstance(data, dict) and data.get("format") == FORMAT):
            raise _Unsaveable("it is not a gdsmc module file")
        if data.get("version") != VERSION:
            raise _Unsaveable(f"its format version is {data.get('version')!r}, not {VERSION}")
        if not isinstance(data.get("module"), dict):
            raise _Unsaveable("it holds no module")
        return _decode_module(data["module"], "the module")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, _Unsaveable) as err:
        raise ValueError(f"gdsmc.load: cannot load {path}: {err}") from err
    except ValueError as err:  # a class's own check refused a value
        raise ValueError(f"gdsmc.load: {path} holds a value its class refuses: {err}") from err


def _is_gdsmc_module(x) -> bool:
    cls = type(x)
    name = cls.__module__
    return isinstance(x, eqx.Module) and (name == "gdsmc" or name.startswith("gdsmc."))


def _encode(x, where: str):
    """`x` as JSON-able data; `where` names it in errors (`controller.reaching.k1`)."""
    if x is None or isinstance(x, bool | int | float | str):
        return x
    if isinstance(x, tuple | list):
        return {type(x).__name__: [_encode(v, f"{where}[{i}]") for i, v in enumerate(x)]}
    if isinstance(x, jax.Array | np.ndarray | np.generic):
        return _encode_array(x, where)
    if _is_gdsmc_module(x):
        cls = type(x)
        fields = {
            f.name: _encode(getattr(x, f.name), f"{where}.{f.name}")
            for f in dataclasses.fields(cls)
        }
        return {"module": cls.__module__, "class": cls.__qualname__, "fields": fields}
    raise ValueError(
        f"gdsmc.save: {where} is a {type(x).__module__}.{type(x).__qualname__}; only gdsmc's "
        "own modules, arrays, numbers, strings, None and tuples or lists of those can be saved"
    )


def _encode_array(x, where: str):
    kind = "jax" if isinstance(x, jax.Array) else "numpy" if isinstance(x, np.ndarray) else "scalar"
    if kind == "jax" and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        raise ValueError(f"gdsmc.save: {where} is a PRNG key, which cannot be saved")
    a = np.asarray(x)
    if a.dtype.kind not in "biuf":
        raise ValueError(f"gdsmc.save: {where} has dtype {a.dtype}; only bool, int, float save")
    return {
        "array": kind,
        "dtype": a.dtype.name,
        "shape": list(a.shape),
        "data": a.ravel().tolist(),
    }


def _decode(node, where: str):
    if node is None or isinstance(node, bool | int | float | str):
        return node
    if isinstance(node, dict) and len(node) == 1 and ("tuple" in node or "list" in node):
        kind, items = next(iter(node.items()))
        values = [_decode(v, f"{where}[{i}]") for i, v in enumerate(items)]
        return tuple(values) if kind == "tuple" else values
    if isinstance(node, dict) and "array" in node:
        return _decode_array(node, where)
    if isinstance(node, dict) and "module" in node:
        return _decode_module(node, where)
    raise _Unsaveable(f"{where} is not something gdsmc.save writes: {node!r}")


def _decode_array(node, where: str):
    try:
        dtype = np.dtype(node["dtype"])
        if dtype.kind not in "biuf":
            raise TypeError(f"dtype {dtype}")
        a = np.asarray(node["data"], dtype).reshape(node["shape"])
    except (KeyError, TypeError, ValueError) as err:
        raise _Unsaveable(f"{where} is not a readable array ({err})") from None
    if node["array"] == "jax":
        return jnp.asarray(a)
    return a if node["array"] == "numpy" else a[()]


def _decode_module(node, where: str):
    cls = _gdsmc_class(node.get("module"), node.get("class"), where)
    fields = node.get("fields")
    names = [f.name for f in dataclasses.fields(cls)]
    if not isinstance(fields, dict) or sorted(fields) != sorted(names):
        got = sorted(fields) if isinstance(fields, dict) else fields
        raise _Unsaveable(
            f"{where} has fields {got}, but {cls.__qualname__} has {sorted(names)} "
            "(written by another gdsmc version?)"
        )
    self = object.__new__(cls)  # as equinox unflattens a module
    for name in names:
        object.__setattr__(self, name, _decode(fields[name], f"{where}.{name}"))
    for kls in reversed(cls.__mro__):
        if "__check_init__" in vars(kls):
            kls.__check_init__(self)
    return self


def _gdsmc_class(module: str, qualname: str, where: str) -> type:
    """The gdsmc module class `module.qualname`, importing nothing outside gdsmc."""
    if not (isinstance(module, str) and isinstance(qualname, str)):
        raise _Unsaveable(f"{where} names no class")
    if not (module == "gdsmc" or module.startswith("gdsmc.")):
        raise _Unsaveable(f"{where} is a {module}.{qualname}, not a gdsmc class")
    try:
        cls = importlib.import_module(module)
        for part in qualname.split("."):
            cls = getattr(cls, part)
    except (ImportError, AttributeError) as err:
        raise _Unsaveable(f"{where} names {module}.{qualname}, which gdsmc lacks") from err
    concrete = isinstance(cls, type) and not inspect.isabstract(cls)
    if not (concrete and issubclass(cls, eqx.Module) and cls.__module__ == module):
        raise _Unsaveable(f"{where} names {module}.{qualname}, not a concrete gdsmc module class")
    return cls
