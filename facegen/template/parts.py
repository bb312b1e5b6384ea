"""The part segmentation file: which vertices make up each face part.

Format (YAML, meant to be edited by hand or written from a DCC tool's selection sets)::

    version: 1
    vertex_count: 11248
    parts:
      nose:
        paired: false          # true for left/right parts made of two mirror pieces
        vertices: 10-12 40 97-130 ...   # 0-based indices and inclusive ranges

Every vertex belongs to exactly one part. The order of ``parts`` is the order of the
sub-latents in the model.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.sparse.csgraph import connected_components

from ..core.errors import BadInputError
from ..io.atomic import atomic_write_bytes
from ..io.yamlfile import read_yaml_mapping

PARTS_VERSION = 1
_RANGE = re.compile(r"^(\d+)(?:-(\d+))?$")


@dataclass(frozen=True)
class Parts:
    """names: part names in latent order; paired: per part; part_ids: (V,) int index into names."""

    names: tuple[str, ...]
    paired: tuple[bool, ...]
    part_ids: np.ndarray

    def mask(self, name: str) -> np.ndarray:
        return self.part_ids == self.index(name)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise BadInputError(f"unknown part '{name}'; parts are {', '.join(self.names)}") from None

    def vertices(self, name: str) -> np.ndarray:
        return np.nonzero(self.mask(name))[0]


def format_ranges(indices: np.ndarray, width: int = 96) -> str:
    """Sorted indices -> '0-12 15 20-31', wrapped to lines of about ``width`` characters."""
    idx = np.unique(np.asarray(indices, dtype=np.int64))
    if idx.size == 0:
        return ""
    breaks = np.nonzero(np.diff(idx) != 1)[0]
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    ends = np.concatenate([idx[breaks], [idx[-1]]])
    tokens = [f"{a}" if a == b else f"{a}-{b}" for a, b in zip(starts, ends)]
    lines, line = [], ""
    for tok in tokens:
        if line and len(line) + 1 + len(tok) > width:
            lines.append(line)
            line = tok
        else:
            line = f"{line} {tok}" if line else tok
    lines.append(line)
    return "\n".join(lines)


def parse_ranges(text: str, *, path: object = None, key: str = "") -> np.ndarray:
    out = []
    for tok in str(text).replace(",", " ").split():
        m = _RANGE.match(tok)
        if not m:
            raise BadInputError(f"'{tok}' is not an index or a range like 10-20", path=path, key=key)
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) else a
        if b < a:
            raise BadInputError(f"range '{tok}' runs backwards", path=path, key=key)
        out.append(np.arange(a, b + 1))
    return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)


def load_parts(path: str | os.PathLike, vertex_count: int) -> Parts:
    """Read and check a parts file against a template of ``vertex_count`` vertices."""
    path = Path(path)
    doc = read_yaml_mapping(path, "parts file")
    unknown = set(doc) - {"version", "vertex_count", "parts"}
    if unknown:
        raise BadInputError("unknown key (expected version, vertex_count, parts)", path=path, key=sorted(unknown)[0])
    if doc.get("version") != PARTS_VERSION:
        raise BadInputError(f"unsupported version {doc.get('version')!r}, expected {PARTS_VERSION}", path=path, key="version")
    if doc.get("vertex_count", vertex_count) != vertex_count:
        raise BadInputError(
            f"written for {doc['vertex_count']} vertices, the template has {vertex_count}", path=path, key="vertex_count"
        )
    parts = doc.get("parts")
    if not isinstance(parts, dict) or not parts:
        raise BadInputError("expected a non-empty mapping of part names", path=path, key="parts")
    part_ids = np.full(vertex_count, -1, dtype=np.int64)
    names: list[str] = []
    paired: list[bool] = []
    for k, (name, entry) in enumerate(parts.items()):
        key = f"parts.{name}"
        if not isinstance(entry, dict):
            raise BadInputError("expected a mapping with 'vertices'", path=path, key=key)
        extra = set(entry) - {"vertices", "paired"}
        if extra:
            raise BadInputError("unknown key (expected vertices, paired)", path=path, key=f"{key}.{sorted(extra)[0]}")
        if not isinstance(entry.get("paired", False), bool):
            raise BadInputError("expected true or false", path=path, key=f"{key}.paired")
        idx = parse_ranges(entry.get("vertices", ""), path=path, key=f"{key}.vertices")
        if idx.size == 0:
            raise BadInputError("part has no vertices", path=path, key=f"{key}.vertices")
        if idx.max() >= vertex_count:
            raise BadInputError(
                f"vertex {idx.max()} does not exist (the template has {vertex_count})", path=path, key=f"{key}.vertices"
            )
        taken = part_ids[idx] >= 0
        if taken.any():
            v = int(idx[taken][0])
            raise BadInputError(
                f"vertex {v} is already in part '{names[part_ids[v]]}'", path=path, key=f"{key}.vertices"
            )
        part_ids[idx] = k
        names.append(str(name))
        paired.append(bool(entry.get("paired", False)))
    missing = np.nonzero(part_ids < 0)[0]
    if missing.size:
        raise BadInputError(
            f"{missing.size} vertices are in no part (first: {format_ranges(missing[:10])})", path=path, key="parts"
        )
    return Parts(names=tuple(names), paired=tuple(paired), part_ids=part_ids)


def parts_yaml(parts: Parts, header: str = "") -> str:
    lines = [f"# {ln}" if ln else "#" for ln in header.splitlines()]
    lines += [f"version: {PARTS_VERSION}", f"vertex_count: {len(parts.part_ids)}", "parts:"]
    for k, name in enumerate(parts.names):
        ranges = format_ranges(np.nonzero(parts.part_ids == k)[0])
        lines.append(f"  {name}:")
        lines.append(f"    paired: {'true' if parts.paired[k] else 'false'}")
        lines.append("    vertices: >-")
        lines += [f"      {ln}" for ln in ranges.splitlines()]
    return "\n".join(lines) + "\n"


def save_parts(path: str | os.PathLike, parts: Parts, header: str = "") -> None:
    atomic_write_bytes(path, parts_yaml(parts, header).encode())


def check_parts(parts: Parts, adjacency, mirror: np.ndarray | None) -> list[str]:
    """Problems with a segmentation on a mesh; an empty list means it is sound.

    Checks that each part is one connected piece (two mirror-image pieces for a paired
    part) and, when a mirror map is given, that part(v) == part(mirror(v)).
    adjacency: (V, V) scipy sparse vertex adjacency; mirror: (V,) int or None.
    """
    problems = []
    for k, name in enumerate(parts.names):
        idx = np.nonzero(parts.part_ids == k)[0]
        n, labels = connected_components(adjacency[idx][:, idx], directed=False)
        want = 2 if parts.paired[k] else 1
        if n != want:
            problems.append(f"part '{name}' has {n} connected pieces, expected {want}")
        elif want == 2 and mirror is not None:
            first = idx[labels == 0]
            if np.any(np.isin(mirror[first], first)) and not np.all(np.isin(mirror[first], first)):
                problems.append(f"part '{name}': its two pieces are not mirror images")
            elif np.all(np.isin(mirror[first], first)):
                problems.append(f"part '{name}': one piece maps onto itself, expected a left and a right piece")
    if mirror is not None:
        bad = np.nonzero(parts.part_ids != parts.part_ids[mirror])[0]
        if bad.size:
            problems.append(f"{bad.size} vertices are in another part than their mirror (first: {int(bad[0])})")
    return problems
