"""Region masks of an atlas (forehead, cheeks, lips, scalp) from the procedural model's
per-vertex geometry, shared by the evaluation (evaluate.py) and the skin-parameter fitting
(skinparams.py)."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .regions import RegionGeometry, region_geometry
from .surface import texel_surface

if TYPE_CHECKING:
    from ..template import Template


@dataclass(frozen=True)
class RegionMasks:
    """(H, W) bool masks of each region at one atlas size (texel centres inside the islands)."""

    tile_px: int
    masks: dict
    inside: np.ndarray


def texel_fields(template: Template, tile_px: int):
    """The per-texel inputs of a region selection: the texel surface at ``tile_px``, the region
    geometry, its channels by name (per island texel) and the texels' height y (mm)."""
    surf = texel_surface(template, int(tile_px), 0)
    ch = {n: surf.channels[:, k] for k, n in enumerate(RegionGeometry.CHANNELS)}
    return surf, region_geometry(template), ch, surf.tm.positions[:, 1]


def rasterize(surf, sel: dict) -> dict:
    """Per-texel selections (island texels) -> (H, W) bool atlas masks, inside the islands."""
    h, w = surf.tm.shape
    out = {}
    for name, m in sel.items():
        img = np.zeros(h * w, bool)
        img[surf.tm.index[m & surf.tm.inside]] = True
        out[name] = img.reshape(h, w)
    return out


@functools.lru_cache(maxsize=4)
def region_masks(template: Template, tile_px: int) -> RegionMasks:
    """Forehead (its part), cheeks (within 18 mm of the cheek centres, off the lips and nose),
    lips (inside the outer lip contour, outside the inner one), scalp (off the face, above the
    ears' top), from the procedural model's per-vertex geometry. Kept per (template, size)."""
    surf, g, ch, y = texel_fields(template, tile_px)
    sel = {
        "forehead": (ch["forehead"] > 0.5) & (ch["brow_dy"] > 8.0),
        "cheeks": (ch["cheek_d"] < 18.0) & (ch["lip_sd"] > 4.0) & (ch["nose"] < 0.3) & (ch["eye_d"] > 6.0),
        "lips": (ch["lip_sd"] < -0.5) & (ch["lip_inner_d"] > 1.0),
        "scalp": (ch["face"] < 0.2) & (ch["ears"] < 0.1) & (y > g.ear_top_y + 10.0),
    }
    masks = rasterize(surf, sel)
    inside = rasterize(surf, {"inside": np.ones(len(y), bool)})["inside"]
    return RegionMasks(int(tile_px), masks, inside)


def check_mask_size(masks: RegionMasks, h: int) -> RegionMasks:
    if masks.tile_px == h:
        return masks
    raise ValueError(f"masks are for {masks.tile_px} px tiles, images are {h} px")


def window_cover(mask: np.ndarray, p: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols, share): top-left corners of the p x p windows on a stride-p/2 grid over
    ``mask`` (H, W) and the share of each window's texels inside it (summed-area table)."""
    c = np.pad(np.cumsum(np.cumsum(mask, 0), 1), ((1, 0), (1, 0)))
    rows, cols = np.arange(0, mask.shape[0] - p + 1, p // 2), np.arange(0, mask.shape[1] - p + 1, p // 2)
    r, q = (a.ravel() for a in np.meshgrid(rows, cols, indexing="ij"))
    return r, q, (c[r + p, q + p] - c[r, q + p] - c[r + p, q] + c[r, q]) / p ** 2


# The full-resolution regions of the patch measures (evaluate.py) and of the region-aware detail
# (detail.py): one definition for both.
FULL_REGIONS = ("face", "lips", "eyes", "scalp", "neck")


@functools.lru_cache(maxsize=2)
def full_region_masks(template: Template, tile_px: int) -> dict:
    """(H, W) bool masks of FULL_REGIONS at ``tile_px``: face (forehead and cheeks skin, also
    nose, chin and the rest of the face part off lips and eyes), lips (vermilion), eyes (the
    lids, within 12 mm of the lid contour), scalp (above the ears' top, off the face), neck
    (below the jaw line, off the face and ears)."""
    surf, g, ch, y = texel_fields(template, tile_px)
    sel = {
        "face": (ch["face"] > 0.7) & (ch["lip_sd"] > 3.0) & (ch["eye_d"] > 12.0) & (ch["brow_dh"] > 8.0),
        "lips": (ch["lip_sd"] < -0.5) & (ch["lip_inner_d"] > 1.0),
        "eyes": (ch["eye_d"] < 12.0) & (ch["eye_d"] > 0.8),
        "scalp": (ch["face"] < 0.2) & (ch["ears"] < 0.1) & (y > g.ear_top_y + 10.0),
        "neck": (ch["face"] < 0.2) & (ch["ears"] < 0.1) & (y < g.chin_y - 15.0),
    }
    return rasterize(surf, sel)
