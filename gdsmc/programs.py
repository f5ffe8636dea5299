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

The key holds: the function's name; the tree structure of the arguments with the module
and class of every node and the repr of every static field and non-array leaf; the shape,
dtype and weak type of every array; `jax_enable_x64`, the default matmul precision, the
dtype promotion rule and `EQX_ON_ERROR`; the backend; the versions of jax, jaxlib, numpy,
diffrax, equinox, lineax and optimistix; and a hash of gdsmc's own source files. A
program is not kept (it runs as usual, through `jit`) when its arguments contain a class
defined outside those packages (your own plant or law: its code is not in the key), a
repr that does not pin its value (an object address, a truncated array), a traced value,
an array sharded over several devices, or when the export fails (e.g. a host callback).
Off by default: the library changes nothing until asked.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import os
import pathlib
import tempfile
import threading
import warnings
from collections.abc import Callable

import equinox as eqx
import jax
import numpy as np

from .params import is_traced

# Classes from these packages may appear in a kept program's arguments: their code is in
# the key (gdsmc's by a hash of its source, the others by their versions).
_KNOWN_PACKAGES = (
    "gdsmc",
    "diffrax",
    "equinox",
    "jax",
    "jaxlib",
    "lineax",
    "optimistix",
    "numpy",
    "builtins",
    "collections",
)
_VERSIONED = ("jax", "jaxlib", "numpy", "diffrax", "equinox", "lineax", "optimistix")
# JAX settings that change what a trace produces.
_CONFIG = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_dtype_promotion")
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


def _environment_key() -> str:
    global _environment
    if _environment is None:
        _environment = f"{_versions()};gdsmc-src={_source_hash()}"
    config = ";".join(f"{name}={getattr(jax.config, name, None)}" for name in _CONFIG)
    return (
        f"{_environment};{config};EQX_ON_ERROR={os.environ.get('EQX_ON_ERROR', '')};"
        f"backend={jax.default_backend()}"
    )


class _Uncacheable(Exception):
    pass


def _pinned_repr(value) -> str:
    text = repr(value)
    if " at 0x" in text or "..." in text:
        raise _Uncacheable(text[:80])
    return text


def _check_type(cls) -> str:
    module = getattr(cls, "__module__", "") or ""
    if module.split(".")[0] not in _KNOWN_PACKAGES:
        raise _Uncacheable(f"{module}.{cls.__qualname__}")
    return f"{module}.{cls.__qualname__}"


def _describe_tree(treedef) -> str:
    """The structure, with every node's module-qualified class and aux data."""
    children = treedef.children()
    if treedef.num_nodes == 1 and treedef.num_leaves == 1 and not children:
        return "*"
    node = treedef.node_data()
    head = "" if node is None else f"{_check_type(node[0])}[{_pinned_repr(node[1])}]"
    return f"{head}({','.join(_describe_tree(c) for c in children)})"


def _leaf_key(leaf) -> str:
    if eqx.is_array(leaf):
        aval = jax.typeof(leaf) if hasattr(jax, "typeof") else jax.core.get_aval(leaf)
        return f"A{aval.str_short()}{'w' if getattr(aval, 'weak_type', False) else ''}"
    _check_type(type(leaf))
    return f"L{type(leaf).__qualname__}:{_pinned_repr(leaf)}"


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
