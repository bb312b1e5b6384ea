"""A studio's albedo atlases (PNG, EXR, TIFF) imported into an albedo set."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..core.errors import BadInputError, MissingInputError
from ..io.atomic import atomic_dir
from ..io.images import read_image, write_image
from .albedoset import AlbedoSet, check_stack_px, load_albedo_set, set_manifest, stack_name, write_manifest
from .pixels import downsample_atlas, from_srgb8, to_srgb8

if TYPE_CHECKING:
    from ..template import Template

IMPORT_SUFFIXES = (".png", ".exr", ".tif", ".tiff")


def _pixel_kind(path: Path) -> str:
    """'float' or 'int': the stored sample type of an image file (header only)."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise BadInputError(f"not a readable image ({oiio.geterror()})", path=path)
    try:
        base = inp.spec().format.basetype
    finally:
        inp.close()
    return "float" if base in (oiio.HALF, oiio.FLOAT, oiio.DOUBLE) else "int"


def _check_map(path: Path, image: np.ndarray, want: tuple[int, int] | None) -> None:
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        ch = 1 if image.ndim == 2 else image.shape[2]
        raise BadInputError(f"has {ch} channel(s); an albedo map needs RGB or RGBA", path=path)
    h, w = image.shape[:2]
    if w != 2 * h:
        raise BadInputError(f"is {w}x{h}; an albedo atlas is two square tiles side by side (width = 2 x height)",
                            path=path)
    if want is not None and (h, w) != want:
        raise BadInputError(f"is {w}x{h}, expected {want[1]}x{want[0]} like the others", path=path)


def import_albedo(folder: str | os.PathLike, out: str | os.PathLike, template: Template, tile_px: int | None = None, *,
                  overwrite: bool = False, progress: bool = True, train_px: int | None = None) -> AlbedoSet:
    """Import a studio's albedo atlases from ``folder`` into an albedo set at ``out``.

    Every non-hidden file in ``folder`` must be a .png, .exr, .tif or .tiff atlas in the atlas
    layout (:mod:`facegen.texture.atlas`): RGB or RGBA (alpha is dropped), width = 2 x height,
    all the same size (and ``tile_px`` high when given). Integer images are taken as
    sRGB-encoded and stored as they are (16-bit rounded to 8); float images (EXR, float TIFF)
    are taken as linear and encoded to sRGB, values clipped to [0, 1]. Tiles must be at least
    ``train_px`` high; a ``train_<train_px>.npy`` stack is stored as by
    :func:`facegen.texture.albedoset.write_albedo_set`. The first file that breaks a rule is
    named in a BadInputError, and nothing is written.
    """
    from tqdm import tqdm

    folder = Path(folder)
    if not folder.is_dir():
        raise MissingInputError("albedo folder not found", path=folder)
    files = sorted(p for p in folder.iterdir() if not p.name.startswith("."))
    for p in files:
        if not p.is_file() or p.suffix.lower() not in IMPORT_SUFFIXES:
            raise BadInputError(f"not an albedo map (expected {', '.join(IMPORT_SUFFIXES)})", path=p)
    if not files:
        raise BadInputError(f"no albedo maps ({', '.join(IMPORT_SUFFIXES)}) in this folder", path=folder)
    check_stack_px(train_px, tile_px)
    want = (int(tile_px), 2 * int(tile_px)) if tile_px is not None else None
    items = []
    stack = []
    with atomic_dir(out, overwrite=overwrite) as stage:
        for i, path in enumerate(tqdm(files, desc="importing albedo maps", unit="map", disable=not progress)):
            kind = _pixel_kind(path)
            image = read_image(path)
            _check_map(path, image, want)
            if train_px is not None and image.shape[0] < int(train_px):
                raise BadInputError(f"is {image.shape[1]}x{image.shape[0]}; tiles must be at least {train_px} px "
                                    f"high (the training size)", path=path)
            want = image.shape[:2]
            rgb = image[..., :3]
            clipped = 0.0
            if rgb.dtype == np.uint8:
                encoded = rgb
            else:
                rgb = rgb.astype(np.float32)
                if not np.isfinite(rgb).all():
                    raise BadInputError("has NaN or infinite values", path=path)
                if kind == "float":
                    clipped = float(((rgb < 0) | (rgb > 1)).any(-1).mean())
                    encoded = to_srgb8(np.clip(rgb, 0, 1))
                else:
                    encoded = np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)
            name = f"albedo_import_{i}.png"
            write_image(stage / name, np.ascontiguousarray(encoded))
            if train_px is not None:
                stack.append(to_srgb8(downsample_atlas(from_srgb8(encoded), int(train_px))))
            items.append({"index": i, "file": name, "source_file": path.name,
                          "source_encoding": "linear (float)" if kind == "float" else "sRGB (integer)",
                          "source_channels": int(image.shape[2]), "clipped_fraction": round(clipped, 6)})
        extra = {}
        if train_px is not None:
            np.save(stage / stack_name(train_px), np.stack(stack), allow_pickle=False)
            extra["stacks"] = {str(int(train_px)): stack_name(train_px)}
        write_manifest(stage, set_manifest("import", template, len(files), int(want[0]), items,
                                           folder=str(folder.resolve()), **extra))
    return load_albedo_set(out)
