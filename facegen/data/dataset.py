"""The on-disk dataset format (docs/datasets.md).

A dataset is a folder::

    dataset.json    format, version, count, vertex_count, units ("mm"), template (name + hash,
                    and for a studio template the files copied beside it), source, seed
    vertices.npy    (N, V, 3) float32, mm, template axes; memory-mapped on load
    weights.npy     (N, 100) float32 identity weights (ICT datasets only)
    names.json      (studio imports) the file each item came from, in item order
    template/       (studio imports) template.obj, parts.yaml[, landmarks.yaml]

The folder is staged beside its destination and renamed into place when complete, so a
dataset either exists whole or not at all.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..core.errors import BadInputError, MissingInputError

if TYPE_CHECKING:
    from ..template import Template

FORMAT = "facegen-dataset"
VERSION = 1


@dataclass(frozen=True)
class Dataset:
    """vertices: (N, V, 3) float32 mm (a read-only memory map); meta: dataset.json."""

    path: Path
    meta: dict
    vertices: np.ndarray

    def __len__(self) -> int:
        return len(self.vertices)

    @property
    def template_hash(self) -> str:
        return self.meta["template"]["hash"]

    def weights(self) -> np.ndarray | None:
        p = self.path / "weights.npy"
        return np.load(p, mmap_mode="r") if p.exists() else None

    def template(self, src=None):
        """The template these vertices live on (checked against the recorded hash)."""
        from ..template import load_template

        info = self.meta["template"]
        if info.get("files"):
            folder = self.path / "template"
            t = load_template(
                mesh=folder / info["files"]["mesh"],
                parts=folder / info["files"]["parts"],
                landmarks=folder / info["files"]["landmarks"] if info["files"].get("landmarks") else None,
                units=info.get("units", "mm"),
            )
        else:
            t = load_template(src)
        if t.hash != info["hash"]:
            raise BadInputError(
                f"was made on template {info['hash']}, the template found has hash {t.hash}",
                path=self.path / "dataset.json", key="template.hash",
            )
        return t

    def split(self, val_fraction: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
        """Deterministic train / validation item indices: the last ``val_fraction`` of items."""
        n_val = int(round(len(self) * val_fraction))
        idx = np.arange(len(self))
        return idx[: len(self) - n_val], idx[len(self) - n_val :]


def load_dataset(path: str | os.PathLike) -> Dataset:
    path = Path(path)
    meta_path = path / "dataset.json"
    if not path.exists():
        raise MissingInputError("dataset folder not found", path=path)
    try:
        meta = json.loads(meta_path.read_text())
    except FileNotFoundError:
        raise BadInputError("not a facegen dataset (no dataset.json)", path=path) from None
    except json.JSONDecodeError as e:
        raise BadInputError(f"not valid JSON ({e.msg})", path=meta_path) from None
    if meta.get("format") != FORMAT:
        raise BadInputError(f"format is {meta.get('format')!r}, expected {FORMAT!r}", path=meta_path, key="format")
    if meta.get("version") != VERSION:
        raise BadInputError(f"unsupported version {meta.get('version')!r}", path=meta_path, key="version")
    try:
        verts = np.load(path / "vertices.npy", mmap_mode="r")
    except FileNotFoundError:
        raise BadInputError("vertices.npy is missing", path=path) from None
    except ValueError as e:
        raise BadInputError(f"vertices.npy is damaged ({e})", path=path) from None
    expected = (meta["count"], meta["vertex_count"], 3)
    if verts.shape != expected or verts.dtype != np.float32:
        raise BadInputError(
            f"vertices.npy holds {verts.dtype} {verts.shape}, dataset.json says float32 {expected}", path=path
        )
    return Dataset(path=path, meta=meta, vertices=verts)


def write_meta(folder: Path, meta: dict) -> None:
    (folder / "dataset.json").write_text(json.dumps(meta, indent=2) + "\n")


def base_meta(template: Template, count: int, source: dict, **extra) -> dict:
    return {
        "format": FORMAT,
        "version": VERSION,
        "count": int(count),
        "vertex_count": int(template.n_verts),
        "units": "mm",
        "axes": "+y up, +z forward, +x subject's left",
        "dtype": "float32",
        "template": {"name": template.name, "hash": template.hash},
        "source": source,
        **extra,
    }
