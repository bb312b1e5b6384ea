"""A sheet of example procedural maps beside the heads they dress (docs/albedo.png)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..core.errors import BadInputError
from . import atlas as atlas_mod
from .params import AlbedoOptions, sample_albedo_params
from .pixels import to_srgb8
from .procedural import render_albedo
from .skin import linear_to_srgb

if TYPE_CHECKING:
    from ..template import Template


def _shrink(image: np.ndarray, factor: int) -> np.ndarray:
    """Box-filter an (H, W, C) linear image by an integer factor."""
    if factor <= 1:
        return image
    h, w, c = image.shape
    return image[: h - h % factor, : w - w % factor].reshape(h // factor, factor, w // factor, factor, c).mean((1, 3))


def albedo_picture(template: Template, seed: int = 0, indices=(0, 1, 2, 3), size: int = 224, tile_px: int | None = None,
                   options: AlbedoOptions = AlbedoOptions()) -> np.ndarray:
    """A sheet of example maps, one row per item: the atlas, then the head front and three-quarter.

    The heads are rendered with vertex colours on a twice-subdivided copy of the template
    (:func:`facegen.texture.atlas.preview_mesh`), the atlas sampled at each corner's UVs.
    ``tile_px`` (default 2 * size) must be a multiple of ``size``; the atlas is box-filtered down.
    Returns (rows * size + gaps, 4 * size + gaps, 3) uint8 sRGB.
    """
    from ..render import Camera, draw_text, grid, render, side_by_side

    tile_px = 2 * size if tile_px is None else int(tile_px)
    if tile_px % size:
        raise BadInputError(f"tile_px {tile_px} is not a multiple of size {size}", key="tile_px")
    verts, tris, corner_uvs = atlas_mod.preview_mesh(template, 2)
    rows = []
    for i in indices:
        p = sample_albedo_params(seed, i, options)
        image = render_albedo(template, p, tile_px, options.gutter_px)
        flat = to_srgb8(_shrink(image, tile_px // size))
        colours = linear_to_srgb(atlas_mod.preview_colors(len(verts), tris, corner_uvs, image))
        heads = [render(verts, tris, colours, Camera(view=v, width=size, height=size)) for v in ("front", "three_quarter")]
        label = f"{seed}/{i}  tone {p.tone:.2f}  {p.hair_style}{'  beard' if p.beard else ''}"
        rows.append(side_by_side([draw_text(np.ascontiguousarray(flat), label, 6, 16, 14, (1, 1, 1))] + heads, gap=4))
    return grid(rows, 1)
