"""sha256 of files, read in blocks: manifests verify assets with it, runs record model folders by it."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

BLOCK = 1 << 20


def update_from_file(h, path: str | os.PathLike) -> None:
    """Feed a file's bytes to the hash object ``h``, a block at a time."""
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(BLOCK), b""):
            h.update(block)


def sha256_file(path: str | os.PathLike) -> str:
    """The sha256 (64 hex) of a file's bytes."""
    h = hashlib.sha256()
    update_from_file(h, path)
    return h.hexdigest()


def folder_hash(folder: str | os.PathLike, names=("config.json", "weights.safetensors")) -> str:
    """sha256 (16 hex) of a model folder's ``names`` (each name, then its bytes; absent ones skipped)."""
    h = hashlib.sha256()
    for name in names:
        p = Path(folder) / name
        if p.exists():
            h.update(name.encode())
            update_from_file(h, p)
    return h.hexdigest()[:16]
