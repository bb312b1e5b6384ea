"""Atomic file and folder writes: write beside the target, then ``os.replace``.

A reader never sees a half-written file, and a failed write (disk full, permission)
leaves nothing behind and raises WriteError naming the path.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from ..core.errors import WriteError


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
    except OSError as e:
        raise WriteError(f"cannot write here ({e.strerror})", path=path) from None
    tmp = Path(name)
    try:
        yield tmp
        if tmp.exists():
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; finished files get the usual mode
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise WriteError(f"cannot write ({e.strerror})", path=path) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, *, overwrite: bool = False) -> Iterator[Path]:
    """Yield an empty staging folder beside ``path``; on success it becomes ``path``.

    An existing ``path`` is refused unless ``overwrite``; then it is replaced only once the
    new folder is complete, so a failure keeps the old one.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise WriteError("already exists (pass --overwrite to replace it)", path=path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".staging", dir=path.parent))
    except OSError as e:
        raise WriteError(f"cannot write here ({e.strerror})", path=path) from None
    try:
        yield stage
        move_into_place(stage, path, path.with_name(f".{path.name}.old"))
    except OSError as e:
        shutil.rmtree(stage, ignore_errors=True)
        raise WriteError(f"cannot write ({e.strerror})", path=path) from None
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


def move_into_place(stage: Path, path: Path, old: Path) -> None:
    """Rename the finished folder ``stage`` to ``path``; an existing ``path`` is first moved to
    ``old`` (same file system) and deleted after, so ``path`` is never half old, half new."""
    os.chmod(stage, 0o777 & ~_umask())  # mkdtemp makes 0700
    if path.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(path, old)
        os.replace(stage, path)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(stage, path)
