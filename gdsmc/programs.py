"""Traced programs kept on disk, so that a script's second start skips JAX's tracing.

JAX's persistent compilation cache (`jax_compilation_cache_dir`) holds XLA's compiled
executables, keyed by the lowered program: to find one, JAX must first trace the Python
code to a jaxpr and lower it, every time a process starts. For gdsmc's closed loops that
tracing is most of a warm first call (the forward-mode gradient of the step test: ~2 s of
tracing against ~0.4 s of cache read; `benchmarks/compile_times.py`).

With `enable_program_cache(directory)`, `simulate` and `Objective`'s gradients keep each
program they trace as a `jax.export` artifact (serialised StableHLO) under `directory`,
keyed by everything the trace depended on, and a later process deserialises it instead of
tracing. The program run is the exported one in both processes, so a rerun computes
exactly what the first run did (tested bit for bit against the plain `jit` path). The
XLA compile of the exported program still goes through JAX's own persistent cache when
that is on (the shipped experiments turn both on).

The key holds: the function's name; the tree structure of the arguments, each node's
class and its static data (an `eqx.Module`'s static fields) walked recursively, with every
non-array leaf; the shape, dtype and weak type of every array; every `jax.config` value as
this thread sees it (none left out: a setting that cannot change a trace only costs a
retrace when it changes); the EQX_* settings equinox's modules hold (read by equinox at
its import: `os.environ` afterwards changes nothing); the backend; the versions of jax,
jaxlib, numpy, diffrax, equinox, lineax and optimistix; and a hash of gdsmc's own source.

A static value is pinned when it is None, a bool, int, float, complex or str, a numpy
scalar or numeric dtype, a tuple, list, dict or frozenset of pinned values, a class defined
in gdsmc, diffrax, equinox, lineax or optimistix (or a Python or numpy scalar type), an
instance of such a class whose state (a dataclass's fields, as an `eqx.Module`'s, else its
attributes) is pinned in turn, or a function such a package defines at top level or in a
class, found again by its qualified name (a bound method: its instance pinned too).
Anything else makes the program not kept (it runs as usual, through `jit`): a class of
your own anywhere in the arguments (your plant, law or sampler: its code is not in the
key), a lambda, closure or other function, an array or traced value inside a static field,
an object of another package, a traced argument, an array sharded over several devices,
or a program whose export fails (e.g. a host callback).
Off by default: the library changes nothing until asked.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import hashlib
import importlib.metadata
import os
import pathlib
import sys
import tempfile
import threading
import types
import warnings
from collections.abc import Callable

import equinox as eqx
import jax
import numpy as np

from .params import is_traced

# Classes and functions from these packages may appear in a kept program's static values:
# their code is in the key (gdsmc's by a hash of its source, the others by their versions).
_KNOWN_PACKAGES = ("gdsmc", "diffrax", "equinox", "lineax", "optimistix")
_VERSIONED = ("jax", "jaxlib", "numpy", "diffrax", "equinox", "lineax", "optimistix")
_SCALARS = (bool, int, float, complex, str)
# Python's containers, as tree nodes and as static values (their own code is Python's).
_CONTAINERS = (tuple, list, dict, type(None), collections.OrderedDict, collections.defaultdict)
_DEPTH = 64  # deeper static values are not kept (a cycle, or nothing gdsmc builds)
_SUFFIX = ".jaxexport"

_directory: pathlib.Path | None = None
_loaded: dict[str, Callable | None] = {}  # key -> the exported program's call (None: not kept)
_lock = threading.Lock()  # guards _loaded and _key_locks
_key_locks: dict[str, threading.Lock] = {}  # one trace or read per key, other keys go on
_warned: set[str] = set()
_environment: str | None = None


def enable_program_cache(directory: str | os.PathLike) -> None:
    """Keep traced programs under `directory` (created if needed) from now on."""
    global _directory
    path = pathlib.Path(directory)
    path.mkdir(parents=True, exist_ok=True)
    _directory = path


def disable_program_cache() -> None:
    """Stop keeping and reading programs (those already loaded in this process are
    forgotten too)."""
    global _directory
    _directory = None
    with _lock:
        _loaded.clear()
        _key_locks.clear()


def program_cache_dir() -> pathlib.Path | None:
    """The directory programs are kept in, or None when the cache is off."""
    return _directory


def _source_hash() -> str:
    h = hashlib.sha256()
    root = pathlib.Path(__file__).resolve().parent
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def _versions() -> str:
    out = []
    for name in _VERSIONED:
        try:
            out.append(f"{name}={importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            out.append(f"{name}=none")
    return ";".join(out)


class _Uncacheable(Exception):
    pass


def _config_value(value) -> str:
    """A JAX setting's value as text: JAX's enums by name, a device by its repr."""
    if isinstance(value, enum.Enum):
        return f"{type(value).__module__}.{type(value).__qualname__}.{value.name}"
    try:
        return _static(value)
    except _Uncacheable:
        text = repr(value)
        if " at 0x" in text or "..." in text:
            raise
        return f"{type(value).__module__}.{type(value).__qualname__}:{text}"


def _equinox_settings() -> str:
    """The EQX_* values equinox's modules hold: what equinox read from the environment
    at its import (a later change to os.environ does not reach them)."""
    found = []
    for name, module in sorted(sys.modules.copy().items()):  # another thread may import
        if module is None or name.split(".")[0] != "equinox":
            continue
        for attr, value in sorted(vars(module).copy().items()):
            if attr.startswith("EQX_"):
                found.append(f"{name}.{attr}={value!r}")
    return ";".join(found)


def _environment_key() -> str:
    """Versions, gdsmc's source, every `jax.config` value (the thread's own, under a
    context manager), equinox's settings and the backend."""
    global _environment
    if _environment is None:
        _environment = f"{_versions()};gdsmc-src={_source_hash()}"
    config = ";".join(f"{k}={_config_value(v)}" for k, v in sorted(jax.config.values.items()))
    return f"{_environment};{config};{_equinox_settings()};backend={jax.default_backend()}"


