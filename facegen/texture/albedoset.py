"""Albedo sets on disk: a folder of 8-bit sRGB atlases, ``albedo.json``, optional training stacks.

:func:`write_albedo_set` writes procedural maps, :func:`facegen.texture.albedo_import.import_albedo`
a studio's; :func:`load_albedo_set` opens either. The format is in docs/textures.md.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..core.errors import BadInputError, MissingInputError
from ..io.atomic import atomic_dir
from ..io.images import read_image, write_image
from .params import AlbedoOptions, sample_albedo_params
from .pixels import downsample_atlas, from_srgb8, to_srgb8
from .procedural import render_albedo

if TYPE_CHECKING:
    from ..template import Template

SET_FORMAT = "facegen-albedo"
SET_VERSION = 1
MANIFEST = "albedo.json"
LAYOUT = ("two UDIM tiles side by side, 1001 (u in [0, 1]) left and 1002 (u in [1, 2]) right; "
          "height tile_px, width 2 tile_px; row 0 is v = 1 (OBJ UVs start at the bottom left)")


@dataclass(frozen=True)
class AlbedoSet:
    """A folder of albedo atlases: ``albedo.json`` plus one 8-bit sRGB PNG per item.

    meta:  the manifest (format, version, source, count, tile_px, template, items, ...)
    """

    path: Path
    meta: dict

    def __len__(self) -> int:
        return int(self.meta["count"])

    @property
    def files(self) -> list[Path]:
        return [self.path / item["file"] for item in self.meta["items"]]

    @property
    def tile_px(self) -> int:
        return int(self.meta["tile_px"])

    def image(self, i: int, linear: bool = True) -> np.ndarray:
        """Item ``i``: (H, W, 3) float32 linear RGB, or the stored uint8 sRGB when not ``linear``."""
        path = self.files[i]
        img = read_image(path)
        want = (self.tile_px, 2 * self.tile_px)
        if img.ndim != 3 or img.shape[:2] != want or img.shape[2] < 3 or img.dtype != np.uint8:
            raise BadInputError(f"is {img.shape[1]}x{img.shape[0]} {img.dtype}, the set's {MANIFEST} says "
                                f"{want[1]}x{want[0]} 8-bit RGB", path=path)
        img = img[..., :3]
        return from_srgb8(img) if linear else img

    def stack(self, tile_px: int) -> np.ndarray:
        """All items at ``tile_px`` (training resolution): (N, tile_px, 2 tile_px, 3) uint8 sRGB.

        Read from the set's stored stack ``train_<tile_px>.npy`` when it has one (memory-mapped,
        read-only), otherwise made from the full-size PNGs by :func:`downsample_atlas` (slow for
        big sets: store one with ``--train-size``).
        """
        tile_px = int(tile_px)
        name = self.meta.get("stacks", {}).get(str(tile_px))
        want = (len(self), tile_px, 2 * tile_px, 3)
        if name:
            path = self.path / name
            if not path.exists():
                raise MissingInputError(f"training stack listed in {MANIFEST} is missing", path=path)
            try:
                arr = np.load(path, mmap_mode="r", allow_pickle=False)
            except (ValueError, OSError, EOFError) as e:
                raise BadInputError(f"not a readable .npy stack ({e})", path=path) from None
            if arr.shape != want or arr.dtype != np.uint8:
                raise BadInputError(f"holds {arr.dtype} {tuple(arr.shape)}, expected uint8 {want}", path=path)
            return arr
        if tile_px > self.tile_px:
            raise BadInputError(f"the set is {self.tile_px} px per tile; cannot make a {tile_px} px stack",
                                path=self.path, key="tile_px")
        out = np.empty(want, np.uint8)
        for i in range(len(self)):
            out[i] = stack_item(self.image(i), tile_px)
        return out


def stack_item(image: np.ndarray, train_px: int) -> np.ndarray:
    """One map as a set's training stack holds it: the (float, linear-RGB) painting shrunk in
    linear light to ``train_px`` (:func:`downsample_atlas`), then rounded once to 8-bit sRGB.
    Anything compared with a stack (the benchmarks' procedural source) goes through this."""
    return to_srgb8(downsample_atlas(image, int(train_px)))


def stack_name(tile_px: int) -> str:
    """File name of a set's training stack at ``tile_px``."""
    return f"train_{int(tile_px)}.npy"


def check_stack_px(train_px: int | None, tile_px: int | None, key: str = "train_px") -> None:
    """Refuse a training-stack size under 4 or above the maps' tile size (None: no stack)."""
    if train_px is None:
        return
    if int(train_px) < 4:
        raise BadInputError(f"a training size must be at least 4, got {train_px}", key=key)
    if tile_px is not None and int(train_px) > int(tile_px):
        raise BadInputError(f"training size {train_px} is larger than the maps' {tile_px} px tiles", key=key)


def item_name(seed: int, index: int) -> str:
    """File name of item ``index`` of procedural set ``seed``."""
    return f"albedo_{int(seed)}_{int(index)}.png"


def set_manifest(source: str, template: Template, count: int, tile_px: int, items: list[dict], **extra) -> dict:
    """The ``albedo.json`` of a set: the common keys, then ``extra``, then the items."""
    return {
        "format": SET_FORMAT,
        "version": SET_VERSION,
        "source": source,
        "count": count,
        "tile_px": tile_px,
        "width": 2 * tile_px,
        "height": tile_px,
        "layout": LAYOUT,
        "encoding": "8-bit sRGB PNG, RGB",
        "template": {"name": template.name, "hash": template.hash},
        **extra,
        "items": items,
    }


def write_manifest(folder: Path, meta: dict) -> None:
    """Write ``albedo.json`` into a (staging) folder."""
    (folder / MANIFEST).write_text(json.dumps(meta, indent=1) + "\n")


def write_albedo_set(template: Template, count: int, seed: int, out: str | os.PathLike, tile_px: int = 1024, *,
                     options: AlbedoOptions = AlbedoOptions(), overwrite: bool = False,
                     progress: bool = True, train_px: int | None = None) -> AlbedoSet:
    """Write items 0..count-1 of set ``seed`` to ``out``: ``albedo_<seed>_<index>.png`` + ``albedo.json``.

    ``train_px`` (None: none) also stores every item shrunk to that tile size
    (:func:`downsample_atlas`) as one ``train_<train_px>.npy`` stack, (N, train_px, 2 train_px, 3)
    uint8 sRGB, which the GAN trainer reads without decoding the full-size PNGs.
    The folder is staged beside ``out`` and renamed into place when complete (an existing
    folder is refused unless ``overwrite``). The manifest records every item's parameters.
    """
    from tqdm import tqdm

    if count < 1:
        raise BadInputError(f"expected a count of at least 1, got {count}", key="count")
    if int(tile_px) < 16:
        raise BadInputError(f"tile_px must be at least 16, got {tile_px}", key="tile_px")
    check_stack_px(train_px, tile_px)
    items = []
    stack = None if train_px is None else np.empty((count, int(train_px), 2 * int(train_px), 3), np.uint8)
    with atomic_dir(out, overwrite=overwrite) as stage:
        for i in tqdm(range(count), desc="albedo maps", unit="map", disable=not progress):
            params = sample_albedo_params(seed, i, options)
            image = render_albedo(template, params, tile_px, options.gutter_px)
            name = item_name(seed, i)
            write_image(stage / name, to_srgb8(image))
            if stack is not None:
                stack[i] = stack_item(image, int(train_px))
            items.append({"index": i, "file": name, "params": params.to_json()})
        extra = {}
        if stack is not None:
            np.save(stage / stack_name(train_px), stack, allow_pickle=False)
            extra["stacks"] = {str(int(train_px)): stack_name(train_px)}
        write_manifest(stage, set_manifest("procedural", template, count, int(tile_px), items, seed=int(seed),
                                           options=options.to_json(), **extra))
    return load_albedo_set(out)


def load_albedo_set(path: str | os.PathLike) -> AlbedoSet:
    """Open an albedo set written by :func:`write_albedo_set` or
    :func:`facegen.texture.albedo_import.import_albedo`."""
    path = Path(path)
    manifest = path / MANIFEST
    if not manifest.exists():
        raise MissingInputError(f"not an albedo set (no {MANIFEST})", path=path)
    try:
        meta = json.loads(manifest.read_text())
    except json.JSONDecodeError as e:
        raise BadInputError(f"not valid JSON ({e})", path=manifest) from None
    if meta.get("format") != SET_FORMAT:
        raise BadInputError(f"expected format '{SET_FORMAT}'", path=manifest, key="format")
    if meta.get("version") != SET_VERSION:
        raise BadInputError(f"unsupported version {meta.get('version')}", path=manifest, key="version")
    return AlbedoSet(path=path, meta=meta)
