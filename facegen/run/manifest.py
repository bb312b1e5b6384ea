"""A run folder's manifests: one JSON line per finished item (its files' hashes, its recipe
hash, the model hashes), appended durably by each shard and merged by item at the end."""

from __future__ import annotations

import json
import os
from pathlib import Path

from ..core.errors import WriteError
from ..io.atomic import atomic_write_bytes
from ..io.hashing import sha256_file


def read_jsonl(path: Path) -> list[dict]:
    """Lines of a JSON-lines file; a torn last line (a kill mid-write) is ignored."""
    rows: list[dict] = []
    try:
        text = path.read_text()
    except FileNotFoundError:
        return rows
    for line in text.splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def manifest_entries(out: Path) -> dict[int, dict]:
    """The latest manifest line per item index, over every shard's manifest and the merged one."""
    entries: dict[int, dict] = {}
    files = sorted((out / "manifest").glob("*.jsonl")) if (out / "manifest").is_dir() else []
    for path in [out / "manifest.jsonl", *files]:
        for row in read_jsonl(path):
            if isinstance(row.get("index"), int):
                entries[row["index"]] = row
    return entries


def verifies(out: Path, entry: dict, spec: str, models: dict) -> bool:
    """Does the asset on disk still match its manifest line, the recipe item and the models?"""
    if entry.get("recipe") != spec or entry.get("models") != models:
        return False
    folder = out / entry.get("id", "")
    for name, digest in entry.get("files", {}).items():
        p = folder / name
        if not p.is_file() or sha256_file(p) != digest:
            return False
    return bool(entry.get("files"))


def append_line(path: Path, row: dict) -> None:
    """Append one JSON line durably; a torn tail from an earlier kill is cut off first."""
    line = (json.dumps(row, sort_keys=True) + "\n").encode()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "ab+") as f:
            size = f.seek(0, os.SEEK_END)
            if size:
                f.seek(size - 1)
                if f.read(1) != b"\n":
                    f.seek(0)
                    data = f.read()
                    f.truncate(data.rfind(b"\n") + 1)
            f.seek(0, os.SEEK_END)
            f.write(line)
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        raise WriteError(f"cannot write ({e.strerror})", path=path) from None


def merge_manifests(out: Path, count: int | None = None) -> list[dict]:
    """Write ``manifest.jsonl``: one line per item, by index (only items that still exist)."""
    entries = manifest_entries(out)
    rows = [entries[i] for i in sorted(entries) if (count is None or i < count) and (out / entries[i]["id"]).is_dir()]
    atomic_write_bytes(out / "manifest.jsonl", "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows).encode())
    return rows