def _known(obj) -> str:
    """The module-qualified name of a class or function defined in a known package."""
    module = getattr(obj, "__module__", None) or ""
    qualname = getattr(obj, "__qualname__", None) or ""
    if module.split(".")[0] not in _KNOWN_PACKAGES or "<" in qualname:
        raise _Uncacheable(f"{module}.{qualname}")
    return f"{module}.{qualname}"


def _function(fn) -> str:
    """A function, by name: only one that its module defines at top level (or a class
    there does), found again under that name; not a lambda, closure or local function."""
    name = _known(fn)
    found = sys.modules.get(fn.__module__)
    for part in fn.__qualname__.split("."):
        found = getattr(found, part, None)
    if getattr(found, "__func__", found) is not fn:  # a classmethod is found bound
        raise _Uncacheable(name)
    return f"fn:{name}"


def _instance(value, depth) -> str:
    """An instance of a known package's class: its class and, recursively, its state
    (a dataclass's fields, as an `eqx.Module`'s are, else its attributes and slots)."""
    cls = type(value)
    name = _known(cls)
    if isinstance(value, enum.Enum):
        return f"{name}.{value.name}"
    if dataclasses.is_dataclass(value):
        names = [f.name for f in dataclasses.fields(value)]
    else:
        slots = {s for c in cls.__mro__ for s in getattr(c, "__slots__", ())}
        names = sorted(getattr(value, "__dict__", {})) + sorted(slots - {"__dict__", "__weakref__"})
    # a subclass of a builtin (a str or a tuple, say) holds its value there
    bases = [b for b in (*_SCALARS, tuple, list, dict, frozenset) if isinstance(value, b)]
    state = [_static(bases[0](value), depth)] if bases else []
    missing = object()
    for attr in names:
        field = getattr(value, attr, missing)
        state.append(f"{attr}=" + ("-" if field is missing else _static(field, depth)))
    return f"{name}{{{','.join(state)}}}"


def _static(value, depth: int = 0) -> str:
    """Text that pins a static value (tree-node data or a non-array leaf), recursively;
    `_Uncacheable` for anything whose value or code the key cannot pin."""
    if depth > _DEPTH:
        raise _Uncacheable("too deep")
    depth += 1
    cls = type(value)
    if value is None or cls in _SCALARS:
        return f"{cls.__name__}:{value!r}"
    if isinstance(value, np.generic) and cls.__module__ == "numpy" and value.dtype.kind in "biufc":
        return f"np.{value.dtype.str}:{value.tobytes().hex()}"
    if isinstance(value, np.dtype) and value.kind in "biufc":
        return f"dtype:{value.str}"
    if cls in (tuple, list):
        return f"{cls.__name__}({','.join(_static(v, depth) for v in value)})"
    if cls is frozenset:
        return f"frozenset({','.join(sorted(_static(v, depth) for v in value))})"
    if cls is dict:
        items = (f"{_static(k, depth)}:{_static(v, depth)}" for k, v in value.items())
        return f"dict({','.join(items)})"
    if isinstance(value, type):
        if value in _CONTAINERS + _SCALARS or (
            issubclass(value, np.generic) and value.__module__ == "numpy"
        ):
            return f"class:{value.__module__}.{value.__name__}"
        return f"class:{_known(value)}"
    if isinstance(value, types.FunctionType):
        return _function(value)
    if isinstance(value, types.MethodType):
        return f"method:{_static(value.__self__, depth)}.{_function(value.__func__)}"
    if eqx.is_array(value) or is_traced(value):
        raise _Uncacheable(f"an array among static values: {cls.__name__}")
    return _instance(value, depth)


def _describe_tree(treedef) -> str:
    """The structure, with every node's class and its static data."""
    children = treedef.children()
    if treedef.num_nodes == 1 and treedef.num_leaves == 1 and not children:
        return "*"
    cls, data = treedef.node_data()
    head = cls.__name__ if cls in _CONTAINERS else _known(cls)
    return f"{head}[{_static(data)}]({','.join(_describe_tree(c) for c in children)})"


