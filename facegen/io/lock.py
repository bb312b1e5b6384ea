"""Advisory file locks (``fcntl.flock``) that the kernel releases when their holder exits,
killed or not, so a lock never outlives its process.

A lock file holds its holder's pid, for the message of whoever finds it taken. Its holder may
delete it on release (``release(remove=True)``): whoever locked the file meanwhile finds, once
it holds the lock, that the path no longer names the file it locked, and starts again, so two
processes never hold "the" lock at once. A file left by a killed holder is free to take.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from ..core.errors import WriteError


class FileLock:
    """An exclusive lock on ``path``: ``acquire()`` waits for it, ``acquire(wait=False)`` gives
    up when another process holds it. Held until ``release`` or the end of the process."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._fd: int | None = None

    def acquire(self, *, wait: bool = True) -> bool:
        """Take the lock and write this process's pid into it; False when another holds it
        (``wait=False``)."""
        while True:
            fd = self._open()
            try:
                fcntl.flock(fd, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                return False
            except OSError as e:
                os.close(fd)
                raise WriteError(f"cannot lock ({e.strerror})", path=self.path) from None
            if self._still_named(fd):
                break
            os.close(fd)  # its holder removed it while we waited: lock the file the path names now
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except OSError as e:
            os.close(fd)
            raise WriteError(f"cannot write the lock ({e.strerror})", path=self.path) from None
        self._fd = fd
        return True

    def _open(self) -> int:
        for _ in range(100):
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                return os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
            except FileNotFoundError:
                continue  # the folder was removed between the two calls (the last holder tidied up)
            except OSError as e:
                raise WriteError(f"cannot write the lock ({e.strerror})", path=self.path) from None
        raise WriteError("cannot create the lock: its folder keeps disappearing", path=self.path)

    def _still_named(self, fd: int) -> bool:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return False
        mine = os.fstat(fd)
        return (st.st_dev, st.st_ino) == (mine.st_dev, mine.st_ino)

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self, *, remove: bool = False) -> None:
        """Let go of the lock; ``remove``: delete its file first (while still holding it)."""
        if self._fd is None:
            return
        if remove:
            self.path.unlink(missing_ok=True)
        os.close(self._fd)  # closing the last descriptor releases the flock
        self._fd = None

    def __enter__(self) -> FileLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def holder_pid(path: str | os.PathLike) -> int | None:
    """The pid written in a lock file (that of its last holder), or None."""
    try:
        text = Path(path).read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def lock_holder(path: str | os.PathLike, *, remove_free: bool = False) -> int | None:
    """The pid of the process holding ``path`` now (0 when it wrote none), or None when free;
    ``remove_free`` deletes a free lock file (one a killed holder left).

    Testing takes the lock for an instant: call it only where every process that takes the lock
    for real first holds a lock of its own that the caller holds (a folder lock).
    """
    try:
        fd = os.open(path, os.O_RDWR | os.O_CLOEXEC)
    except FileNotFoundError:
        return None
    except OSError as e:
        raise WriteError(f"cannot read the lock ({e.strerror})", path=path) from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return holder_pid(path) or 0
        if remove_free:
            try:
                st, mine = os.stat(path), os.fstat(fd)
            except FileNotFoundError:
                return None
            if (st.st_dev, st.st_ino) == (mine.st_dev, mine.st_ino):
                Path(path).unlink(missing_ok=True)
        return None
    finally:
        os.close(fd)
