"""`tune`'s checkpoints: a JSON header and the arrays by `equinox.tree_serialise_leaves`.

Nothing in a checkpoint is executed on load (no pickle): the header is JSON (numbers as
Python floats, which round-trip exactly), the arrays are numpy's `.npy` records read into a
template of the right structure. Writes are atomic (a temporary file in the same folder,
renamed over the target).
"""

from __future__ import annotations

import io
import json
import os
import tempfile

import equinox as eqx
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
    path = os.fspath(path)
    buffer = io.BytesIO()
    eqx.tree_serialise_leaves(buffer, arrays)
    blob = MAGIC + json.dumps(_plain(header)).encode() + b"\n" + buffer.getvalue()
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tune-", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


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
