"""`tune`'s checkpoints: a JSON header and the arrays by `equinox.tree_serialise_leaves`.

Nothing in a checkpoint is executed on load (no pickle): the header is JSON (numbers as
Python floats, which round-trip exactly), the arrays are numpy's `.npy` records read into a
template of the right structure. Writes are atomic (a temporary file in the same folder,
renamed over the target).

A checkpoint belongs to one problem: `fingerprint` hashes a value (a pytree of modules,
arrays, numbers, functions) by its structure and the exact bytes of its leaves, so that
`tune(resume=True)` can refuse a checkpoint of another problem.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import re
import tempfile

import equinox as eqx
import jax
import numpy as np

MAGIC = b"GDSMC-TUNE-CHECKPOINT 1\n"


def _plain(x):
    """numpy values and arrays as JSON-able Python numbers and lists."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray | np.generic):
        return x.tolist()
    return x


def save(path, header: dict, arrays) -> None:
    """Write `header` (JSON-able) and the pytree `arrays` to `path`, atomically."""
    buffer = io.BytesIO()
    eqx.tree_serialise_leaves(buffer, arrays)
    blob = MAGIC + json.dumps(_plain(header)).encode() + b"\n" + buffer.getvalue()
    write_atomic(path, blob)


def write_atomic(path, blob: bytes, *, overwrite: bool = True) -> None:
    """Write `blob` to `path` through a temporary file in the same folder, so that `path`
    holds either its old content or all of `blob`. With `overwrite=False` an existing
    `path` is left alone and `FileExistsError` raised (a hard link, atomic too)."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".gdsmc-", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        if overwrite:
            os.replace(tmp, path)
        else:
            _link(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _link(tmp, path):
    """Move `tmp` to `path` unless `path` exists (`FileExistsError`)."""
    try:
        os.link(tmp, path)  # atomic, and fails if path exists, whoever made it
    except FileExistsError:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it") from None
    except OSError:  # a file system without hard links: check, then rename
        if os.path.exists(path):
            raise FileExistsError(f"{path} exists; pass overwrite=True to replace it") from None
        os.replace(tmp, path)


def _read(path, like_arrays=None):
    """(header, arrays or None): the arrays only when `like_arrays` is given."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            if f.readline() != MAGIC:
                raise ValueError("it does not start with the gdsmc tune checkpoint header")
            header = json.loads(f.readline())
            if not isinstance(header, dict):
                raise ValueError("its header is not a JSON object")
            if like_arrays is None:
                return header, None
            arrays = eqx.tree_deserialise_leaves(f, like_arrays)
            if f.read(1):
                raise ValueError("it has trailing data")
    except (OSError, ValueError, TypeError, KeyError, EOFError, RuntimeError) as err:
        raise ValueError(
            f"tune: checkpoint {path} is not a readable gdsmc tune checkpoint ({err})"
        ) from err
    return header, arrays


def read_header(path) -> dict:
    """The JSON header of the checkpoint at `path` (a `ValueError` naming the file if it is
    not a gdsmc tune checkpoint)."""
    return _read(path)[0]


def load(path, like_arrays) -> tuple[dict, object]:
    """(header, arrays) from `path`, the arrays read into the structure of `like_arrays`;
    a `ValueError` naming the file if it is not a gdsmc tune checkpoint or is corrupt."""
    return _read(path, like_arrays)


# A repr's memory addresses ("<function f at 0x7f...>") differ between processes.
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


def _describe(x, out: list, depth: int = 0) -> None:
    """Append to `out` a description of `x` that two values share exactly when they are
    the same problem piece: classes by module and name, dataclass (equinox module) fields
    by name, static or not, array leaves by dtype, shape and bytes (PRNG keys by their key
    data), numbers by value (exactly), functions by name, code, defaults and closure
    values."""
    if depth > 50:  # a function whose closure holds itself, say
        out.append("deeper than 50 levels")
        return
    d = depth + 1
    if x is None or isinstance(x, bool | np.bool_ | str):
        out.append(f"{type(x).__name__}:{x}")
    elif isinstance(x, int | float | np.integer | np.floating):  # 100 and 100.0 alike
        out.append(f"number:{float(x).hex() if float(x) == x else repr(x)}")
    elif isinstance(x, jax.Array | np.ndarray):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            out.append(f"key:{x.dtype}")
            x = jax.random.key_data(x)
        a = np.ascontiguousarray(np.asarray(x))
        out.append(f"array:{a.dtype.str}:{a.shape}:{hashlib.sha256(a.tobytes()).hexdigest()}")
    elif isinstance(x, dict):
        out.append(f"dict:{len(x)}")
        for k in sorted(x, key=repr):
            out.append(f"key:{k!r}")
            _describe(x[k], out, d)
    elif isinstance(x, list | tuple | set | frozenset):
        out.append(f"{type(x).__name__}:{len(x)}")
        for v in sorted(x, key=repr) if isinstance(x, set | frozenset) else x:
            _describe(v, out, d)
    elif dataclasses.is_dataclass(x) and not isinstance(x, type):
        out.append(f"class:{type(x).__module__}.{type(x).__qualname__}")
        for f in dataclasses.fields(x):
            out.append(f"field:{f.name}")
            _describe(getattr(x, f.name, None), out, d)
    elif hasattr(x, "__code__"):
        _describe_function(x, out, d)
    else:
        out.append(f"object:{type(x).__module__}.{type(x).__qualname__}:")
        out.append(_ADDRESS.sub("", repr(x)))


def _describe_function(fn, out: list, depth: int) -> None:
    out.append(f"function:{getattr(fn, '__module__', '')}.{getattr(fn, '__qualname__', '')}")
    _describe_code(fn.__code__, out, depth)
    _describe(getattr(fn, "__defaults__", None), out, depth)
    cells = getattr(fn, "__closure__", None) or ()
    _describe(tuple(c.cell_contents for c in cells), out, depth)


def _describe_code(code, out: list, depth: int) -> None:
    """Bytecode, names and constants (nested code likewise): not the file or line, so
    moving a function within its file keeps its fingerprint."""
    out.append(f"code:{hashlib.sha256(code.co_code).hexdigest()}:{code.co_names}")
    for c in code.co_consts:
        if hasattr(c, "co_code"):
            _describe_code(c, out, depth + 1)
        else:
            _describe(c, out, depth + 1)


def fingerprint(x) -> str:
    """A hash (hex) of `x`'s structure and values: equal for equal problem pieces (the
    same classes, static fields, numbers and leaf bytes), different when any differs. A
    function is known by its name, code, defaults and closure, not by the globals it
    reads."""
    out: list[str] = []
    _describe(x, out)
    return hashlib.sha256("\n".join(out).encode()).hexdigest()[:32]