def _leaf_key(leaf) -> str:
    if eqx.is_array(leaf):
        try:
            aval = jax.typeof(leaf) if hasattr(jax, "typeof") else jax.core.get_aval(leaf)
        except TypeError as err:  # e.g. a numpy array of objects
            raise _Uncacheable(str(err)[:80]) from err
        return f"A{aval.str_short()}{'w' if getattr(aval, 'weak_type', False) else ''}"
    return f"L{_static(leaf)}"


def program_key(name: str, args) -> str | None:
    """The cache key of `name` called on `args` (a pytree), or None if not cacheable."""
    leaves, treedef = jax.tree.flatten(args)
    if any(is_traced(leaf) for leaf in leaves):
        return None
    if any(isinstance(leaf, jax.Array) and len(leaf.devices()) > 1 for leaf in leaves):
        return None  # sharded over devices: an exported program is for one device
    try:
        text = "|".join(
            (name, _environment_key(), _describe_tree(treedef), *map(_leaf_key, leaves))
        )
    except _Uncacheable:
        return None
    return hashlib.sha256(text.encode()).hexdigest()[:40]


def _write_atomic(path: pathlib.Path, blob: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise


def _exported_call(fn, name, key, args, out_tree):
    """The jitted call of the exported program for `key`: read from disk, or traced,
    exported and written. None if it cannot be exported."""
    from jax import export

    dyn, static = eqx.partition(args, eqx.is_array)
    in_leaves, in_tree = jax.tree.flatten(dyn)
    path = _directory / f"{name}-{key}{_SUFFIX}"
    exp = None
    if path.exists():
        try:
            exp = export.deserialize(bytearray(path.read_bytes()))
            if len(exp.in_avals) != len(in_leaves) or len(exp.out_avals) != out_tree.num_leaves:
                exp = None
        except Exception:  # a truncated or foreign file: trace again and replace it
            exp = None
    if exp is None:

        def flat(leaves):
            out = fn(*eqx.combine(jax.tree.unflatten(in_tree, leaves), static))
            leaves_out, tree = jax.tree.flatten(out)
            if tree != out_tree:
                raise _Uncacheable(f"{name}: output structure {tree} is not {out_tree}")
            return leaves_out

        try:
            exp = export.export(jax.jit(flat))(in_leaves)
            _write_atomic(path, exp.serialize())
        except _Uncacheable:
            return None
        except Exception as err:  # e.g. a host callback, or flatbuffers missing
            why = f"{type(err).__name__}: {str(err)[:200]}"
            if why not in _warned:
                _warned.add(why)
                warnings.warn(
                    f"gdsmc.programs: {name} cannot be kept on disk and runs as usual "
                    f"({why}). Host callbacks come from equinox's runtime checks: set "
                    "EQX_ON_ERROR=nan before importing equinox to keep such programs.",
                    RuntimeWarning,
                    stacklevel=4,
                )
            return None
    call = jax.jit(exp.call)

    def run(args):
        leaves = jax.tree.leaves(eqx.filter(args, eqx.is_array))
        return jax.tree.unflatten(out_tree, call(leaves))

    return run


def call(fn: Callable, args: tuple, out_tree, name: str | None = None):
    """`fn(*args)`, through the kept program when the cache is on and `args` allow it.

    **Arguments:** `fn` a function of `args` (jit-able; arrays traced, the rest static),
    `args` a tuple, `out_tree` the tree structure of `fn`'s output (known without
    tracing: a program whose output does not have it is not kept), or a function of no
    arguments that returns it (called only when the cache is on), `name` a file-name
    prefix (default `fn.__name__`).
    """
    if _directory is None:
        return fn(*args)
    name = name or getattr(fn, "__name__", "program")
    key = program_key(name, args)
    if key is None:
        return fn(*args)
    if callable(out_tree):
        out_tree = out_tree()
    with _lock:
        key_lock = _key_locks.setdefault(key, threading.Lock())
    with key_lock:
        if key not in _loaded:
            _loaded[key] = _exported_call(fn, name, key, args, out_tree)
        run = _loaded[key]
    return fn(*args) if run is None else run(args)


def tuple_tree(n: int):
    """The tree structure of a tuple of `n` arrays."""
    return jax.tree.structure(tuple(np.zeros(()) for _ in range(n)))


def kept(name: str, outputs: int):
    """Decorate a function of positional arguments returning a tuple of `outputs` arrays
    so that its calls go through `call` (the program kept on disk when the cache is on)."""
    tree = tuple_tree(outputs)

    def wrap(fn):
        def wrapper(*args):
            return call(fn, args, tree, name)

        wrapper.__wrapped__ = fn
        wrapper.__name__ = name
        wrapper.__doc__ = fn.__doc__
        return wrapper

    return wrap
