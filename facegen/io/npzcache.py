"""Derived arrays kept on disk between processes: one ``.npz`` per key, under ``$FACEGEN_CACHE``.

Each file stores its full key beside the arrays, so a file name collision or a file from
another layout reads as a miss. A missing, unreadable or foreign file is a miss (the caller
rebuilds and overwrites it); a cache that cannot be written only warns. Files are written
atomically, and loading never unpickles.
"""

from __future__ import annotations

import dataclasses
import os
import typing
import warnings
import zipfile
from pathlib import Path

import numpy as np

from ..core.errors import WriteError
from .atomic import atomic_path

CACHE_ENV = "FACEGEN_CACHE"


def cache_dir() -> Path:
    """``$FACEGEN_CACHE`` or ``~/.cache/facegen``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env) if env else Path.home() / ".cache" / "facegen"


def read_arrays(path: Path, key: str) -> dict[str, np.ndarray] | None:
    """The arrays stored at ``path`` under ``key``, or None."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    stored = arrays.pop("key", None)
    return arrays if stored is not None and str(stored) == key else None


def write_arrays(path: Path, key: str, arrays: dict[str, np.ndarray], what: str) -> None:
    """Store ``arrays`` at ``path`` under ``key``; on failure warn that ``what`` is not cached."""
    if "key" in arrays:
        raise ValueError("'key' is reserved for the cache key")
    try:
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, key=np.asarray(key), **typing.cast(dict[str, typing.Any], arrays))  # savez's stub reads **arrays as its flags
    except WriteError as e:
        warnings.warn(f"{what} not cached: {e}", stacklevel=3)


def to_arrays(value) -> dict[str, np.ndarray]:
    """An array, bytes, or a dataclass of arrays, numbers and such dataclasses, as named arrays."""
    if isinstance(value, np.ndarray):
        return {"value": value}
    if isinstance(value, bytes):
        return {"bytes": np.frombuffer(value, np.uint8)}
    if not dataclasses.is_dataclass(value):
        raise TypeError(f"cannot store a {type(value).__name__}")
    out = {}
    for f in dataclasses.fields(value):
        v = getattr(value, f.name)
        if dataclasses.is_dataclass(v):
            out.update({f"{f.name}.{k}": a for k, a in to_arrays(v).items()})
        elif isinstance(v, (np.ndarray, int, float, np.number)):
            out[f.name] = np.asarray(v)
        else:
            raise TypeError(f"cannot store field {f.name} ({type(v).__name__})")
    return out


def from_arrays(kind, arrays: dict[str, np.ndarray]):
    """The inverse of :func:`to_arrays` for a value of type ``kind`` (np.ndarray, bytes or the
    dataclass). KeyError when an array is missing."""
    if kind is np.ndarray:
        return arrays["value"]
    if kind is bytes:
        return arrays["bytes"].tobytes()
    hints = typing.get_type_hints(kind)
    values = {}
    for f in dataclasses.fields(kind):
        t = hints[f.name]
        if dataclasses.is_dataclass(t):
            prefix = f"{f.name}."
            values[f.name] = from_arrays(t, {k[len(prefix):]: a for k, a in arrays.items() if k.startswith(prefix)})
        elif t in (int, float):
            values[f.name] = t(arrays[f.name])
        else:
            values[f.name] = arrays[f.name]
    return kind(**values)
